"""Stage 1: the hybrid median filter, and the general image filters of the other stages.

* :func:`hybrid_median_blur` / :class:`HybridMedianBlur` (below);
* :func:`gaussian_blur` / :class:`GaussianBlur`: separable Gaussian
  smoothing with replicate border (the smoothing of the edge detector);
* :func:`area_downsample` / :class:`AreaDownsample`: area averaging by an
  integer factor (the coarse image of the coarse-to-fine detectors).

The hybrid median filter:

For every pixel and channel, with a ``k x k`` window (``k = 2 r + 1``)::

    plus  = median of the "+" arm: the window's middle row and middle column
    cross = median of the "x" arm: the window's two diagonals
    out   = median(centre, plus, cross)

Both arms include the centre, so each holds ``4 r + 1`` values (5 / 9 / 13
for k = 3 / 5 / 7). Outside the image the nearest border pixel is repeated
(replicate border), so a constant image stays constant up to its borders.

The medians are selection networks of ``torch.minimum``/``torch.maximum``
on shifted views of one padded copy of the image (see ``_selection``): no
``k x k`` unfold, no sort, the dtype is kept (uint8 stays uint8, which is
what makes it fast), and float input is differentiable (the gradient of a
median is routed to the input value that was selected).
"""
from __future__ import annotations

import math
import threading
from typing import Callable, List, Optional, Tuple, TypeVar

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from . import _backends
from ._checks import FLOAT_DTYPES, IMAGE_DTYPES, check_channels_first, check_image, check_number, check_odd_kernel_size
from ._selection import clamp_program, hybrid_program, program_slots, run_program

__all__ = ["hybrid_median_blur", "HybridMedianBlur", "gaussian_blur", "GaussianBlur", "gaussian_kernel1d",
           "area_downsample", "AreaDownsample"]

def _arm_offsets(radius: int) -> Tuple[List[Tuple[int, int]], List[Tuple[int, int]]]:
    """(dy, dx) offsets of the "+" and "x" arms, centre first in both."""
    plus = [(0, 0)] + [(0, d) for d in range(-radius, radius + 1) if d] + [(d, 0) for d in range(-radius, radius + 1) if d]
    cross = [(0, 0)] + [(d, d) for d in range(-radius, radius + 1) if d] + [(d, -d) for d in range(-radius, radius + 1) if d]
    return plus, cross


def _replicate_pad(x: torch.Tensor, radius: int) -> torch.Tensor:
    """Replicate-pad the last two dims of (N, H, W) by ``radius`` (any dtype).

    One copy of the image plus its borders; differentiable.
    """
    n, h, w = x.shape
    r = radius
    p = x.new_empty((n, h + 2 * r, w + 2 * r))
    p[:, r : r + h, r : r + w] = x
    p[:, r : r + h, :r] = x[:, :, :1]
    p[:, r : r + h, r + w :] = x[:, :, w - 1 :]
    p[:, :r] = p[:, r : r + 1]
    p[:, r + h :] = p[:, r + h - 1 : r + h]
    return p


def _tiles(planes: int, height: int, width: int, tile_elements: int) -> Tuple[int, int]:
    """(planes, rows) per tile: about ``tile_elements`` elements, >= 16 rows when possible."""
    rows = min(height, max(16, tile_elements // max(1, planes * width)))
    per = max(1, min(planes, tile_elements // max(1, rows * width)))
    return per, rows


#: Fewest elements per thread of the inference path's tiles: one thread per this many elements of the padded
#: planes at most. On smaller shares (the detector's crops of 8 or 16 frames, 0.2-0.4 M elements in all) the
#: threads hand the GIL to each other between operations of a few microseconds each, and two take longer than one.
_MIN_SHARED_TILE = 1 << 18


def _default_tile_elements(device: torch.device, dtype: torch.dtype) -> int:
    # CPU: 1 MiB per buffer (uint8: 2**20 elements, float32: 2**18), shared among the threads that run the
    # tiles: each thread's tiles and buffers stay in its cache, and the scratch memory is the same at any
    # thread count (`e2h-torch bench --stages median` times the default).
    # Accelerators: large tiles (few kernel launches) that still bound the scratch memory.
    return max(1, (1 << 20) // dtype.itemsize) if device.type == "cpu" else 1 << 22


def hybrid_median_blur(input: torch.Tensor, kernel_size: int = 5, *, tile_elements: Optional[int] = None) -> torch.Tensor:
    """Hybrid median filter: median of the centre, the "+" arm median and the "x" arm median.

    Args:
        input: (B, C, H, W) images, uint8 or float (16, 32 or 64 bit). Each
            channel is filtered on its own. B = 0 gives an empty result.
        kernel_size: odd window size k >= 3; each arm holds ``2k - 1`` values.
        tile_elements: the op works on tiles (a block of planes by a band of
            rows) of about this many elements, which bounds the scratch memory
            and keeps it in cache; a tuning knob with no effect on the result.
            Default: 1 MiB per buffer on CPU (2**20 uint8 or 2**18 float32
            elements), 2**22 elements on other devices. Without autograd on
            CPU the tiles run on ``torch.get_num_threads()`` threads (fewer
            where each would get under 2**18 elements), each op of a tile on
            one thread, with tiles of at most ``tile_elements / threads``
            elements (the same scratch memory at any thread count), and at
            least one tile per thread.

    Returns:
        (B, C, H, W) tensor of the input's dtype and device; a new tensor (the
        input is never modified). Differentiable for float input.

    Border: replicate (values beyond the border repeat the border pixel).

    NaN policy: NaN propagates. An output pixel is NaN exactly when a value of
    its "+" or "x" arm is NaN (``torch.minimum``/``torch.maximum`` semantics);
    infinities are ordinary values.

    Example:
        >>> x = torch.rand(2, 3, 32, 32)
        >>> hybrid_median_blur(x, 5).shape
        torch.Size([2, 3, 32, 32])
    """
    check_image(input, "input", dtypes=IMAGE_DTYPES)
    check_channels_first(input, "input")
    k = check_odd_kernel_size(kernel_size, "kernel_size")
    if tile_elements is None:
        tile_elements = _default_tile_elements(input.device, input.dtype)
    check_number(tile_elements, "tile_elements", minimum=1, integer=True)
    b, c, h, w = input.shape
    if b == 0:
        return input.clone()
    if input.dtype == torch.uint8 and torch.compiler.is_compiling():
        # Inductor's CPU code for uint8 min/max is not vectorised (~60x slower than
        # eager at 720x1280); float32 holds every uint8 value exactly, and min/max
        # only select, so the result is the same.
        return hybrid_median_blur(input.to(torch.float32), k).to(torch.uint8)
    r = k // 2
    planes = input.reshape(b * c, h, w)
    padded = _replicate_pad(planes, r)
    plus_offsets, cross_offsets = _arm_offsets(r)
    offsets = plus_offsets + cross_offsets[1:]  # the centre, the "+" arm's others, the "x" arm's others
    n_arm = len(plus_offsets)
    program, output = hybrid_program(n_arm)

    n_planes = b * c
    compiling = torch.compiler.is_compiling()
    differentiable = compiling or (torch.is_grad_enabled() and input.requires_grad)
    # CPU inference: the tiles on the user's torch threads, each a 1 / threads share of the scratch
    threads = _backends.user_threads() if input.device.type == "cpu" and not differentiable else 1
    if compiling:
        # Under torch.compile: one tile of plain ops. Inductor fuses the whole
        # selection network into one loop nest (no intermediates in memory),
        # whereas the out= buffers and Python tile loop of the eager fast path
        # would be traced as hundreds of in-place copies into views (slower
        # than eager). Same min/max operations on each element: same result.
        per, rows = n_planes, h
    else:
        total = n_planes * h * (w + 2 * r)
        threads = max(1, min(threads, total // _MIN_SHARED_TILE))  # each a share worth its hand-offs
        size = max(1, tile_elements // threads)
        if threads > 1:  # a tile per thread at least
            size = min(size, -(-total // threads))
        per, rows = _tiles(n_planes, h, w + 2 * r, size)
    tiles = [(p0, min(n_planes, p0 + per), y0, min(h, y0 + rows))
             for p0 in range(0, n_planes, per) for y0 in range(0, h, rows)]

    def views(tile: Tuple[int, int, int, int]) -> List[torch.Tensor]:
        p0, p1, y0, y1 = tile
        return [padded[p0:p1, y0 + r + dy : y1 + r + dy, r + dx : r + dx + w] for dy, dx in offsets]

    if differentiable:
        # Differentiable (or compiled) path: plain ops (autograd records them), tiles joined.
        if len(tiles) == 1:
            out = run_program(program, output, views(tiles[0]))
        else:
            bands = []
            for p0 in range(0, n_planes, per):
                bands.append(torch.cat([run_program(program, output, views(t)) for t in tiles if t[0] == p0], dim=1))
            out = torch.cat(bands, dim=0)
        return out.reshape(b, c, h, w)

    # Inference path: the same selection on runs of whole padded rows, every
    # intermediate in a reused buffer. Output pixel (y, x) of a plane sits at flat
    # index q = (y + r) * (w + 2r) + x + r of its padded plane, and its neighbour
    # (dy, dx) at q + dy * (w + 2r) + dx, so each input of the program is one
    # slice of the flat planes (a contiguous run per plane: the fastest
    # element-wise loop, one call per input and tile); the 2r padding columns
    # between rows are computed too (0.3 % at 720p). The last instruction writes
    # the valid columns straight into the output. A tile is a band of rows of a
    # plane, or several whole planes when they are small (crops). On CPU the
    # tiles run on the threads of _backends.map_images, each tile's operations
    # on one thread with that thread's own buffers: one hand-off per thread
    # instead of a wake-up of torch's thread pool for every operation (its
    # threads sleep between operations under OMP_WAIT_POLICY=PASSIVE).
    # Integer input: with clamps, one pass for each min(max(.)) pair (exact);
    # float input keeps the plain program (NaN propagation of torch.minimum).
    if not input.dtype.is_floating_point:
        program, output = clamp_program(program, output, len(offsets))
    n_slots = program_slots(program, output, len(offsets))
    wp = w + 2 * r
    flat = padded.reshape(n_planes, -1)
    shifts = [(dy + r) * wp + dx + r for dy, dx in offsets]
    out = torch.empty_like(planes)
    scratch = threading.local()

    def tile(i: int) -> None:
        p0, p1, y0, y1 = tiles[i]
        pool = getattr(scratch, "pool", None)
        if pool is None:
            pool = scratch.pool = torch.empty((n_slots, min(per, n_planes), rows * wp), dtype=input.dtype,
                                              device=input.device)
        n = (y1 - y0) * wp - 2 * r  # up to the tile's last valid pixel in each plane (a plane's end)
        inputs = [flat[p0:p1, y0 * wp + s : y0 * wp + s + n] for s in shifts]
        bufs = [t[: p1 - p0, :n] for t in pool.unbind(0)]
        run_program(program, output, inputs, bufs, out=out[p0:p1, y0:y1],
                    last=lambda t: t.as_strided((p1 - p0, y1 - y0, w), (t.stride(0), wp, 1)))

    if threads > 1 and len(tiles) > 1:
        _backends.map_images(tile, len(tiles), threads, opencv=False)
    else:
        for i in range(len(tiles)):
            tile(i)
    return out.reshape(b, c, h, w)


class HybridMedianBlur(nn.Module):
    """Module form of :func:`hybrid_median_blur`.

    Args:
        kernel_size: odd window size k >= 3.

    Shape:
        - Input: (B, C, H, W), uint8 or float.
        - Output: (B, C, H, W), same dtype.

    Example:
        >>> blur = HybridMedianBlur(5)
        >>> blur(torch.rand(1, 3, 16, 16)).shape
        torch.Size([1, 3, 16, 16])
    """

    def __init__(self, kernel_size: int = 5) -> None:
        super().__init__()
        self.kernel_size = check_odd_kernel_size(kernel_size, "kernel_size")

    def forward(self, input: torch.Tensor) -> torch.Tensor:
        return hybrid_median_blur(input, self.kernel_size)

    def extra_repr(self) -> str:
        return f"kernel_size={self.kernel_size}"


# --------------------------------------------------------------------------- Gaussian smoothing

_Fn = TypeVar("_Fn", bound=Callable)


def constant_result(fn: _Fn) -> _Fn:
    """Mark ``fn`` (Python values of Python arguments) as constant for torch.compile: it is called once while
    tracing and its result embedded (no graph break).

    The marker ``torch.compiler.assume_constant_result`` sets, set here without importing ``torch._dynamo``
    (which that function does, adding seconds to ``import e2h_torch``).
    """
    fn._dynamo_marked_constant = True  # type: ignore[attr-defined]
    return fn


def gaussian_kernel1d(sigma: float, truncate: float = 3.0, *, dtype: torch.dtype = torch.float32,
                      device: torch.device | str | None = None) -> torch.Tensor:
    """Normalised 1-D Gaussian of radius ``ceil(truncate * sigma)`` (at least 1).

    Returns:
        (2 * radius + 1,) tensor summing to one.
    """
    radius = max(1, int(math.ceil(truncate * sigma)))
    t = torch.arange(-radius, radius + 1, dtype=torch.float64)
    k = torch.exp(-0.5 * (t / sigma) ** 2)
    return (k / k.sum()).to(dtype=dtype, device=device)


@constant_result
def gaussian_taps(sigma: float) -> List[float]:
    """:func:`gaussian_kernel1d` (radius ``ceil(3 sigma)``, float64) as a list of Python floats (``sigma > 0``)."""
    return gaussian_kernel1d(sigma, dtype=torch.float64).tolist()


def blur_padded(p: torch.Tensor, taps: List[float], acc: Optional[torch.Tensor] = None,
                out: Optional[torch.Tensor] = None) -> torch.Tensor:
    """Separable filter ``taps`` of an image padded by ``r = len(taps) // 2`` on each side (unchecked).

    Shape (..., H + 2 r, W + 2 r) -> (..., H, W), in ``p``'s float dtype (uint8 is
    cast first). The kernel is applied with shifted slices, one multiply-add per
    tap, along y then x; on CPU this is several times faster than ``conv2d``
    with one channel. ``acc`` ((..., H, W + 2 r)) and ``out`` are optional
    preallocated buffers: the same operations then write into them instead of
    new tensors (as the strips of the edge detector do), which gives the
    same values.
    """
    n = len(taps)
    h, w = p.shape[-2] - n + 1, p.shape[-1] - n + 1
    if not p.is_floating_point():
        p = p.to(torch.float32)
    acc = p[..., 0:h, :] * taps[0] if acc is None else torch.mul(p[..., 0:h, :], taps[0], out=acc)  # along y
    for j in range(1, n):
        acc.add_(p[..., j:j + h, :], alpha=taps[j])
    out = acc[..., 0:w] * taps[0] if out is None else torch.mul(acc[..., 0:w], taps[0], out=out)  # along x
    for j in range(1, n):
        out.add_(acc[..., j:j + w], alpha=taps[j])
    return out


def gaussian_blur(input: torch.Tensor, sigma: float, truncate: float = 3.0) -> torch.Tensor:
    """Separable Gaussian smoothing with replicate border.

    The kernel is :func:`gaussian_kernel1d` (radius ``ceil(truncate * sigma)``,
    at least 1), applied along y then x with shifted slices.

    Args:
        input: (B, C, H, W) float tensor; each channel is smoothed on its own.
        sigma: standard deviation in pixels; 0 returns the input unchanged.
        truncate: kernel radius in units of ``sigma``.

    Returns:
        (B, C, H, W) tensor, same dtype. Differentiable.

    Example:
        >>> gaussian_blur(torch.rand(2, 3, 16, 16), 1.0).shape
        torch.Size([2, 3, 16, 16])
    """
    check_image(input, "input", dtypes=FLOAT_DTYPES)
    check_number(sigma, "sigma", minimum=0.0)
    check_number(truncate, "truncate", minimum=0.0)
    if sigma == 0 or input.shape[0] == 0:
        return input
    taps = gaussian_kernel1d(float(sigma), float(truncate), dtype=torch.float64).tolist()
    r = len(taps) // 2
    return blur_padded(F.pad(input, (r, r, r, r), mode="replicate"), taps)


class GaussianBlur(nn.Module):
    """Module form of :func:`gaussian_blur`.

    Args:
        sigma: standard deviation in pixels (>= 0).
        truncate: kernel radius in units of ``sigma``.

    Shape:
        - Input: (B, C, H, W), float.
        - Output: (B, C, H, W), same dtype.
    """

    def __init__(self, sigma: float, truncate: float = 3.0) -> None:
        super().__init__()
        self.sigma = float(check_number(sigma, "sigma", minimum=0.0))
        self.truncate = float(check_number(truncate, "truncate", minimum=0.0))

    def forward(self, input: torch.Tensor) -> torch.Tensor:
        return gaussian_blur(input, self.sigma, self.truncate)

    def extra_repr(self) -> str:
        return f"sigma={self.sigma}, truncate={self.truncate}"


# --------------------------------------------------------------------------- area downsampling


def area_downsample(input: torch.Tensor, factor: int, *, backend: str = "auto") -> torch.Tensor:
    """Area-average images by an integer ``factor``; rows / columns beyond a multiple of it are dropped.

    Output pixel (i, j) is the mean of the input's ``factor x factor`` block
    at rows ``f i .. f i + f - 1``, columns ``f j .. f j + f - 1``, so it is
    centred on input position (f j + (f - 1) / 2, f i + (f - 1) / 2) (x, y).

    Args:
        input: (B, C, H, W), uint8 or float; H, W >= ``factor``.
        factor: integer >= 1 (1 returns the input itself).
        backend: ``"torch"`` (sums over ``f`` row slices, then over columns of
            the ``f`` times smaller result; any device), ``"opencv"``
            (OpenCV's kernels plane by plane, the planes in parallel: CPU
            uint8 input with ``factor`` 2 or odd, which gives the same values,
            tested) or ``"auto"`` (``"opencv"`` where it applies: faster than
            the torch sums on CPU).

    Returns:
        (B, C, H // factor, W // factor), the input's dtype. uint8 stays uint8:
        the mean rounded half up, ``floor((sum + f^2 // 2) / f^2)`` (summed in
        int16 / int32: a quarter of the memory traffic of a float pool);
        float is differentiable.

    Example:
        >>> area_downsample(torch.rand(2, 3, 31, 40), 3).shape
        torch.Size([2, 3, 10, 13])
    """
    check_image(input, "input", dtypes=IMAGE_DTYPES)
    check_number(factor, "factor", minimum=1, integer=True)
    h, w = input.shape[-2:]
    if factor > min(h, w):
        raise ValueError(f"input must be at least factor={factor} pixels high and wide, got shape "
                         f"{tuple(input.shape)}")
    kernel = _backends.get_kernel("area_downsample", backend, input, factor=factor)
    if factor == 1:
        return input
    return kernel(input[..., : h - h % factor, : w - w % factor], factor)


def _area_opencv_rule(x: torch.Tensor, factor: int) -> Optional[str]:
    if x.device.type != "cpu":
        return f"CPU tensors, got input on {x.device}"
    if x.dtype != torch.uint8:
        return f"uint8 input, got {str(x.dtype).replace('torch.', '')}"
    if factor != 2 and factor % 2 == 0:
        return f"factor 2 or an odd factor (even factors round ties differently), got {factor}"
    if x.numel() == 0:
        return "a non-empty input"
    return None


_backends.register_opencv_rule("area_downsample", _area_opencv_rule, "use backend='torch' or 'auto'")


@_backends.register_kernel("area_downsample", "torch")
def _area_sums(x: torch.Tensor, factor: int) -> torch.Tensor:
    """:func:`area_downsample` of (..., H, W), H and W multiples of ``factor``, by torch sums (any device)."""
    n = factor * factor
    if x.dtype == torch.uint8:
        acc_dtype = torch.int16 if 255 * n + n // 2 <= torch.iinfo(torch.int16).max else torch.int32
    else:
        acc_dtype = x.dtype
    rows = x[..., 0::factor, :].to(acc_dtype, copy=True)  # a new tensor: the input is never written
    for i in range(1, factor):
        rows.add_(x[..., i::factor, :])
    acc = rows[..., 0::factor].clone()
    for j in range(1, factor):
        acc.add_(rows[..., j::factor])
    if x.dtype != torch.uint8:
        return acc * (1.0 / n)
    acc.add_(n // 2)
    if n & (n - 1) == 0:  # a power of two: a shift, several times faster than an integer division
        return acc.bitwise_right_shift_(n.bit_length() - 1).to(torch.uint8)
    # floor(v / n) as trunc((v + 0.5) / n) in float32, several times faster than an integer division:
    # (v + 0.5) / n is at least 0.5 / n from an integer, far above the float rounding (< 1e-4 for v < 2^16)
    return acc.to(torch.float32).add_(0.5).mul_(1.0 / n).to(torch.uint8)


@_backends.register_kernel("area_downsample", "opencv")
def _area_opencv(x: torch.Tensor, f: int) -> torch.Tensor:
    """:func:`area_downsample` by ``f`` (2 or odd) of uint8 CPU (..., H, W), H and W multiples of ``f``,
    plane by plane (the planes in parallel, :func:`e2h_torch._backends.map_images`).

    ``f = 2``: ``cv2.resize(INTER_AREA)``, which averages each 2 x 2 block in
    integers, ``(a + b + c + d + 2) >> 2`` (its SIMD path). Odd ``f`` (up to
    15, whose sums fit in uint16): the block sums by row slices added in
    uint16, a transpose, the same again, and ``cv2.convertScaleAbs`` by
    ``1 / f^2`` (rounding to nearest: no mean of an odd block is a tie, as
    ``sum / f^2`` is at least ``1 / (2 f^2)`` from a half), faster than
    ``cv2.resize``'s generic area loop; larger odd ``f``:
    ``cv2.resize``, which rounds ``sum * (1 / f^2)`` to nearest as well. Each
    equals the rounded-half-up mean of the torch path (tested); even
    ``f > 2`` has ties, rounded differently, and takes the torch path.
    """
    cv2 = _backends.cv2()
    h, w = x.shape[-2:]
    planes = x.reshape(-1, h, w)  # the input view (rows and columns beyond a multiple cropped): strided rows
    out = torch.empty(planes.shape[0], h // f, w // f, dtype=torch.uint8)
    src, dst = planes.numpy(), out.numpy()
    summed = f % 2 == 1 and f * f * 255 <= np.iinfo(np.uint16).max

    def plane(i: int) -> None:
        if not summed:
            cv2.resize(src[i], (w // f, h // f), dst=dst[i], interpolation=cv2.INTER_AREA)
            return
        rows = np.add(src[i, 0::f], src[i, 1::f], dtype=np.uint16)  # (h / f, w): sums of f rows
        for r in range(2, f):
            np.add(rows, src[i, r::f], out=rows)
        cols = cv2.transpose(rows)  # (w, h / f)
        block = np.add(cols[0::f], cols[1::f])  # (w / f, h / f)
        for c in range(2, f):
            np.add(block, cols[c::f], out=block)
        dst[i] = cv2.transpose(cv2.convertScaleAbs(block, alpha=1.0 / (f * f)))

    _backends.map_images(plane, src.shape[0])
    return out.view(*x.shape[:-2], h // f, w // f)


class AreaDownsample(nn.Module):
    """Module form of :func:`area_downsample`.

    Args:
        factor: integer >= 1.

    Shape:
        - Input: (B, C, H, W), uint8 or float.
        - Output: (B, C, H // factor, W // factor), same dtype.
    """

    def __init__(self, factor: int) -> None:
        super().__init__()
        self.factor = int(check_number(factor, "factor", minimum=1, integer=True))

    def forward(self, input: torch.Tensor) -> torch.Tensor:
        return area_downsample(input, self.factor)

    def extra_repr(self) -> str:
        return f"factor={self.factor}"
