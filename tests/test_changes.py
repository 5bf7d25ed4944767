"""Camera change detection, offline and online, on transform series from synthetic ground truth."""
from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
import torch

from e2h_torch.changes import OnlineChangeDetector, detect_changes, noise_scales, robust_noise, segment_index
from e2h_torch.pose import ReferencePose
from e2h_torch.simulation import RunConfig, measured_track

H, W = 720, 1280


def tracks(cfg: RunConfig, seed: int, noise: float = 0.02):
    return measured_track(cfg, seed, noise)


def measured(program: str, seed: int, **cur):
    """The per-frame camera series of a current run against its reference run."""
    base = RunConfig(program=program, duration_s=4.0)
    ref = tracks(base, 100 + seed)
    res = ReferencePose(ref, (H, W), offset=0)(tracks(replace(base, seed=seed, **cur), 200 + seed))
    return res


def synthetic_series(n=160, steps=((50, (0.3, 2.0, -1.0)), (110, (0.0, -0.8, 0.0))), noise=(0.016, 0.02, 0.02),
                     vib=0.3, seed=0):
    g = np.random.default_rng(seed)
    x = np.zeros((n, 3))
    for k, s in steps:
        x[k:] += s
    x += g.normal(size=(n, 3)) * np.asarray(noise)
    t = np.arange(n) / 25.0
    x[:, 1] += vib * np.sin(2 * np.pi * 7.3 * t + 0.4)
    x[:, 2] += vib * np.sin(2 * np.pi * 9.6 * t + 1.1)
    return x


@pytest.mark.parametrize("program, bump_frame, bump, vib", [
    ("rotation", 33, (0.5, 6.0, -4.0), 0.0),
    ("shift_rotate", 61, (0.0, 1.5, 0.0), 0.3),
    ("fine_shift", 47, (0.2, 0.0, 0.0), 0.3),
    ("static", 20, (0.0, 0.0, -0.8), 0.3),
])
def test_every_bump_found_within_one_frame(program, bump_frame, bump, vib):
    res = measured(program, seed=bump_frame, bump_frame=bump_frame, bump=bump, vibration_px=vib)
    assert len(res.changes) == 1, res.changes
    c = res.changes[0]
    assert abs(c.frame - bump_frame) <= 1
    tol_px = 0.05 + 0.3 * vib
    assert abs(c.dtheta_deg - bump[0]) <= 0.01
    assert abs(c.dx_px - bump[1]) <= tol_px and abs(c.dy_px - bump[2]) <= tol_px
    assert math.isclose(c.dx_mm, c.dx_px * RunConfig().mm_per_px)
    assert c.time_s == pytest.approx(c.frame / 25.0)


@pytest.mark.parametrize("program", ["rotation", "shift_rotate", "fine_shift", "static"])
@pytest.mark.parametrize("vib", [0.0, 0.3])
def test_no_false_alarms_without_a_bump(program, vib):
    for seed in range(2):
        res = measured(program, seed=seed, camera=(0.4, -5.0, 3.0), vibration_px=vib)
        assert res.changes == [], (program, vib, seed, res.changes)
        assert int(res.segment.max()) == 0


def test_two_steps_and_masked_rows():
    x = synthetic_series()
    valid = np.ones(len(x), bool)
    valid[[10, 49, 77]] = False
    x[77] = np.nan
    ch = detect_changes(torch.from_numpy(x), torch.from_numpy(valid), frame=torch.arange(len(x)) + 1000)
    assert [c.frame for c in ch] == [1050, 1110]
    assert ch[0].dx_px == pytest.approx(2.0, abs=0.15) and ch[1].dx_px == pytest.approx(-0.8, abs=0.15)
    assert ch[0].dtheta_deg == pytest.approx(0.3, abs=0.01)
    seg = segment_index(len(x), ch)
    assert seg[49] == 0 and seg[50] == 1 and seg[110] == 2


def test_min_step_and_short_series():
    x = synthetic_series(steps=((50, (0.0, 0.3, 0.0)),), vib=0.0)
    assert detect_changes(x) == []  # 0.3 px < min_step 0.5 px
    assert [c.frame for c in detect_changes(x, min_step=(0.05, 0.2, 0.2))] == [50]
    assert detect_changes(x[:4]) == []
    with pytest.raises(ValueError, match="min_step"):
        detect_changes(x, min_step=(1.0, 2.0))
    with pytest.raises(ValueError, match="camera"):
        detect_changes(np.zeros((5, 2)))


def test_robust_noise_ignores_steps():
    x = synthetic_series(vib=0.0)
    s = robust_noise(x)
    np.testing.assert_allclose(s, [0.016, 0.02, 0.02], rtol=0.25)


@pytest.mark.parametrize("batch", [1, 7])
@pytest.mark.parametrize("known_noise", [True, False])
def test_online_detector_latency_bound(batch, known_noise):
    x = synthetic_series(n=200, steps=((20, (0.0, 3.0, 0.0)), (90, (0.3, 0.0, 0.0)), (150, (0.0, 0.0, 0.9))))
    offline = detect_changes(x)
    assert len(offline) == 3 and all(abs(c.frame - f) <= 1 for c, f in zip(offline, (20, 90, 150)))
    det = OnlineChangeDetector(**(dict(zip(("noise", "scale"), noise_scales(x))) if known_noise else {}))
    found = []
    for i in range(0, len(x), batch):
        found += det.update(torch.from_numpy(x[i:i + batch]), frame=np.arange(i, min(i + batch, len(x))))
    assert len(found) == 3 and all(abs(c.frame - f) <= 1 for c, f in zip(found, (20, 90, 150)))
    for c in found:
        warm = det.warmup + det.guard - c.frame  # a change within the warm-up is raised when it ends
        bound = det.latency if (known_noise or c.latency > warm) else warm
        assert 0 <= c.latency <= bound + batch - 1, (c, bound)
    assert det.latency == 9 + det.guard == 11  # window - 1, and the guard rows after the last row tested
    assert found[1].dtheta_deg == pytest.approx(0.3, abs=0.03)


def test_online_matches_offline_on_a_measured_run_and_skips_invalid():
    res = measured("shift_rotate", seed=3, bump_frame=55, vibration_px=0.3)
    det = OnlineChangeDetector()
    valid = res.raw_valid.clone()
    valid[56] = False
    got = []
    for i in range(len(res.raw)):
        got += det.update(res.raw[i], valid=valid[i:i + 1], frame=res.frame[i:i + 1], time_s=res.time_s[i:i + 1])
    # Rows 54-55 and 57-58, within ``guard`` rows of the unmeasured 56, are not used: 59 is the first new-pose row.
    assert [c.frame for c in got] == [59]
    assert got[0].reported_at - 55 <= det.latency + 1 + 2 * det.guard  # the unused rows lengthen the wait
    det.reset()
    assert det.changes == []


def _alternating_steps(sigma_deg: float, n_steps: int = 200, gap: int = 150, step_deg: float = 0.05, seed: int = 1):
    """White noise with rotation steps of ``step_deg`` every ``gap`` rows, alternately up and back: (x, step rows)."""
    g = np.random.default_rng(seed)
    x = g.normal(size=(gap * (n_steps + 1), 3)) * np.array([sigma_deg, 0.02, 0.02])
    at = np.arange(1, n_steps + 1) * gap
    for j, f in enumerate(at):
        x[f:, 0] += step_deg if j % 2 == 0 else -step_deg
    return x, at


def _report_delays(det: OnlineChangeDetector, x: np.ndarray, at: np.ndarray, gap: int) -> np.ndarray:
    rep = np.array([c.reported_at for c in det.update(x)])
    out = []
    for f in at:
        h = np.flatnonzero((rep >= f) & (rep < f + gap))
        out.append(rep[h[0]] - f if h.size else gap)
    return np.array(out)


def test_longer_right_parts_decide_steps_close_to_the_threshold():
    """Steps of min_step at a noise where the window test alone misses some when the window has just filled."""
    x, at = _alternating_steps(0.016)
    noise = (0.016, 0.02, 0.02)
    det = OnlineChangeDetector(noise=noise)
    assert det.extend == 2
    late = _report_delays(det, x, at, 150)
    assert late.max() <= det.latency + det.extend, late.max()
    assert (late > det.latency).any()  # some are decided by the longer parts, after the window test's bound
    only_window = _report_delays(OnlineChangeDetector(noise=noise, extend=0), x, at, 150)
    assert only_window.max() > det.latency + det.extend  # without them, some are reported later still
    assert len(det.changes) == len(at)  # one change per step, none in between


def test_online_parameters_are_checked():
    with pytest.raises(ValueError, match="extend"):
        OnlineChangeDetector(window=10, extend=11)
    with pytest.raises(TypeError, match="extend"):
        OnlineChangeDetector(extend=1.5)
    with pytest.raises(ValueError, match="trim"):
        OnlineChangeDetector(window=10, trim=5)
    assert OnlineChangeDetector(window=10, trim=4).trim == 4
