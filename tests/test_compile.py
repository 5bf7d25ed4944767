"""torch.compile (inductor) gives the eager results: filter, Canny, detector.

Small shapes, ``dynamic=False``, one compiled callable per op reused across
parametrisations (a new shape is one recompilation, within the cache limit).
"""
from __future__ import annotations

import functools

import pytest
import torch

from e2h_torch import FiducialDetector, canny, hybrid_median_blur


@functools.lru_cache(maxsize=None)
def _compile_works() -> str:
    """'' if inductor can compile and run a tiny function here, else the reason."""
    try:
        torch._dynamo.reset()
        f = torch.compile(lambda a: (a * 2).sin(), dynamic=False)
        x = torch.rand(4)
        torch.testing.assert_close(f(x), (x * 2).sin())
        return ""
    except Exception as e:  # no C++ compiler, broken toolchain...
        return f"{type(e).__name__}: {e}"[:300]
    finally:
        torch._dynamo.reset()


@pytest.fixture(scope="module", autouse=True)
def _inductor():
    reason = _compile_works()
    if reason:
        print(f"torch.compile unavailable: {reason}")
        pytest.skip(f"torch.compile (inductor CPU) unavailable: {reason}")
    old = torch._dynamo.config.cache_size_limit
    torch._dynamo.config.cache_size_limit = 16
    torch._dynamo.reset()
    yield
    torch._dynamo.reset()
    torch._dynamo.config.cache_size_limit = old


_blur5 = torch.compile(lambda x: hybrid_median_blur(x, 5), dynamic=False)


@pytest.mark.parametrize("dtype", [torch.float32, torch.uint8])
@pytest.mark.parametrize("shape", [(2, 3, 48, 64), (1, 1, 17, 23)])
def test_hybrid_median_compiled_equals_eager(shape, dtype):
    g = torch.Generator().manual_seed(0)
    x = torch.rand(shape, generator=g)
    if dtype == torch.uint8:
        x = (x * 255).to(torch.uint8)
    with torch.no_grad():
        assert torch.equal(_blur5(x), hybrid_median_blur(x, 5))


def test_hybrid_median_compiled_no_recompile_no_break():
    x = torch.rand(2, 3, 48, 64)
    torch._dynamo.reset()
    ex = torch._dynamo.explain(lambda a: hybrid_median_blur(a, 5))(x)
    assert ex.graph_break_count == 0 and ex.graph_count == 1
    torch._dynamo.reset()
    counter = torch._dynamo.testing.CompileCounter()
    f = torch.compile(lambda a: hybrid_median_blur(a, 5), backend=counter, dynamic=False)
    for _ in range(3):
        assert torch.equal(f(x), hybrid_median_blur(x, 5))
    assert counter.frame_count == 1  # compiled once: no guard on a cache that the first call fills


def test_hybrid_median_compiled_gradient():
    x = torch.rand(1, 2, 16, 20, dtype=torch.float64, requires_grad=True)
    f = torch.compile(lambda a: hybrid_median_blur(a, 3), dynamic=False)
    (g_c,) = torch.autograd.grad(f(x).square().sum(), x)
    (g_e,) = torch.autograd.grad(hybrid_median_blur(x, 3).square().sum(), x)
    assert torch.equal(g_c, g_e)


_canny = torch.compile(lambda x, hyst: canny(x, 0.1, 0.2, 1.0, hysteresis=hyst), dynamic=False)


# One case: each is a compilation of the whole edge pipeline (~30 s on 2 cores). uint8 and
# hysteresis=False compile too (checked by hand at 48x64 and 720x1280, docs/learning.md).
@pytest.mark.parametrize("dtype, hyst", [(torch.float32, True)])
def test_canny_compiled_equals_eager(dtype, hyst):
    g = torch.Generator().manual_seed(1)
    img = torch.zeros(2, 1, 48, 64)  # B > 1: the strip loop under compile is one strip of the batch
    img[..., 12:36, 16:48] = 1.0
    img[1] = img[1].flip(-1)
    img[..., 20:28, 24:40] = 0.4
    img = (img + 0.05 * torch.rand(img.shape, generator=g)).clamp(0, 1)
    if dtype == torch.uint8:
        img = (img * 255).round().to(torch.uint8)
    with torch.no_grad():
        mag_c, edges_c = _canny(img, hyst)
        mag_e, edges_e = canny(img, 0.1, 0.2, 1.0, hysteresis=hyst, backend="torch")  # the kernel compile traces
    assert edges_e.any()
    torch.testing.assert_close(mag_c, mag_e, rtol=1e-5, atol=1e-6)
    assert torch.equal(edges_c, edges_e)


@pytest.mark.parametrize("threads", [1, 2])
def test_opencv_kernels_run_eager_inside_compiled_code(threads):
    """A compiled caller of an OpenCV / NumPy kernel (area_downsample by 3: NumPy uint16 row sums on CPU planes)
    gets the eager result on 1 and 2 threads: dynamo does not trace into ``map_images`` (a graph break), whose
    NumPy code it would run as torch operations (uint16 addition is not implemented there)."""
    from e2h_torch.filters import area_downsample

    x = torch.randint(0, 256, (3, 3, 36, 48), dtype=torch.uint8, generator=torch.Generator().manual_seed(0))
    old = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        eager = area_downsample(x, 3)
        torch._dynamo.reset()
        compiled = torch.compile(lambda a: area_downsample(a, 3) + 0, backend="eager", dynamic=False)(x)
    finally:
        torch.set_num_threads(old)
        torch._dynamo.reset()
    assert torch.equal(compiled, eager)


def test_detector_compiled_equals_eager():
    """Dynamo capture (with its graph breaks) of the whole detector gives the eager result.

    backend="eager": the FX graphs between the ~100 breaks run as traced. The
    inductor backend gives the same results too, but its compilation takes
    minutes on a 2-core machine (and the compiled detector is slower than
    eager), too long for this suite; see docs/learning.md.
    """
    from e2h_torch.simulation import RunConfig, render_run

    frames, _ = next(render_run(RunConfig(height=180, width=320, um_per_px=1125.0, duration_s=0.1)))
    det = FiducialDetector((4.0, 10.0))
    with torch.no_grad():
        eager = det(frames)
        torch._dynamo.reset()
        compiled = torch.compile(det, backend="eager", dynamic=False)(frames)
    torch._dynamo.reset()
    assert eager.found.any()
    assert torch.equal(compiled.found, eager.found)
    for name in ("red", "blue", "radius"):
        torch.testing.assert_close(getattr(compiled, name), getattr(eager, name), rtol=0, atol=1e-4,
                                   equal_nan=True, msg=name)
