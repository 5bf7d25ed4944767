"""Per-segment camera models in the correction, change confirmation, machine errors, time alignment, bad input.

Scenes: a pinhole camera tilted over the bed (simulation.RunConfig(pinhole=...)), tracks = true projected
centres + Gaussian noise (simulation.measured_track), no video rendering.
"""
from __future__ import annotations

import dataclasses
from dataclasses import replace

import pytest
import torch

from e2h_torch._camera_turn import L_PX, fit_turn, turn_matrix
from e2h_torch.camera_models import apply_model
from e2h_torch.changes import CameraChange
from e2h_torch.pinhole import PinholeCamera
from e2h_torch.pose import ReferencePose, estimate_offset, warp_frames
from e2h_torch.segment_models import confirm_changes, fit_segment_cameras
from e2h_torch.simulation import RunConfig, camera_homographies, ground_truth, measured_track
from e2h_torch.track import Track

H, W = 720, 1280
BUMP = (0.2, -0.12, 0.4)


def tilted_runs(program="sweep", duration_s=4.0, tilt=18.0, bump=BUMP, noise=0.025, bump_at=0.5):
    ref_cfg = RunConfig(program=program, duration_s=duration_s, pinhole=PinholeCamera(tilt_deg=tilt))
    n = ref_cfg.n_frames
    cur_cfg = replace(ref_cfg, pinhole=replace(ref_cfg.pinhole, bump_frame=int(n * bump_at), bump_rotation_deg=bump))
    return ref_cfg, cur_cfg, measured_track(ref_cfg, 1, noise), measured_track(cur_cfg, 2, noise)


def truth_rms_mm(track: Track, cfg: RunConfig) -> float:
    gt = ground_truth(cfg)
    e = torch.cat([track.red - torch.stack([gt["x_red"], gt["y_red"]], 1),
                   track.blue - torch.stack([gt["x_blue"], gt["y_blue"]], 1)])
    return float(e.norm(dim=1).square().mean().sqrt()) * cfg.mm_per_px


def sub(track: Track, a: int, b: int) -> Track:
    """Rows a..b-1 of a track, renumbered from frame 0."""
    out = {}
    for f in dataclasses.fields(track):
        v = getattr(track, f.name)
        out[f.name] = v[a:b] if isinstance(v, torch.Tensor) and v.dim() and v.shape[0] == len(track) else v
    t = replace(track, **out)
    return replace(t, frame=torch.arange(b - a))


@pytest.fixture(scope="module")
def sweep():
    return tilted_runs()


def test_homography_per_segment_beats_rigid_on_a_tilted_sweep(sweep):
    ref_cfg, cur_cfg, ref, cur = sweep
    rigid = ReferencePose(ref, (H, W), offset=0, camera_model="rigid")(cur)
    auto = ReferencePose(ref, (H, W), offset=0, camera_model="auto")(cur)
    assert [c.frame for c in auto.changes] == [c.frame for c in rigid.changes]
    assert len(auto.changes) == 1 and abs(auto.changes[0].frame - 50) <= 1
    # Before the bump both runs see the same camera: a larger model than rigid is refused (F test), and the
    # segment is taken for the reference camera turned (by nothing).
    assert auto.segment_cameras.model == ("homography", "homography")
    assert "refused" in auto.segment_cameras.reason[0] and "F = " in auto.segment_cameras.reason[0]
    assert "camera turned" in auto.segment_cameras.note[0] and "chained" in auto.segment_cameras.note[1]
    e_rigid, e_auto = truth_rms_mm(rigid.corrected, ref_cfg), truth_rms_mm(auto.corrected, ref_cfg)
    assert e_auto <= 0.012 and e_rigid >= 0.025, (e_auto, e_rigid)
    # The applied model is the true relative homography to a fraction of a pixel over the segment.
    h_true = camera_homographies(cur_cfg)[-1] @ torch.linalg.inv(camera_homographies(ref_cfg)[-1])
    assert (auto.h[-1] / auto.h[-1][2, 2] - h_true / h_true[2, 2]).abs()[:2, :2].max() < 2e-3
    se = auto.camera_se
    assert torch.isfinite(se).all() and (se[:, 1:] > 0).all() and (se[:, 1:] < 0.05).all()


def test_rigid_model_is_the_papers_median(sweep):
    _, _, ref, cur = sweep
    a = ReferencePose(ref, (H, W), offset=0)(cur)
    b = ReferencePose(ref, (H, W), offset=0, camera_model="rigid")(cur)
    torch.testing.assert_close(a.camera, b.camera)
    assert a.segment_cameras is None and a.camera_model == "rigid"


def test_a_change_the_segment_models_agree_on_is_dropped(sweep):
    _, _, ref, cur = sweep
    res = ReferencePose(ref, (H, W), offset=0, camera_model="auto")(cur)
    real = res.changes[0]
    fake = CameraChange(index=25, frame=25, time_s=1.0, dtheta_deg=0.0, dx_px=0.6, dy_px=0.0)
    rr, rb, cr, cb = ref.red.double(), ref.blue.double(), cur.red.double(), cur.blue.double()
    valid = torch.ones(len(ref), dtype=torch.bool)
    kept, dropped = confirm_changes(rr, rb, cr, cb, valid, [fake, real], (H, W), model="auto")
    assert kept == [real] and len(dropped) == 1 and "frame 25" in dropped[0]


def test_a_real_bump_under_vibration_is_kept():
    # Untilted camera, vibration 0.3 px: the segment models' standard errors are large, but two maps fit the
    # two sides far better than one (Chow's F), so the 1.5 px bump stays, as with the rigid model.
    base = RunConfig(program="shift_rotate", duration_s=4.0)
    ref = measured_track(base, 161, 0.02)
    cur = measured_track(replace(base, seed=61, bump_frame=61, bump=(0.0, 1.5, 0.0), vibration_px=0.3), 261, 0.02)
    for model in ("rigid", "auto"):
        res = ReferencePose(ref, (H, W), offset=0, camera_model=model)(cur)
        assert [c.frame for c in res.changes] == [61], (model, res.changes, res.dropped_changes)


def _inject(track: Track, mm: torch.Tensor, mm_per_px: float) -> Track:
    px = (mm / mm_per_px)[:, None] * torch.tensor([1.0, 0.0], dtype=torch.float64)
    return replace(track, red=track.red + px, blue=track.blue + px)


def _kept(base: Track, moved: Track, inj: torch.Tensor, mm_per_px: float) -> float:
    d = ((moved.red[:, 0] + moved.blue[:, 0]) - (base.red[:, 0] + base.blue[:, 0])) / 2 * mm_per_px
    a, b = d - d.mean(), inj - inj.mean()
    return float((a * b).sum() / (b * b).sum())


MACHINE_ERRORS = {
    "short": lambda t: ((t >= 20) & (t < 30)).double() * 0.05,
    "most of a segment": lambda t: ((t >= 62) & (t < 97)).double() * 0.05,
    "across the change": lambda t: ((t >= 40) & (t < 62)).double() * 0.05,
    "drift": lambda t: 0.02 * t / (len(t) - 1),
    "drift and a stretch": lambda t: 0.02 * t / (len(t) - 1) + ((t >= 70) & (t < 80)).double() * 0.05,
}


@pytest.mark.parametrize("focal_px", [1400.0, None])
@pytest.mark.parametrize("case", list(MACHINE_ERRORS))
def test_machine_errors_are_kept_with_the_homography(sweep, case, focal_px):
    ref_cfg, _, ref, cur = sweep
    mm = ref_cfg.mm_per_px
    inj = MACHINE_ERRORS[case](torch.arange(len(cur), dtype=torch.float64))
    pose = ReferencePose(ref, (H, W), offset=0, camera_model="auto", focal_px=focal_px)
    kept = _kept(pose(cur).corrected, pose(_inject(cur, inj, mm)).corrected, inj, mm)
    assert 0.9 <= kept <= 1.1, kept


def test_turn_and_focal_term_from_red_blue_vectors_ignore_machine_errors():
    # Points of a camera turn (f = 1400 px) with a different machine error in every frame (both disks moved
    # alike): the red - blue fit recovers the turn and the focal term exactly, the position fit does not.
    g = torch.Generator().manual_seed(5)
    c = torch.tensor([639.5, 359.5], dtype=torch.float64)
    true = torch.tensor([4.9, -2.8, 0.007, (L_PX / 1400.0) ** 2], dtype=torch.float64)
    red = torch.rand(60, 2, generator=g, dtype=torch.float64) * torch.tensor([900.0, 500.0]) + 190.0
    ref = torch.stack([red, red + torch.tensor([-120.0, 60.0], dtype=torch.float64)], 1)  # (60, 2 disks, 2)
    cur = apply_model(turn_matrix(true, c)[None], ref.reshape(1, -1, 2))[0].reshape(60, 2, 2)
    cur = cur + 0.3 * torch.randn(60, 1, 2, generator=g, dtype=torch.float64)
    par, cov, _ = fit_turn(ref, cur, c, shift=true[:2], differences=True)
    torch.testing.assert_close(par[2:], true[2:], atol=1e-9, rtol=0)
    assert float(cov[2, 2]) > 0 and float(cov[3, 3]) > 0 and float(cov[0, 0]) == 0
    by_pos, _, _ = fit_turn(ref.reshape(-1, 2), cur.reshape(-1, 2), c, shift=true[:2])
    assert abs(float(by_pos[2] - true[2])) > 1e-5


def test_camera_turn_is_the_rotation_of_a_pinhole_camera():
    # K R K^-1 of a turn about the camera centre (principal point at the image centre).
    c = torch.tensor([639.5, 359.5], dtype=torch.float64)
    f = 1400.0
    omega = torch.tensor([0.003, -0.005, 0.007], dtype=torch.float64)  # about x (tilt), y (pan), z (roll)
    wx = torch.tensor([[0.0, -omega[2], omega[1]], [omega[2], 0.0, -omega[0]], [-omega[1], omega[0], 0.0]],
                      dtype=torch.float64)
    k = torch.tensor([[f, 0.0, c[0]], [0.0, f, c[1]], [0.0, 0.0, 1.0]], dtype=torch.float64)
    want = k @ torch.linalg.matrix_exp(wx) @ torch.linalg.inv(k)
    par = torch.tensor([f * omega[1], -f * omega[0], omega[2], (L_PX / f) ** 2], dtype=torch.float64)
    got = turn_matrix(par, c)
    torch.testing.assert_close(got / got[2, 2], want / want[2, 2], atol=1e-9, rtol=1e-10)
    rigid = turn_matrix(torch.tensor([2.0, -1.0, 0.01, 0.0], dtype=torch.float64), c)
    assert float(rigid[2, :2].abs().max()) == 0.0  # Q = 0: a rigid change


def test_rigid_model_absorbs_a_long_machine_error(sweep):
    # The paper's median per segment takes a long stretch of machine error for the camera.
    ref_cfg, _, ref, cur = sweep
    inj = MACHINE_ERRORS["most of a segment"](torch.arange(len(cur), dtype=torch.float64))
    pose = ReferencePose(ref, (H, W), offset=0, camera_model="rigid")
    kept = _kept(pose(cur).corrected, pose(_inject(cur, inj, ref_cfg.mm_per_px)).corrected, inj, ref_cfg.mm_per_px)
    assert kept < 0.6, kept


def test_chaining_keeps_a_machine_error_across_a_change(sweep):
    ref_cfg, _, ref, cur = sweep
    mm = ref_cfg.mm_per_px
    inj = MACHINE_ERRORS["across the change"](torch.arange(len(cur), dtype=torch.float64))
    out = {}
    for chain in (True, False):
        r = ReferencePose(ref, (H, W), offset=0, camera_model="auto", focal_px=1400.0, chain=chain)
        out[chain] = _kept(r(cur).corrected, r(_inject(cur, inj, mm)).corrected, inj, mm)
    assert out[True] >= 0.9 and out[False] < 0.6, out


def test_per_frame_mode_erases_machine_errors(sweep):
    ref_cfg, _, ref, cur = sweep
    mm = ref_cfg.mm_per_px
    t = torch.arange(len(cur), dtype=torch.float64)
    inj = ((t >= 20) & (t < 30)).double() * 0.05
    pose = ReferencePose(ref, (H, W), offset=0, mode="per-frame")
    assert abs(_kept(pose(cur).corrected, pose(_inject(cur, inj, mm)).corrected, inj, mm)) < 0.05


# ----------------------------------------------------------------------------- time alignment

@pytest.mark.parametrize("model", ["rigid", "auto"])
def test_tilted_rotation_is_not_aligned_to_a_wrong_lag(model):
    _, _, ref, cur = tilted_runs(program="rotation", duration_s=9.6)
    est = estimate_offset(ref, cur, model=model, max_lag=30)
    assert est.offset == 0
    if model == "auto":  # a homography absorbs a time shift of a turn: every lag fits
        assert est.ambiguous and "match" in est.reason


@pytest.mark.parametrize("case,true", [("equal", 0), ("unequal", 0), ("late", -5), ("early", 3)])
def test_periodic_program_several_periods(case, true):
    base = RunConfig(program="fine_shift", fps=10.0, duration_s=9.6)  # period 24 frames, 4 periods
    ref = measured_track(base, 1)
    cur = measured_track(replace(base, camera=(0.3, 3.0, -2.0), bump_frame=50), 2)
    n = len(ref)
    cuts = {"equal": (0, n, 0, n), "unequal": (0, n, 0, n - 20), "late": (0, n - 5, 5, n), "early": (3, n, 0, n - 3)}
    ra, rb, ca, cb = cuts[case]
    est = estimate_offset(sub(ref, ra, rb), sub(cur, ca, cb), model="auto")
    assert est.offset == true
    assert est.ambiguous and est.runner_up, "several cycles match: flagged, with runner-ups"
    assert all(abs(abs(lag - true) % 24) <= 1 or abs(abs(lag - true) % 24 - 24) <= 1 for lag, _ in est.runner_up[:2])


def test_true_offset_is_found_without_ambiguity():
    long = RunConfig(program="shift_rotate", duration_s=5.0)
    ref, cur = measured_track(long, 5), measured_track(replace(long, camera=(0.3, 4.0, -2.0)), 6)
    est = estimate_offset(sub(ref, 0, 100), sub(cur, 7, 107), max_lag=15, model="auto")
    assert est.offset == -7 and not est.ambiguous


# ----------------------------------------------------------------------------- bad input

def test_static_target_falls_back_with_a_reason():
    ref_cfg = RunConfig(program="static", duration_s=2.0, pinhole=PinholeCamera(tilt_deg=18.0))
    cur_cfg = replace(ref_cfg, pinhole=replace(ref_cfg.pinhole, bump_frame=0, bump_rotation_deg=BUMP))
    ref, cur = measured_track(ref_cfg, 1), measured_track(cur_cfg, 2)
    res = ReferencePose(ref, (H, W), offset=0, camera_model="auto")(cur)
    assert res.segment_cameras.model[0] in ("rigid", "similarity")
    assert "does not support affine" in res.segment_cameras.reason[0]
    assert torch.isfinite(res.corrected.red).all() and torch.isfinite(res.camera_se).all()
    for offset in (0, None):  # the time alignment itself never needs more than the data support
        with pytest.raises(ValueError, match=r"segment 0 \(frames 0-49\): camera model 'homography' cannot be "
                                             r"estimated"):
            ReferencePose(ref, (H, W), offset=offset, camera_model="homography")(cur)


def test_degenerate_segments_never_give_nan():
    rr = torch.tensor([[100.0, 100.0]]).repeat(6, 1)
    rb = rr + torch.tensor([40.0, 0.0])
    cr, cb = rr + 1.0, rb + 1.0
    seg = torch.tensor([0, 0, 0, 0, 1, 1])
    cams = fit_segment_cameras(rr, rb, cr, cb, torch.ones(6, dtype=torch.bool), seg, torch.arange(6), (H, W), model="auto")
    assert torch.isfinite(cams.h).all() and torch.isfinite(cams.cov_h).all()
    assert all(m in ("translation", "rigid", "similarity") for m in cams.model)
    assert all(r for r in cams.reason)  # every refusal is stated
    # A segment without a valid frame borrows its neighbour's model.
    valid = torch.tensor([True, True, True, True, False, False])
    cams = fit_segment_cameras(rr, rb, cr, cb, valid, seg, torch.arange(6), (H, W), model="auto")
    torch.testing.assert_close(cams.h[1], cams.h[0])
    assert "no frame" in cams.reason[1]
    # A change one frame before the end (a side of one frame, points in one spot) is tested, not an error.
    last = CameraChange(index=5, frame=5, time_s=0.2, dtheta_deg=0.0, dx_px=1.0, dy_px=0.0)
    kept, dropped = confirm_changes(rr, rb, cr, cb, torch.ones(6, dtype=torch.bool), [last], (H, W))
    assert kept == [] and len(dropped) == 1 and "frame 5" in dropped[0]


def test_non_rigid_model_needs_segments_mode():
    ref = measured_track(RunConfig(program="static", duration_s=1.0), 1)
    with pytest.raises(ValueError, match="needs mode 'segments'"):
        ReferencePose(ref, (H, W), mode="per-frame", camera_model="homography")
    with pytest.raises(ValueError, match="camera_model"):
        ReferencePose(ref, (H, W), camera_model="projective")


def test_warp_frames_applies_a_homography():
    h = torch.tensor([[1.0, 0.01, 3.0], [-0.01, 1.0, -2.0], [1e-5, -2e-5, 1.0]], dtype=torch.float64)
    img = torch.zeros(1, 1, 64, 96)
    img[..., 30, 40] = 1.0
    fwd = warp_frames(img, h, inverse=False, mode="nearest")
    p = h @ torch.tensor([40.0, 30.0, 1.0], dtype=torch.float64)
    y, x = divmod(int(fwd[0, 0].argmax()), 96)
    assert abs(x - float(p[0] / p[2])) <= 1 and abs(y - float(p[1] / p[2])) <= 1
    back = warp_frames(fwd, h, inverse=True, mode="nearest")
    y2, x2 = divmod(int(back[0, 0].argmax()), 96)
    assert abs(x2 - 40) <= 1 and abs(y2 - 30) <= 1
    with pytest.raises(ValueError, match="camera must have shape"):
        warp_frames(img, torch.zeros(2, 3, 3))


# ----------------------------------------------------------------------------- report and command line

def test_cli_camera_model_report_and_columns(sweep, tmp_path, capsys):
    from e2h_torch.cli import main
    from e2h_torch.io import read_csv

    _, _, ref, cur = sweep
    ref.to_csv(tmp_path / "ref.csv")
    cur.to_csv(tmp_path / "cur.csv")
    rc = main(["correct", str(tmp_path / "cur.csv"), "--reference", str(tmp_path / "ref.csv"), "--out",
               str(tmp_path / "out"), "--size", "1280x720", "--camera-model", "auto", "--no-plots"])
    assert rc == 0
    first = capsys.readouterr().out.splitlines()[0]
    assert "camera model auto" in first
    cam = read_csv(tmp_path / "out" / "camera.csv")
    assert list(cam)[:4] == ["frame", "dx_px", "dy_px", "dtheta_deg"]
    assert set(cam["model_dof"]) == {8}
    assert abs(cam["h31"][-1]) > 1e-7  # perspective terms survive the CSV
    assert (cam["applied_dx_se_px"] > 0).all() and (cam["applied_dtheta_se_deg"] > 0).all()
    md = (tmp_path / "out" / "errors.md").read_text()
    assert "## Camera per segment" in md and "homography" in md and "refused" in md
    assert "## Time alignment" in md and "runner-up" in md and "se_dx_px" in md


def test_cli_flags_an_ambiguous_alignment(tmp_path, capsys):
    from e2h_torch.cli import main

    base = RunConfig(program="fine_shift", fps=10.0, duration_s=9.6)
    measured_track(base, 1).to_csv(tmp_path / "ref.csv")
    measured_track(replace(base, camera=(0.3, 3.0, -2.0)), 2).to_csv(tmp_path / "cur.csv")
    rc = main(["correct", str(tmp_path / "cur.csv"), "--reference", str(tmp_path / "ref.csv"), "--out",
               str(tmp_path / "out"), "--size", "1280x720", "--no-plots"])
    assert rc == 0
    assert "TIME ALIGNMENT AMBIGUOUS" in capsys.readouterr().out.splitlines()[0]
    assert "The time alignment is ambiguous" in (tmp_path / "out" / "errors.md").read_text()


def test_cli_explicit_homography_on_a_static_target_names_the_segment(tmp_path, capsys):
    from e2h_torch.cli import main

    base = RunConfig(program="static", duration_s=2.0)
    measured_track(base, 1).to_csv(tmp_path / "ref.csv")
    measured_track(replace(base, camera=(0.3, 3.0, -2.0)), 2).to_csv(tmp_path / "cur.csv")
    rc = main(["correct", str(tmp_path / "cur.csv"), "--reference", str(tmp_path / "ref.csv"), "--out",
               str(tmp_path / "out"), "--size", "1280x720", "--offset", "0", "--camera-model", "homography"])
    err = capsys.readouterr().err
    assert rc == 2 and "segment 0 (frames 0-49)" in err and "homography" in err and "cannot be estimated" in err
    assert not (tmp_path / "out").exists()
