"""hough_circles(backend="opencv"): OpenCV's kernels give the torch path's edges up to the int16 rounding."""
from __future__ import annotations

import math

import pytest
import torch

from e2h_torch._edges_opencv import gradient_scale, opencv_edge_points
from e2h_torch._hough_vote import edge_points, get_edge_features
from e2h_torch.filters import area_downsample, gaussian_taps as _gaussian_taps
from e2h_torch.hough import CircleHough, hough_circles, unit_edge_strength
from e2h_torch.synthetic import disk_coverage, fiducial_frame, smooth_texture


def scene(h=150, w=220, seed=0, dtype=torch.float32):
    """(2, 1, H, W): disks (one bright, one dark, one crossing the border) on texture with noise."""
    g = torch.Generator().manual_seed(seed)
    out = []
    for k in range(2):
        img = 0.45 + 0.15 * smooth_texture(h, w, scale=6.0, generator=g)[0]
        for cx, cy, r, v in ((60.3 + 7 * k, 70.8, 21.4, 0.9), (160.6, 60.2 + 5 * k, 15.7, 0.05),
                             (205.0, 130.0, 18.0, 0.8)):
            a = disk_coverage(h, w, cx, cy, r)
            img = img * (1 - a) + v * a
        img = img + 0.01 * torch.randn(h, w, generator=g, dtype=torch.float64)
        out.append(img.clamp(0, 1))
    return torch.stack(out)[:, None].to(dtype)


def torch_points(x, low, high, sigma):
    unit = unit_edge_strength(sigma)
    mag, edges, gx, gy = get_edge_features(x, low, high, sigma, False, True)
    return edge_points(mag, gx, gy, edges, unit=unit)


@pytest.mark.parametrize("sigma", [0.0, 1.0, 1.6])
def test_edge_points_match_the_torch_path(sigma):
    x = scene()
    low, high = 0.02, 0.05
    ref = torch_points(x, low, high, sigma)
    taps = _gaussian_taps(sigma) if sigma > 0 else None
    got = opencv_edge_points(x, low, high, taps, unit_edge_strength(sigma), gradient_scale(x, low, high))
    assert ref.flat.numel() > 1000
    # the same pixels except where a comparison falls within the int16 rounding
    common, ia, ib = _intersect(ref.flat, got.flat)
    n_diff = ref.flat.numel() + got.flat.numel() - 2 * common.numel()
    assert n_diff <= 0.005 * ref.flat.numel(), n_diff
    assert torch.equal(ref.batch[ia], got.batch[ib])
    # positions, directions and weights from the float gradients: equal up to float rounding
    for name in ("x", "y", "nx", "ny", "offset"):
        assert torch.allclose(getattr(ref, name)[ia], getattr(got, name)[ib], atol=2e-4, rtol=0), name
    assert torch.allclose(ref.weight[ia], got.weight[ib], rtol=1e-4, atol=0)


def _intersect(a, b):
    """Common values of two sorted 1-D index tensors and their positions in each."""
    pos = torch.searchsorted(b, a).clamp_max(b.numel() - 1)
    hit = b[pos] == a
    return a[hit], hit.nonzero().squeeze(1), pos[hit]


def test_sorted_by_pixel_and_uint8_scale():
    x8 = (scene() * 255).round().to(torch.uint8)
    xf = x8.float() / 255
    got = opencv_edge_points(xf, 0.02, 0.05, _gaussian_taps(1.0), 1.0, gradient_scale(xf, 0.02, 0.05))
    assert bool((got.flat[1:] > got.flat[:-1]).all())
    # uint8 grey goes to the kernels as it is (scaled by 1/255 in the first one): the points of its float image
    for sigma, taps in ((1.0, _gaussian_taps(1.0)), (0.0, None)):
        p8 = opencv_edge_points(x8, 0.02, 0.05, taps, 1.0, gradient_scale(x8, 0.02, 0.05))
        pf = opencv_edge_points(xf, 0.02, 0.05, taps, 1.0, gradient_scale(xf, 0.02, 0.05))
        assert torch.equal(p8.flat, pf.flat), sigma
        for name, a, b in zip(p8._fields, p8, pf):
            if name in ("x", "y", "offset"):
                # the sub-pixel vertex of a log-parabola amplifies float rounding (up to 1e-4 px here), and flips
                # from -0.5 to +0.5 where the two neighbours tie exactly (sigma = 0 on integer images): a few
                # points in a thousand
                off = ((a.double() - b.double()).abs() > 1e-3).sum().item()
                assert off <= 0.005 * a.numel(), (sigma, name, off)
            else:
                assert torch.allclose(a.double(), b.double(), rtol=1e-5, atol=1e-5), (sigma, name)
    # and the same circles, at full resolution and coarse-to-fine
    for f in (1, 2):
        a = hough_circles(x8, (12, 25), backend="opencv", downsample=f)
        b = hough_circles(xf, (12, 25), backend="opencv", downsample=f)
        assert bool(a.valid.any()) and torch.equal(a.valid, b.valid)
        assert torch.allclose(a.circles, b.circles, atol=1e-4) and torch.allclose(a.score, b.score, atol=1e-5)


def test_wide_range_images_use_a_smaller_scale():
    x = scene() * 300.0  # intensities up to 300: the int16 sums must not saturate
    q = gradient_scale(x, 6.0, 15.0)
    assert q < 8000 and 4 * 300 * q <= 32767
    ref = torch_points(x, 6.0, 15.0, 1.0)
    got = opencv_edge_points(x, 6.0, 15.0, _gaussian_taps(1.0), unit_edge_strength(1.0), q)
    common, _, _ = _intersect(ref.flat, got.flat)
    assert common.numel() >= 0.99 * ref.flat.numel() > 500


def test_high_thresholds_use_a_smaller_scale():
    # thresholds above 0.5 (in [0, 1] units) would not fit cv2.Canny's int16 units at q = 8000:
    # two binary (aliased) unit-contrast disks, no smoothing: magnitudes up to ~0.7 on the diagonals
    yy, xx = torch.meshgrid(torch.arange(120.0), torch.arange(160.0), indexing="ij")
    x = torch.zeros(1, 1, 120, 160)
    for cx, cy, r in ((50.3, 60.6, 20.2), (118.7, 55.1, 16.4)):
        x[0, 0] = torch.maximum(x[0, 0], ((xx - cx) ** 2 + (yy - cy) ** 2 < r * r).float())
    low, high = 0.3, 0.52
    q = gradient_scale(x, low, high)
    assert 8 * high * q <= 32767 and q < 8000
    ref = torch_points(x, low, high, 0.0)
    got = opencv_edge_points(x, low, high, None, unit_edge_strength(0.0), q)
    common, _, _ = _intersect(ref.flat, got.flat)
    # binary images are full of exact ties (equal neighbours in NMS), which the int16 rounding can break
    # the other way: a few per cent of their edge pixels differ, the circles do not
    assert common.numel() >= 0.9 * max(ref.flat.numel(), got.flat.numel()) and ref.flat.numel() > 100
    kw = dict(max_circles=4, threshold=0.3, low_threshold=low, high_threshold=high, sigma=0.0)
    a = hough_circles(x, (12, 25), backend="torch", **kw)
    b = hough_circles(x, (12, 25), backend="opencv", **kw)
    assert torch.equal(a.valid, b.valid) and int(a.valid.sum()) == 2
    # the two disks score within 1 % of each other: compare them as a set (sorted by x)
    ca, cb = (sorted(r.circles[0, :2].tolist()) for r in (a, b))
    assert max(abs(u - v) for p, q in zip(ca, cb) for u, v in zip(p, q)) < 0.05


def test_same_circles_as_the_torch_backend():
    x = scene()
    kw = dict(max_circles=4, threshold=0.15, low_threshold=0.02, high_threshold=0.05)
    for downsample in (1, 2):
        a = hough_circles(x, (12, 25), backend="torch", downsample=downsample, **kw)
        b = hough_circles(x, (12, 25), backend="opencv", downsample=downsample, **kw)
        assert int(a.valid.sum()) >= 4 and torch.equal(a.valid, b.valid)
        assert (a.circles - b.circles).abs().max() < 0.01
        assert (a.score - b.score).abs().max() < 0.01


def test_fiducial_frame_centres_agree():
    f = fiducial_frame(red=(700.4, 330.7), blue=(560.2, 390.1), seed=3)[None]
    grey = (0.299 * f[:, 0] + 0.587 * f[:, 1] + 0.114 * f[:, 2]).round().to(torch.uint8)[:, None]
    kw = dict(max_circles=8, low_threshold=50 / 2040, high_threshold=100 / 2040)
    a = hough_circles(grey, (15, 35), backend="torch", **kw)
    b = hough_circles(grey, (15, 35), **kw)  # auto: OpenCV on CPU
    assert torch.equal(a.valid, b.valid) and int(a.valid.sum()) >= 2
    assert (a.circles - b.circles).abs().max() < 0.01


def test_blank_and_constant_images():
    for value in (0.0, 0.5, 1.0):
        res = hough_circles(torch.full((2, 1, 40, 50), value), (5, 10), backend="opencv")
        assert not res.valid.any()
    pts = opencv_edge_points(torch.zeros(1, 1, 20, 30), 0.02, 0.05, _gaussian_taps(1.0), 1.0, 8000.0)
    assert pts.flat.numel() == 0 and pts.x.dtype == torch.float32


def test_auto_uses_torch_where_opencv_does_not_apply():
    x = scene(80, 120, dtype=torch.float64)
    kw = dict(max_circles=2, threshold=0.15, low_threshold=0.02, high_threshold=0.05)
    # float64: the torch path (OpenCV would round to float32 and int16)
    assert torch.equal(hough_circles(x, (12, 25), **kw).circles, hough_circles(x, (12, 25), backend="torch", **kw).circles)
    # autograd records: the differentiable torch path
    xg = x.clone().requires_grad_(True)
    res = hough_circles(xg, (12, 25), **kw)
    assert res.circles.requires_grad
    # relative thresholds: torch
    r1 = hough_circles(x.float(), (12, 25), relative=True, max_circles=2)
    r2 = hough_circles(x.float(), (12, 25), relative=True, max_circles=2, backend="torch")
    assert torch.equal(r1.circles, r2.circles)


@pytest.mark.parametrize("kwargs,match", [
    (dict(relative=True), "absolute thresholds"),
    (dict(backend="cuda"), "backend"),
])
def test_opencv_backend_errors(kwargs, match):
    kw = dict(backend="opencv")
    kw.update(kwargs)
    with pytest.raises(ValueError, match=match):
        hough_circles(torch.rand(1, 1, 30, 30), (5, 10), **kw)


def test_opencv_backend_rejects_autograd_and_float64():
    with pytest.raises(ValueError, match="requires grad"):
        hough_circles(torch.rand(1, 1, 30, 30, requires_grad=True), (5, 10), backend="opencv")
    with pytest.raises(ValueError, match="float64"):
        hough_circles(torch.rand(1, 1, 30, 30, dtype=torch.float64), (5, 10), backend="opencv")


def test_module_takes_the_backend():
    x = scene()
    m = CircleHough((12, 25), backend="torch", max_circles=3)
    assert "backend='torch'" in repr(m)
    assert torch.equal(m(x).circles, hough_circles(x, (12, 25), backend="torch", max_circles=3).circles)
    with pytest.raises(ValueError, match="backend"):
        CircleHough((12, 25), backend="gpu")


def test_gradient_scale():
    assert math.isclose(gradient_scale(torch.rand(1, 1, 9, 9), 0.1, 0.2), 8000.0)
    assert math.isclose(gradient_scale(torch.rand(1, 1, 9, 9) * 10, 0.1, 0.2), 32000.0 / (4 * 10), rel_tol=0.2)
    assert math.isclose(gradient_scale(torch.rand(1, 1, 9, 9), 0.1, 1.0), 32767.0 / 8.0)
    assert gradient_scale(torch.zeros(1, 1, 9, 9), 0.0, 0.0) == 8000.0


def test_auto_dispatch(monkeypatch):
    """``auto`` takes the OpenCV path for CPU inference (coarse and fine stages) and the torch ops otherwise."""
    import e2h_torch._edges_opencv as eo

    calls = []
    real = eo.opencv_edge_points
    monkeypatch.setattr(eo, "opencv_edge_points", lambda *a, **k: calls.append(a[0].shape) or real(*a, **k))
    x = scene()
    hough_circles(x, (12, 25), max_circles=2)
    assert len(calls) == 1
    calls.clear()
    hough_circles(x, (12, 25), max_circles=2, downsample=2)  # the coarse image, then the crops
    assert len(calls) == 2 and calls[0][-1] == x.shape[-1] // 2 and calls[1][-1] < x.shape[-1] // 2
    calls.clear()
    hough_circles(x.clone().requires_grad_(True), (12, 25), max_circles=2)  # autograd: torch
    hough_circles(x, (12, 25), max_circles=2, backend="torch")
    hough_circles(x.double(), (12, 25), max_circles=2)
    assert calls == []
    with torch.no_grad():  # no recording: OpenCV again, whatever requires_grad says
        hough_circles(x.clone().requires_grad_(True), (12, 25), max_circles=2)
    assert len(calls) == 1


def test_rgb_and_channels_last_input():
    x = scene()
    rgb = x.expand(-1, 3, -1, -1).contiguous(memory_format=torch.channels_last)
    a = hough_circles(rgb, (12, 25), max_circles=3)
    b = hough_circles(rgb, (12, 25), max_circles=3, backend="torch")
    assert torch.equal(a.valid, b.valid) and int(a.valid.sum()) >= 2
    assert (a.circles - b.circles).abs().max() < 0.01


def test_benchmark_frames_edge_masks_agree():
    """The figure in the module doc: on the benchmark's frames at half resolution (the coarse image of
    ``downsample=2``), the two backends' edge masks differ on under 0.2 % of the edge pixels."""
    from e2h_torch._hough_edges import grey as _grey
    from e2h_torch.bench import make_frames

    frames = torch.from_numpy(make_frames(2)).permute(0, 3, 1, 2)
    grey = _grey(area_downsample(_grey(frames).mul(255).round().to(torch.uint8), 2))
    low, high = 50 / 2040, 100 / 2040
    ref = torch_points(grey, low, high, 1.0)
    got = opencv_edge_points(grey, low, high, _gaussian_taps(1.0), unit_edge_strength(1.0),
                             gradient_scale(grey, low, high))
    common, _, _ = _intersect(ref.flat, got.flat)
    n_diff = ref.flat.numel() + got.flat.numel() - 2 * common.numel()
    print(f"\n{n_diff} of {ref.flat.numel()} edge pixels differ")
    assert ref.flat.numel() > 5000 and n_diff <= 0.002 * ref.flat.numel()


def flat_maps():
    """(4, 1, 120, 170) float32 evidence-like maps: flat 0 with faint noise (its range under the thresholds'),
    blurred disks (one cut by the border, one in a corner), one blank map and one textured everywhere."""
    g = torch.Generator().manual_seed(11)
    h, w = 120, 170
    maps = torch.zeros(4, h, w, dtype=torch.float64)
    maps[0] = 0.8 * disk_coverage(h, w, 60.3, 50.7, 12.4) + 0.6 * disk_coverage(h, w, 165.0, 20.0, 9.0)
    maps[1] = 0.7 * disk_coverage(h, w, 4.0, 115.0, 10.0)
    maps[3] = 0.5 + 0.3 * smooth_texture(h, w, scale=5.0, generator=g)[0]
    maps[:3] += 0.004 * torch.rand(3, h, w, generator=g, dtype=torch.float64)
    return maps[:, None].float()


@pytest.mark.parametrize("sigma", [0.0, 1.0, 2.0])
@pytest.mark.parametrize("subpixel", [False, True])
def test_skip_flat_gives_the_dense_points_bit_for_bit(sigma, subpixel):
    from e2h_torch._edges_opencv import active_window, dense_edge_points

    x = flat_maps()
    low, high = 0.02, 0.05
    dense = dense_edge_points(x, low, high, sigma, False, 1.0, "opencv", subpixel)
    skipped = dense_edge_points(x, low, high, sigma, False, 1.0, "opencv", subpixel, skip_flat=True)
    assert dense.flat.numel() > 100
    for name, a, b in zip(dense._fields, dense, skipped):
        assert torch.equal(a, b), name
    # the windows: none for the blank map, the whole map where it is textured, a box around the disks else
    halo = (len(_gaussian_taps(sigma)) // 2 if sigma > 0 else 0) + 2
    spread = math.sqrt(2.0) * low
    windows = [active_window(m[0].numpy(), spread, halo) for m in x]
    assert windows[2] is None and windows[3] == (0, 120, 0, 170)
    y0, y1, x0, x1 = windows[1]
    assert y1 == 120 and x0 == 0 and (y1 - y0) * (x1 - x0) < 0.1 * 120 * 170
    skipped_torch = dense_edge_points(x, low, high, sigma, False, 1.0, "torch", subpixel, skip_flat=True)
    assert torch.equal(skipped_torch.flat, dense_edge_points(x, low, high, sigma, False, 1.0, "torch", subpixel).flat)


@pytest.mark.parametrize("w", [203, 426])
def test_skip_flat_is_exact_wherever_the_disks_lie(w):
    """Disks at random places (the windows start and end at every column phase): the dense points bit for bit."""
    from e2h_torch._edges_opencv import dense_edge_points

    g = torch.Generator().manual_seed(w)
    h = 97
    maps = torch.zeros(12, 1, h, w, dtype=torch.float64)
    for i in range(12):
        for _ in range(1 + i % 3):
            cx, cy = float(torch.rand(1, generator=g)) * w, float(torch.rand(1, generator=g)) * h
            maps[i, 0] += 0.7 * disk_coverage(h, w, cx, cy, 5.0 + 10.0 * float(torch.rand(1, generator=g)))
    maps += 0.003 * torch.rand(maps.shape, generator=g, dtype=torch.float64)
    x = maps.float()
    for sigma in (0.0, 1.0, 1.5):
        dense = dense_edge_points(x, 0.02, 0.05, sigma, False, 1.0, "opencv", True)
        skipped = dense_edge_points(x, 0.02, 0.05, sigma, False, 1.0, "opencv", True, skip_flat=True)
        assert dense.flat.numel() > 200
        for name, a, b in zip(dense._fields, dense, skipped):
            assert torch.equal(a, b), (sigma, name)
