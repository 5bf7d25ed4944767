"""Tests of e2h_torch._hysteresis.hysteresis (both backends) against a slow flood fill."""
from __future__ import annotations

from collections import deque

import cv2
import numpy as np
import pytest
import torch

from e2h_torch.synthetic import spiral_mask
from e2h_torch._hysteresis import _hysteresis_torch, hysteresis

BACKENDS = ("torch", "opencv")


def reference_hysteresis(weak: np.ndarray, strong: np.ndarray) -> np.ndarray:
    """Breadth-first flood fill from every strong pixel through 8-connected candidates.

    ``weak`` and ``strong`` are (B, 1, H, W) bool arrays; candidates are ``weak | strong``.
    """
    cand = weak | strong
    out = np.zeros_like(cand)
    b, _, h, w = cand.shape
    for i in range(b):
        c, o = cand[i, 0], out[i, 0]
        queue = deque(zip(*np.nonzero(strong[i, 0])))
        for y, x in queue:
            o[y, x] = True
        while queue:
            y, x = queue.popleft()
            for dy in (-1, 0, 1):
                for dx in (-1, 0, 1):
                    yy, xx = y + dy, x + dx
                    if 0 <= yy < h and 0 <= xx < w and c[yy, xx] and not o[yy, xx]:
                        o[yy, xx] = True
                        queue.append((yy, xx))
    return out


def random_masks(b: int, h: int, w: int, density: float, strong_fraction: float, seed: int):
    g = torch.Generator().manual_seed(seed)
    weak = torch.rand(b, 1, h, w, generator=g) < density
    strong = weak & (torch.rand(b, 1, h, w, generator=g) < strong_fraction)
    return weak, strong


def geodesic_distances(m: np.ndarray, start) -> np.ndarray:
    """8-connected BFS distances inside ``m`` from ``start`` (-1: unreachable)."""
    h, w = m.shape
    dist = np.full(m.shape, -1)
    dist[start] = 0
    queue = deque([start])
    while queue:
        y, x = queue.popleft()
        for dy in (-1, 0, 1):
            for dx in (-1, 0, 1):
                yy, xx = y + dy, x + dx
                if 0 <= yy < h and 0 <= xx < w and m[yy, xx] and dist[yy, xx] < 0:
                    dist[yy, xx] = dist[y, x] + 1
                    queue.append((yy, xx))
    return dist


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("density", [0.02, 0.2, 0.45, 0.6, 0.9])
def test_random_masks_match_flood_fill(backend, density):
    weak, strong = random_masks(4, 37, 53, density, 0.01, seed=int(density * 100))
    expected = reference_hysteresis(weak.numpy(), strong.numpy())
    got = hysteresis(weak, strong, backend=backend)
    assert got.dtype == torch.bool and got.shape == weak.shape
    assert got.sum() > 0 or expected.sum() == 0
    np.testing.assert_array_equal(got.numpy(), expected)


@pytest.mark.parametrize("backend", BACKENDS)
def test_many_random_cases(backend):
    for seed in range(20):
        g = torch.Generator().manual_seed(seed)
        h, w = int(torch.randint(1, 30, (), generator=g)), int(torch.randint(1, 30, (), generator=g))
        density = float(torch.rand((), generator=g))
        weak, strong = random_masks(3, h, w, density, 0.05, seed=seed + 1000)
        expected = reference_hysteresis(weak.numpy(), strong.numpy())
        np.testing.assert_array_equal(hysteresis(weak, strong, backend=backend).numpy(), expected,
                                      err_msg=f"seed {seed}, size {h}x{w}, density {density:.2f}")


def test_spiral_mask_is_one_long_path():
    m, end = spiral_mask()
    dist = geodesic_distances(m, end)
    assert ((dist >= 0) == m).all()  # one component
    print(f"\nspiral: {int(m.sum())} px, geodesic length {dist.max()} px")
    assert dist.max() > 800 and dist[0, 0] == dist.max()  # the outer end is the farthest


@pytest.mark.parametrize("backend", BACKENDS)
def test_spiral_with_seed_at_inner_end(backend):
    m, (y, x) = spiral_mask()
    h, w = m.shape
    weak = torch.zeros(2, 1, h + 4, w + 6, dtype=torch.bool)
    weak[:, 0, 2:2 + h, 3:3 + w] = torch.from_numpy(m)
    weak[:, 0, 0, 0] = True  # an isolated candidate without seed
    strong = torch.zeros_like(weak)
    strong[0, 0, 2 + y, 3 + x] = True  # image 1 has no seed at all
    got = hysteresis(weak, strong, backend=backend)
    expected = weak.clone()
    expected[:, 0, 0, 0] = False
    expected[1] = False
    np.testing.assert_array_equal(got.numpy(), expected.numpy())
    np.testing.assert_array_equal(got.numpy(), reference_hysteresis(weak.numpy(), strong.numpy()))


def test_torch_backend_iterations_are_logarithmic():
    m, (y, x) = spiral_mask(121)  # a path of about 7300 pixels
    weak = torch.from_numpy(m)[None, None]
    strong = torch.zeros_like(weak)
    strong[0, 0, y, x] = True
    got, iterations = _hysteresis_torch(weak, strong)
    np.testing.assert_array_equal(got.numpy(), weak.numpy())
    print(f"\nspiral of {int(m.sum())} px: {iterations} iterations of the torch backend")
    # plain min-label propagation would need thousands of iterations
    assert iterations <= 40, iterations


def test_components_do_not_cross_images():
    weak = torch.zeros(3, 1, 4, 5, dtype=torch.bool)
    weak[0, 0, 3, :] = True  # bottom row of image 0
    weak[1, 0, 0, :] = True  # top row of image 1: adjacent in memory to image 0's bottom row
    weak[1, 0, :, 4] = True  # right column of image 1
    weak[2, 0, :, 0] = True  # left column of image 2
    strong = torch.zeros_like(weak)
    strong[0, 0, 3, 2] = True
    strong[1, 0, 3, 4] = True
    for backend in BACKENDS:
        got = hysteresis(weak, strong, backend=backend)
        assert got[0].equal(weak[0]), backend
        assert got[1].equal(weak[1]), backend
        assert not got[2].any(), backend


@pytest.mark.parametrize("backend", BACKENDS + ("auto",))
def test_empty_batch_and_empty_masks(backend):
    weak = torch.zeros(0, 1, 5, 7, dtype=torch.bool)
    out = hysteresis(weak, weak.clone(), backend=backend)
    assert out.shape == (0, 1, 5, 7) and out.dtype == torch.bool
    weak = torch.zeros(2, 1, 5, 7, dtype=torch.bool)
    assert not hysteresis(weak, weak.clone(), backend=backend).any()


@pytest.mark.parametrize("backend", BACKENDS)
def test_strong_outside_weak_counts_as_candidate(backend):
    weak = torch.zeros(1, 1, 3, 6, dtype=torch.bool)
    weak[0, 0, 1, 1:4] = True
    strong = torch.zeros_like(weak)
    strong[0, 0, 1, 4] = True  # not in weak, but adjacent to the chain
    expected = weak.clone()
    expected[0, 0, 1, 4] = True
    assert hysteresis(weak, strong, backend=backend).equal(expected)


def test_inputs_not_modified():
    weak, strong = random_masks(2, 20, 20, 0.4, 0.05, seed=3)
    w0, s0 = weak.clone(), strong.clone()
    for backend in BACKENDS:
        hysteresis(weak, strong, backend=backend)
    assert weak.equal(w0) and strong.equal(s0)


def test_non_contiguous_input():
    weak, strong = random_masks(2, 40, 30, 0.5, 0.02, seed=5)
    wt, st = weak.transpose(2, 3), strong.transpose(2, 3)
    expected = reference_hysteresis(wt.numpy().copy(), st.numpy().copy())
    for backend in BACKENDS:
        np.testing.assert_array_equal(hysteresis(wt, st, backend=backend).numpy(), expected)


def test_bad_inputs():
    weak = torch.zeros(1, 1, 4, 4, dtype=torch.bool)
    with pytest.raises(TypeError, match="weak"):
        hysteresis(weak.float(), weak)
    with pytest.raises(TypeError, match="strong"):
        hysteresis(weak, weak.to(torch.uint8))
    with pytest.raises(TypeError, match="weak"):
        hysteresis(weak.numpy(), weak)
    with pytest.raises(ValueError, match="weak"):
        hysteresis(weak[0], weak[0])
    with pytest.raises(ValueError, match="weak"):
        hysteresis(weak.expand(1, 2, 4, 4), weak.expand(1, 2, 4, 4))
    with pytest.raises(ValueError, match="strong"):
        hysteresis(weak, torch.zeros(1, 1, 4, 5, dtype=torch.bool))
    with pytest.raises(ValueError, match="weak"):
        hysteresis(torch.zeros(1, 1, 0, 4, dtype=torch.bool), torch.zeros(1, 1, 0, 4, dtype=torch.bool))
    with pytest.raises(ValueError, match="backend"):
        hysteresis(weak, weak, backend="scipy")


def test_mixed_devices():
    # CPU-only machines have no second real device: the meta device stands in.
    weak = torch.zeros(1, 1, 4, 4, dtype=torch.bool)
    meta = torch.zeros(1, 1, 4, 4, dtype=torch.bool, device="meta")
    with pytest.raises(ValueError, match="strong"):
        hysteresis(weak, meta)
    with pytest.raises(ValueError, match="backend"):
        hysteresis(meta, meta, backend="opencv")


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device on this machine")
def test_cuda_matches_cpu():
    weak, strong = random_masks(3, 64, 80, 0.45, 0.01, seed=11)
    expected = hysteresis(weak, strong, backend="opencv")
    got = hysteresis(weak.cuda(), strong.cuda())  # auto -> torch backend
    assert got.device.type == "cuda"
    assert got.cpu().equal(expected)
    with pytest.raises(ValueError, match="strong"):
        hysteresis(weak.cuda(), strong)


def test_backends_agree_on_canny_candidates():
    from e2h_torch.edges import canny
    from e2h_torch.synthetic import disk_coverage, smooth_texture

    g = torch.Generator().manual_seed(21)
    img = 0.5 + 0.1 * smooth_texture(96, 128, scale=3.0, generator=g)
    for cx, cy, r in ((30, 40, 20), (90, 50, 30), (64, 64, 12)):
        img = img * (1 - disk_coverage(96, 128, cx, cy, r)) + 0.9 * disk_coverage(96, 128, cx, cy, r)
    x = img[None].float().expand(2, 1, -1, -1).clone()
    x[1] = x[1].flip(-1)
    mag, weak = canny(x, 0.01, 0.01, 1.0, hysteresis=False)
    strong = mag > 0.05
    a, b = hysteresis(weak, strong, backend="opencv"), hysteresis(weak, strong, backend="torch")
    assert a.any() and not a.equal(weak)  # some candidates are dropped, some kept
    assert a.equal(b)
    np.testing.assert_array_equal(a.numpy(), reference_hysteresis(weak.numpy(), strong.numpy()))
    assert a.equal(canny(x, 0.01, 0.05, 1.0)[1])


@pytest.mark.parametrize("density,h,w", [(0.05, 40, 60), (0.3, 80, 90), (0.45, 400, 400)])
def test_opencv_label_lookups(density, h, w):
    """Few labels (8-bit look-up), many labels (np.take) and >= 65535 candidates (32-bit labels)."""
    weak, strong = random_masks(1, h, w, density, 0.1, seed=int(density * 1000) + h)
    n_labels = cv2.connectedComponents(weak.numpy()[0, 0].view(np.uint8), connectivity=8)[0]
    assert (n_labels <= 256) == (density < 0.1) and strong.any()
    got = hysteresis(weak, strong, backend="opencv")
    np.testing.assert_array_equal(got.numpy(), hysteresis(weak, strong, backend="torch").numpy())
    if h * w < 10000:
        np.testing.assert_array_equal(got.numpy(), reference_hysteresis(weak.numpy(), strong.numpy()))
    if density > 0.4:
        assert int(weak.sum()) >= 65535


def test_opencv_many_seeds():
    """More than 1/8 of the pixels are seeds: the seeds' labels come from a masked copy of the labels."""
    weak, strong = random_masks(2, 50, 70, 0.6, 0.5, seed=77)
    assert strong.float().mean() > 1 / 8
    got = hysteresis(weak, strong, backend="opencv")
    np.testing.assert_array_equal(got.numpy(), reference_hysteresis(weak.numpy(), strong.numpy()))
