"""FiducialDetector on synthetic frames with known sub-pixel geometry."""
from __future__ import annotations

import math

import pytest
import torch

from e2h_torch.fiducial import ColourSegmenter, FiducialDetector
from e2h_torch.simulation import RunConfig, render_run

# 640x360 frames: the seed's camera at half resolution (disk radius ~12.4 px).
SMALL = dict(height=360, width=640, um_per_px=562.5, fps=10.0)
RADII = (8.0, 20.0)


@pytest.fixture(scope="module")
def clean_run():
    cfg = RunConfig(program="rotation", duration_s=0.4, noise_sigma=1.0, camera=(0.3, 1.7, -2.2), **SMALL)
    frames, truth = next(render_run(cfg, chunk_size=4))
    return frames, truth


def centre_errors(res, truth):
    e = torch.stack([res.red[:, 0] - truth["x_red"], res.red[:, 1] - truth["y_red"],
                     res.blue[:, 0] - truth["x_blue"], res.blue[:, 1] - truth["y_blue"]], dim=1)
    return e


@pytest.mark.parametrize("coarse_to_fine", [True, False])
@pytest.mark.parametrize("refine_on", ["luma", "colour"])
def test_sub_pixel_centres_radii_and_theta(clean_run, coarse_to_fine, refine_on):
    frames, truth = clean_run
    det = FiducialDetector(RADII, coarse_to_fine=coarse_to_fine, refine_on=refine_on)
    with torch.no_grad():
        res = det(frames)
    assert res.found.all()
    e = centre_errors(res, truth)
    rmse = float(e.pow(2).mean().sqrt())
    print(f"coarse_to_fine={coarse_to_fine} refine_on={refine_on}: centre RMSE {rmse:.4f} px")
    assert rmse < 0.1  # a pixel-quantised detector is off by ~0.3 px RMS
    assert float((res.radius - truth["r_red"][:, None]).abs().max()) < 0.25
    assert float((res.theta_deg - truth["theta_deg"]).abs().max()) < 0.1
    assert res.red.dtype == torch.float32 and res.found.dtype == torch.bool
    assert (res.score > 0.5).all()


def test_missing_disk_is_nan_and_not_found(clean_run):
    frames, truth = clean_run
    f = frames[:2].clone()
    x, y, r = (float(truth[k][0]) for k in ("x_blue", "y_blue", "r_blue"))
    f[0, :, int(y - r - 3) : int(y + r + 4), int(x - r - 3) : int(x + r + 4)] = 236  # paper over the blue disk
    res = FiducialDetector(RADII)(f)
    assert res.found[0].tolist() == [True, False] and res.found[1].tolist() == [True, True]
    assert torch.isnan(res.blue[0]).all() and math.isnan(float(res.radius[0, 1])) and float(res.score[0, 1]) == 0
    assert math.isnan(float(res.theta_deg[0])) and not math.isnan(float(res.theta_deg[1]))


def test_no_target_no_detection():
    cfg = RunConfig(program="static", duration_s=0.1, **SMALL)
    frames, truth = next(render_run(cfg))
    # Cover the whole target (paper and both disks) with grey bed.
    lo_x = int(min(truth["x_red"][0], truth["x_blue"][0]) - 60)
    hi_x = int(max(truth["x_red"][0], truth["x_blue"][0]) + 60)
    lo_y = int(min(truth["y_red"][0], truth["y_blue"][0]) - 60)
    hi_y = int(max(truth["y_red"][0], truth["y_blue"][0]) + 60)
    frames = frames.clone()
    frames[:, :, lo_y:hi_y, lo_x:hi_x] = 115
    res = FiducialDetector(RADII)(frames)
    assert not res.found.any()
    assert torch.isnan(res.red).all() and torch.isnan(res.theta_deg).all()


def test_occlusion_found_when_mostly_visible_never_when_covered():
    cfg = RunConfig(program="static", duration_s=3.0, tool=True, **SMALL)
    chunks = list(render_run(cfg, chunk_size=10))
    frames = torch.cat([c[0] for c in chunks])
    vis = torch.cat([c[1]["visible_red"] for c in chunks])
    res = FiducialDetector(RADII)(frames)
    mostly = vis >= 0.7
    covered = vis < 0.25
    assert covered.any() and mostly.sum() > 10
    assert res.found[mostly, 0].all(), f"missed at visibility {vis[mostly & ~res.found[:, 0]].tolist()}"
    assert not res.found[covered, 0].any(), f"found at visibility {vis[covered & res.found[:, 0]].tolist()}"
    assert res.found[:, 1].all()  # blue is never covered


def test_batch_consistency(clean_run):
    frames, _ = clean_run
    det = FiducialDetector(RADII)
    full = det(frames)
    for i in range(frames.shape[0]):
        one = det(frames[i : i + 1])
        assert torch.allclose(one.red, full.red[i : i + 1], atol=1e-4)
        assert torch.allclose(one.blue, full.blue[i : i + 1], atol=1e-4)


def test_float_input_and_empty_batch(clean_run):
    frames, _ = clean_run
    det = FiducialDetector(RADII)
    a = det(frames[:1])
    b = det(frames[:1].float() / 255)
    assert torch.allclose(a.red, b.red, atol=1e-3)
    empty = det(frames[:0])
    assert empty.red.shape == (0, 2) and empty.found.shape == (0, 2) and empty.theta_deg.shape == (0,)


def test_a_no_grad_call_equals_the_inference_call_and_gives_ordinary_tensors(clean_run, monkeypatch):
    frames, _ = clean_run
    det = FiducialDetector(RADII)
    with torch.inference_mode():
        ref = det(frames[:2])
    modes = []
    detect = FiducialDetector._detect

    def spy(self, x):
        modes.append(torch.is_inference_mode_enabled())
        return detect(self, x)

    monkeypatch.setattr(FiducialDetector, "_detect", spy)
    with torch.no_grad():
        res = det(frames[:2])
    det(frames[:1])  # grad mode: recorded for the segmenter's parameters, not in inference mode
    assert modes == [True, False]
    for name, a, b in zip(res._fields, res, ref):
        assert not a.is_inference(), name
        assert a.dtype == b.dtype and torch.equal(torch.nan_to_num(a), torch.nan_to_num(b)), name
    assert bool(res.found.all())
    w = torch.ones(2, requires_grad=True)  # the outputs can be saved for backward and changed in place
    (res.red[:, 0] * w).sum().backward()
    assert torch.equal(w.grad, res.red[:, 0])
    res.red.add_(1.0)


def test_gradients_reach_frames_and_segmenter(clean_run):
    frames, _ = clean_run
    x = (frames[:1].double() / 255).requires_grad_()
    det = FiducialDetector(RADII, kernel_size=0).double()
    res = det(x)
    loss = res.red.sum() + res.blue.sum() + res.radius.sum()
    loss.backward()
    assert x.grad is not None and torch.isfinite(x.grad).all() and x.grad.abs().sum() > 0


def test_module_moves_and_has_learnable_colour_parameters():
    det = FiducialDetector(RADII)
    names = {n for n, _ in det.named_parameters()}
    assert names == {"segmenter.threshold", "segmenter.log_softness"}
    assert det.double().segmenter.threshold.dtype == torch.float64
    assert "coarse_to_fine=True" in repr(det)


@pytest.mark.parametrize("kwargs, exc, match", [
    ({"radius_range": (0.0, 10.0)}, ValueError, "radius_range"),
    ({"radius_range": (20.0, 10.0)}, ValueError, "radius_range"),
    ({"radius_range": 5}, TypeError, "radius_range"),
    ({"kernel_size": 4}, ValueError, "kernel_size"),
    ({"downsample": 0}, ValueError, "downsample"),
    ({"refine_on": "hsv"}, ValueError, "refine_on"),
    ({"coarse_to_fine": "yes"}, TypeError, "coarse_to_fine"),
])
def test_bad_arguments(kwargs, exc, match):
    with pytest.raises(exc, match=match):
        FiducialDetector(**kwargs)


@pytest.mark.parametrize("bad, exc", [(torch.zeros(3, 32, 32, dtype=torch.uint8), ValueError),
                                      (torch.zeros(1, 1, 32, 32, dtype=torch.uint8), ValueError),
                                      (torch.zeros(1, 3, 32, 32, dtype=torch.int32), TypeError)])
def test_bad_frames(bad, exc):
    with pytest.raises(exc, match="frames"):
        FiducialDetector(RADII)(bad)


def test_segmenter_bad_parameters():
    with pytest.raises(ValueError, match="red.softness"):
        ColourSegmenter(red={"threshold": 0.2, "softness": 0.0})


@pytest.mark.parametrize("layout", ["contiguous", "channels_last"])
def test_crops_are_the_image_slices(layout):
    """Crops inside the image (the strided-view path), near its borders (moved inside) and, with autograd, the
    gather path: all the plain slices at the returned origins."""
    from e2h_torch._hough_refine import crops as _crops

    frames = torch.randint(0, 256, (3, 3, 50, 64), dtype=torch.uint8, generator=torch.Generator().manual_seed(2))
    if layout == "channels_last":
        frames = frames.contiguous(memory_format=torch.channels_last)
    owner = torch.tensor([0, 2, 1, 1, 2])
    centres = torch.tensor([[10.4, 12.6], [63.0, 49.0], [30.2, 20.7], [0.0, 0.0], [40.5, 2.5]])
    size = 21
    got, origin = _crops(frames, owner, centres, size)
    grad, origin2 = _crops(frames.double().requires_grad_(True), owner, centres, size)
    assert got.shape == (5, 3, size, size) and torch.equal(origin, origin2)
    for i in range(5):
        x0, y0 = (int(v) for v in origin[i])
        assert 0 <= x0 <= 64 - size and 0 <= y0 <= 50 - size
        ref = frames[int(owner[i]), :, y0:y0 + size, x0:x0 + size]
        assert torch.equal(got[i], ref) and torch.equal(grad[i].detach(), ref.double())
    inside = (10.4, 12.6)  # far from the borders: centred on the rounded centre
    assert tuple(int(v) for v in origin[0]) == (round(inside[0]) - size // 2, round(inside[1]) - size // 2)


def test_padded_crops_are_the_slices_of_the_replicate_padded_image():
    """Padded crops (the fine stage's, for its filter): inside the image one slice each, near a border the
    gather with a replicated border; both equal the slices of the replicate-padded frames."""
    from e2h_torch._hough_refine import crops as _crops

    frames = torch.randint(0, 256, (3, 3, 50, 64), dtype=torch.uint8, generator=torch.Generator().manual_seed(4))
    size, pad = 15, 2
    padded = torch.nn.functional.pad(frames.float(), (pad,) * 4, mode="replicate").to(torch.uint8)
    for centres, owner in (([[20.0, 15.0], [40.4, 30.6], [33.0, 24.0]], [0, 2, 2]),  # all inside: slices
                           ([[20.0, 15.0], [8.0, 8.0], [60.0, 45.0]], [1, 0, 2])):  # two reach a border
        got, origin = _crops(frames, torch.tensor(owner), torch.tensor(centres), size, pad)
        assert got.shape == (3, 3, size + 2 * pad, size + 2 * pad)
        for i, o in enumerate(owner):
            x0, y0 = (int(v) for v in origin[i])
            assert torch.equal(got[i], padded[o, :, y0 : y0 + size + 2 * pad, x0 : x0 + size + 2 * pad])


@pytest.mark.parametrize("centre", [(40.2, 30.7), (3.0, 2.0), (76.0, 55.0)])
def test_filtered_crop_equals_crop_of_filtered_frame(centre):
    """The fine stage filters padded crops; inside the image that is exactly the filtered frame's crop."""
    from e2h_torch.filters import hybrid_median_blur
    from e2h_torch._hough_refine import crops as _crops

    frames = torch.randint(0, 256, (2, 3, 60, 80), dtype=torch.uint8, generator=torch.Generator().manual_seed(1))
    owner = torch.tensor([1])
    c = torch.tensor([centre])
    size, k = 21, 5
    inner, origin = _crops(hybrid_median_blur(frames, k), owner, c, size)
    padded, origin2 = _crops(frames, owner, c, size, pad=k // 2)
    assert padded.shape[-2:] == (size + k - 1, size + k - 1) and torch.equal(origin, origin2)
    assert torch.equal(hybrid_median_blur(padded, k)[..., k // 2 : k // 2 + size, k // 2 : k // 2 + size], inner)


def test_cpu_sub_batches_give_the_same_result(clean_run, monkeypatch):
    import e2h_torch.fiducial as fid

    frames, _ = clean_run
    det = FiducialDetector(RADII)
    whole = det(frames)
    monkeypatch.setattr(fid, "CPU_CHUNK", 3)  # 4 frames: sub-batches of 3 and 1
    split = det(frames)
    for a, b in zip(whole, split):
        assert torch.equal(torch.nan_to_num(a, nan=-1.0), torch.nan_to_num(b, nan=-1.0))


@pytest.mark.parametrize("by_size", [False, True])
@pytest.mark.parametrize("inference", [True, False])
@pytest.mark.parametrize("threads", [2, 3])
def test_a_cpu_call_gives_the_same_result_on_any_number_of_torch_threads(clean_run, threads, inference, by_size,
                                                                          monkeypatch):
    # the hybrid median's tiles and the OpenCV kernels run on the torch threads (one torch thread each inside
    # them, under the caller's autograd mode); the result does not depend on how many, and the caller's count
    # comes back. by_size: the threads the frames' size gives (these small frames: one); else every thread
    from e2h_torch import _backends

    if not by_size:
        monkeypatch.setattr(_backends, "TORCH_PIXELS_PER_THREAD", 1)
        monkeypatch.setattr(_backends, "IMAGE_PIXELS_PER_THREAD", 1)
    frames, _ = clean_run
    det = FiducialDetector(RADII)
    before = torch.get_num_threads()
    try:
        results = []
        for n in (1, threads):
            torch.set_num_threads(n)
            with torch.inference_mode(inference):
                results.append(det(frames))
            assert torch.get_num_threads() == n
        for a, b in zip(*results):
            assert torch.equal(torch.nan_to_num(a, nan=-1.0), torch.nan_to_num(b, nan=-1.0))
    finally:
        torch.set_num_threads(before)


def test_a_cpu_call_gives_threads_by_the_frames_size(clean_run, monkeypatch):
    # inside the call: torch operations one thread per TORCH_PIXELS_PER_THREAD pixels of a coarse sub-batch
    # (at most CPU_CHUNK frames), the per-image work one per IMAGE_PIXELS_PER_THREAD pixels of all the frames,
    # at most the user's count; the user's count after it
    import e2h_torch.fiducial as fid
    from e2h_torch import _backends

    frames, _ = clean_run
    pixels = frames.shape[0] * frames.shape[-2] * frames.shape[-1]
    seen = []
    real = fid.hybrid_median_blur

    def spy(x, k):
        seen.append((torch.get_num_threads(), _backends.user_threads()))
        return real(x, k)

    monkeypatch.setattr(fid, "hybrid_median_blur", spy)
    det = FiducialDetector(RADII)
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(3)
        assert frames.shape[0] == 4
        for chunk, per_torch, per_image, expected in [(8, pixels, pixels // 2, (1, 2)), (8, 1, 1, (3, 3)),
                                                      (8, 2 * pixels, 4 * pixels, (1, 1)),
                                                      (8, pixels // 2, pixels // 2, (2, 2)),
                                                      (2, pixels // 2, pixels // 2, (1, 2))]:  # 2 of 4 frames
            monkeypatch.setattr(fid, "CPU_CHUNK", chunk)
            monkeypatch.setattr(_backends, "TORCH_PIXELS_PER_THREAD", per_torch)
            monkeypatch.setattr(_backends, "IMAGE_PIXELS_PER_THREAD", per_image)
            seen.clear()
            det(frames)
            assert seen and set(seen) == {expected}
            assert torch.get_num_threads() == 3 and _backends.user_threads() == 3
    finally:
        torch.set_num_threads(before)


def test_a_cpu_call_sets_opencv_threads_once_and_gives_them_back(clean_run, monkeypatch):
    from e2h_torch import _backends

    frames, _ = clean_run
    cv2 = _backends.cv2()
    before = cv2.getNumThreads()
    det = FiducialDetector(RADII)
    try:
        cv2.setNumThreads(2)
        expected = det(frames)
        calls = []
        real = cv2.setNumThreads
        monkeypatch.setattr(cv2, "setNumThreads", lambda n: (calls.append(n), real(n)))
        got = det(frames)
        # one change each way per call, whatever the number of OpenCV kernels inside; the user's count after
        assert calls == [1, 2] and cv2.getNumThreads() == 2
        for a, b in zip(expected, got):
            assert torch.equal(torch.nan_to_num(a, nan=-1.0), torch.nan_to_num(b, nan=-1.0))
    finally:
        cv2.setNumThreads(before)
