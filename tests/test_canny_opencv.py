"""canny / edge_features with OpenCV's kernel: dispatch, and agreement with the torch kernel and cv2.Canny."""
from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from e2h_torch import Canny, canny, edge_features
from e2h_torch.colour import rgb_to_grey
from e2h_torch.synthetic import fiducial_frame, smooth_texture

# cv2.Canny(u8, 50, 100, L2gradient=True) in e2h_torch's units (Sobel / 8 of the [0, 1] image)
LOW, HIGH = 50 / 2040, 100 / 2040


def frames() -> torch.Tensor:
    """(2, 3, 360, 480) uint8 RGB: synthetic fiducial frames (texture, T-slots, bolts, disks, noise)."""
    return torch.stack([fiducial_frame(360, 480, red=(300.4 + 3 * i, 160.7), blue=(200.2, 190.1 + 2 * i),
                                       seed=i) for i in range(2)])


def texture(dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """(1, 1, 200, 260) smooth texture with noise in [0, 1] (uint8: rounded)."""
    g = torch.Generator().manual_seed(3)
    img = (0.5 + 0.2 * smooth_texture(200, 260, scale=6.0, generator=g)[0]
           + 0.02 * torch.randn(200, 260, generator=g, dtype=torch.float64)).clamp(0, 1)[None, None]
    return (img * 255).round().to(torch.uint8) if dtype == torch.uint8 else img.to(dtype)


def noise() -> torch.Tensor:
    return torch.rand(1, 1, 120, 150, generator=torch.Generator().manual_seed(4))


def grey_u8(x: torch.Tensor) -> torch.Tensor:
    return torch.from_numpy(np.stack([cv2.cvtColor(f.permute(1, 2, 0).numpy(), cv2.COLOR_RGB2GRAY)
                                      for f in x]))[:, None]


INPUTS = {
    "fiducial RGB uint8": frames,
    "fiducial grey uint8": lambda: grey_u8(frames()),
    "fiducial grey float32": lambda: rgb_to_grey(frames()).float(),
    "texture uint8": lambda: texture(torch.uint8),
    "texture float32": texture,
    "uniform noise float32": noise,
}


@pytest.mark.parametrize("name", list(INPUTS))
@pytest.mark.parametrize("sigma", [0.0, 1.0])
@pytest.mark.parametrize("low, high", [(LOW, HIGH), (0.01, 0.03)])
def test_opencv_kernel_agrees_with_the_torch_kernel(name, sigma, low, high):
    x = INPUTS[name]()
    before = x.clone()
    ref = edge_features(x, low, high, sigma, backend="torch")
    got = edge_features(x, low, high, sigma, backend="opencv")
    assert torch.equal(x, before)  # the input is not modified
    for a, b in zip(ref, got):
        assert a.shape == b.shape and a.dtype == b.dtype
    assert ref.edges.sum() > 100
    # edges: equal except where a comparison ties (diagonal NMS ties, the int16 rounding): under 0.1 % of the pixels
    differ = (ref.edges != got.edges).sum().item()
    assert differ <= 1e-3 * ref.edges.numel(), differ
    assert differ <= 0.01 * ref.edges.sum().item(), differ
    # magnitude: on the edge pixels only, and the torch kernel's to float rounding where both keep a pixel
    assert not got.magnitude[~got.edges].any()
    # (> low up to the int16 rounding of the sums that cv2.Canny compares: 1/8000 of a sum, / 8)
    assert bool((got.magnitude[got.edges] > low - 2e-5).all())
    both = ref.edges & got.edges
    torch.testing.assert_close(got.magnitude[both], ref.magnitude[both], rtol=1e-5, atol=0)
    # gradients: cv2.Sobel's, equal to float rounding
    for a, b in ((ref.gx, got.gx), (ref.gy, got.gy)):
        torch.testing.assert_close(b, a, rtol=0, atol=1e-6)
    # canny computes the same as edge_features, without gx, gy
    mag, edges = canny(x, low, high, sigma, backend="opencv")
    assert torch.equal(edges, got.edges)
    torch.testing.assert_close(mag, got.magnitude, rtol=1e-6, atol=0)


@pytest.mark.parametrize("name", ["fiducial grey uint8", "texture uint8"])
@pytest.mark.parametrize("t1, t2", [(50, 100), (20, 40), (100, 100)])
def test_uint8_grey_without_smoothing_is_cv2_canny(name, t1, t2):
    x = INPUTS[name]()
    mag, edges = canny(x, t1 / 2040, t2 / 2040, sigma=0.0, backend="auto")  # OpenCV on CPU
    expected = np.stack([cv2.Canny(f[0].numpy(), t1, t2, L2gradient=True) > 0 for f in x])
    assert expected.any()
    assert np.array_equal(edges[:, 0].numpy(), expected)
    # the magnitude at the edges: the exact integer Sobel sums' L2 norm / (8 * 255)
    g = x[:, 0].numpy()
    sx = np.stack([cv2.Sobel(f, cv2.CV_64F, 1, 0, ksize=3, borderType=cv2.BORDER_REPLICATE) for f in g])
    sy = np.stack([cv2.Sobel(f, cv2.CV_64F, 0, 1, ksize=3, borderType=cv2.BORDER_REPLICATE) for f in g])
    ridge = np.where(expected, np.hypot(sx, sy) / 2040, 0)
    np.testing.assert_allclose(mag[:, 0].numpy(), ridge, rtol=1e-6, atol=0)


@pytest.mark.parametrize("backend", ["torch", "opencv"])
@pytest.mark.parametrize("name", ["fiducial RGB uint8", "fiducial grey uint8", "texture float32"])
@pytest.mark.parametrize("sigma", [0.0, 1.0])
@pytest.mark.parametrize("hysteresis", [True, False])
def test_edges_without_the_magnitude_are_the_edges_with_it(backend, name, sigma, hysteresis):
    x = INPUTS[name]()
    before = x.clone()
    mag, edges = canny(x, LOW, HIGH, sigma, hysteresis=hysteresis, backend=backend)
    none, alone = canny(x, LOW, HIGH, sigma, hysteresis=hysteresis, backend=backend, magnitude=False)
    assert none is None and mag is not None
    assert alone.dtype == torch.bool and alone.shape == edges.shape and edges.any()
    assert torch.equal(alone, edges)
    assert torch.equal(x, before)


@pytest.mark.parametrize("b", [1, 3])
@pytest.mark.parametrize("threads", [1, 2])
def test_uint8_edges_alone_are_cv2_canny_in_batches(b, threads):
    # one image on two threads: cv2.Canny of the image with OpenCV's threads; else its Sobel sums, image by image
    x = grey_u8(torch.cat([frames(), frames()[:1]]))[:b]
    user = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        none, edges = canny(x, LOW, HIGH, 0.0, magnitude=False)  # auto: OpenCV on CPU
    finally:
        torch.set_num_threads(user)
    expected = np.stack([cv2.Canny(f[0].numpy(), 50, 100, L2gradient=True) > 0 for f in x])
    assert none is None and expected.any()
    assert np.array_equal(edges[:, 0].numpy(), expected)


def test_magnitude_flag_is_checked_and_kept_by_the_module():
    x = texture()
    with pytest.raises(TypeError, match="magnitude"):
        canny(x, LOW, HIGH, magnitude="no")  # type: ignore[call-overload]
    with pytest.raises(TypeError, match="magnitude"):
        Canny(LOW, HIGH, magnitude=1)  # type: ignore[arg-type]
    module = Canny(LOW, HIGH, 1.0, magnitude=False)
    assert "magnitude=False" in repr(module)
    none, edges = module(x)
    assert none is None and torch.equal(edges, canny(x, LOW, HIGH, 1.0)[1])
    empty = torch.zeros(0, 1, 8, 9, dtype=torch.uint8)
    none, edges = canny(empty, LOW, HIGH, magnitude=False)
    assert none is None and edges.shape == (0, 1, 8, 9) and edges.dtype == torch.bool


def test_hysteresis_off_gives_the_candidates():
    x = texture()
    _, cand = canny(x, LOW, HIGH, 1.0, hysteresis=False, backend="opencv")
    mag, edges = canny(x, LOW, HIGH, 1.0, backend="opencv")
    _, ref = canny(x, LOW, HIGH, 1.0, hysteresis=False, backend="torch")
    assert bool((cand | ~edges).all()) and edges.sum() < cand.sum()  # hysteresis keeps a subset
    assert (cand != ref).sum().item() <= 1e-3 * cand.numel()
    assert bool((mag[edges] > LOW).all())


def test_no_edges_above_the_largest_magnitude_and_empty_batches():
    x = texture(torch.uint8)
    mag, edges = canny(x, 0.9, 0.95, 0.0, backend="opencv")
    assert not edges.any() and not mag.any()
    empty = torch.zeros(0, 1, 8, 9, dtype=torch.uint8)
    f = edge_features(empty, LOW, HIGH, backend="opencv")
    assert all(t.shape == (0, 1, 8, 9) for t in f)


def test_autograd_and_other_dtypes_take_the_torch_kernel():
    x = texture().requires_grad_(True)
    mag, edges = canny(x, LOW, HIGH, 1.0, backend="auto")  # autograd records, so torch
    assert mag.requires_grad
    ref_mag, ref_edges = canny(x, LOW, HIGH, 1.0, backend="torch")
    assert torch.equal(edges, ref_edges) and torch.equal(mag, ref_mag)  # the torch kernel's
    mag.sum().backward()
    assert x.grad is not None and x.grad.abs().sum() > 0
    with torch.no_grad():  # no recording: OpenCV, the same values up to ties
        cv_mag, cv_edges = canny(x, LOW, HIGH, 1.0, backend="auto")
        assert not cv_mag[~cv_edges].any() and not ref_mag.detach()[~ref_edges].any()
        both = cv_edges & ref_edges
        torch.testing.assert_close(cv_mag[both], ref_mag.detach()[both], rtol=1e-5, atol=0)
    x64 = texture(torch.float64)
    assert torch.equal(canny(x64, LOW, HIGH, 1.0, backend="auto")[1], canny(x64, LOW, HIGH, 1.0, backend="torch")[1])


def test_default_backend_is_auto_with_one_meaning_of_the_outputs():
    # canny's default takes OpenCV's kernels for CPU inference and the torch kernel elsewhere; its magnitude is
    # the magnitude on the edge pixels with either kernel
    x = texture()
    with torch.no_grad():
        mag, edges = canny(x, LOW, HIGH, 1.0)
        cv_mag, cv_edges = canny(x, LOW, HIGH, 1.0, backend="opencv")
        ref_mag, ref_edges = canny(x, LOW, HIGH, 1.0, backend="torch")
    assert torch.equal(mag, cv_mag) and torch.equal(edges, cv_edges)
    assert Canny().backend == "auto"
    assert not ref_mag[~ref_edges].any() and not mag[~edges].any()
    ridge = edge_features(x, LOW, HIGH, 1.0)  # edge_features keeps the torch kernel's NMS ridge by default
    assert (ridge.magnitude[~ridge.edges] > 0).any()
    torch.testing.assert_close(ref_mag, ridge.magnitude * ridge.edges, rtol=0, atol=0)
    assert (edges != ref_edges).sum().item() <= 1e-3 * edges.numel()
    both = edges & ref_edges
    torch.testing.assert_close(mag[both], ref_mag[both], rtol=1e-5, atol=0)
    # a tensor that records autograd takes the torch kernel under "auto": the same values, differentiable
    g = x.clone().requires_grad_(True)
    g_mag, g_edges = canny(g, LOW, HIGH, 1.0)
    assert g_mag.requires_grad and torch.equal(g_edges, ref_edges) and torch.equal(g_mag.detach(), ref_mag)


def test_explicit_opencv_says_why_it_does_not_apply():
    x = texture()
    with pytest.raises(ValueError, match="autograd"):
        canny(x.clone().requires_grad_(True), LOW, HIGH, backend="opencv")
    with pytest.raises(ValueError, match="float64"):
        edge_features(x.double(), LOW, HIGH, backend="opencv")
    with pytest.raises(ValueError, match="absolute thresholds"):
        canny(x, 0.1, 0.2, relative=True, backend="opencv")
    with pytest.raises(ValueError, match="backend"):
        canny(x, LOW, HIGH, backend="cuda")
    with pytest.raises(ValueError, match="backend"):
        Canny(backend="numpy")
    with pytest.raises(ValueError, match="finite"):
        canny(torch.full((1, 1, 4, 4), float("nan")), LOW, HIGH, backend="opencv")


def test_module_passes_the_backend():
    x = texture()
    for backend in ("torch", "opencv", "auto"):
        module = Canny(LOW, HIGH, 1.0, backend=backend)
        assert f"backend={backend!r}" in repr(module)
        for a, b in zip(module(x), canny(x, LOW, HIGH, 1.0, backend=backend)):
            assert torch.equal(a, b)


def test_torch_compile_traces_the_torch_kernel():
    x = texture(torch.uint8)
    torch._dynamo.reset()
    compiled = torch.compile(lambda t: canny(t, LOW, HIGH, 1.0), backend="eager", dynamic=False)(x)
    torch._dynamo.reset()
    for a, b in zip(compiled, canny(x, LOW, HIGH, 1.0, backend="torch")):
        assert torch.equal(a, b)


@pytest.mark.parametrize("shape,density", [((720, 1280), 0.012), ((37, 53), 0.3), ((8, 8), 1.0), ((16, 24), 0.0),
                                           ((5, 3), 0.5), ((1, 1), 1.0)])
def test_nonzero_flat_is_findnonzero_in_row_major_order(shape, density):
    from e2h_torch._canny_opencv import nonzero_flat

    rng = np.random.default_rng(7)
    mask = np.where(rng.random(shape) < density, 255, 0).astype(np.uint8)
    xy = cv2.findNonZero(mask)
    expected = np.zeros(0, np.int64) if xy is None else xy.reshape(-1, 2) @ np.array([1, shape[1]])
    got = nonzero_flat(mask)
    assert got.dtype == np.int64
    np.testing.assert_array_equal(got, expected)
    before = mask.copy()
    nonzero_flat(mask)
    np.testing.assert_array_equal(mask, before)  # the mask is not modified
