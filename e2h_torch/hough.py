"""Stage 3: sub-pixel, differentiable circle Hough transform over a batch.

Two entry points, one result type:

* :func:`hough_circles` takes (B, 1, H, W) grey or (B, 3, H, W) RGB images
  (uint8 or float) and computes Canny-style edge features itself
  (Gaussian ``sigma``, Sobel, non-maximum suppression, two thresholds with
  hysteresis), by the torch ops of :func:`~e2h_torch.edges.edge_features`
  (any device, differentiable) or, on CPU without autograd, by OpenCV's
  kernels computing the same edges (``backend``).
* :func:`hough_circles_from_gradients` takes precomputed features: an edge
  strength map, the gradients ``gx``, ``gy`` and optionally an edge mask
  (e.g. Canny on a colour-evidence map).

:class:`CircleHough` is the ``nn.Module`` form of :func:`hough_circles`.

Both return a :class:`HoughResult` of fixed size K = ``max_circles`` so that
batches stay batched: ``circles`` (B, K, 3) as (x, y, r), ``score`` (B, K)
and ``valid`` (B, K). Rows are sorted by decreasing score; padded rows
(``valid`` False) are all zeros, so gradients stay finite. ``score`` is the
angular coverage of the circle by edge points, in units of the edge strength
of a unit-contrast step: about 1 for a full circle of contrast 1, 0.5 for a
half circle. ``downsample > 1`` detects on the image area-averaged by that
factor and locates each circle again at full resolution.

Conventions: x = column, y = row, the centre of the top-left pixel is
(0, 0). ``gx`` grows to the right and ``gy`` downwards, so the gradient points
from dark to bright: on a *bright* disk (brighter than its surroundings) it
points towards the centre, on a *dark* disk away from it.

The algorithm (edge points, votes, peaks, radius, least-squares fit, score),
its memory bounds, its edge backends and its special cases (concentric
circles, circles partly outside the image) are described in
docs/algorithms.md.
"""
from __future__ import annotations

import dataclasses
from typing import Optional, Sequence

import torch
from torch import nn

from . import _backends
from ._checks import FLOAT_DTYPES, IMAGE_DTYPES, check_image, check_radius_range, check_same_device, check_tensor
from ._hough_edges import detect, edge_grey
from ._hough_refine import coarse_to_fine
from ._hough_search import HoughParams, HoughResult, empty_result, radius_bands, search
from ._hough_vote import edge_points, unit_edge_strength

__all__ = ["HoughResult", "hough_circles", "hough_circles_from_gradients", "CircleHough", "radius_bands", "unit_edge_strength"]


def hough_circles_from_gradients(
    magnitude: torch.Tensor,
    gx: torch.Tensor,
    gy: torch.Tensor,
    radius_range: Sequence[float],
    *,
    edges: Optional[torch.Tensor] = None,
    max_circles: int = 8,
    min_distance: Optional[float] = None,
    threshold: float = 0.2,
    polarity: str = "both",
    refine: str = "fit",
    strength_unit: float = 1.0,
    radius_step: float = 0.5,
    candidate_fraction: float = 0.5,
    edge_sigma: Optional[float] = None,
) -> HoughResult:
    """Find circles from precomputed edge features.

    Args:
        magnitude: (B, 1, H, W) float edge strength (e.g. the NMS-masked
            gradient magnitude of ``edges.edge_features``); the vote weights.
        gx, gy: (B, 1, H, W) float smoothed gradients (x right, y down).
            Their direction gives the vote direction; ``hypot(gx, gy)`` gives
            the sub-pixel edge position (so it must not be NMS-masked).
        radius_range: ``(r_min, r_max)`` in pixels, ``0 < r_min <= r_max``.
        edges: (B, 1, H, W) bool edge mask; default ``magnitude > 0``.
        max_circles: K >= 1, the fixed number of output rows per image.
        min_distance: minimum distance between returned centres in pixels;
            default ``r_min``. 0 disables the check.
        threshold: minimum ``score``, in units of ``strength_unit`` (see the
            :func:`hough_circles`: ~1 for a full circle of strength ``strength_unit``).
        polarity: ``"bright"`` (disk brighter than its surround: gradient
            points inwards), ``"dark"`` or ``"both"``.
        refine: ``"fit"`` (least-squares circle fit, default) or
            ``"centroid"`` (accumulator centroid + radial-histogram radius).
        strength_unit: the edge strength of a "unit" circle (scores are
            divided by it).
        radius_step: spacing of the vote radius samples, <= 0.5 px.
        candidate_fraction: accumulator peaks below
            ``candidate_fraction * threshold`` are not examined.
        edge_sigma: the Gaussian sigma used to compute ``gx``, ``gy``; if
            given, radii are corrected for the inward shift of the gradient
            ridge of a blurred circle, ``(edge_sigma^2 + 0.5) / (2 r)``.

    Returns:
        :class:`HoughResult` with K = ``max_circles``. Differentiable w.r.t.
        ``magnitude``, ``gx`` and ``gy``.
    """
    check_image(magnitude, "magnitude", dtypes=FLOAT_DTYPES, channels=(1,))
    check_image(gx, "gx", dtypes=FLOAT_DTYPES, channels=(1,))
    check_image(gy, "gy", dtypes=FLOAT_DTYPES, channels=(1,))
    for name, t in (("gx", gx), ("gy", gy)):
        if t.shape != magnitude.shape:
            raise ValueError(f"{name} must have the shape of magnitude {tuple(magnitude.shape)}, got {tuple(t.shape)}")
    if edges is not None:
        check_tensor(edges, "edges")
        if edges.dtype != torch.bool:
            raise TypeError(f"edges must be a bool tensor, got {str(edges.dtype).replace('torch.', '')}")
        if edges.shape != magnitude.shape:
            raise ValueError(f"edges must have the shape of magnitude {tuple(magnitude.shape)}, got {tuple(edges.shape)}")
    check_same_device(magnitude=magnitude, gx=gx, gy=gy, edges=edges)
    params = HoughParams.for_gradients(radius_range, max_circles=max_circles, min_distance=min_distance,
                                       threshold=threshold, polarity=polarity, refine=refine,
                                       strength_unit=strength_unit, radius_step=radius_step,
                                       candidate_fraction=candidate_fraction, edge_sigma=edge_sigma)
    if edges is None:
        edges = magnitude.detach() > 0
    dtype = torch.promote_types(torch.promote_types(magnitude.dtype, gx.dtype), gy.dtype)
    if dtype in (torch.float16, torch.bfloat16):
        dtype = torch.float32
    b, _, h, w = magnitude.shape
    if b == 0:
        return empty_result(0, params.max_circles, dtype, magnitude.device)
    # on CPU, threads by the images' size (see _hough_circles)
    with _backends.threads_by_size(magnitude):
        pts = edge_points(magnitude.to(dtype), gx.to(dtype), gy.to(dtype), edges, unit=float(params.strength_unit))
        return search(pts, b, h, w, params)


def hough_circles(
    input: torch.Tensor,
    radius_range: Sequence[float],
    *,
    max_circles: int = 8,
    min_distance: Optional[float] = None,
    threshold: float = 0.2,
    polarity: str = "both",
    low_threshold: float = 0.015,
    high_threshold: float = 0.03,
    sigma: float = 1.0,
    relative: bool = False,
    refine: str = "fit",
    radius_step: float = 0.5,
    candidate_fraction: float = 0.5,
    skip_flat: bool = False,
    downsample: int = 1,
    backend: str = "auto",
) -> HoughResult:
    """Find circles in a batch of images.

    Args:
        input: (B, 1, H, W) grey or (B, 3, H, W) RGB, uint8 (scaled to [0, 1])
            or float (used as given, normally in [0, 1]).
        radius_range: ``(r_min, r_max)`` in pixels, ``0 < r_min <= r_max``.
        max_circles: K >= 1, the fixed number of output rows per image.
        min_distance: minimum distance between centres (default ``r_min``).
        threshold: minimum ``score``: contrast (in [0, 1] units) times the
            visible fraction of the perimeter. The default 0.2 keeps a full
            circle of contrast 0.2 (51 grey levels) or a half circle of
            contrast 0.4; textured backgrounds and clutter (rectangles,
            lines) score below ~0.17 in the benchmark scenes.
        polarity: ``"bright"`` (disk brighter than its surround: the
            gradient points inwards), ``"dark"`` or ``"both"``.
        low_threshold, high_threshold: edge hysteresis thresholds on the
            gradient magnitude (intensity per pixel, [0, 1] scale), or fractions
            of each image's largest magnitude if ``relative``.
        sigma: Gaussian smoothing before the Sobel gradients, pixels.
        relative: see ``low_threshold``.
        refine: ``"fit"`` (least-squares circle fit) or ``"centroid"``
            (accumulator centroid and radial-histogram radius).
        radius_step: vote radius spacing, <= 0.5 px (see ``downsample``).
        candidate_fraction: see :func:`hough_circles_from_gradients`.
        skip_flat: compute the edges only where the image's range of values
            can give a gradient above ``low_threshold``: the torch kernel on
            the 16 x 16 tiles that can (and their neighbours; images where
            most tiles are busy take the dense path; one more host
            synchronisation), OpenCV's kernels in each image's window of such
            rows and columns. The same result, faster on mostly flat images
            such as colour-evidence maps. Absolute thresholds only (ignored
            with ``relative=True``).
        downsample: coarse-to-fine when > 1: the transform runs on the image
            area-averaged by this factor (radii, ``min_distance`` scaled), and
            each circle it finds is located again at full resolution in a crop
            around it (radius window: the coarse radius +- ``1.5 *
            downsample`` px; the edge thresholds are the same). Centre,
            radius and score come from the fine stage where it finds the
            circle, else from the coarse one; a circle the coarse stage found
            is kept if that final score reaches ``threshold`` (the coarse
            stage only detects: edge points at pixel centres, votes
            ``radius_step`` accumulator pixels apart, i.e. 1 px of the
            downsampled image by default, and the wide fit rounds; the fine
            stage is always a least-squares fit: ``refine`` has no effect).
            Several times faster on large frames, with the full-resolution
            precision; circles closer than
            a few pixels or below about 4 px of radius at the coarse scale are
            not separated. ``r_min / downsample`` must be >= 4; absolute
            thresholds only.
        backend: how the (dense) edge points are computed. ``"torch"``: the
            torch ops of :func:`~e2h_torch.edges.edge_features`, on any
            device, differentiable. ``"opencv"``: the same edges by OpenCV's
            kernels (``cv2.sepFilter2D``, ``cv2.Sobel``, ``cv2.Canny``) on
            the Sobel sums rounded to int16 (1/32 of a grey level for images
            in [0, 1]; the edge masks differ only where a comparison falls
            within that rounding, about 0.1 % of the edge pixels of natural
            images), several times faster; CPU tensors, no autograd,
            absolute thresholds, uint8 or float32 input only. ``"auto"``
            (default): ``"opencv"`` where it applies, else ``"torch"``. The
            fine stage of ``downsample > 1`` uses the same backend.

    Returns:
        :class:`HoughResult`; float32 for uint8 input, else the input's float
        dtype (float32 for half precision). Differentiable for float input.
    """
    check_image(input, "input", dtypes=IMAGE_DTYPES, channels=(1, 3))
    params = HoughParams.for_images(radius_range, max_circles=max_circles, min_distance=min_distance,
                                    threshold=threshold, polarity=polarity, low_threshold=low_threshold,
                                    high_threshold=high_threshold, sigma=sigma, relative=relative, refine=refine,
                                    radius_step=radius_step, candidate_fraction=candidate_fraction,
                                    skip_flat=skip_flat, downsample=downsample, backend=backend)
    return _hough_circles(input, params)


def _hough_circles(input: torch.Tensor, params: HoughParams) -> HoughResult:
    """:func:`hough_circles` of a checked ``input`` with checked ``params``, on CPU with threads by the images'
    size (``_backends.threads_by_size``: the many small torch operations of the vote and the fits on one thread
    below 32 720p frames, the per-image OpenCV kernels one per frame)."""
    with _backends.threads_by_size(input):
        return _hough_circles_in(input, params)


def _hough_circles_in(input: torch.Tensor, params: HoughParams) -> HoughResult:
    backend = _backends.resolve("edge_points", params.backend, input, relative=params.relative)
    if backend != params.backend:
        params = dataclasses.replace(params, backend=backend)
    if input.shape[0] == 0:
        dtype = input.dtype if input.dtype in (torch.float32, torch.float64) else torch.float32
        return empty_result(0, params.max_circles, dtype, input.device)
    if params.downsample > 1:
        return coarse_to_fine(input, params)
    return detect(edge_grey(input, backend, params.skip_flat), params)


class CircleHough(nn.Module):
    """``nn.Module`` form of :func:`hough_circles` (no parameters).

    ``CircleHough(radius_range=(r_min, r_max), **options)(input)`` equals
    ``hough_circles(input, radius_range, **options)``; the options are
    validated here, once.
    """

    def __init__(self, radius_range: Sequence[float], **options: object) -> None:
        super().__init__()
        check_radius_range(radius_range)
        allowed = {"max_circles", "min_distance", "threshold", "polarity", "low_threshold", "high_threshold",
                   "sigma", "relative", "refine", "radius_step", "candidate_fraction", "skip_flat", "downsample",
                   "backend"}
        unknown = set(options) - allowed
        if unknown:
            raise TypeError(f"CircleHough got unexpected option(s): {', '.join(sorted(unknown))}")
        self.params = HoughParams.for_images(radius_range, **options)
        self.radius_range = (self.params.r_min, self.params.r_max)
        self.options = dict(options)

    def forward(self, input: torch.Tensor) -> HoughResult:
        check_image(input, "input", dtypes=IMAGE_DTYPES, channels=(1, 3))
        return _hough_circles(input, self.params)

    def extra_repr(self) -> str:
        opts = ", ".join(f"{k}={v!r}" for k, v in self.options.items())
        return f"radius_range={self.radius_range}" + (f", {opts}" if opts else "")
