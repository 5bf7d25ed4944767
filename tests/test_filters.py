"""Tests of the filters against explicit loop (or direct convolution) references: hybrid median, Gaussian
blur, area downsampling."""
from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from e2h_torch import AreaDownsample, GaussianBlur, HybridMedianBlur, area_downsample, gaussian_blur, hybrid_median_blur
from e2h_torch.filters import gaussian_kernel1d
from e2h_torch._selection import clamp_program, hybrid_program, median_program, program_slots, run_program


def reference_hybrid_median(img: np.ndarray, k: int) -> np.ndarray:
    """Slow, obvious definition: loops over pixels, replicate border, np.median."""
    b, c, h, w = img.shape
    r = k // 2
    out = np.empty_like(img)

    def at(plane, y, x):
        return plane[min(max(y, 0), h - 1), min(max(x, 0), w - 1)]

    for bi in range(b):
        for ci in range(c):
            plane = img[bi, ci].astype(np.float64)
            for y in range(h):
                for x in range(w):
                    plus = [at(plane, y, x + d) for d in range(-r, r + 1)] + [
                        at(plane, y + d, x) for d in range(-r, r + 1) if d != 0
                    ]
                    cross = [at(plane, y + d, x + d) for d in range(-r, r + 1)] + [
                        at(plane, y + d, x - d) for d in range(-r, r + 1) if d != 0
                    ]
                    assert len(plus) == len(cross) == 4 * r + 1
                    out[bi, ci, y, x] = np.median([plane[y, x], np.median(plus), np.median(cross)])
    return out


def random_images(shape, dtype, seed=0):
    g = torch.Generator().manual_seed(seed)
    if dtype == torch.uint8:
        return torch.randint(0, 256, shape, generator=g, dtype=torch.uint8)
    return torch.rand(shape, generator=g, dtype=torch.float64).to(dtype)


@pytest.mark.parametrize("n", [1, 3, 5, 7, 9, 11, 13, 15, 17])
def test_median_program_is_exact_by_zero_one_principle(n):
    # A comparator network selects the median of all inputs iff it does so for
    # every 0/1 input (the 0-1 principle), so this check is exhaustive.
    program, output = median_program(n)
    bits = torch.tensor(list(itertools.product([0, 1], repeat=n)), dtype=torch.uint8).T.contiguous()
    expected = (bits.sum(0) > n // 2).to(torch.uint8)
    assert torch.equal(run_program(program, output, list(bits)), expected)
    buffers = [torch.empty_like(bits[0]) for _ in range(program_slots(program, output, n))]
    assert torch.equal(run_program(program, output, list(bits), buffers), expected)


def test_median_program_sizes_are_small():
    # The dedicated networks must be used: 10 ops for 5 values, 30 for 9.
    assert len(median_program(5)[0]) == 10
    assert len(median_program(9)[0]) == 30


@pytest.mark.parametrize("kernel_size", [3, 5, 7, 9])
@pytest.mark.parametrize("dtype", [torch.uint8, torch.float16, torch.bfloat16, torch.float32, torch.float64])
@pytest.mark.parametrize("shape", [(1, 1, 7, 11), (3, 2, 13, 9)])
def test_matches_reference(kernel_size, dtype, shape):
    x = random_images(shape, dtype, seed=kernel_size)
    expected = reference_hybrid_median(x.to(torch.float64).numpy(), kernel_size)
    got = hybrid_median_blur(x, kernel_size)
    assert got.shape == x.shape and got.dtype == dtype
    # The median selects one of the input values, so equality is exact in every dtype.
    np.testing.assert_array_equal(got.to(torch.float64).numpy(), expected)


@pytest.mark.parametrize("kernel_size", [3, 5, 7])
def test_image_smaller_than_kernel(kernel_size):
    x = random_images((2, 3, 2, 3), torch.float32, seed=1)
    expected = reference_hybrid_median(x.double().numpy(), kernel_size)
    np.testing.assert_array_equal(hybrid_median_blur(x, kernel_size).double().numpy(), expected)


@pytest.mark.parametrize("tile_elements", [1, 50, 700, 1 << 30])
def test_tiling_does_not_change_result(tile_elements):
    x = random_images((3, 3, 37, 41), torch.uint8, seed=2)
    expected = hybrid_median_blur(x, 5, tile_elements=1 << 30)
    assert torch.equal(hybrid_median_blur(x, 5, tile_elements=tile_elements), expected)
    xg = x.double().requires_grad_()
    assert torch.equal(hybrid_median_blur(xg, 5, tile_elements=tile_elements).detach(), expected.double())


@pytest.mark.parametrize("threads", [1, 2, 3])
@pytest.mark.parametrize("dtype", [torch.uint8, torch.float32])
def test_tiles_on_several_threads_match_the_reference(threads, dtype, monkeypatch):
    # CPU inference runs the tiles on torch.get_num_threads() threads (each tile's ops on one thread, with
    # that thread's own buffers); under inference mode as well, and the caller's thread count comes back.
    # The size bound per thread is lifted, so that this small image (checked against the slow loop) is split.
    import e2h_torch.filters as filters
    from e2h_torch import _backends

    monkeypatch.setattr(filters, "_MIN_SHARED_TILE", 1)
    calls = []
    real = _backends.map_images
    monkeypatch.setattr(_backends, "map_images", lambda fn, n, threads=None, **kw: (calls.append((n, threads)),
                                                                                    real(fn, n, threads, **kw))[1])
    x = random_images((2, 3, 23, 29), dtype, seed=5)
    expected = torch.from_numpy(reference_hybrid_median(x.numpy(), 5))
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(threads)
        for tile_elements in (60, 400, 1 << 30):
            assert torch.equal(hybrid_median_blur(x, 5, tile_elements=tile_elements), expected)
            with torch.inference_mode():
                assert torch.equal(hybrid_median_blur(x, 5, tile_elements=tile_elements), expected)
            assert torch.get_num_threads() == threads
        assert (threads == 1) == (calls == []) and all(t == threads for _, t in calls)
    finally:
        torch.set_num_threads(before)


def test_the_tiles_go_to_as_many_threads_as_their_size_is_worth(monkeypatch):
    # CPU inference: one thread per 2**18 elements of the padded planes at most, and then a tile per thread
    from e2h_torch import _backends

    calls = []
    real = _backends.map_images
    monkeypatch.setattr(_backends, "map_images", lambda fn, n, threads=None, **kw: (calls.append((n, threads)),
                                                                                    real(fn, n, threads, **kw))[1])
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        x = random_images((64, 3, 84, 84), torch.uint8, seed=7)  # the detector's crops of 32 frames: 1.4 M
        y = hybrid_median_blur(x, 5)
        assert len(calls) == 1 and calls[0][0] >= 2 and calls[0][1] == 2
        assert torch.equal(y, hybrid_median_blur(x, 5, tile_elements=1000))
        calls.clear()
        torch.set_num_threads(8)  # 1.4 M elements: 5 threads' worth
        assert torch.equal(hybrid_median_blur(x, 5), y)
        assert len(calls) == 1 and calls[0][0] >= 5 and calls[0][1] == 5
        calls.clear()
        torch.set_num_threads(2)
        small = x[:16]  # the crops of 8 frames: 0.35 M elements, one thread's worth
        assert torch.equal(hybrid_median_blur(small, 5), y[:16])
        hybrid_median_blur(random_images((1, 1, 40, 40), torch.uint8), 5)  # 2 K elements: one tile, one thread
        assert calls == []
    finally:
        torch.set_num_threads(before)


@pytest.mark.parametrize("dtype", [torch.uint8, torch.float32])
def test_empty_batch(dtype):
    x = torch.zeros(0, 3, 9, 8, dtype=dtype)
    out = hybrid_median_blur(x)
    assert out.shape == (0, 3, 9, 8) and out.dtype == dtype


@pytest.mark.parametrize("kernel_size", [3, 5, 7, 9])
@pytest.mark.parametrize("dtype", [torch.uint8, torch.float32])
def test_constant_image_stays_constant_including_borders(kernel_size, dtype):
    x = torch.full((2, 3, 10, 12), 200, dtype=dtype)
    out = hybrid_median_blur(x, kernel_size)
    assert torch.equal(out, x), "borders must not darken (zero padding would)"


def test_edges_and_corners_are_preserved():
    # A step edge and a bright square corner survive; an isolated spike does not.
    x = torch.zeros(1, 1, 20, 20)
    x[..., 5:15, 5:15] = 1.0
    x[..., 2, 17] = 1.0
    out = hybrid_median_blur(x, 5)
    assert out[0, 0, 2, 17] == 0.0
    assert torch.equal(out[..., 5:15, 5:15], x[..., 5:15, 5:15])
    assert out.sum() == x[..., 5:15, 5:15].sum()


def test_batch_and_channels_are_independent():
    x = random_images((3, 2, 15, 16), torch.float32, seed=3)
    full = hybrid_median_blur(x, 5)
    for b in range(3):
        for c in range(2):
            assert torch.equal(full[b : b + 1, c : c + 1], hybrid_median_blur(x[b : b + 1, c : c + 1], 5))


def test_nan_policy_propagates_within_arms_only():
    x = random_images((1, 1, 15, 15), torch.float32, seed=4)
    x[0, 0, 7, 7] = float("nan")
    out = hybrid_median_blur(x, 5)
    nan = torch.isnan(out[0, 0])
    expected = torch.zeros(15, 15, dtype=torch.bool)
    for d in range(-2, 3):
        expected[7, 7 + d] = expected[7 + d, 7] = True
        expected[7 + d, 7 + d] = expected[7 + d, 7 - d] = True
    assert torch.equal(nan, expected)


def test_infinities_are_ordinary_values():
    x = torch.zeros(1, 1, 9, 9)
    x[..., 4, 4] = float("inf")
    out = hybrid_median_blur(x, 3)
    assert torch.isfinite(out).all() and out.max() == 0


def test_input_not_modified():
    x = random_images((2, 3, 11, 13), torch.uint8, seed=5)
    before = x.clone()
    hybrid_median_blur(x, 5)
    assert torch.equal(x, before)


def test_non_contiguous_input():
    x = random_images((2, 13, 11, 3), torch.float32, seed=6).permute(0, 3, 1, 2)
    assert not x.is_contiguous()
    assert torch.equal(hybrid_median_blur(x, 5), hybrid_median_blur(x.contiguous(), 5))


def test_gradcheck_float64():
    x = random_images((1, 2, 7, 8), torch.float64, seed=7).requires_grad_()
    assert torch.autograd.gradcheck(lambda t: hybrid_median_blur(t, 3), (x,), eps=1e-6, atol=1e-5)
    assert torch.autograd.gradcheck(lambda t: hybrid_median_blur(t, 5), (x,), eps=1e-6, atol=1e-5)


def test_gradient_routes_to_selected_pixel():
    x = random_images((1, 1, 9, 9), torch.float64, seed=8).requires_grad_()
    out = hybrid_median_blur(x, 5)
    out[0, 0, 4, 4].backward()
    g = x.grad[0, 0]
    assert g.sum().item() == pytest.approx(1.0)
    (iy, ix) = divmod(int(g.argmax()), 9)
    assert x[0, 0, iy, ix].item() == out[0, 0, 4, 4].item()


def test_module_matches_functional():
    x = random_images((2, 3, 12, 10), torch.float32, seed=9)
    m = HybridMedianBlur(7)
    assert "kernel_size=7" in repr(m)
    assert torch.equal(m(x), hybrid_median_blur(x, 7))
    assert list(m.parameters()) == []


@pytest.mark.parametrize(
    "bad, exc, match",
    [
        (torch.zeros(3, 8, 8), ValueError, "input"),
        (torch.zeros(1, 1, 1, 8, 8), ValueError, "input"),
        (torch.zeros(1, 1, 8, 8, dtype=torch.int32), TypeError, "input"),
        (torch.zeros(1, 1, 8, 8, dtype=torch.bool), TypeError, "input"),
        (torch.zeros(1, 0, 8, 8), ValueError, "input"),
        (torch.zeros(1, 1, 0, 8), ValueError, "input"),
        (np.zeros((1, 1, 8, 8)), TypeError, "input"),
    ],
)
def test_bad_input(bad, exc, match):
    with pytest.raises(exc, match=match):
        hybrid_median_blur(bad)


@pytest.mark.parametrize("k, exc", [(4, ValueError), (1, ValueError), (-3, ValueError), (0, ValueError), (3.0, TypeError), ("5", TypeError), (True, TypeError)])
def test_bad_kernel_size(k, exc):
    with pytest.raises(exc, match="kernel_size"):
        hybrid_median_blur(torch.zeros(1, 1, 8, 8), k)
    with pytest.raises(exc, match="kernel_size"):
        HybridMedianBlur(k)


# --------------------------------------------------------------------------- Gaussian blur


def test_gaussian_kernel_and_blur_match_direct_convolution():
    x = torch.rand(2, 3, 11, 17, dtype=torch.float64)
    for sigma in (0.6, 1.0, 2.3):
        k = gaussian_kernel1d(sigma, dtype=torch.float64)
        assert k.sum().item() == pytest.approx(1.0)
        r = (k.numel() - 1) // 2
        k2 = (k[:, None] * k[None, :]).expand(3, 1, -1, -1)
        expected = F.conv2d(F.pad(x, (r, r, r, r), mode="replicate"), k2, groups=3)
        torch.testing.assert_close(gaussian_blur(x, sigma), expected)
    assert gaussian_blur(x, 0.0) is x


def test_gaussian_blur_module_checks_and_gradient():
    x = torch.rand(1, 2, 9, 12, dtype=torch.float64, requires_grad=True)
    m = GaussianBlur(1.2)
    assert "sigma=1.2" in repr(m)
    assert torch.equal(m(x), gaussian_blur(x, 1.2))
    assert torch.autograd.gradcheck(lambda t: gaussian_blur(t, 0.8), (x,))
    with pytest.raises(TypeError, match="input"):
        gaussian_blur(torch.zeros(1, 1, 4, 4, dtype=torch.uint8), 1.0)
    with pytest.raises(ValueError, match="sigma"):
        GaussianBlur(-1.0)


# --------------------------------------------------------------------------- area downsampling


def reference_area_downsample(x: torch.Tensor, factor: int) -> torch.Tensor:
    """Loop definition: the mean of each factor x factor block, rounded half up for uint8 (int64 result)."""
    b, c, hh, ww = x.shape
    h, w = hh // factor, ww // factor
    ref = torch.zeros(b, c, h, w, dtype=torch.int64)
    n = factor * factor
    for i in range(h):
        for j in range(w):
            block = x[:, :, i * factor : (i + 1) * factor, j * factor : (j + 1) * factor].long()
            ref[:, :, i, j] = (block.sum(dim=(2, 3)) + n // 2) // n
    return ref


@pytest.mark.parametrize("backend", ["auto", "torch"])
@pytest.mark.parametrize("factor", [2, 3, 4, 5, 7])
@pytest.mark.parametrize("shape,layout", [((2, 3, 13, 17), "contiguous"), ((1, 3, 70, 131), "channels_last"),
                                          ((3, 1, 64, 96), "contiguous")])
def test_area_downsample_uint8_is_the_rounded_mean(factor, shape, layout, backend):
    # "auto": on CPU factor 2 runs cv2.resize(INTER_AREA), 3, 5, 7 OpenCV's uint16 block sums, 4 the torch
    # sums; "torch": all of
    # them the torch sums (as on other devices); all against the loop
    x = torch.randint(0, 256, shape, dtype=torch.uint8, generator=torch.Generator().manual_seed(factor))
    if layout == "channels_last":
        x = x.contiguous(memory_format=torch.channels_last)
    before = x.clone()
    out = area_downsample(x, factor, backend=backend)
    assert torch.equal(x, before)
    h, w = shape[2] // factor, shape[3] // factor
    assert out.dtype == torch.uint8 and torch.equal(out.long(), reference_area_downsample(x, factor))
    xf = x.double() / 255
    assert torch.allclose(area_downsample(xf, factor, backend=backend),
                          F.avg_pool2d(xf[..., : h * factor, : w * factor], factor))


def test_area_downsample_large_odd_factor_takes_cv2_resize():
    # 17 x 17 blocks of 255 overflow uint16 sums: OpenCV's kernel takes cv2.resize(INTER_AREA) there
    x = torch.randint(0, 256, (1, 3, 70, 131), dtype=torch.uint8, generator=torch.Generator().manual_seed(17))
    x[..., :17, :17] = 255
    for backend in ("opencv", "torch"):
        assert torch.equal(area_downsample(x, 17, backend=backend).long(), reference_area_downsample(x, 17))


def test_area_downsample_does_not_modify_its_input_and_is_differentiable():
    x = torch.rand(1, 3, 8, 10, dtype=torch.float64, requires_grad=True)
    before = x.detach().clone()
    out = area_downsample(x, 2)
    assert torch.equal(x.detach(), before)
    assert torch.autograd.gradcheck(lambda t: area_downsample(t, 2), (x,))
    out.sum().backward()
    assert torch.allclose(x.grad, torch.full_like(x, 0.25))


def test_area_downsample_module_and_errors():
    x = torch.randint(0, 256, (2, 3, 12, 9), dtype=torch.uint8)
    assert torch.equal(AreaDownsample(3)(x), area_downsample(x, 3))
    assert "factor=3" in repr(AreaDownsample(3))
    assert area_downsample(x, 1) is x
    with pytest.raises(TypeError, match="factor"):
        area_downsample(x, 2.0)
    with pytest.raises(ValueError, match="factor"):
        area_downsample(x, 0)
    with pytest.raises(ValueError, match="factor"):
        area_downsample(x, 10)  # larger than the image
    with pytest.raises(ValueError, match="uint8"):
        area_downsample(x.float(), 2, backend="opencv")
    with pytest.raises(ValueError, match="odd factor"):
        area_downsample(x, 4, backend="opencv")
    with pytest.raises(ValueError, match="backend"):
        area_downsample(x, 2, backend="cuda")


@pytest.mark.parametrize("n", [5, 9])
def test_hybrid_program_with_and_without_clamps_is_exact_by_zero_one_principle(n):
    # Both programs are compositions of min and max (clamp(x, lo, hi) = min(max(x, lo), hi)), so the
    # 0-1 principle holds for them as for comparator networks: this check over all 0/1 inputs is exhaustive.
    program, output = hybrid_program(n)
    fused, fused_output = clamp_program(program, output, 2 * n - 1)
    assert any(op == "clamp" for op, *_ in fused) and len(fused) < len(program)
    bits = torch.tensor(list(itertools.product([0, 1], repeat=2 * n - 1)), dtype=torch.uint8).T.contiguous()
    centre, plus, cross = bits[0], bits[:n], torch.cat([bits[:1], bits[n:]])
    expected = ((centre.int() + (plus.sum(0) > n // 2) + (cross.sum(0) > n // 2)) >= 2).to(torch.uint8)
    assert torch.equal(run_program(program, output, list(bits)), expected)
    for prog, out in ((program, output), (fused, fused_output)):
        buffers = [torch.empty_like(bits[0]) for _ in range(program_slots(prog, out, 2 * n - 1))]
        result = torch.empty_like(bits[0])
        assert torch.equal(run_program(prog, out, list(bits), buffers, out=result), expected)
        assert torch.equal(result, expected)


def test_clamp_program_sizes():
    # Fewer passes over memory: 49 instead of 64 for k = 5 (19 instead of 24 for k = 3).
    for n, plain, fused in ((5, 24, 19), (9, 64, 49)):
        program, output = hybrid_program(n)
        assert len(program) == plain and len(clamp_program(program, output, 2 * n - 1)[0]) == fused


@pytest.mark.parametrize("kernel_size", [3, 5, 7])
def test_uint8_fast_path_matches_float_path_on_a_frame(kernel_size):
    # The integer inference path (clamps, flat runs, tiles) against the float path (plain min/max) and
    # the autograd path, on a frame with large flat areas and borders, with tiles that split rows.
    from e2h_torch.synthetic import fiducial_frame

    x = fiducial_frame(96, 160, red=(100.3, 40.2), blue=(50.1, 60.7))[None]
    x = torch.cat([x, x.flip(-1)])
    got = hybrid_median_blur(x, kernel_size, tile_elements=1000)
    assert torch.equal(got.double(), hybrid_median_blur(x.double(), kernel_size))
    xg = x.double().requires_grad_()
    assert torch.equal(got.double(), hybrid_median_blur(xg, kernel_size).detach())
