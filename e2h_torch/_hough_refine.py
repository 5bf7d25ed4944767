"""Coarse-to-fine circle detection: downsampling, crops, and the full-resolution refinement.

Private helpers shared by :func:`e2h_torch.hough.hough_circles` (``downsample > 1``)
and :class:`e2h_torch.fiducial.FiducialDetector`: circles found on an image
area-averaged by ``f`` are located again at full resolution, in a crop around
each, by the same transform restricted to a narrow radius window.
Conventions: x = column, y = row, pixel centres at integer coordinates.
"""
from __future__ import annotations

import math
from typing import Tuple

import torch


def area_downsample(x: torch.Tensor, factor: int) -> torch.Tensor:
    """Area-average (B, C, H, W) by ``factor``; rows/columns beyond a multiple are dropped.

    Output pixel (i, j) is centred on input position (f j + (f - 1) / 2,
    f i + (f - 1) / 2) (x, y). uint8 stays uint8: the mean rounded half up,
    ``floor((sum + f^2 // 2) / f^2)``, summed in int16/int32 (a quarter of the
    memory traffic of a float pool); float is differentiable. The sums run
    over rows first (``f`` row slices, contiguous), then over columns of the
    ``f`` times smaller result; for uint8 on CPU with f = 2 or an odd f it is
    ``cv2.resize(INTER_AREA)`` image by image, which gives the same values
    (tested): several times faster for f = 2; for odd f about as fast at
    batch 8 and faster on large batches (one image at a time stays in cache).
    """
    if factor == 1:
        return x
    h, w = x.shape[-2:]
    x = x[..., : h - h % factor, : w - w % factor]
    if (factor == 2 or factor % 2) and x.dtype == torch.uint8 and x.device.type == "cpu" and x.numel() > 0:
        return _area_opencv(x, factor)
    return _area_sums(x, factor)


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


def _area_opencv(x: torch.Tensor, f: int) -> torch.Tensor:
    """:func:`area_downsample` by ``f`` (2 or odd) of uint8 CPU (..., H, W), H and W multiples of ``f``:
    ``cv2.resize(INTER_AREA)`` plane by plane.

    For an exact factor of 2 OpenCV averages each 2 x 2 block in integers,
    ``(a + b + c + d + 2) >> 2`` (its SIMD path); for another integer factor
    it rounds ``sum * (1 / f^2)`` to the nearest integer in float. Both equal
    the rounded-half-up mean of the torch path (tested): for odd ``f`` no
    mean is a tie (``sum / f^2`` is at least ``1 / (2 f^2)`` from a half),
    far above the float rounding; even ``f > 2`` has ties, rounded
    differently, and takes the torch path.
    """
    import cv2  # local import: the torch path must not need OpenCV

    h, w = x.shape[-2:]
    planes = x.reshape(-1, h, w)  # the input view (rows and columns beyond a multiple cropped): strided rows
    out = torch.empty(planes.shape[0], h // f, w // f, dtype=torch.uint8)
    src, dst = planes.numpy(), out.numpy()
    for i in range(src.shape[0]):
        cv2.resize(src[i], (w // f, h // f), dst=dst[i], interpolation=cv2.INTER_AREA)
    return out.view(*x.shape[:-2], h // f, w // f)


def to_full_resolution(circles: torch.Tensor, factor: int) -> torch.Tensor:
    """(..., 3) circles (x, y, r) of a ``factor``-downsampled image -> full-resolution pixels."""
    if factor == 1:
        return circles
    off = torch.tensor([(factor - 1) / 2, (factor - 1) / 2, 0.0], dtype=circles.dtype, device=circles.device)
    return circles * factor + off


def crops(images: torch.Tensor, owner: torch.Tensor, centres: torch.Tensor, size: int,
          pad: int = 0) -> Tuple[torch.Tensor, torch.Tensor]:
    """Square crops of ``size`` around ``centres``, kept inside the image where possible.

    Args:
        images: (T, C, H, W).
        owner: (N,) image index of each crop.
        centres: (N, 2) approximate centres (x, y), px (finite).
        pad: extra pixels on every side (for a filter applied to the crop).

    Returns:
        ``(crops (N, C, size + 2 pad, size + 2 pad), origins (N, 2))``: the
        top-left pixel (x0, y0) of the inner ``size x size`` crop in the
        image; pixels beyond the border replicate it. Differentiable.
    """
    t, c, h, w = images.shape
    half = size // 2
    ix = centres[:, 0].detach().round().long() - half
    iy = centres[:, 1].detach().round().long() - half
    ix = ix.clamp(0, max(0, w - size)) if w >= size else ix
    iy = iy.clamp(0, max(0, h - size)) if h >= size else iy
    origins = torch.stack([ix, iy], dim=1).to(centres.dtype)
    if pad == 0 and h >= size and w >= size and not images.requires_grad:
        # every crop lies inside its image: windows of a sliding-window view, rows of ``size`` elements copied
        st, sc, sh, sw = images.stride()
        view = images.as_strided((t, c, h - size + 1, w - size + 1, size, size), (st, sc, sh, sw, sh, sw),
                                 images.storage_offset())
        return view[owner, :, iy, ix], origins
    ar = torch.arange(-pad, size + pad, device=images.device)
    xs = (ix[:, None] + ar).clamp(0, w - 1)  # (N, S)
    ys = (iy[:, None] + ar).clamp(0, h - 1)
    out = images[owner[:, None, None], :, ys[:, :, None], xs[:, None, :]]  # (N, S, S, C)
    return out.permute(0, 3, 1, 2), origins


def crop_size(coarse_radii: torch.Tensor, margin: float, sigma: float) -> Tuple[int, float, float]:
    """``(size, lo_r, hi_r)``: one radius window for all crops (the union of the
    coarse radii +- ``margin``) and a crop side just large enough for it plus
    the edge detector's reach. One host synchronisation."""
    rc = coarse_radii.detach()
    lo_r = max(0.5, float(rc.min()) - margin)
    hi_r = float(rc.max()) + margin
    return 2 * int(math.ceil(hi_r + 3 * sigma + 4)) + 1, lo_r, hi_r


def refine_in_crops(crop: torch.Tensor, origin: torch.Tensor, coarse: torch.Tensor, window: Tuple[float, float],
                    margin: float, low: float, high: float, sigma: float, polarity: str,
                    backend: str = "torch") -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Locate each coarse circle again in its full-resolution crop.

    No voting: the coarse circle is the start of the least-squares fit to the
    crop's edge points (two rounds with wide bands, then the final fit, as
    after a downsampled accumulator), and the fitted circle's angular support
    is its score.

    Args:
        crop: (N, 1, S, S) float grey (or evidence) crops; uint8 grey (its
            values / 255) for the OpenCV backend.
        origin: (N, 2) the crops' top-left pixels (x0, y0) in the image.
        coarse: (N, 3) the coarse circles (x, y, r) in full-resolution pixels.
        window: (lo_r, hi_r) radii the fit may end in (about; +-1 px).
        margin: the fitted circle is accepted within ``margin`` px of the
            coarse centre and radius.
        low, high, sigma: the edge detector's thresholds and smoothing.
        polarity: as :func:`~e2h_torch.hough.hough_circles`.
        backend: the edge backend, as ``hough_circles(backend=...)``
            (``"auto"`` resolved here, on ``crop``).

    Returns:
        ``(circles (N, 3), score (N,), ok (N,))``: the fitted circle in image
        coordinates and its score; where it is not accepted (``ok`` False)
        the coarse circle and a score of 0. Differentiable with respect to
        ``crop`` (and ``coarse`` where not accepted).
    """
    from ._edges_opencv import dense_edge_points, resolve
    from .hough import _SIGNS, locate, unit_edge_strength

    backend = resolve(backend, crop, False)
    pts = dense_edge_points(crop, low, high, sigma, False, unit_edge_strength(sigma), backend)
    size = crop.shape[-1]
    local = (coarse[:, :2] - origin)[:, None]  # (N, 1, 2) the coarse centre in crop coordinates
    lo_r, hi_r = window
    c, r, score = locate(pts, size, size, local, lo_r, hi_r, _SIGNS[polarity][1], True, "fit", sigma,
                         r0=coarse[:, None, 2])
    c, r, score = c[:, 0], r[:, 0], score[:, 0]
    d = torch.linalg.vector_norm(c - local[:, 0], dim=-1)
    ok = (d <= margin) & ((r - coarse[:, 2]).abs() <= margin) & (r >= lo_r - 1.0) & (r <= hi_r + 1.0)
    ok = ok & (score >= 0.05) & torch.isfinite(c).all(-1) & torch.isfinite(r)
    fitted = torch.cat([c + origin, r[:, None]], dim=1)
    circles = torch.where(ok[:, None], fitted, coarse)
    return circles, torch.where(ok, score, torch.zeros_like(score)), ok
