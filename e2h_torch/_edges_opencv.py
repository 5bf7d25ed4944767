"""Edge points with OpenCV's kernels: the CPU inference path of the circle Hough transform.

The same edges as :func:`e2h_torch.edges.edge_features` (Gaussian blur of the
replicate-padded image, 3x3 Sobel of the replicate-padded blurred image,
non-maximum suppression along the gradient direction quantised to 45 degree
sectors, strictly greater than the upper / left neighbour and not less than
the lower / right one, two strict thresholds on the L2 magnitude, 8-connected
hysteresis), computed image by image by ``cv2.sepFilter2D`` and ``cv2.Sobel``
(float32), then ``cv2.Canny`` on int16 copies of the Sobel sums; the edge
points come from the same sub-pixel localisation
(:func:`~e2h_torch._hough_vote.points_at`) as the torch path's, on the float
sums.

The one difference is in the edge mask: ``cv2.Canny`` takes int16
gradients, the float Sobel sums rounded to ``1 / q`` (:func:`gradient_scale`:
``q = 8000`` for images in [0, 1] with thresholds up to 0.5, i.e. 1/32 of a
grey level; smaller where the image's range or the high threshold would not
fit in int16). The mask differs from the torch path's only at pixels where a
comparison of NMS, threshold or sector boundary falls within that rounding
(under 0.2 % of the edge pixels of the benchmark frames at half resolution, tested; on
binary, aliased images, full of exact ties between neighbours, a few per
cent; tested). The points' positions, directions and weights come from the
float gradients, equal to the torch path's up to float rounding. Not
differentiable (NumPy arrays); CPU tensors only.
"""
from __future__ import annotations

import math
from typing import List, Optional, Tuple

import numpy as np
import torch

from . import _backends
from ._canny_opencv import as_taps, gradient_scale, nonzero_flat, opencv_rule, sobel_canny
from ._checks import check_finite
from ._flat_tiles import tiled_edge_points
from ._hough_vote import EdgePoints, edge_points, get_edge_features, points_at
from .colour import to_float_image
from .filters import gaussian_taps

_backends.register_opencv_rule("edge_points", opencv_rule)


def dense_edge_points(grey: torch.Tensor, low: float, high: float, sigma: float, relative: bool, unit: float,
                      backend: str, subpixel: bool = True, skip_flat: bool = False) -> EdgePoints:
    """Edge points of (B, 1, H, W) float or uint8 ``grey`` by the torch ops or OpenCV's kernels.

    ``backend``: ``"torch"`` or ``"opencv"`` (resolved by the caller, see
    :func:`e2h_torch._backends.resolve`). uint8 stands for its values / 255:
    OpenCV's kernels scale it themselves (no float copy, and no finiteness or
    range pass); the torch ops get the float image. ``subpixel`` False: the
    points stay at their pixel centres (no log-parabola offset).
    ``skip_flat`` (absolute thresholds only): the same points, computed only
    where the image is not flat (mostly flat images such as colour evidence
    maps): on its active tiles (torch, ``_flat_tiles``) or in the bounding
    box of its active rows and columns (OpenCV, :func:`active_window`).
    Non-finite input raises ``ValueError`` on either path.
    """
    return _backends.registered("edge_points", backend)(grey, low, high, sigma, relative, unit, subpixel, skip_flat)


@_backends.register_kernel("edge_points", "torch")
def _torch_edge_points(grey: torch.Tensor, low: float, high: float, sigma: float, relative: bool, unit: float,
                       subpixel: bool, skip_flat: bool) -> EdgePoints:
    if skip_flat and not relative:
        check_finite(grey, "input")  # the dense path checks inside its kernels
        pts = tiled_edge_points(grey, low, high, sigma, unit, subpixel=subpixel)
        if pts is not None:
            return pts
    if grey.dtype == torch.uint8:
        grey = to_float_image(grey)
    mag, edges, gx, gy = get_edge_features(grey, low, high, sigma, relative, True)
    return edge_points(mag, gx, gy, edges, unit=unit, subpixel=subpixel)


@_backends.register_kernel("edge_points", "opencv")
def _opencv_dense_edge_points(grey: torch.Tensor, low: float, high: float, sigma: float, relative: bool,
                              unit: float, subpixel: bool, skip_flat: bool) -> EdgePoints:
    if grey.dtype != torch.uint8:
        check_finite(grey, "input")
        grey = grey.float()
    q = gradient_scale(grey, low, high)
    return opencv_edge_points(grey, low, high, gaussian_taps(sigma) if sigma > 0 else None, unit, q,
                              subpixel=subpixel, skip_flat=skip_flat)


def opencv_edge_points(grey: torch.Tensor, low: float, high: float, taps: Optional[List[float]], unit: float,
                       q: float, *, subpixel: bool = True, skip_flat: bool = False) -> EdgePoints:
    """Sparse edge points of (B, 1, H, W) float32 or uint8 CPU ``grey`` (finite; B >= 1).

    Args:
        grey: the images, intensities on the scale of the thresholds (uint8:
            its values / 255, scaled inside the first kernel).
        low, high: hysteresis thresholds on the gradient magnitude (intensity
            per pixel).
        taps: the 1-D Gaussian kernel (None: no smoothing).
        unit: the unit edge strength (weights are divided by it).
        q: the fixed-point scale (:func:`gradient_scale`), so that the
            thresholds and every Sobel sum fit in int16.
        subpixel: False: no sub-pixel offsets (points at pixel centres).
        skip_flat: each image's kernels run only in its :func:`active_window`
            (the same points).

    Returns:
        :class:`~e2h_torch._hough_vote.EdgePoints` sorted by flat pixel
        index, float32.
    """
    b, _, h, w = grey.shape
    g = grey.detach().reshape(b, h, w).contiguous().numpy()
    sx = np.empty((b, h, w), np.float32)  # Sobel sums (8 x the derivative), float
    sy = np.empty((b, h, w), np.float32)
    scale = 1.0 / 255.0 if grey.dtype == torch.uint8 else 1.0
    k = as_taps(taps)
    # thresholds in int16 units: the magnitude is the Sobel sum / 8
    lo_c, hi_c = 8.0 * low * q, 8.0 * high * q
    per_image: List[Optional[np.ndarray]] = [None] * b
    halo = (len(k) // 2 if k is not None else 0) + 2  # blur + Sobel + NMS
    spread = math.sqrt(2.0) * low / scale * (1.0 - 1e-4)  # see active_window

    def image(i: int) -> None:
        if not skip_flat:
            edges = sobel_canny(g[i], k, scale, q, lo_c, hi_c, sx[i], sy[i])
            pixels = nonzero_flat(edges)  # row-major
        else:
            window = active_window(g[i], spread, halo)
            if window is None:
                return
            y0, y1, x0, x1 = window
            ax = np.empty((y1 - y0, x1 - x0), np.float32)
            ay = np.empty_like(ax)
            edges = sobel_canny(g[i, y0:y1, x0:x1], k, scale, q, lo_c, hi_c, ax, ay)
            sx[i, y0:y1, x0:x1] = ax  # the points read the sums at their pixels and next to them only
            sy[i, y0:y1, x0:x1] = ay
            local = nonzero_flat(edges)  # row-major in the window: row-major in the image
            row = local // (x1 - x0)
            pixels = (row + y0) * w + (local - row * (x1 - x0) + x0)
        if pixels.size:
            per_image[i] = pixels

    _backends.map_images(image, b)
    owners = [i for i, pixels in enumerate(per_image) if pixels is not None]
    found = [per_image[i] for i in owners]
    if found:
        in_image = torch.from_numpy(np.concatenate(found))
        counts = torch.tensor([len(f) for f in found])
        batch = torch.repeat_interleave(torch.tensor(owners), counts)
    else:
        in_image = torch.zeros(0, dtype=torch.long)
        batch = torch.zeros(0, dtype=torch.long)
    yi = in_image // w
    xi = in_image - yi * w
    flat = batch * (h * w) + in_image
    # positions, directions and weights from the float gradients (as the torch path's, up to float rounding)
    return points_at(None, torch.from_numpy(sx).view(-1), torch.from_numpy(sy).view(-1), flat, w, batch, flat, xi, yi,
                     h, w, unit=unit, subpixel=subpixel, grad_scale=0.125)


#: Window widths of :func:`active_window` are multiples of this many pixels (float32 lanes of 512-bit registers).
_SIMD_WIDTH = 16


def _band_range(lo: np.ndarray, hi: np.ndarray, radius: int) -> np.ndarray:
    """For 1-D per-line minima ``lo`` and maxima ``hi`` (float32): the range over each line and the ``radius``
    lines on either side of it (fewer at the ends: OpenCV's morphology ignores the pixels beyond the border)."""
    cv2 = _backends.cv2()
    line = np.ones((1, 2 * radius + 1), np.uint8)
    band_hi = cv2.dilate(np.ascontiguousarray(hi, np.float32)[None], line)
    band_lo = cv2.erode(np.ascontiguousarray(lo, np.float32)[None], line)
    return (band_hi - band_lo)[0]


def active_window(g: np.ndarray, spread: float, halo: int) -> Optional[Tuple[int, int, int, int]]:
    """``(y0, y1, x0, x1)``: a window of the (H, W) image ``g`` outside which no pixel can be an edge candidate and
    inside which the candidates' edge computation is exact; None: no pixel can be one.

    A candidate needs a gradient magnitude above ``low``, and the magnitude is
    at most ``R / sqrt(2)`` for ``R`` the range of the input the blur and
    Sobel read around the pixel (``_flat_tiles``): ``spread`` is
    ``sqrt(2) * low`` in ``g``'s units, with a slack for rounding. The range
    over a square of radius ``halo`` (blur, Sobel and NMS) is at most the
    range over the ``2 halo + 1`` rows through it: candidates lie in rows
    whose band of rows spans more than ``spread``; the same holds for the
    columns, over the rows of those bands. The window is the bounding box of
    those rows and columns, grown by ``halo`` (clipped to the image): the
    blur, Sobel and NMS of every candidate read only pixels inside it, and a
    pixel next to the window's own border reads replicated pixels of its own
    neighbourhood, so it cannot become a candidate either.
    """
    h, w = g.shape
    live_rows = np.flatnonzero(_band_range(g.min(axis=1), g.max(axis=1), halo) > spread)
    if live_rows.size == 0:
        return None
    y0, y1 = max(0, int(live_rows[0]) - halo), min(h, int(live_rows[-1]) + 1 + halo)
    slab = g[y0:y1]  # every pixel a candidate's neighbourhood reads lies in these rows
    live_cols = np.flatnonzero(_band_range(slab.min(axis=0), slab.max(axis=0), halo) > spread)
    if live_cols.size == 0:
        return None
    # columns in whole SIMD registers from a register boundary of the image's rows: OpenCV's filters compute
    # the last pixels of a row that fill no register otherwise (float rounding differs), so that every pixel
    # of the window is computed as in the whole image (tested bit for bit)
    x0 = max(0, int(live_cols[0]) - halo) // _SIMD_WIDTH * _SIMD_WIDTH
    x1 = x0 + -(-(int(live_cols[-1]) + 1 + halo - x0) // _SIMD_WIDTH) * _SIMD_WIDTH
    if x1 > w - w % _SIMD_WIDTH:  # the image's last pixels: as in the whole image up to its border
        x1 = w
    return y0, y1, x0, x1
