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
import torch.nn.functional as F


def area_downsample(x: torch.Tensor, factor: int) -> torch.Tensor:
    """Area-average (B, C, H, W) by ``factor``; rows/columns beyond a multiple are dropped.

    Output pixel (i, j) is centred on input position (f j + (f - 1) / 2,
    f i + (f - 1) / 2) (x, y). uint8 stays uint8 (the mean rounded half up,
    summed in int16/int32: a quarter of the memory traffic of a float pool);
    float uses ``avg_pool2d`` (differentiable).
    """
    if factor == 1:
        return x
    h, w = x.shape[-2:]
    x = x[..., : h - h % factor, : w - w % factor]
    if x.dtype != torch.uint8:
        return F.avg_pool2d(x, factor)
    n = factor * factor
    acc_dtype = torch.int16 if 255 * n + n // 2 <= torch.iinfo(torch.int16).max else torch.int32
    acc = x[..., 0::factor, 0::factor].to(acc_dtype)
    for i in range(factor):
        for j in range(factor):
            if i or j:
                acc.add_(x[..., i::factor, j::factor])
    acc.add_(n // 2)
    if n & (n - 1) == 0:  # a power of two: a shift, several times faster than an integer division
        acc.bitwise_right_shift_(n.bit_length() - 1)
    else:
        acc.div_(n, rounding_mode="floor")
    return acc.to(torch.uint8)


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
    ar = torch.arange(-pad, size + pad, device=images.device)
    xs = (ix[:, None] + ar).clamp(0, w - 1)  # (N, S)
    ys = (iy[:, None] + ar).clamp(0, h - 1)
    out = images[owner[:, None, None], :, ys[:, :, None], xs[:, None, :]]  # (N, S, S, C)
    return out.permute(0, 3, 1, 2), torch.stack([ix, iy], dim=1).to(centres.dtype)


def crop_size(coarse_radii: torch.Tensor, margin: float, sigma: float) -> Tuple[int, float, float]:
    """``(size, lo_r, hi_r)``: one radius window for all crops (the union of the
    coarse radii +- ``margin``) and a crop side just large enough for it plus
    the edge detector's reach. One host synchronisation."""
    rc = coarse_radii.detach()
    lo_r = max(0.5, float(rc.min()) - margin)
    hi_r = float(rc.max()) + margin
    return 2 * int(math.ceil(hi_r + 3 * sigma + 4)) + 1, lo_r, hi_r


def refine_in_crops(crop: torch.Tensor, origin: torch.Tensor, coarse: torch.Tensor, window: Tuple[float, float],
                    margin: float, low: float, high: float, sigma: float,
                    polarity: str) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Locate each coarse circle again in its full-resolution crop.

    Args:
        crop: (N, 1, S, S) float grey (or evidence) crops.
        origin: (N, 2) the crops' top-left pixels (x0, y0) in the image.
        coarse: (N, 3) the coarse circles (x, y, r) in full-resolution pixels.
        window: (lo_r, hi_r) the radius window searched.
        margin: a fine circle is accepted within ``margin`` px of the coarse
            centre and radius.
        low, high, sigma: the edge detector's thresholds and smoothing.
        polarity: as :func:`~e2h_torch.hough.hough_circles`.

    Returns:
        ``(circles (N, 3), score (N,), ok (N,))``: the best-scoring accepted
        fine circle in image coordinates and its score; where none is
        accepted (``ok`` False) the coarse circle and a score of 0.
        Differentiable with respect to ``crop``.
    """
    from .edges import edge_features
    from .hough import hough_circles_from_gradients, unit_edge_strength

    f = edge_features(crop, low, high, sigma)
    res = hough_circles_from_gradients(f.magnitude, f.gx, f.gy, window, edges=f.edges, max_circles=4,
                                       threshold=0.05, polarity=polarity, strength_unit=unit_edge_strength(sigma),
                                       edge_sigma=sigma)
    fc, fs, fv = res
    local = coarse[:, :2] - origin  # the coarse centre in crop coordinates
    d = torch.linalg.vector_norm(fc[..., :2] - local[:, None], dim=-1)
    dr = (fc[..., 2] - coarse[:, None, 2]).abs()
    ok = fv & (d <= margin) & (dr <= margin)
    pick = torch.where(ok, fs, torch.full_like(fs, -1.0)).argmax(dim=1)
    rows = torch.arange(crop.shape[0], device=crop.device)
    chosen = fc[rows, pick]
    refined = torch.cat([chosen[:, :2] + origin, chosen[:, 2:3]], dim=1)
    any_ok = ok.any(dim=1)
    circles = torch.where(any_ok[:, None], refined, coarse)
    score = torch.where(any_ok, fs[rows, pick], torch.zeros_like(fs[:, 0]))
    return circles, score, any_ok
