import math

import pytest
import torch

from e2h_torch.synthetic import composite, disk_coverage, fiducial_frame, smooth_texture


@pytest.mark.parametrize("cx, cy, r", [(30.37, 25.81, 10.0), (12.5, 40.25, 7.3)])
def test_disk_area_and_centroid_match_geometry(cx, cy, r):
    cov = disk_coverage(64, 64, cx, cy, r, supersample=16)
    assert cov.min() >= 0 and cov.max() <= 1
    assert float(cov.sum()) == pytest.approx(math.pi * r * r, rel=2e-3)
    ys, xs = torch.meshgrid(torch.arange(64.0, dtype=torch.float64), torch.arange(64.0, dtype=torch.float64), indexing="ij")
    assert float((cov * xs).sum() / cov.sum()) == pytest.approx(cx, abs=5e-3)
    assert float((cov * ys).sum() / cov.sum()) == pytest.approx(cy, abs=5e-3)


def test_ring_area_and_clipping():
    ring = disk_coverage(80, 80, 40.0, 40.0, 20.0, inner_radius=15.0, supersample=16)
    assert float(ring.sum()) == pytest.approx(math.pi * (20 ** 2 - 15 ** 2), rel=3e-3)
    half = disk_coverage(40, 40, 0.0, 20.0, 10.0, supersample=16)  # centre on the left border column
    assert float(half.sum()) == pytest.approx(math.pi * 100 / 2 + 10, rel=0.03)
    assert disk_coverage(10, 10, -50.0, -50.0, 5.0).sum() == 0


def test_bad_geometry():
    with pytest.raises(ValueError):
        disk_coverage(10, 10, 5, 5, 0.0)
    with pytest.raises(ValueError):
        disk_coverage(10, 10, 5, 5, 3.0, inner_radius=4.0)


def test_texture_and_composite():
    t = smooth_texture(30, 40, channels=2, generator=torch.Generator().manual_seed(1))
    assert t.shape == (2, 30, 40)
    assert float(t.mean()) == pytest.approx(0, abs=1e-9) and float(t.std()) == pytest.approx(1, abs=1e-6)
    bg = torch.zeros(3, 5, 5, dtype=torch.float64)
    a = torch.zeros(5, 5, dtype=torch.float64)
    a[2, 2] = 0.5
    out = composite(bg, a, (1.0, 0.5, 0.0))
    assert out[:, 2, 2].tolist() == [0.5, 0.25, 0.0] and out.sum() == 0.75
    with pytest.raises(ValueError):
        composite(bg, a, (1.0, 0.5))


def test_fiducial_frame_colours():
    f = fiducial_frame(180, 320, red=(200.3, 90.2), blue=(130.6, 100.4), radius=15.0, seed=3)
    assert f.shape == (3, 180, 320) and f.dtype == torch.uint8
    red = f[:, 90, 200].int()
    blue = f[:, 100, 131].int()
    assert red[0] > 180 and red[1] < 80 and red[2] < 80
    assert blue[2] > 160 and blue[0] < 80


def test_rotated_rectangle_area_and_orientation():
    from e2h_torch.synthetic import rectangle_coverage

    r = rectangle_coverage(100, 120, 60.3, 50.2, 30.0, 10.0, angle_deg=30.0, supersample=8)
    assert float(r.sum()) == pytest.approx(4 * 30 * 10, rel=5e-3)
    ys, xs = torch.meshgrid(torch.arange(100.0, dtype=torch.float64), torch.arange(120.0, dtype=torch.float64), indexing="ij")
    m = r.sum()
    mx, my = (r * xs).sum() / m, (r * ys).sum() / m
    cxx = (r * (xs - mx) ** 2).sum() / m
    cyy = (r * (ys - my) ** 2).sum() / m
    cxy = (r * (xs - mx) * (ys - my)).sum() / m
    angle = 0.5 * math.degrees(math.atan2(2 * float(cxy), float(cxx - cyy)))
    assert float(mx) == pytest.approx(60.3, abs=0.01) and angle == pytest.approx(30.0, abs=0.2)
