"""Tests of e2h_torch.edges: filters, NMS, Canny / edge_features."""
from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
import torch
import torch.nn.functional as F

from e2h_torch.edges import (
    Canny,
    EdgeFeatures,
    canny,
    edge_features,
    non_maximum_suppression,
    sobel_gradients,
)
from e2h_torch.filters import gaussian_blur
from e2h_torch.synthetic import composite, disk_coverage, smooth_texture

OPENCV_SCALE = 8 * 255  # t_ours = t_cv / (8 * 255)


# --------------------------------------------------------------------------- images


def natural_image(h: int, w: int, seed: int, noise: float = 0.02) -> torch.Tensor:
    """Grey float64 (1, H, W) image in [0, 1]: texture, rectangles, anti-aliased disks, noise."""
    g = torch.Generator().manual_seed(seed)
    rnd = lambda: float(torch.rand((), generator=g))  # noqa: E731
    img = 0.5 + 0.08 * smooth_texture(h, w, scale=5.0, generator=g)
    ys = torch.arange(h, dtype=torch.float64)[:, None]
    xs = torch.arange(w, dtype=torch.float64)[None, :]
    for _ in range(4):
        x0, y0, ww, hh = rnd() * w, rnd() * h, 10 + rnd() * w / 3, 10 + rnd() * h / 3
        cov = ((xs - x0 + 0.5).clamp(0, 1) * (x0 + ww - xs + 0.5).clamp(0, 1)
               * (ys - y0 + 0.5).clamp(0, 1) * (y0 + hh - ys + 0.5).clamp(0, 1))
        img = composite(img, cov, [0.1 + 0.8 * rnd()])
    for _ in range(8):
        cov = disk_coverage(h, w, rnd() * w, rnd() * h, 5 + rnd() * min(h, w) / 4)
        img = composite(img, cov, [0.1 + 0.8 * rnd()])
    img = img + noise * torch.randn(img.shape, generator=g, dtype=torch.float64)
    return img.clamp(0, 1)


def to_uint8(img: torch.Tensor) -> torch.Tensor:
    return (img * 255).round().clamp(0, 255).to(torch.uint8)


def half_plane(h: int, w: int, angle_deg: float, cx: float, cy: float, supersample: int = 8) -> torch.Tensor:
    """Anti-aliased step: 1 where (p - c) . n > 0, n = (cos a, sin a) in (x, y)."""
    s = supersample
    sub = (torch.arange(s, dtype=torch.float64) + 0.5) / s - 0.5
    xs = (torch.arange(w, dtype=torch.float64)[:, None] + sub).reshape(-1)
    ys = (torch.arange(h, dtype=torch.float64)[:, None] + sub).reshape(-1)
    a = math.radians(angle_deg)
    inside = ((xs[None, :] - cx) * math.cos(a) + (ys[:, None] - cy) * math.sin(a)) > 0
    return inside.double().view(h, s, w, s).mean(dim=(1, 3))


def within_one_pixel(a: np.ndarray, b: np.ndarray) -> float:
    """Fraction of the pixels of ``a`` that have a pixel of ``b`` at Chebyshev distance <= 1."""
    near_b = cv2.dilate(b.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    return float((a & near_b).sum()) / max(1, int(a.sum()))


# --------------------------------------------------------------------------- filters


def test_sobel_is_true_derivative():
    ys, xs = torch.meshgrid(torch.arange(7.0), torch.arange(9.0), indexing="ij")
    ramp = (0.3 * xs - 0.2 * ys)[None, None]
    gx, gy = sobel_gradients(ramp)
    torch.testing.assert_close(gx[..., 1:-1, 1:-1], torch.full((1, 1, 5, 7), 0.3))
    torch.testing.assert_close(gy[..., 1:-1, 1:-1], torch.full((1, 1, 5, 7), -0.2))


# --------------------------------------------------------------------------- NMS

DIRECTIONS = {  # name: (gx, gy, step along the gradient (dy, dx))
    "horizontal": (1.0, 0.0, (0, 1)),
    "vertical": (0.0, 1.0, (1, 0)),
    "down_right": (1.0, 1.0, (1, 1)),
    "down_left": (-1.0, 1.0, (1, -1)),
}


def _grads(shape, gx, gy):
    return torch.full(shape, gx), torch.full(shape, gy)


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_nms_two_pixel_ridge_keeps_one_per_row(sign):
    h, w = 9, 12
    m = torch.zeros(1, 1, h, w)
    row_values = torch.linspace(0.5, 1.5, h)[:, None]
    m[0, 0, :, 3] = 0.3 * row_values[:, 0]
    m[0, 0, :, 4:6] = row_values  # two columns, equal within each row
    m[0, 0, :, 6] = 0.4 * row_values[:, 0]
    gx, gy = _grads(m.shape, sign, 0.0)
    keep = non_maximum_suppression(m, gx, gy)[0, 0]
    assert keep.sum(dim=1).tolist() == [1] * h
    assert keep[:, 4].all()
    # the same ridge transposed: one pixel per column
    keep_t = non_maximum_suppression(m.transpose(2, 3), *_grads((1, 1, w, h), 0.0, sign))[0, 0]
    assert keep_t.sum(dim=0).tolist() == [1] * h


@pytest.mark.parametrize("name", ["down_right", "down_left"])
def test_nms_diagonal_tie_keeps_one_of_two(name):
    gx, gy, (dy, dx) = DIRECTIONS[name]
    m = torch.zeros(1, 1, 9, 9)
    m[0, 0, 4, 4] = 1.0
    m[0, 0, 4 + dy, 4 + dx] = 1.0  # tie with the next pixel along the gradient
    keep = non_maximum_suppression(m, *_grads(m.shape, gx, gy))[0, 0]
    assert keep.sum().item() == 1
    assert keep[4, 4]


@pytest.mark.parametrize("name", list(DIRECTIONS))
def test_nms_compares_along_the_gradient(name):
    gx, gy, (dy, dx) = DIRECTIONS[name]
    n = 11
    for along in (True, False):
        # a one-pixel line of constant magnitude, along or across the gradient
        sy, sx = (dy, dx) if along else (dx, -dy)
        m = torch.zeros(1, 1, n + 4, n + 4)
        pts = [(2 + (n // 2) + k * sy, 2 + (n // 2) + k * sx) for k in range(-(n // 2), n // 2 + 1)]
        for y, x in pts:
            m[0, 0, y, x] = 1.0
        keep = non_maximum_suppression(m, *_grads(m.shape, gx, gy))[0, 0]
        if along:  # neighbours along the gradient tie: only the line's first pixel survives
            first = min(pts)
            assert keep.sum().item() == 1 and keep[first], name
        else:  # the line is a ridge across the gradient: all of it survives, nothing else
            expected = torch.zeros_like(keep)
            for y, x in pts:
                expected[y, x] = True
            assert keep.equal(expected), name


@pytest.mark.parametrize("name", ["horizontal", "vertical"])
def test_nms_single_pixel_line_stays_one_pixel(name):
    gx, gy, _ = DIRECTIONS[name]
    profile = torch.tensor([0.1, 0.3, 0.7, 1.0, 0.6, 0.2, 0.05])  # peak at index 3
    m = profile.view(1, 1, 1, -1).expand(1, 1, 8, 7).clone()
    if name == "vertical":
        m = m.transpose(2, 3).contiguous()
    keep = non_maximum_suppression(m, *_grads(m.shape, gx, gy))[0, 0]
    expected = torch.zeros_like(keep)
    if name == "vertical":
        expected[3, :] = True
    else:
        expected[:, 3] = True
    assert keep.equal(expected)


def test_nms_border_counts_as_zero():
    m = torch.ones(1, 1, 3, 5)
    keep = non_maximum_suppression(m, *_grads(m.shape, 1.0, 0.0))[0, 0]
    assert keep[:, 0].all() and keep.sum().item() == 3  # only the first column beats its (zero) left side


def test_nms_zero_magnitude_never_kept():
    m = torch.zeros(1, 1, 4, 4)
    assert not non_maximum_suppression(m, m, m).any()


# --------------------------------------------------------------------------- Canny geometry


@pytest.mark.parametrize("angle", [0, 15, 30, 45, 60, 75, 90, 105, 120, 135, 150, 165])
def test_step_edges_are_thin_and_on_the_line(angle):
    h = w = 41
    cx, cy = 20.3, 19.8
    img = half_plane(h, w, angle, cx, cy)
    u8 = to_uint8(0.2 + 0.6 * img)[None, None]
    _, edges = canny(u8, 0.05, 0.1, sigma=0.0)
    e = edges[0, 0].numpy()
    ys, xs = np.nonzero(e)
    a = math.radians(angle)
    dist = (xs - cx) * math.cos(a) + (ys - cy) * math.sin(a)
    assert len(xs) >= 35
    assert np.abs(dist).max() <= 1.0, angle
    # thin: at most 2 pixels per row (steep lines) / per column (flat lines), 1 for axis-aligned edges
    per = e[3:-3].sum(axis=1) if abs(math.cos(a)) >= abs(math.sin(a)) else e[:, 3:-3].sum(axis=0)
    limit = 1 if angle % 90 == 0 else 2
    assert per.max() <= limit and per.min() >= 1, (angle, per)
    # as OpenCV on the same uint8 image (the only rule difference is diagonal ties: ours keeps a superset)
    e_cv = cv2.Canny(u8[0, 0].numpy(), 0.05 * OPENCV_SCALE, 0.1 * OPENCV_SCALE, L2gradient=True) > 0
    assert not (e_cv & ~e).any()
    assert within_one_pixel(e, e_cv) == 1.0


def test_step_between_columns_gives_one_pixel_per_row():
    img = torch.zeros(1, 1, 6, 10)
    img[..., 5:] = 1.0
    magnitude, edges = canny(img, 0.1, 0.2, sigma=0.0)
    assert edges[0, 0].sum(dim=1).tolist() == [1] * 6
    assert edges[0, 0, :, 4].all()
    assert magnitude[0, 0, :, 4].tolist() == [0.5] * 6  # a unit step has derivative 4/8
    assert (magnitude[0, 0, :, 5] == 0).all()


# --------------------------------------------------------------------------- OpenCV agreement


@pytest.mark.parametrize("seed,noise,t1,t2", [(0, 0.01, 50, 150), (1, 0.03, 20, 60), (2, 0.02, 30, 90),
                                              (3, 0.03, 10, 30)])
def test_agreement_with_opencv_presmoothed(seed, noise, t1, t2):
    img = natural_image(180, 240, seed, noise)
    # pre-smooth once, identically for both, then quantise
    g = to_uint8(gaussian_blur(img[None].float(), 1.0))
    e_cv = cv2.Canny(g[0, 0].numpy(), t1, t2, L2gradient=True) > 0
    magnitude, edges = canny(g, t1 / OPENCV_SCALE, t2 / OPENCV_SCALE, sigma=0.0)
    e = edges[0, 0].numpy()
    cv_in_ours, ours_in_cv = within_one_pixel(e_cv, e), within_one_pixel(e, e_cv)
    exact = float((e == e_cv).mean())
    msg = (f"opencv {int(e_cv.sum())} px, ours {int(e.sum())} px; opencv within 1 px of ours {cv_in_ours:.4f}, "
           f"ours within 1 px of opencv {ours_in_cv:.4f}; identical pixels {exact:.5f}")
    print(f"\n[canny vs cv2, t=({t1},{t2}), noise {noise}] {msg}")
    assert e_cv.sum() > 300, msg
    assert cv_in_ours >= 0.95 and ours_in_cv >= 0.95, msg
    # uint8, sigma = 0: magnitudes compared in OpenCV's integer units; diagonal ties are the only
    # difference, where ours keeps one pixel and OpenCV none, so ours is a superset
    assert not (e_cv & ~e).any(), msg


@pytest.mark.parametrize("seed,t1,t2", [(4, 30, 90), (5, 15, 45)])
def test_agreement_with_opencv_own_smoothing(seed, t1, t2):
    """Looser: OpenCV smooths in uint8 (values rounded to integers, fixed-point kernel), which moves
    magnitudes by a few OpenCV units and flips near-threshold chains; typically 92-99 % agree."""
    img = natural_image(180, 240, seed, 0.03)
    u8 = to_uint8(img)[None]
    g = u8[0, 0].numpy()
    blurred = cv2.GaussianBlur(g, (7, 7), 1.0, borderType=cv2.BORDER_REPLICATE)
    e_cv = cv2.Canny(blurred, t1, t2, L2gradient=True) > 0
    e = canny(u8, t1 / OPENCV_SCALE, t2 / OPENCV_SCALE, sigma=1.0)[1][0, 0].numpy()
    cv_in_ours, ours_in_cv = within_one_pixel(e_cv, e), within_one_pixel(e, e_cv)
    msg = (f"opencv {int(e_cv.sum())} px, ours {int(e.sum())} px; opencv within 1 px of ours {cv_in_ours:.4f}, "
           f"ours within 1 px of opencv {ours_in_cv:.4f}")
    print(f"\n[canny(sigma=1) vs GaussianBlur+cv2.Canny, t=({t1},{t2})] {msg}")
    assert cv_in_ours >= 0.90 and ours_in_cv >= 0.90, msg


# --------------------------------------------------------------------------- gradients


@pytest.mark.parametrize("sigma", [0.0, 0.8])
def test_gradcheck_magnitude(sigma):
    g = torch.Generator().manual_seed(7)
    x = torch.rand(1, 1, 8, 9, generator=g, dtype=torch.float64, requires_grad=True)
    f = lambda t: edge_features(t, 0.01, 0.05, sigma).magnitude  # noqa: E731
    assert (f(x) > 0).sum() > 5  # the ridge is not empty
    assert torch.autograd.gradcheck(f, (x,), eps=1e-6, atol=1e-6)
    gfun = lambda t: edge_features(t, 0.01, 0.05, sigma)[2:]  # noqa: E731  (gx, gy)
    assert torch.autograd.gradcheck(gfun, (x,), eps=1e-6, atol=1e-6)


def test_gradcheck_rgb():
    g = torch.Generator().manual_seed(8)
    x = torch.rand(2, 3, 6, 7, generator=g, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda t: canny(t, 0.01, 0.05, 0.7)[0], (x,), eps=1e-6, atol=1e-6)


def test_gradient_finite_on_flat_areas():
    x = torch.zeros(1, 1, 10, 10, requires_grad=True)
    with torch.no_grad():
        x[..., 5:] = 1.0
    magnitude, _ = canny(x, 0.1, 0.2, sigma=0.0)
    magnitude.sum().backward()
    assert torch.isfinite(x.grad).all()
    assert x.grad.abs().sum() > 0
    assert (x.grad[..., :, :2] == 0).all()  # far from the ridge


# --------------------------------------------------------------------------- shapes, dtypes, semantics


def _batch(b: int, c: int, seed: int = 0, h: int = 24, w: int = 31) -> torch.Tensor:
    imgs = [natural_image(h, w, seed + i, 0.02) for i in range(b)]
    x = torch.stack(imgs).float() if b else torch.zeros(0, 1, h, w)
    if c == 3:
        x = torch.cat([x, x.flip(-1), 1 - x], dim=1)
    return x


@pytest.mark.parametrize("dtype", [torch.uint8, torch.float16, torch.bfloat16, torch.float32, torch.float64])
@pytest.mark.parametrize("c", [1, 3])
@pytest.mark.parametrize("b", [0, 1, 3])
def test_shapes_and_dtypes(dtype, c, b):
    x = _batch(b, c)
    x = to_uint8(x) if dtype == torch.uint8 else x.to(dtype)
    f = edge_features(x, 0.02, 0.05, 1.0)
    assert isinstance(f, EdgeFeatures)
    out_dtype = torch.float32 if dtype == torch.uint8 else dtype
    for t in (f.magnitude, f.gx, f.gy):
        assert t.shape == (b, 1, 24, 31) and t.dtype == out_dtype
    assert f.edges.shape == (b, 1, 24, 31) and f.edges.dtype == torch.bool
    if b:
        assert f.edges.any()
        assert ((f.magnitude > 0) | ~f.edges).all()  # edges lie on the ridge


def test_low_precision_close_to_float32():
    x = _batch(2, 1)
    ref = edge_features(x, 0.02, 0.05, 1.0)
    for dtype in (torch.float16, torch.bfloat16):
        f = edge_features(x.to(dtype), 0.02, 0.05, 1.0)
        agree = (f.edges == ref.edges).float().mean().item()
        assert agree > 0.97, (dtype, agree)


def test_uint8_matches_float_input():
    u8 = to_uint8(_batch(2, 1))
    a = edge_features(u8, 0.02, 0.05, 1.0)
    b = edge_features(u8.double() / 255, 0.02, 0.05, 1.0)
    torch.testing.assert_close(a.gx, b.gx.float(), atol=1e-6, rtol=1e-5)
    torch.testing.assert_close(a.gy, b.gy.float(), atol=1e-6, rtol=1e-5)
    assert (a.edges == b.edges).float().mean() > 0.995


def test_rgb_uses_bt601_grey():
    x = _batch(2, 3)
    grey = 0.299 * x[:, 0:1] + 0.587 * x[:, 1:2] + 0.114 * x[:, 2:3]
    a, b = edge_features(x, 0.02, 0.05, 1.0), edge_features(grey, 0.02, 0.05, 1.0)
    torch.testing.assert_close(a.magnitude, b.magnitude)
    assert a.edges.equal(b.edges)


def test_gradients_are_smoothed_sobel():
    x = _batch(2, 1).double()
    f = edge_features(x, 0.02, 0.05, 1.3)
    gx, gy = sobel_gradients(gaussian_blur(x, 1.3))
    torch.testing.assert_close(f.gx, gx)
    torch.testing.assert_close(f.gy, gy)
    ridge = f.magnitude > 0
    torch.testing.assert_close(f.magnitude[ridge], torch.hypot(gx, gy)[ridge])


def test_thresholds_strict_and_hysteresis_flag():
    x = _batch(3, 1)
    low, high = 0.03, 0.08
    ridge = edge_features(x, low, high, 1.0, backend="torch")  # the magnitude on the whole NMS ridge
    mag, edges = ridge.magnitude, ridge.edges
    _, cand = canny(x, low, high, 1.0, hysteresis=False, backend="torch")
    assert cand.equal(mag > low)  # candidates: on the ridge and > low
    assert torch.equal(canny(x, low, high, 1.0, backend="torch")[0], mag * edges)  # canny: on the edges
    assert (cand | ~edges).all()  # hysteresis keeps a subset
    assert edges.sum() < cand.sum()
    assert (edges | ~(mag > high)).all()  # strong pixels are always kept
    # a threshold equal to a magnitude value excludes it (strict >)
    v = mag[mag > 0].max().item()
    _, e = canny(x, v, v, 1.0, backend="torch")  # OpenCV compares int16-rounded sums
    assert not e.any()


def test_relative_thresholds_per_image():
    x = _batch(1, 1, seed=3)
    pair = torch.cat([x, 0.25 + 0.5 * x])  # same image at half contrast
    _, rel = canny(pair, 0.1, 0.3, 1.0, relative=True)
    assert rel[0].any() and rel[0].equal(rel[1])
    _, absolute = canny(pair, 0.05, 0.12, 1.0)
    assert not absolute[0].equal(absolute[1])
    # relative == absolute at the same fractions of that image's maximum magnitude
    f = edge_features(x, 0.0, 0.0, 1.0)
    peak = torch.hypot(f.gx, f.gy).max().item()
    _, a = canny(x, 0.1 * peak, 0.3 * peak, 1.0)
    assert (rel[0] == a[0]).float().mean() > 0.999
    _, none = canny(torch.full((1, 1, 8, 8), 0.5), 0.1, 0.2, relative=True)  # flat image: no edges
    assert not none.any()


def test_module_equals_functional():
    x = _batch(2, 3)
    m = Canny(0.02, 0.06, 1.5, relative=False, hysteresis=True)
    assert "low_threshold=0.02" in repr(m)
    mag_m, e_m = m(x)
    mag_f, e_f = canny(x, 0.02, 0.06, 1.5)
    assert torch.equal(mag_m, mag_f) and torch.equal(e_m, e_f)
    mag_r, e_r = Canny(0.1, 0.5, relative=True)(x)
    assert torch.equal(e_r, canny(x, 0.1, 0.5, relative=True)[1])


@pytest.mark.parametrize("dtype", [torch.uint8, torch.float32])
def test_batch_consistency(dtype):
    x = _batch(3, 1)
    x = to_uint8(x) if dtype == torch.uint8 else x
    whole = edge_features(x, 0.02, 0.05, 1.0)
    for i in range(3):
        one = edge_features(x[i:i + 1], 0.02, 0.05, 1.0)
        for a, b in zip(one, whole):
            assert torch.equal(a, b[i:i + 1])


def test_input_not_modified():
    x = _batch(2, 3)
    x0 = x.clone()
    canny(x, 0.02, 0.05, 1.0)
    assert torch.equal(x, x0)
    grey = x[:, :1].clone().requires_grad_(True)
    g0 = grey.detach().clone()
    mag, _ = canny(grey, 0.02, 0.05, 0.0)
    mag.sum().backward()
    assert torch.equal(grey.detach(), g0)
    u8 = to_uint8(x)
    u0 = u8.clone()
    canny(u8, 0.02, 0.05, 0.0)
    assert torch.equal(u8, u0)


def test_non_contiguous_input():
    x = _batch(2, 1, h=31, w=24)
    xt = x.transpose(2, 3)
    a = edge_features(xt, 0.02, 0.05, 1.0)
    b = edge_features(xt.contiguous(), 0.02, 0.05, 1.0)
    assert torch.equal(a.edges, b.edges) and torch.equal(a.magnitude, b.magnitude)


def test_tiny_images():
    for h, w in ((1, 1), (1, 5), (4, 1), (2, 2)):
        f = edge_features(torch.rand(2, 1, h, w), 0.0, 0.0, 1.0)
        assert f.edges.shape == (2, 1, h, w)


# --------------------------------------------------------------------------- bad input


def test_bad_inputs():
    x = torch.rand(1, 1, 8, 8)
    with pytest.raises(TypeError, match="input"):
        canny(x.numpy())
    with pytest.raises(ValueError, match="input"):
        canny(x[0])
    with pytest.raises(ValueError, match="input"):
        canny(x[None])
    with pytest.raises(TypeError, match="input"):
        canny((x * 255).to(torch.int32))
    with pytest.raises(TypeError, match="input"):
        canny(x > 0.5)
    with pytest.raises(ValueError, match="input"):
        canny(torch.rand(1, 2, 8, 8))
    with pytest.raises(ValueError, match="input"):
        canny(torch.rand(1, 1, 0, 8))
    with pytest.raises(ValueError, match="input"):
        canny(torch.rand(1, 1, 8, 0))
    bad = x.clone()
    bad[0, 0, 3, 3] = float("nan")
    with pytest.raises(ValueError, match="input"):
        canny(bad)
    bad[0, 0, 3, 3] = float("inf")
    with pytest.raises(ValueError, match="input"):
        canny(bad)
    with pytest.raises(ValueError, match="low_threshold"):
        canny(x, 0.3, 0.2)
    with pytest.raises(ValueError, match="low_threshold"):
        canny(x, -0.1, 0.2)
    with pytest.raises(ValueError, match="high_threshold"):
        canny(x, 0.1, -0.2)
    with pytest.raises(ValueError, match="high_threshold"):
        canny(x, 0.1, 1.5, relative=True)
    with pytest.raises(ValueError, match="low_threshold"):
        canny(x, float("nan"), 0.2)
    with pytest.raises(TypeError, match="low_threshold"):
        canny(x, "0.1", 0.2)
    with pytest.raises(ValueError, match="sigma"):
        canny(x, 0.1, 0.2, -1.0)
    with pytest.raises(TypeError, match="relative"):
        canny(x, 0.1, 0.2, relative=1)
    with pytest.raises(TypeError, match="hysteresis"):
        canny(x, 0.1, 0.2, hysteresis="yes")
    with pytest.raises(ValueError, match="low_threshold"):
        Canny(0.5, 0.1)
    with pytest.raises(ValueError, match="sigma"):
        Canny(0.1, 0.2, sigma=-0.5)
    with pytest.raises(ValueError, match="gx"):
        non_maximum_suppression(x, x[..., :7], x)
    with pytest.raises(TypeError, match="magnitude"):
        non_maximum_suppression(x > 0, x, x)


def test_nms_mixed_devices():
    x = torch.rand(1, 1, 4, 4)
    meta = torch.empty(1, 1, 4, 4, device="meta")
    with pytest.raises(ValueError, match="gy"):
        non_maximum_suppression(x, x, meta)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device on this machine")
def test_cuda_matches_cpu():
    x = _batch(3, 3)
    a = edge_features(x, 0.02, 0.05, 1.0)
    b = edge_features(x.cuda(), 0.02, 0.05, 1.0)
    assert b.edges.device.type == "cuda"
    torch.testing.assert_close(b.magnitude.cpu(), a.magnitude, atol=1e-6, rtol=1e-5)
    assert (b.edges.cpu() == a.edges).float().mean() > 0.999


# --------------------------------------------------------------------------- strips, fast path


def reference_nms(m: torch.Tensor, gx: torch.Tensor, gy: torch.Tensor) -> torch.Tensor:
    """Direct bool formulation of the NMS rule (zero outside the image, '>' before, '>=' after)."""
    p = F.pad(m, (1, 1, 1, 1))
    c = p[..., 1:-1, 1:-1]
    shifted = lambda dy, dx: p[..., 1 + dy:p.shape[-2] - 1 + dy, 1 + dx:p.shape[-1] - 1 + dx]  # noqa: E731
    pairs = {"h": ((0, -1), (0, 1)), "v": ((-1, 0), (1, 0)), "d": ((-1, -1), (1, 1)), "a": ((-1, 1), (1, -1))}
    keep = {k: (c > shifted(*before)) & (c >= shifted(*after)) for k, (before, after) in pairs.items()}
    slope = gy / gx
    steep = slope.abs()
    horizontal, vertical = steep < math.tan(math.pi / 8), steep > math.tan(3 * math.pi / 8)
    diag = torch.where(slope > 0, keep["d"], keep["a"])
    return torch.where(horizontal, keep["h"], torch.where(vertical, keep["v"], diag))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_nms_matches_reference_with_ties_and_zeros(dtype):
    g = torch.Generator().manual_seed(11)
    m = torch.randint(0, 4, (3, 1, 23, 29), generator=g).to(dtype)  # many ties and zeros
    gx = torch.randint(-3, 4, m.shape, generator=g).to(dtype)
    gy = torch.randint(-3, 4, m.shape, generator=g).to(dtype)
    assert non_maximum_suppression(m, gx, gy).equal(reference_nms(m, gx, gy))


def _all_outputs(x, strip_elements, **kw):
    from e2h_torch._edges_strips import edge_features_core

    return edge_features_core(x, kw.get("low", 0.02), kw.get("high", 0.05), kw.get("sigma", 1.0),
                          kw.get("relative", False), kw.get("link", True), True, strip_elements)


@pytest.mark.parametrize("sigma", [0.0, 1.0, 2.2])
@pytest.mark.parametrize("kind", ["uint8", "float32", "float64", "rgb"])
@pytest.mark.parametrize("relative", [False, True])
def test_strip_size_does_not_change_results(sigma, kind, relative):
    x = _batch(3, 3 if kind == "rgb" else 1, seed=5, h=37, w=23)
    x = to_uint8(x) if kind == "uint8" else x.double() if kind == "float64" else x
    low, high = (0.1, 0.3) if relative else (0.02, 0.05)
    whole = _all_outputs(x, 10 ** 9, sigma=sigma, relative=relative, low=low, high=high)
    # 1 row per strip, 1, 4, 5 rows (37 = 7 * 5 + 2), one whole image, two whole images (3 = 2 + 1), the batch
    for strip_elements in (1, 25, 100, 26 * 5, 39 * 25, 2 * 39 * 25, 0):
        strips = _all_outputs(x, strip_elements, sigma=sigma, relative=relative, low=low, high=high)
        for a, b in zip(strips, whole):
            assert torch.equal(a, b), strip_elements


@pytest.mark.parametrize("sigma", [0.0, 1.0])
def test_autograd_path_equals_inference_path(sigma):
    x = _batch(2, 1, seed=6, h=40, w=33).requires_grad_(True)
    recorded = edge_features(x, 0.02, 0.05, sigma)
    assert recorded.magnitude.requires_grad and recorded.gx.requires_grad
    with torch.no_grad():
        plain = edge_features(x, 0.02, 0.05, sigma, backend="torch")  # the same kernel without autograd
    for a, b in zip(recorded, plain):
        assert torch.equal(a.detach(), b)


def test_large_frame_matches_reference_pipeline():
    """720p-like frame, default strips: the outputs equal a direct whole-image formulation."""
    img = natural_image(150, 410, seed=12, noise=0.03)
    u8 = to_uint8(img)[None]
    for sigma in (0.0, 1.0):
        f = edge_features(u8, 20 / OPENCV_SCALE, 40 / OPENCV_SCALE, sigma, backend="torch")  # the strip engine
        x = u8.float()
        if sigma:
            x = gaussian_blur(x, sigma)
        sx, sy = (t * 8 for t in sobel_gradients(x))  # exact: Sobel sums of the 0..255 image
        sq = sx * sx + sy * sy
        keep = reference_nms(sq, sx, sy)
        assert torch.equal(f.edges & ~keep, torch.zeros_like(keep))
        ridge = torch.where(keep, sq.sqrt() / OPENCV_SCALE, torch.zeros_like(sq))
        torch.testing.assert_close(f.magnitude, ridge, rtol=1e-6, atol=1e-7)
        assert (f.magnitude > 0).equal(keep & (sq > 0))
