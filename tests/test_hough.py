"""Tests of e2h_torch.hough: accuracy, behaviour, gradients, batching, bad input."""
from __future__ import annotations

import math

import pytest
import torch

from e2h_torch.hough import CircleHough, HoughResult, hough_circles, hough_circles_from_gradients, radius_bands
from e2h_torch.synthetic import disk_coverage, smooth_texture


def render(h, w, circles, *, bg=0.2, noise=0.0, texture=0.0, seed=0, dtype=torch.float32):
    """(1, 1, H, W) image: anti-aliased disks (cx, cy, r, value) or rings
    (cx, cy, r, value, inner) painted in order over a (textured) background."""
    g = torch.Generator().manual_seed(seed)
    img = torch.full((h, w), float(bg), dtype=torch.float64)
    if texture:
        img = img + texture * smooth_texture(h, w, scale=6.0, generator=g)[0]
    for c in circles:
        cx, cy, r, v = c[:4]
        inner = c[4] if len(c) > 4 else 0.0
        a = disk_coverage(h, w, cx, cy, r, inner_radius=inner)
        img = img * (1 - a) + v * a
    if noise:
        img = img + noise * torch.randn(h, w, generator=g, dtype=torch.float64)
    return img.clamp(0, 1)[None, None].to(dtype)


def found(res: HoughResult, i: int = 0):
    """Valid (x, y, r) rows of image ``i``."""
    return res.circles[i][res.valid[i]].tolist()


def match(rows, cx, cy, r=None, tol=1.0):
    """The row closest to (cx, cy) if within ``tol`` (and its radius within tol)."""
    best = None
    for x, y, rr in rows:
        d = math.hypot(x - cx, y - cy)
        if d <= tol and (r is None or abs(rr - r) <= tol) and (best is None or d < best[0]):
            best = (d, (x, y, rr))
    return None if best is None else best[1]


# --------------------------------------------------------------------------- accuracy


def test_clean_disk_subpixel():
    cx, cy, r = 100.37, 80.81, 20.0
    img = render(160, 200, [(cx, cy, r, 0.8)])
    res = hough_circles(img, (15, 30))
    assert res.circles.shape == (1, 8, 3) and res.score.shape == (1, 8) and res.valid.shape == (1, 8)
    assert int(res.valid.sum()) == 1
    x, y, rr = res.circles[0, 0].tolist()
    assert math.hypot(x - cx, y - cy) < 0.1  # a pixel-quantised detector is off by ~0.5
    assert abs(rr - r) < 0.1
    assert 0.45 < float(res.score[0, 0]) < 0.75  # ~ contrast 0.6 for a full circle


def test_noisy_textured_disk():
    cx, cy, r = 70.62, 64.29, 17.3
    img = render(128, 140, [(cx, cy, r, 0.75)], bg=0.35, noise=5 / 255, texture=0.04, seed=3)
    res = hough_circles(img, (12, 25))
    x, y, rr = res.circles[0, 0].tolist()
    assert res.valid[0, 0]
    assert math.hypot(x - cx, y - cy) < 0.3
    assert abs(rr - r) < 0.3


def test_dark_disk_and_polarity():
    cx, cy, r = 50.4, 45.7, 14.0
    img = render(96, 100, [(cx, cy, r, 0.1)], bg=0.7)
    for pol in ("dark", "both"):
        res = hough_circles(img, (10, 20), polarity=pol)
        assert match(found(res), cx, cy, r, tol=0.1) is not None, pol
    assert not hough_circles(img, (10, 20), polarity="bright").valid.any()


def test_ring_returns_one_of_its_edges():
    cx, cy = 60.3, 58.6
    img = render(120, 120, [(cx, cy, 30.0, 0.9, 22.0)])
    rows = found(hough_circles(img, (18, 36), min_distance=10))
    assert len(rows) == 1
    x, y, r = rows[0]
    assert math.hypot(x - cx, y - cy) < 0.1
    assert min(abs(r - 30.0), abs(r - 22.0)) < 0.1


# --------------------------------------------------------------------------- behaviour


def test_several_radii_all_found():
    truth = [(40.3, 40.6, 10.0), (120.8, 50.2, 22.5), (60.1, 120.4, 30.2), (150.5, 130.7, 15.7)]
    img = render(180, 200, [(x, y, r, 0.8) for x, y, r in truth], texture=0.03)
    rows = found(hough_circles(img, (9, 32), min_distance=15))
    assert len(rows) == 4
    for x, y, r in truth:
        m = match(rows, x, y, r, tol=0.2)
        assert m is not None, (x, y, r, rows)


def test_two_circles_at_min_distance():
    d = 30.0
    img = render(100, 130, [(45.3, 50.2, 12.0, 0.8), (45.3 + d, 50.2, 12.0, 0.8)])
    rows = found(hough_circles(img, (10, 15), min_distance=d))
    assert len(rows) == 2
    assert match(rows, 45.3, 50.2, 12.0, 0.1) and match(rows, 75.3, 50.2, 12.0, 0.1)
    # closer than min_distance: one suppressed
    rows = found(hough_circles(img, (10, 15), min_distance=d + 2))
    assert len(rows) == 1


def test_only_k_strongest():
    truth = [(30.2, 30.4, 12.0, 0.95), (90.6, 30.1, 12.0, 0.45), (30.3, 90.7, 12.0, 0.7), (90.1, 90.2, 12.0, 0.3)]
    img = render(120, 120, truth, bg=0.0)
    res = hough_circles(img, (10, 15), max_circles=2)
    assert res.circles.shape == (1, 2, 3)
    rows = found(res)
    assert len(rows) == 2
    assert match(rows, 30.2, 30.4, tol=0.2) and match(rows, 30.3, 90.7, tol=0.2)
    assert float(res.score[0, 0]) > float(res.score[0, 1])
    res4 = hough_circles(img, (10, 15), max_circles=6)
    assert int(res4.valid.sum()) == 4
    s = res4.score[0, :4]
    assert bool((s[:-1] >= s[1:]).all())
    assert not res4.valid[0, 4:].any() and bool((res4.circles[0, 4:] == 0).all())


def test_nothing_on_texture_blank_constant():
    tex = render(128, 128, [], bg=0.5, texture=0.08, noise=5 / 255, seed=7)
    for img in (tex, torch.zeros(1, 1, 64, 64), torch.full((1, 1, 64, 64), 0.6),
                torch.full((1, 3, 40, 50), 255, dtype=torch.uint8)):
        res = hough_circles(img, (8, 20))
        assert not res.valid.any()
        assert bool(torch.isfinite(res.circles).all()) and bool((res.circles == 0).all())


def test_half_circle_arc():
    cx, cy, r = 64.37, 60.81, 25.0
    img = render(128, 128, [(cx, cy, r, 0.8)])
    img[..., : int(cy), :] = 0.2  # erase the upper half
    rows = found(hough_circles(img, (18, 32)))
    m = match(rows, cx, cy, tol=0.3)
    assert m is not None and abs(m[2] - r) < 0.3


def test_partly_outside_image():
    cx, cy, r = 8.4, 50.6, 20.0  # a third of the disk is left of the image
    img = render(100, 100, [(cx, cy, r, 0.8)])
    rows = found(hough_circles(img, (15, 25)))
    m = match(rows, cx, cy, tol=0.3)
    assert m is not None and abs(m[2] - r) < 0.3


def test_circles_near_each_other():
    a, b = (40.3, 50.5, 15.0), (74.1, 52.8, 16.0)  # 2.9 px gap between the rims
    img = render(100, 120, [(*a, 0.8), (*b, 0.8)])
    rows = found(hough_circles(img, (12, 20)))
    assert match(rows, *a, tol=0.15) and match(rows, *b, tol=0.15)


def test_concentric_one_centre():
    cx, cy = 60.6, 55.3
    img = render(120, 120, [(cx, cy, 30.0, 0.8), (cx, cy, 15.0, 0.2)])
    rows = found(hough_circles(img, (12, 34)))
    assert len(rows) == 1  # documented: one centre, the radius of strongest support
    x, y, r = rows[0]
    assert math.hypot(x - cx, y - cy) < 0.1 and min(abs(r - 30), abs(r - 15)) < 0.1


def test_wide_radius_range_bands():
    assert len(radius_bands(5, 40)) == 2
    assert radius_bands(5, 15) == [(5, 15)]
    truth = [(30.4, 30.7, 6.0), (95.2, 60.3, 38.0)]
    img = render(120, 140, [(x, y, r, 0.8) for x, y, r in truth])
    rows = found(hough_circles(img, (5, 40)))
    for x, y, r in truth:
        assert match(rows, x, y, r, tol=0.2), rows


# scikit-image's own circle tests (skimage/transform/tests/test_hough_transform.py:
# test_hough_circle, test_hough_circle_peaks, ..._total_peak, ..._min_distance):
# the same image sizes, centres, radii and peak options. skimage draws 1-px
# perimeters for a transform that takes edge pixels; the equivalent input for
# an image-gradient transform is the binary (pixel-quantised) disk, painted in
# the same order, whose edge is the perimeter to within half a pixel.
skdraw = pytest.importorskip("skimage.draw")


def _binary_disks(shape, circles):
    img = torch.zeros(shape)
    for i, (row, col, r) in enumerate(circles):
        rr, cc = skdraw.disk((row, col), r, shape=shape)
        img[torch.as_tensor(rr), torch.as_tensor(cc)] = 1.0 - 0.4 * i
    return img[None, None]


def test_skimage_single_circle():
    img = _binary_disks((120, 100), [(99, 50, 20)])  # skimage: x_0, y_0 = 99, 50 -> row 99, column 50
    rows = found(hough_circles(img, (20, 20)))
    assert len(rows) == 1 and match(rows, 50, 99, 20, tol=1.0)


def test_skimage_two_circles_and_total_peaks():
    img = _binary_disks((120, 100), [(99, 50, 20), (49, 60, 30)])
    rows = found(hough_circles(img, (20, 30), min_distance=1))
    assert len(rows) == 2
    assert match(rows, 50, 99, 20, 1.0) and match(rows, 60, 49, 30, 1.0)
    rows = found(hough_circles(img, (20, 30), min_distance=1, max_circles=1))  # total_num_peaks=1
    assert len(rows) == 1 and match(rows, 50, 99, 20, 1.0)  # the stronger (higher-contrast) disk


def test_skimage_min_distance():
    img = _binary_disks((120, 100), [(50, 50, 20), (60, 60, 30)])  # centres 14.1 px apart
    rows = found(hough_circles(img, (20, 30), min_distance=15))
    assert len(rows) == 1 and (match(rows, 50, 50, 20, 1.0) or match(rows, 60, 60, 30, 1.0))
    rows = found(hough_circles(img, (20, 30), min_distance=5))
    assert len(rows) == 2 and match(rows, 50, 50, 20, 1.0) and match(rows, 60, 60, 30, 1.0)


# --------------------------------------------------------------------------- batch, entry points


def test_batch_consistency_and_module():
    imgs = torch.cat([
        render(96, 112, [(40.3, 44.8, 14.0, 0.8)], seed=1, noise=0.01),
        render(96, 112, [(70.2, 50.1, 20.0, 0.7), (25.5, 30.5, 11.0, 0.9)], seed=2, noise=0.01),
        render(96, 112, [], texture=0.05, seed=3),
    ])
    batch = hough_circles(imgs, (10, 22), max_circles=4)
    for i in range(3):
        one = hough_circles(imgs[i:i + 1], (10, 22), max_circles=4)
        assert torch.equal(one.valid[0], batch.valid[i])
        torch.testing.assert_close(one.circles[0], batch.circles[i], atol=1e-4, rtol=0)
        torch.testing.assert_close(one.score[0], batch.score[i], atol=1e-5, rtol=0)
    mod = CircleHough(radius_range=(10, 22), max_circles=4)
    out = mod(imgs)
    assert torch.equal(out.circles, batch.circles) and torch.equal(out.valid, batch.valid)
    assert "radius_range=(10.0, 22.0)" in repr(mod)
    fast = CircleHough(radius_range=(10, 22), max_circles=4, downsample=2, skip_flat=True)(imgs)
    assert torch.equal(fast.valid, hough_circles(imgs, (10, 22), max_circles=4, downsample=2).valid)
    assert "downsample=2" in repr(CircleHough(radius_range=(10, 22), downsample=2))


def test_rgb_uint8_and_empty_batch():
    img = render(80, 90, [(40.6, 38.2, 15.0, 0.9)])
    u8 = (img * 255).round().to(torch.uint8).expand(-1, 3, -1, -1).contiguous()
    res = hough_circles(u8, (10, 20))
    assert res.circles.dtype == torch.float32
    assert match(found(res), 40.6, 38.2, 15.0, 0.15)
    empty = hough_circles(u8[:0], (10, 20), max_circles=3)
    assert empty.circles.shape == (0, 3, 3) and empty.valid.shape == (0, 3)


def test_from_gradients_entry_point():
    from e2h_torch._hough_vote import unit_edge_strength
    from e2h_torch.edges import edge_features

    img = render(90, 90, [(44.3, 46.1, 16.0, 0.8)])
    mag, edges, gx, gy = edge_features(img, 0.015, 0.03, 1.0)
    a = hough_circles(img, (12, 20))
    b = hough_circles_from_gradients(mag, gx, gy, (12, 20), edges=edges, strength_unit=unit_edge_strength(1.0),
                                     edge_sigma=1.0)
    torch.testing.assert_close(a.circles, b.circles)
    torch.testing.assert_close(a.score, b.score)
    c = hough_circles_from_gradients(mag, gx, gy, (12, 20), threshold=0.1)  # edges = magnitude > 0, raw scores
    assert match(found(c), 44.3, 46.1, 16.0, 0.3)


# --------------------------------------------------------------------------- gradients


def test_gradients_reach_the_input():
    for refine in ("fit", "centroid"):
        img = render(64, 64, [(31.3, 30.6, 12.0, 0.8)], dtype=torch.float64).requires_grad_(True)
        res = hough_circles(img, (9, 15), refine=refine)
        assert res.valid[0, 0]
        (res.circles[0, 0].sum() + res.score[0, 0]).backward()
        g = img.grad
        assert g is not None and bool(torch.isfinite(g).all()) and float(g.abs().sum()) > 0, refine
    # the gradients predict how the circle moves: first-order change of the
    # output for the image change of a 0.1 px shift (x, then radius)
    img = render(64, 64, [(31.3, 30.6, 12.0, 0.8)], dtype=torch.float64).requires_grad_(True)
    c = hough_circles(img, (9, 15)).circles[0, 0]
    gx, gr = (torch.autograd.grad(c[i], img, retain_graph=True)[0] for i in (0, 2))
    dx = render(64, 64, [(31.4, 30.6, 12.0, 0.8)], dtype=torch.float64) - img.detach()
    dr = render(64, 64, [(31.3, 30.6, 12.1, 0.8)], dtype=torch.float64) - img.detach()
    assert 0.06 < float((gx * dx).sum()) < 0.14 and abs(float((gr * dx).sum())) < 0.02
    assert 0.06 < float((gr * dr).sum()) < 0.14 and abs(float((gx * dr).sum())) < 0.02


def test_gradcheck_float64():
    base = render(24, 24, [(11.37, 12.21, 6.3, 0.9)], dtype=torch.float64)

    def f(x):
        return hough_circles(x, (4.5, 8.5), max_circles=1).circles[0, 0]

    assert bool(hough_circles(base, (4.5, 8.5), max_circles=1).valid[0, 0])
    x = base.clone().requires_grad_(True)
    assert torch.autograd.gradcheck(f, (x,), eps=1e-6, atol=1e-5, rtol=1e-3, fast_mode=True)


# --------------------------------------------------------------------------- internals of the fast path


def _random_points(b, h, w, n, seed, dtype=torch.float64):
    from e2h_torch._hough_vote import EdgePoints

    g = torch.Generator().manual_seed(seed)
    flat = torch.randperm(b * h * w, generator=g)[:n].sort().values
    batch = flat // (h * w)
    rem = flat % (h * w)
    y = (rem // w).to(dtype) + torch.rand(n, generator=g, dtype=dtype) - 0.5
    x = (rem % w).to(dtype) + torch.rand(n, generator=g, dtype=dtype) - 0.5
    a = torch.rand(n, generator=g, dtype=dtype) * 2 * math.pi
    wt = torch.rand(n, generator=g, dtype=dtype) + 0.1
    return EdgePoints(batch, flat, x, y, torch.cos(a), torch.sin(a), wt, torch.zeros(n, dtype=dtype))


@pytest.mark.parametrize("factor", [1, 2])
@pytest.mark.parametrize("size, radii", [((3, 37, 45), (6.0, 9.0)), ((2, 20, 24), (30.0, 41.0))])
def test_vote_fast_path_equals_autograd_path(factor, size, radii):
    """The in-place scatter path (no autograd) and the differentiable path give
    the same accumulator, with full padding and with clamping (radii larger
    than the image), for both accumulator factors."""
    from e2h_torch._hough_vote import EdgePoints, radius_samples, vote_centres

    b, h, w = size
    pts = _random_points(b, h, w, 300, seed=factor)
    rs = radius_samples(*radii, 0.5)
    with torch.no_grad():
        fast = vote_centres(pts, b, h, w, rs, (1.0, -1.0), factor=factor, chunk=997)
    wt = pts.weight.clone().requires_grad_(True)
    slow = vote_centres(EdgePoints(*pts[:6], wt, pts.offset), b, h, w, rs, (1.0, -1.0), factor=factor)
    assert fast.shape == slow.shape == (b, -(-h // factor), -(-w // factor))
    torch.testing.assert_close(fast, slow.detach(), atol=1e-12, rtol=1e-9)
    slow.sum().backward()
    assert wt.grad is not None and bool(torch.isfinite(wt.grad).all())
    # float32 agrees too (float index arithmetic)
    p32 = EdgePoints(*(t.float() if t.is_floating_point() else t for t in pts))
    with torch.no_grad():
        f32 = vote_centres(p32, b, h, w, rs, (1.0, -1.0), factor=factor)
    torch.testing.assert_close(f32.double(), fast, atol=1e-5, rtol=1e-4)


def test_vote_is_bilinear_in_the_downsampled_accumulator():
    """One point, one radius: its weight lands on the four accumulator pixels
    around (p + r n - (f - 1) / 2) / f, bilinearly."""
    from e2h_torch._hough_vote import EdgePoints, vote_centres

    x, y, r = 20.3, 11.6, 6.0
    one = lambda v: torch.tensor([v], dtype=torch.float64)  # noqa: E731
    pts = EdgePoints(torch.tensor([0]), torch.tensor([12 * 40 + 20]), one(x), one(y), one(0.6), one(0.8),
                     one(1.0), one(0.0))
    with torch.no_grad():
        acc = vote_centres(pts, 1, 30, 40, [r], (1.0,), factor=2)[0]
    u, v = (x + r * 0.6 - 0.5) / 2, (y + r * 0.8 - 0.5) / 2
    i, j = int(math.floor(v)), int(math.floor(u))
    fx, fy = u - j, v - i
    total = 1.0 / (2 * math.pi * r)  # dr = 1 for a single radius
    expect = torch.zeros(15, 20, dtype=torch.float64)
    expect[i, j], expect[i, j + 1] = total * (1 - fx) * (1 - fy), total * fx * (1 - fy)
    expect[i + 1, j], expect[i + 1, j + 1] = total * (1 - fx) * fy, total * fx * fy
    torch.testing.assert_close(acc, expect)


@pytest.mark.parametrize("shape", [(2, 1, 64, 80), (1, 1, 7, 9), (3, 1, 33, 17)])
def test_flat_nonzero_equals_nonzero(shape):
    from e2h_torch._hough_vote import flat_nonzero

    g = torch.Generator().manual_seed(0)
    m = torch.rand(shape, generator=g) < 0.03
    m[0, 0, 0, 0] = True
    m.view(-1)[-1] = True
    assert torch.equal(flat_nonzero(m), torch.nonzero(m.reshape(-1)).squeeze(1))
    assert flat_nonzero(torch.zeros(shape, dtype=torch.bool)).numel() == 0
    sub = m[..., 1:]  # not contiguous
    assert torch.equal(flat_nonzero(sub), torch.nonzero(sub.reshape(-1)).squeeze(1))


def test_gather_windows_equals_brute_force():
    from e2h_torch._hough_radius import gather_windows

    b, h, w = 2, 50, 70
    pts = _random_points(b, h, w, 900, seed=5, dtype=torch.float32)
    centre = torch.tensor([[[10.4, 12.6], [69.0, 49.0], [35.2, 24.9]], [[-3.0, 20.0], [40.0, 30.0], [0.0, 0.0]]])
    r_in, r_out = 4.5, 11.0
    win = gather_windows(pts, h, w, centre, r_in, r_out)
    ci = torch.round(centre).long()
    px = pts.flat % w
    py = (pts.flat // w) % h
    for i in range(b):
        for j in range(centre.shape[1]):
            d2 = ((px - ci[i, j, 0]) ** 2 + (py - ci[i, j, 1]) ** 2).double()
            sel = (pts.batch == i) & (d2 >= r_in ** 2) & (d2 <= r_out ** 2)
            k = int(sel.sum())
            assert int((win.w[i, j] > 0).sum()) == k
            torch.testing.assert_close(win.px[i, j, :k], pts.x[sel])  # row-major order
            torch.testing.assert_close(win.w[i, j, :k], pts.weight[sel])
            assert bool((win.w[i, j, k:] == 0).all())


# --------------------------------------------------------------------------- bad input


@pytest.mark.parametrize(
    "kwargs, exc, word",
    [
        (dict(radius_range=(0, 10)), ValueError, "r_min"),
        (dict(radius_range=(-2, 10)), ValueError, "r_min"),
        (dict(radius_range=(12, 10)), ValueError, "r_min"),
        (dict(radius_range=(5,)), TypeError, "radius_range"),
        (dict(radius_range=5), TypeError, "radius_range"),
        (dict(max_circles=0), ValueError, "max_circles"),
        (dict(max_circles=2.5), TypeError, "max_circles"),
        (dict(polarity="up"), ValueError, "polarity"),
        (dict(refine="magic"), ValueError, "refine"),
        (dict(threshold=-1), ValueError, "threshold"),
        (dict(min_distance=-1), ValueError, "min_distance"),
        (dict(radius_step=1.0), ValueError, "radius_step"),
        (dict(sigma=-1), ValueError, "sigma"),
        (dict(low_threshold=0.3, high_threshold=0.1), ValueError, "low_threshold"),
    ],
)
def test_bad_arguments(kwargs, exc, word):
    img = torch.zeros(1, 1, 16, 16)
    kw = dict(radius_range=(4, 8))
    kw.update(kwargs)
    rr = kw.pop("radius_range")
    with pytest.raises(exc, match=word):
        hough_circles(img, rr, **kw)


def test_bad_tensors():
    with pytest.raises(ValueError, match="input"):
        hough_circles(torch.zeros(16, 16), (4, 8))
    with pytest.raises(ValueError, match="input"):
        hough_circles(torch.zeros(1, 2, 16, 16), (4, 8))
    with pytest.raises(TypeError, match="input"):
        hough_circles(torch.zeros(1, 1, 16, 16, dtype=torch.int32), (4, 8))
    with pytest.raises(TypeError, match="input"):
        hough_circles([[0.0]], (4, 8))
    z = torch.zeros(1, 1, 16, 16)
    with pytest.raises(ValueError, match="gx"):
        hough_circles_from_gradients(z, z[..., :8], z, (4, 8))
    with pytest.raises(TypeError, match="edges"):
        hough_circles_from_gradients(z, z, z, (4, 8), edges=z)
    with pytest.raises(TypeError, match="magnitude"):
        hough_circles_from_gradients(z.to(torch.uint8), z, z, (4, 8))
    with pytest.raises(TypeError, match="bogus"):
        CircleHough((4, 8), bogus=1)
    with pytest.raises(ValueError, match="r_min"):
        CircleHough((8, 4))


# ----------------------------------------------------------------- coarse-to-fine (downsample > 1)


def test_downsample_matches_full_resolution_and_finds_every_circle():
    circles = [(60.37, 50.81, 20.0, 0.8), (150.2, 70.6, 14.3, 0.05), (110.5, 130.25, 26.1, 0.9)]
    img = render(180, 220, circles, noise=2 / 255, texture=0.05, seed=3)
    full = hough_circles(img, (12, 30), max_circles=5, threshold=0.1)  # the dark disk has a contrast of 0.15
    coarse = hough_circles(img, (12, 30), max_circles=5, threshold=0.1, downsample=2)
    assert int(coarse.valid[0].sum()) == 3
    for cx, cy, r, _ in circles:
        a, b = match(found(full), cx, cy, r), match(found(coarse), cx, cy, r)
        assert a is not None and b is not None
        tol = 0.1 if r != 14.3 else 0.25  # the low-contrast dark disk: less precise at any resolution
        assert math.hypot(b[0] - cx, b[1] - cy) < tol and abs(b[2] - r) < 1.5 * tol  # full-resolution precision
        assert math.hypot(b[0] - a[0], b[1] - a[1]) < 0.02 and abs(b[2] - a[2]) < 0.02
    s = coarse.score[0]
    assert torch.all(s[:-1] >= s[1:])  # sorted by score


@pytest.mark.parametrize("f", [2, 3])
def test_downsample_behaviour_cases(f):
    """The behaviour cases of full resolution, coarse-to-fine: a half arc, a disk a third outside the image,
    only the K strongest, nothing on texture."""
    cx, cy, r = 64.37, 60.81, 25.0
    arc = render(128, 128, [(cx, cy, r, 0.8)])
    arc[..., : int(cy), :] = 0.2  # the upper half erased
    m = match(found(hough_circles(arc, (18, 32), downsample=f)), cx, cy, tol=0.3)
    assert m is not None and abs(m[2] - r) < 0.3
    out = render(100, 100, [(8.4, 50.6, 20.0, 0.8)])
    m = match(found(hough_circles(out, (15, 25), downsample=f)), 8.4, 50.6, tol=0.3)
    assert m is not None and abs(m[2] - 20.0) < 0.3
    if f == 2:  # r_min / f >= 4
        truth = [(30.2, 30.4, 12.0, 0.95), (90.6, 30.1, 12.0, 0.45), (30.3, 90.7, 12.0, 0.7), (90.1, 90.2, 12.0, 0.3)]
        img = render(120, 120, truth, bg=0.0)
        rows = found(hough_circles(img, (10, 15), max_circles=2, downsample=f))
        assert len(rows) == 2 and match(rows, 30.2, 30.4, tol=0.2) and match(rows, 30.3, 90.7, tol=0.2)
        assert int(hough_circles(img, (10, 15), max_circles=6, downsample=f).valid.sum()) == 4
    tex = render(128, 128, [], bg=0.5, texture=0.08, noise=5 / 255, seed=7)
    assert not hough_circles(tex, (12, 20), downsample=f).valid.any()


@pytest.mark.parametrize("backend", ["torch", "opencv"])
def test_downsample_coarse_stage_votes_and_points(monkeypatch, backend):
    """The coarse stage votes at half-accumulator-pixel spacing from points at pixel centres; full resolution
    keeps half-pixel votes from sub-pixel points."""
    import e2h_torch._hough_search as hough_mod

    calls = []
    real = hough_mod.vote_centres

    def spy(pts, b, h, w, radii, signs, *, factor=1, chunk=None):
        calls.append((h, factor, (radii[-1] - radii[0]) / (len(radii) - 1), bool((pts.offset == 0).all()),
                      bool((pts.x == pts.x.round()).all() and (pts.y == pts.y.round()).all())))
        return real(pts, b, h, w, radii, signs, factor=factor, chunk=chunk)

    monkeypatch.setattr(hough_mod, "vote_centres", spy)
    img = render(150, 150, [(70.37, 75.81, 30.0, 0.8)], texture=0.05)
    for f in (1, 3):
        calls.clear()
        res = hough_circles(img, (20, 40), downsample=f, backend=backend)
        assert len(calls) == 1 and bool(res.valid[0, 0])
        h, factor, spacing, no_offset, integral = calls[0]
        assert h == 150 // f and factor == 2
        if f == 1:
            assert spacing <= 0.5 and not no_offset and not integral
        else:  # 20 / 3 .. 40 / 3 coarse px at <= 1 px (half an accumulator pixel)
            assert 0.9 < spacing <= 1.0 and no_offset and integral
        c = res.circles[0, 0]
        assert math.hypot(float(c[0]) - 70.37, float(c[1]) - 75.81) < 0.05 and abs(float(c[2]) - 30.0) < 0.1


def test_downsample_clutter_no_more_circles_than_full_resolution():
    """On the speed scene of tools/accuracy_hough.py (texture, rectangles, lines, noise, 4 disks per frame), the
    coarse-to-fine result keeps only circles whose final score reaches the threshold: the circles full resolution
    finds, and at most one more (clutter that scores above the threshold at the coarse scale only used to stay)."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "tools" / "accuracy_hough.py"
    spec = importlib.util.spec_from_file_location("accuracy_hough", path)
    tool = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tool)
    x = torch.from_numpy(tool.make_frames(4))[:, None]
    full = hough_circles(x, (15, 35), max_circles=8, **tool.SPEED_EDGE)
    for f in (2, 3):
        res = hough_circles(x, (15, 35), max_circles=8, downsample=f, **tool.SPEED_EDGE)
        assert bool((res.score[res.valid] >= 0.2).all()) and bool((res.score[~res.valid] == 0).all())
        extra = missing = 0
        for i in range(x.shape[0]):
            a, b = found(full, i), found(res, i)
            extra += sum(match(a, p[0], p[1], tol=3.0) is None for p in b)
            missing += sum(match(b, p[0], p[1], tol=3.0) is None for p in a)
        assert missing == 0 and extra <= 1, (f, missing, extra)


def test_downsample_uint8_rgb_batch_consistency_and_nothing_found():
    a = render(120, 160, [(50.3, 60.6, 18.0, 0.9)], seed=1)
    b = render(120, 160, [], seed=2)
    x = (torch.cat([a, b]).repeat(1, 3, 1, 1) * 255).round().to(torch.uint8)
    both = hough_circles(x, (10, 25), downsample=2)
    assert both.circles.dtype == torch.float32
    assert int(both.valid[0].sum()) == 1 and int(both.valid[1].sum()) == 0
    alone = hough_circles(x[:1], (10, 25), downsample=2)
    assert torch.equal(alone.circles[0], both.circles[0]) and torch.equal(alone.valid[0], both.valid[0])
    c = both.circles[0, 0]
    assert math.hypot(float(c[0]) - 50.3, float(c[1]) - 60.6) < 0.1


def test_downsample_gradients_reach_the_input():
    img = render(64, 64, [(31.4, 30.7, 12.0, 0.8)], dtype=torch.float64).requires_grad_(True)
    res = hough_circles(img, (9, 16), max_circles=1, downsample=2)
    assert bool(res.valid[0, 0])
    g, = torch.autograd.grad(res.circles[0, 0, 0], img)
    assert torch.isfinite(g).all() and g.abs().sum() > 0


@pytest.mark.parametrize("kwargs, exc, match_", [
    ({"downsample": 0}, ValueError, "downsample"),
    ({"downsample": 1.5}, TypeError, "downsample"),
    ({"downsample": 4}, ValueError, "too coarse"),
    ({"downsample": 2, "relative": True, "low_threshold": 0.1, "high_threshold": 0.2}, ValueError, "absolute"),
])
def test_downsample_bad_arguments(kwargs, exc, match_):
    with pytest.raises(exc, match=match_):
        hough_circles(torch.zeros(1, 1, 40, 40), (10, 20), **kwargs)


@pytest.mark.parametrize("r", [5.2, 5.7, 6.3, 7.1, 7.8])
def test_small_radii_with_the_downsampled_accumulator(r):
    """Bands from r_lo = 5 px vote into the 2x accumulator; the fit keeps full-resolution precision."""
    from e2h_torch._hough_vote import accumulator_factor

    assert accumulator_factor(5.0) == 2 and accumulator_factor(4.9) == 1
    img = render(48, 56, [(25.37, 22.81, r, 0.8)], noise=2 / 255, texture=0.05, seed=int(10 * r))
    res = hough_circles(img, (5.0, 8.0) if r < 6 else (6.0, 9.0), max_circles=1)
    x, y, rr = res.circles[0, 0].tolist()
    assert bool(res.valid[0, 0])
    assert math.hypot(x - 25.37, y - 22.81) < 0.1 and abs(rr - r) < 0.1


# --------------------------------------------------------------------------- threads


def three_disk_images():
    """(3, 1, 120, 160) small noisy disks: far below a torch thread's or an image thread's share of pixels."""
    return torch.cat([render(120, 160, [(70.3 + 5 * i, 60.6, 22.0, 0.8)], noise=0.02, seed=i) for i in range(3)])


def spy_threads(monkeypatch, module):
    """Record (torch threads, image threads) at each call of ``module.search``; returns the list."""
    from e2h_torch import _backends

    seen = []
    real = module.search

    def spy(*args, **kwargs):
        seen.append((torch.get_num_threads(), _backends.user_threads()))
        return real(*args, **kwargs)

    monkeypatch.setattr(module, "search", spy)
    return seen


@pytest.fixture
def threads_back():
    before = torch.get_num_threads()
    yield
    torch.set_num_threads(before)


@pytest.mark.parametrize("downsample", [1, 3])
def test_cpu_threads_follow_the_images_size_and_the_result_does_not(downsample, monkeypatch, threads_back):
    # on CPU the transform's torch operations run on one thread per TORCH_PIXELS_PER_THREAD pixels, its per-image
    # OpenCV kernels one per IMAGE_PIXELS_PER_THREAD (at most the user's count), the user's count after the call;
    # the circles are the same on any number of threads
    import e2h_torch._hough_edges as he
    from e2h_torch import _backends

    img = three_disk_images()
    seen = spy_threads(monkeypatch, he)
    torch.set_num_threads(1)
    ref = hough_circles(img, (15, 30), downsample=downsample)
    torch.set_num_threads(3)
    pixels = img.shape[0] * img.shape[-2] * img.shape[-1]
    for per_torch, per_image, expected in [(None, None, (1, 1)), (pixels // 2, pixels // 3, (2, 3)),
                                           (2 * pixels, pixels // 2, (1, 2))]:
        if per_torch is not None:
            monkeypatch.setattr(_backends, "TORCH_PIXELS_PER_THREAD", per_torch)
            monkeypatch.setattr(_backends, "IMAGE_PIXELS_PER_THREAD", per_image)
        seen.clear()
        res = hough_circles(img, (15, 30), downsample=downsample)
        assert seen and set(seen) == {expected}  # these small images: one thread of each by default
        assert torch.get_num_threads() == 3 and _backends.user_threads() == 3
        for a, b in zip(res, ref):
            assert torch.equal(a, b)


def test_from_gradients_on_cpu_runs_its_torch_operations_on_threads_by_size(monkeypatch, threads_back):
    import e2h_torch.hough as hough_module
    from e2h_torch.edges import edge_features

    f = edge_features(three_disk_images(), 0.015, 0.03, sigma=1.0)
    seen = spy_threads(monkeypatch, hough_module)
    torch.set_num_threads(1)
    ref = hough_circles_from_gradients(f.magnitude, f.gx, f.gy, (15, 30), edges=f.edges)
    torch.set_num_threads(3)
    seen.clear()
    res = hough_circles_from_gradients(f.magnitude, f.gx, f.gy, (15, 30), edges=f.edges)
    assert seen == [(1, 1)] and torch.get_num_threads() == 3  # small images: one thread of each
    for a, b in zip(res, ref):
        assert torch.equal(a, b)
