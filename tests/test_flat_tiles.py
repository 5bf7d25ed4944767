"""hough_circles(skip_flat=True): the tiled edge computation gives exactly the dense result."""
from __future__ import annotations

import pytest
import torch

from e2h_torch._flat_tiles import MAX_ACTIVE_FRACTION, active_tiles_fraction, tiled_edge_points
from e2h_torch._hough_vote import edge_points, get_edge_features
from e2h_torch.hough import hough_circles, unit_edge_strength
from e2h_torch.synthetic import disk_coverage


def evidence_like(h, w, disks, seed=0, dtype=torch.float32):
    """(B, 1, H, W) maps: 0 away from the disks, ~1 on them (as colour evidence), a little noise on the ink."""
    g = torch.Generator().manual_seed(seed)
    out = torch.zeros(len(disks), 1, h, w, dtype=torch.float64)
    for i, circles in enumerate(disks):
        for cx, cy, r in circles:
            a = disk_coverage(h, w, cx, cy, r)
            out[i, 0] = torch.maximum(out[i, 0], a * (0.9 + 0.1 * torch.rand(h, w, generator=g, dtype=torch.float64)))
    return out.to(dtype)


SCENES = [
    [(40.3, 50.7, 12.2), (150.2, 90.9, 9.5)],
    [(3.0, 60.0, 14.0)],  # crosses the left border
    [(199.0, 118.5, 11.0), (100.0, 31.9, 16.0)],  # crosses the bottom-right corner; on a tile boundary
    [],  # nothing: no active tile
]


@pytest.mark.parametrize("sigma", [0.0, 1.0, 1.5])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64, torch.uint8])
def test_same_circles_as_dense(sigma, dtype):
    x = evidence_like(121, 203, SCENES)  # sizes not multiples of the tile
    if dtype == torch.uint8:
        x = (x * 255).round().to(torch.uint8)
    else:
        x = x.to(dtype)
    kw = dict(max_circles=3, threshold=0.3, polarity="bright", low_threshold=0.05, high_threshold=0.12, sigma=sigma)
    dense = hough_circles(x, (8, 18), backend="torch", **kw)  # the tiles are exact w.r.t. the torch ops
    tiled = hough_circles(x, (8, 18), skip_flat=True, backend="torch", **kw)  # (OpenCV's kernels take no tiles)
    for a, b in zip(dense, tiled):
        assert torch.equal(a, b)
    assert int(dense.valid.sum()) == 5  # the test exercises real circles


def test_edge_points_identical_and_fallback_when_busy():
    x = evidence_like(200, 320, SCENES[:2])
    unit = unit_edge_strength(1.0)
    pts = tiled_edge_points(x, 0.05, 0.12, 1.0, unit)
    ref = edge_points(*(get_edge_features(x, 0.05, 0.12, 1.0, False, True)[i] for i in (0, 2, 3, 1)), unit=unit)
    assert pts is not None and pts.flat.numel() > 50
    for a, b in zip(pts, ref):
        assert torch.equal(a, b)
    # a textured image: every tile is busy, the dense path is used (None)
    busy = torch.rand(1, 1, 100, 160, generator=torch.Generator().manual_seed(0))
    assert active_tiles_fraction(busy, 0.05) > MAX_ACTIVE_FRACTION
    assert tiled_edge_points(busy, 0.05, 0.12, 1.0, unit) is None


def test_gradients_match_dense():
    x = evidence_like(64, 96, [[(40.3, 30.7, 12.2)]], dtype=torch.float64).requires_grad_(True)
    kw = dict(max_circles=1, threshold=0.3, polarity="bright", low_threshold=0.05, high_threshold=0.12)
    g_dense, = torch.autograd.grad(hough_circles(x, (8, 18), **kw).circles.sum(), x)
    g_tiled, = torch.autograd.grad(hough_circles(x, (8, 18), skip_flat=True, **kw).circles.sum(), x)
    assert g_dense.abs().sum() > 0
    assert torch.allclose(g_dense, g_tiled, atol=1e-12)


def test_bad_flag():
    with pytest.raises(TypeError, match="skip_flat"):
        hough_circles(torch.zeros(1, 1, 8, 8), (2, 4), skip_flat=1)


@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_non_finite_input_is_rejected(bad):
    x = torch.zeros(1, 1, 100, 100)
    x[0, 0, 5, 5] = bad
    with pytest.raises(ValueError, match="finite"):
        hough_circles(x, (10, 20), skip_flat=True)
