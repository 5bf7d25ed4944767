"""Coarse-to-fine circle detection: crops and the full-resolution refinement (private).

Circles found on an image area-averaged by ``f``
(:func:`e2h_torch.filters.area_downsample`) are located again at full
resolution, in a crop around each, by the least-squares fit of the transform
restricted to a narrow radius window. :func:`locate_in_crops` is that fine
stage, shared by :func:`coarse_to_fine` (``hough_circles(downsample=f)``) and
:class:`e2h_torch.fiducial.FiducialDetector`. Conventions: x = column, y = row,
pixel centres at integer coordinates.
"""
from __future__ import annotations

import math
from typing import Callable, Tuple

import torch

from . import _backends
from ._edges_opencv import dense_edge_points
from ._hough_edges import detect, edge_grey
from ._hough_search import SIGNS, HoughParams, HoughResult, locate
from ._hough_vote import EdgePoints, unit_edge_strength
from .filters import area_downsample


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
    full = size + 2 * pad
    if h >= full and w >= full and not images.requires_grad:
        x0, y0 = ix - pad, iy - pad
        if pad == 0:
            # windows of a sliding-window view: rows of ``full`` elements copied, no border to replicate
            st, sc, sh, sw = images.stride()
            view = images.as_strided((t, c, h - full + 1, w - full + 1, full, full), (st, sc, sh, sw, sh, sw),
                                     images.storage_offset())
            return view[owner, :, y0, x0], origins
        if not torch.compiler.is_compiling():
            # with a pad, one host synchronisation (eager only): the corners, to check that every padded crop
            # lies inside its image and to copy each as one slice (many times faster than a gather)
            corners = torch.stack([owner, x0, y0]).tolist()
            if all(0 <= x <= w - full and 0 <= y <= h - full for x, y in zip(corners[1], corners[2])):
                return torch.stack([images[o, :, y:y + full, x:x + full] for o, x, y in zip(*corners)]), origins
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
    pts = crop_edge_points(crop, low, high, sigma, backend)
    with _backends.one_torch_thread(coarse):  # the fit: many operations on a few thousand points
        return fit_in_crops(pts, crop.shape[-1], origin, coarse, window, margin, sigma, polarity)


def crop_edge_points(crop: torch.Tensor, low: float, high: float, sigma: float, backend: str = "torch") -> EdgePoints:
    """The sub-pixel edge points of (N, 1, S, S) crops (``EdgePoints.batch``: the crop), as :func:`refine_in_crops`."""
    backend = _backends.resolve("edge_points", backend, crop, relative=False)
    return dense_edge_points(crop, low, high, sigma, False, unit_edge_strength(sigma), backend)


def fit_in_crops(pts: EdgePoints, size: int, origin: torch.Tensor, coarse: torch.Tensor, window: Tuple[float, float],
                 margin: float, sigma: float, polarity: str) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The circle fit of :func:`refine_in_crops` on the edge points ``pts`` of its ``size x size`` crops."""
    local = (coarse[:, :2] - origin)[:, None]  # (N, 1, 2) the coarse centre in crop coordinates
    lo_r, hi_r = window
    c, r, score = locate(pts, size, size, local, lo_r, hi_r, SIGNS[polarity][1], True, True, sigma,
                         r0=coarse[:, None, 2])
    c, r, score = c[:, 0], r[:, 0], score[:, 0]
    d = torch.linalg.vector_norm(c - local[:, 0], dim=-1)
    ok = (d <= margin) & ((r - coarse[:, 2]).abs() <= margin) & (r >= lo_r - 1.0) & (r <= hi_r + 1.0)
    ok = ok & (score >= 0.05) & torch.isfinite(c).all(-1) & torch.isfinite(r)
    fitted = torch.cat([c + origin, r[:, None]], dim=1)
    circles = torch.where(ok[:, None], fitted, coarse)
    return circles, torch.where(ok, score, torch.zeros_like(score)), ok


def locate_in_crops(images: torch.Tensor, owner: torch.Tensor, coarse: torch.Tensor, margin: float, sigma: float,
                    low: float, high: float, polarity: str, *, backend: str = "torch", pad: int = 0,
                    prepare: Callable[[torch.Tensor], torch.Tensor] = lambda crop: crop,
                    ) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The fine stage of coarse-to-fine: each coarse circle located again in a full-resolution crop around it.

    Args:
        images: (T, C, H, W) full-resolution images.
        owner: (N,) the image of each circle.
        coarse: (N, 3) the coarse circles (x, y, r) in full-resolution pixels.
        margin: the fit is accepted within ``margin`` px of the coarse centre
            and radius; the crops hold the coarse radii +- ``margin``
            (:func:`crop_size`).
        sigma, low, high, polarity, backend: as :func:`refine_in_crops`.
        pad: the crops get ``pad`` more pixels on every side, for ``prepare``.
        prepare: (N, C, S + 2 pad, S + 2 pad) crops -> the (N, 1, S, S) image
            the edges are found in (a filter, the grey or an evidence map).

    Returns:
        As :func:`refine_in_crops`. One host synchronisation (the crop size).
    """
    size, lo_r, hi_r = crop_size(coarse[:, 2], margin, sigma)
    crop, origin = crops(images, owner, coarse[:, :2], size, pad)
    return refine_in_crops(prepare(crop), origin, coarse, (lo_r, hi_r), margin, low, high, sigma, polarity, backend)


def coarse_to_fine(input: torch.Tensor, params: HoughParams) -> HoughResult:
    """``hough_circles(..., downsample=f)`` (``params`` validated, backend resolved): detect on the
    area-averaged image, locate in full-resolution crops.

    The input is downsampled (uint8 as uint8) and cropped before the grey
    conversion: only the small image and the crops are converted (uint8 grey
    not at all for OpenCV's kernels)."""
    f, backend = params.downsample, params.backend
    # the coarse stage only finds and scores the circles (see HoughParams.coarse); the fine stage
    # localises the edges and fits again at full resolution
    coarse = detect(edge_grey(area_downsample(input, f), backend, params.skip_flat), params.coarse_stage())
    b, k = coarse.valid.shape
    valid = coarse.valid
    circles = to_full_resolution(coarse.circles, f).reshape(b * k, 3)
    score = coarse.score.reshape(b * k)
    idx = valid.reshape(-1).nonzero().squeeze(1)
    if idx.numel() > 0:
        fine, fine_score, ok = locate_in_crops(
            input, idx // k, circles[idx], 1.5 * f,  # the coarse circle is within a fraction of a coarse pixel
            params.sigma, params.low_threshold, params.high_threshold, params.polarity, backend=backend,
            prepare=lambda crop: edge_grey(crop, backend, False))
        circles = circles.clone()
        circles[idx] = fine
        score = score.clone()
        score[idx] = torch.where(ok, fine_score, score[idx])
        # a circle stays valid only if its final score (the fine one where the fine stage found it) reaches the
        # threshold: clutter that scores just above it at the coarse scale falls below it at full resolution
        valid = valid & (score.detach() >= params.threshold).view(b, k)
    circles = torch.where(valid.reshape(-1, 1), circles, torch.zeros_like(circles)).view(b, k, 3)
    score = torch.where(valid.reshape(-1), score, torch.zeros_like(score)).view(b, k)
    # sorted by the final score, valid rows first
    order = torch.argsort(torch.where(valid, score.detach(), torch.full_like(score.detach(), -1.0)), dim=1,
                          descending=True)
    return HoughResult(torch.gather(circles, 1, order[..., None].expand(-1, -1, 3)), torch.gather(score, 1, order),
                       torch.gather(valid, 1, order))
