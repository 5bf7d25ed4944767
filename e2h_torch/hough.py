"""Stage 3: sub-pixel, differentiable circle Hough transform over a batch.

Two entry points, one result type:

* :func:`hough_circles` takes (B, 1, H, W) grey or (B, 3, H, W) RGB images
  (uint8 or float) and computes Canny-style edge features itself
  (``edges.edge_features``: Gaussian ``sigma``, Sobel, non-maximum
  suppression, two thresholds with hysteresis).
* :func:`hough_circles_from_gradients` takes precomputed features: an edge
  strength map, the gradients ``gx``, ``gy`` and optionally an edge mask
  (e.g. Canny on a colour-evidence map).

:class:`CircleHough` is the ``nn.Module`` form of :func:`hough_circles`.

Both return a :class:`HoughResult` of fixed size K = ``max_circles`` so that
batches stay batched: ``circles`` (B, K, 3) as (x, y, r), ``score`` (B, K)
and ``valid`` (B, K). Rows are sorted by decreasing score; padded rows
(``valid`` False) are all zeros, so gradients stay finite.

Conventions: x = column, y = row, the centre of the top-left pixel is
(0, 0). ``gx`` grows to the right and ``gy`` downwards, so the gradient points
from dark to bright: on a *bright* disk (brighter than its surroundings) it
points towards the centre, on a *dark* disk away from it.

Algorithm
---------
1. *Edge points.* Edge pixels are gathered sparsely (``nonzero``), each
   moved to sub-pixel precision along x (where ``|gx| >= |gy|``) or y by the
   vertex of a parabola through ``log hypot(gx, gy)`` at the pixel and its two
   neighbours (Devernay's variant of non-maximum suppression). Each point's
   weight is its edge strength times the edge length it stands for
   (``1 / max(|nx|, |ny|)`` pixels), divided by a unit strength.
2. *Centres.* Every edge point votes along its gradient direction at radius
   samples from ``r_min`` to ``r_max`` (spacing ``radius_step`` <= 0.5 px),
   towards the centre of a bright disk, of a dark disk or both (``polarity``),
   with weight ``w * dr / (2 pi r)``, split bilinearly over the four
   accumulator pixels around the vote; votes outside the image are dropped.
   The accumulator is (B, H, W) per radius band, or, with ``refine="fit"``
   and bands with ``r_lo >= 5`` px, (B, ceil(H / 2), ceil(W / 2)): downsampled
   by a factor f = 2 (``_hough_vote.ACC_FACTOR``; accumulator pixel (i, j)
   is centred on image position (2 j + 0.5, 2 i + 0.5)), the votes still
   split bilinearly at their sub-pixel position in it; the least-squares fit
   (step 5) gives the precision. Never (B, n_radii, H, W); the work is
   O(edge pixels x radii). Radius ranges wider than 3x are split into bands
   of ratio <= 3 (overlapping by 1 px), each with its own accumulator.
3. *Peaks.* Local maxima of the box sum of the accumulator (f = 1: 3x3 box,
   maxima over 5x5; f = 2: the accumulator pixel, maxima over 3x3), scaled so
   that a full circle of unit strength scores about 1, above
   ``candidate_fraction * threshold`` (tested sparsely on the pixels above
   it), the ``max(4K, K + 16)`` best per image, refined by the weighted
   centroid of their 3x3 accumulator window; a greedy pass at
   ``min_distance - 2`` px drops duplicates and the ``2K + 8`` best go on.
4. *Radius.* For each centre, a radial histogram of the weights of the
   direction-consistent edge points in an annulus around it (gradient within
   30 degrees of the radial direction, with the polarity's sign), each point
   adding ``w / (2 pi d)`` at its distance ``d`` (bins of 0.5 px, linear
   binning, [1, 2, 1] smoothing); the radius is its highest bin refined by a
   parabola.
5. *Refinement* (``refine="fit"``, the default): a weighted least-squares
   circle fit (algebraic Kasa fit, then Gauss-Newton steps on the geometric
   distance with a Tukey weight, bands 1.5, 1, 1 px) to the sub-pixel edge
   points near the stage-4 circle; with a downsampled accumulator (whose
   peak may be 2-3 px off, for partial arcs or on clutter) the fit runs
   twice: first with bands 3, 2 px, then as above from its circle; the
   coarse stage of ``downsample > 1`` stops after the wide rounds (its
   circles are fitted again at full resolution; it also skips the sub-pixel
   step 1 and spaces its votes ``radius_step`` *accumulator* pixels apart).
   ``refine="centroid"`` stops after steps 3 and 4 (on a full-resolution
   accumulator).
6. *Score and selection.* ``score`` is an angular coverage: the final circle
   is cut into sectors of about 2 px of arc; each sector takes the largest
   edge strength among the direction-consistent edge points within 1 px of
   the circle; ``score`` is the mean over sectors, in units of the unit
   strength. So it is about 1 for a full circle of unit strength and 0.5 for
   a half circle, independent of the edge-chain thickness. For
   :func:`hough_circles` the unit strength is the peak edge magnitude of a
   unit-contrast step (so ``score`` ~ contrast x visible fraction of the
   perimeter, for images in [0, 1]; uint8 images are scaled by 1/255).
   Circles with ``score >= threshold`` are kept, greedily by score at least
   ``min_distance`` apart (on the refined centres), the K best. Radii are
   corrected for the inward shift of the gradient ridge of a blurred circle,
   ``(sigma^2 + 0.5) / (2 r)`` (``sigma`` of the edge smoothing; blur already
   in the image is not known and not corrected).

Memory: :func:`hough_circles` computes edge features on sub-batches of at
most ``EDGE_CHUNK_PIXELS`` pixels and keeps only the sparse edge points
(sorted by pixel index: the annulus around a candidate is found by binary
search, no dense map is kept); votes are scattered into the padded
accumulators of a group of images stacked in one buffer, in chunks of
``VOTE_CHUNK`` samples; the output keeps one (B, H / f, W / f) accumulator
per band at a time.

Edge backends (``backend``): the edge points of step 1 come from the torch
ops of :func:`~e2h_torch.edges.edge_features` (any device, differentiable)
or, on CPU without autograd, from OpenCV's kernels computing the same
edges (``_edges_opencv``: ``cv2.sepFilter2D``, ``cv2.Sobel``, ``cv2.Canny``
on the Sobel sums rounded to int16; the points' positions, directions and
weights from the float gradients, equal to the torch path's up to float
rounding; the edge masks differ where a comparison falls within the int16
rounding, about 0.1 % of the edge pixels of natural images, a few per cent on
binary images full of exact ties). ``"auto"`` picks OpenCV where it
applies; ``tools/accuracy_hough.py`` gives the same RMSE to 3 digits with
either.

Speed (CPU, inference): without autograd the votes are computed in place in
preallocated buffers and scattered with ``scatter_add_``
(``_hough_vote._vote_fast``); with autograd, a differentiable ``index_add``
path gives the same accumulator.

Differentiability: with float input, ``circles`` and ``score`` are
differentiable functions of the input through the gradients, the sub-pixel
edge positions, the weights, the vote accumulator (``refine="centroid"``)
and the least-squares fit. Discrete choices (which pixels are edges, which
accumulator pixel is a peak, which points fall in a band) are piecewise
constant and carry no gradient.

Special cases: centres must lie inside the image (votes outside are dropped);
circles partly outside the image are found from their visible arc, with a
score reduced to the visible fraction. Concentric circles share one centre:
one circle is returned there (the one the radial histogram peak picks, the
strongest edge support), like OpenCV's ``HOUGH_GRADIENT``; a ring (annulus)
is returned as its outer or its inner edge circle. The refined radius may fall up to 1 px outside ``radius_range``.
"""
from __future__ import annotations

import math
from typing import List, NamedTuple, Optional, Sequence, Tuple

import torch
from torch import nn

from ._checks import FLOAT_DTYPES, IMAGE_DTYPES, check_choice, check_image, check_number, check_same_device, check_tensor
from ._edges_opencv import BACKENDS, dense_edge_points, resolve, usable
from ._flat_tiles import tiled_edge_points
from .edges import _check_finite
from ._hough_refine import area_downsample, crop_size, crops, refine_in_crops, to_full_resolution
from ._hough_peaks import accumulator_peaks, centroid3, greedy_min_distance
from ._hough_radius import circle_support, fit_circle, gather_windows, radial_histogram_radius
from ._hough_vote import (EdgePoints, acc_to_image, accumulator_factor, edge_points, radius_samples,
                          unit_edge_strength, vote_centres)

__all__ = ["HoughResult", "hough_circles", "hough_circles_from_gradients", "CircleHough", "radius_bands", "unit_edge_strength"]

POLARITIES = ("both", "bright", "dark")
REFINES = ("fit", "centroid")
#: hough_circles computes edge features on sub-batches of at most this many
#: pixels (at least one image), bounding their temporary memory.
EDGE_CHUNK_PIXELS = 1 << 22
_SIGNS = {"bright": ((1.0,), 1.0), "dark": ((-1.0,), -1.0), "both": ((1.0, -1.0), 0.0)}


class HoughResult(NamedTuple):
    """Fixed-size circle detections of a batch.

    Attributes:
        circles: (B, K, 3) float, (x, y, r) in pixels; zeros where not valid.
        score: (B, K) float, angular edge coverage x strength (see the
            module doc), sorted decreasing; zero where not valid.
        valid: (B, K) bool.
    """

    circles: torch.Tensor
    score: torch.Tensor
    valid: torch.Tensor


def _check_radius_range(radius_range: object) -> Tuple[float, float]:
    if not isinstance(radius_range, (tuple, list)) or len(radius_range) != 2:
        raise TypeError(f"radius_range must be a pair (r_min, r_max), got {radius_range!r}")
    r_min = float(check_number(radius_range[0], "radius_range[0] (r_min)"))
    r_max = float(check_number(radius_range[1], "radius_range[1] (r_max)"))
    if not r_min > 0:
        raise ValueError(f"radius_range: r_min must be > 0, got {r_min}")
    if r_min > r_max:
        raise ValueError(f"radius_range: r_min must be <= r_max, got ({r_min}, {r_max})")
    return r_min, r_max


def radius_bands(r_min: float, r_max: float, max_ratio: float = 3.0) -> List[Tuple[float, float]]:
    """Split ``[r_min, r_max]`` into geometric bands of ratio <= ``max_ratio``,
    neighbours overlapping by 1 px (each band has its own accumulator)."""
    if r_max <= max_ratio * r_min:
        return [(r_min, r_max)]
    n = int(math.ceil(math.log(r_max / r_min) / math.log(max_ratio) - 1e-9))
    q = (r_max / r_min) ** (1.0 / n)
    edges = [r_min * q ** i for i in range(n + 1)]
    edges[-1] = r_max
    return [(edges[i] if i == 0 else max(r_min, edges[i] - 1.0), edges[i + 1]) for i in range(n)]


def _check_common(max_circles: object, min_distance: object, threshold: object, polarity: object,
                  refine: object, radius_step: object, candidate_fraction: object) -> None:
    check_number(max_circles, "max_circles", minimum=1, integer=True)
    if min_distance is not None:
        check_number(min_distance, "min_distance", minimum=0.0)
    check_number(threshold, "threshold", minimum=0.0)
    check_choice(polarity, "polarity", POLARITIES)
    check_choice(refine, "refine", REFINES)
    check_number(radius_step, "radius_step", minimum=0.0, strict=True)
    if radius_step > 0.5:
        raise ValueError(f"radius_step must be <= 0.5 px (half-pixel steps or finer), got {radius_step}")
    check_number(candidate_fraction, "candidate_fraction", minimum=0.0, strict=True)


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
            module doc: ~1 for a full circle of strength ``strength_unit``).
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
    r_min, r_max = _check_radius_range(radius_range)
    _check_common(max_circles, min_distance, threshold, polarity, refine, radius_step, candidate_fraction)
    check_number(strength_unit, "strength_unit", minimum=0.0, strict=True)
    if edge_sigma is not None:
        check_number(edge_sigma, "edge_sigma", minimum=0.0)
    if edges is None:
        edges = magnitude.detach() > 0
    dtype = torch.promote_types(torch.promote_types(magnitude.dtype, gx.dtype), gy.dtype)
    if dtype in (torch.float16, torch.bfloat16):
        dtype = torch.float32
    b, _, h, w = magnitude.shape
    if b == 0:
        return _empty(0, int(max_circles), dtype, magnitude.device)
    pts = edge_points(magnitude.to(dtype), gx.to(dtype), gy.to(dtype), edges, unit=float(strength_unit))
    return _search(pts, b, h, w, r_min, r_max, int(max_circles),
                   r_min if min_distance is None else float(min_distance), float(threshold), polarity, refine,
                   float(radius_step), float(candidate_fraction), None if edge_sigma is None else float(edge_sigma))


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
        polarity: ``"bright"``, ``"dark"`` or ``"both"`` (see the module doc).
        low_threshold, high_threshold: edge hysteresis thresholds on the
            gradient magnitude (intensity per pixel, [0, 1] scale), or fractions
            of each image's largest magnitude if ``relative``.
        sigma: Gaussian smoothing before the Sobel gradients, pixels.
        relative: see ``low_threshold``.
        refine: ``"fit"`` or ``"centroid"`` (see the module doc).
        radius_step: vote radius spacing, <= 0.5 px (see ``downsample``).
        candidate_fraction: see :func:`hough_circles_from_gradients`.
        skip_flat: compute the edges only on the 16 x 16 tiles whose
            neighbourhood's range of values can give a gradient above
            ``low_threshold`` (and their neighbours): the same result, several
            times faster on mostly flat images such as colour-evidence maps;
            images where most tiles are busy take the dense path. Absolute
            thresholds only (ignored with ``relative=True``); one more host
            synchronisation.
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
    r_min, r_max = _check_radius_range(radius_range)
    _check_common(max_circles, min_distance, threshold, polarity, refine, radius_step, candidate_fraction)
    check_number(low_threshold, "low_threshold", minimum=0.0)
    check_number(high_threshold, "high_threshold", minimum=0.0)
    if low_threshold > high_threshold:
        raise ValueError(f"low_threshold must be <= high_threshold, got {low_threshold} > {high_threshold}")
    check_number(sigma, "sigma", minimum=0.0)
    if not isinstance(relative, bool):
        raise TypeError(f"relative must be a bool, got {type(relative).__name__}")
    if not isinstance(skip_flat, bool):
        raise TypeError(f"skip_flat must be a bool, got {type(skip_flat).__name__}")
    check_number(downsample, "downsample", minimum=1, integer=True)
    downsample = int(downsample)
    if downsample > 1:
        if r_min / downsample < 4.0:
            raise ValueError(f"downsample={downsample} is too coarse for r_min={r_min}: r_min / downsample must be "
                             f">= 4 px")
        if relative:
            raise ValueError("downsample > 1 needs absolute thresholds (relative=False): the crops of the fine "
                             "stage have other maxima than the whole image")
    backend = _resolve_backend(input, backend, relative)
    if input.shape[0] == 0:
        dtype = input.dtype if input.dtype in (torch.float32, torch.float64) else torch.float32
        return _empty(0, int(max_circles), dtype, input.device)
    grey = None if downsample > 1 else _edge_grey(input, backend, skip_flat)
    md = r_min if min_distance is None else float(min_distance)
    args = (int(max_circles), float(threshold), polarity, float(low_threshold), float(high_threshold), float(sigma),
            relative, refine, float(radius_step), float(candidate_fraction), skip_flat, backend)
    if downsample == 1:
        return _hough_grey(grey, r_min, r_max, md, *args)
    return _coarse_to_fine(input, downsample, r_min, r_max, md, *args)


def _hough_grey(grey: torch.Tensor, r_min: float, r_max: float, min_distance: float, max_circles: int,
                threshold: float, polarity: str, low_threshold: float, high_threshold: float, sigma: float,
                relative: bool, refine: str, radius_step: float, candidate_fraction: float,
                skip_flat: bool, backend: str) -> HoughResult:
    """:func:`hough_circles` at one resolution on (B >= 1, 1, H, W) float ``grey`` (uint8 for the OpenCV
    backend without ``skip_flat``: see :func:`_edge_grey`; unchecked).

    ``refine="coarse"``: the coarse stage of ``downsample > 1`` (see :func:`_search`); its edge points
    stay at their pixel centres (the fine stage localises the edges again at full resolution).
    """
    unit = unit_edge_strength(float(sigma))
    subpixel = refine != "coarse"
    b, _, h, w = grey.shape
    # edge features in sub-batches of <= EDGE_CHUNK_PIXELS pixels: their
    # temporaries dominate the peak memory; only the sparse edge points are kept
    step = max(1, EDGE_CHUNK_PIXELS // (h * w))
    parts, sizes = [], []
    for i in range(0, b, step):
        part = grey[i:i + step]
        pts = None
        if skip_flat and not relative:
            _check_finite(part)  # the dense path checks inside edge_features
            pts = tiled_edge_points(part, float(low_threshold), float(high_threshold), float(sigma), unit,
                                    subpixel=subpixel)
        if pts is None:
            pts = dense_edge_points(part, float(low_threshold), float(high_threshold), float(sigma), relative, unit,
                                    backend, subpixel)
        parts.append(pts)
        sizes.append(part.shape[0])
    del grey
    pts = _merge(parts, h, w, sizes)
    del parts
    return _search(pts, b, h, w, r_min, r_max, max_circles, min_distance, threshold, polarity, refine,
                   radius_step, candidate_fraction, sigma)


def _resolve_backend(input: torch.Tensor, backend: object, relative: bool) -> str:
    """The edge backend of :func:`hough_circles`: ``"torch"`` or ``"opencv"`` (checked)."""
    check_choice(backend, "backend", BACKENDS)
    if backend == "opencv" and not usable(input, relative):
        if input.device.type != "cpu":
            why = f"CPU tensors, got input on {input.device}"
        elif torch.is_grad_enabled() and input.requires_grad:
            why = "no autograd (it is not differentiable), but input requires grad"
        elif relative:
            why = "absolute thresholds (relative=False)"
        else:
            why = f"uint8 or float32 input, got {str(input.dtype).replace('torch.', '')}"
        raise ValueError(f"backend='opencv' needs {why}; use backend='torch' or 'auto'")
    return resolve(str(backend), input, relative)


def _grey(input: torch.Tensor) -> torch.Tensor:
    """(B, 1, H, W) float grey of a grey or RGB, uint8 or float image (16-bit floats as float32)."""
    from .colour import rgb_to_grey

    grey = rgb_to_grey(input)
    return grey.float() if grey.dtype in (torch.float16, torch.bfloat16) else grey


def _edge_grey(input: torch.Tensor, backend: str, skip_flat: bool) -> torch.Tensor:
    """The (B, 1, H, W) grey the edge points are computed from: uint8 grey as it is where only OpenCV's kernels
    read it (they scale it by 1 / 255 themselves: no float copy), else :func:`_grey`."""
    if backend == "opencv" and not skip_flat and input.dtype == torch.uint8 and input.shape[1] == 1:
        return input
    return _grey(input)


def _coarse_to_fine(input: torch.Tensor, f: int, r_min: float, r_max: float, min_distance: float, max_circles: int,
                    threshold: float, polarity: str, low_threshold: float, high_threshold: float, sigma: float,
                    relative: bool, refine: str, radius_step: float, candidate_fraction: float,
                    skip_flat: bool, backend: str) -> HoughResult:
    """``hough_circles(..., downsample=f)``: detect on the area-averaged image, locate in full-resolution crops.

    The input is downsampled (uint8 as uint8) and cropped before the grey
    conversion: only the small image and the crops are converted (uint8 grey
    not at all for OpenCV's kernels)."""
    # the coarse stage only finds and scores the circles (refine="coarse", see _search); the fine stage
    # localises the edges and fits again at full resolution
    coarse = _hough_grey(_edge_grey(area_downsample(input, f), backend, skip_flat), r_min / f, r_max / f,
                         min_distance / f, max_circles, threshold, polarity, low_threshold, high_threshold, sigma,
                         relative, "coarse", radius_step, candidate_fraction, skip_flat, backend)
    b, k = coarse.valid.shape
    valid = coarse.valid
    circles = to_full_resolution(coarse.circles, f).reshape(b * k, 3)
    score = coarse.score.reshape(b * k)
    idx = valid.reshape(-1).nonzero().squeeze(1)
    if idx.numel() > 0:
        m = 1.5 * f  # the coarse circle is within a fraction of a coarse pixel
        size, lo_r, hi_r = crop_size(circles[idx, 2], m, sigma)
        crop, origin = crops(input, idx // k, circles[idx, :2], size)
        crop = _edge_grey(crop, backend, False)
        fine, fine_score, ok = refine_in_crops(crop, origin, circles[idx], (lo_r, hi_r), m, low_threshold,
                                               high_threshold, sigma, polarity, backend)
        circles = circles.clone()
        circles[idx] = fine
        score = score.clone()
        score[idx] = torch.where(ok, fine_score, score[idx])
        # a circle stays valid only if its final score (the fine one where the fine stage found it) reaches the
        # threshold: clutter that scores just above it at the coarse scale falls below it at full resolution
        valid = valid & (score.detach() >= threshold).view(b, k)
    circles = torch.where(valid.reshape(-1, 1), circles, torch.zeros_like(circles)).view(b, k, 3)
    score = torch.where(valid.reshape(-1), score, torch.zeros_like(score)).view(b, k)
    # sorted by the final score, valid rows first
    order = torch.argsort(torch.where(valid, score.detach(), torch.full_like(score.detach(), -1.0)), dim=1,
                          descending=True)
    return HoughResult(torch.gather(circles, 1, order[..., None].expand(-1, -1, 3)), torch.gather(score, 1, order),
                       torch.gather(valid, 1, order))


class CircleHough(nn.Module):
    """``nn.Module`` form of :func:`hough_circles` (no parameters).

    ``CircleHough(radius_range=(r_min, r_max), **options)(input)`` equals
    ``hough_circles(input, radius_range, **options)``.
    """

    def __init__(self, radius_range: Sequence[float], **options: object) -> None:
        super().__init__()
        self.radius_range = tuple(_check_radius_range(radius_range))
        allowed = {"max_circles", "min_distance", "threshold", "polarity", "low_threshold", "high_threshold",
                   "sigma", "relative", "refine", "radius_step", "candidate_fraction", "skip_flat", "downsample",
                   "backend"}
        unknown = set(options) - allowed
        if unknown:
            raise TypeError(f"CircleHough got unexpected option(s): {', '.join(sorted(unknown))}")
        self.options = dict(options)
        # validate once, on a dummy call's checks
        _check_common(self.options.get("max_circles", 8), self.options.get("min_distance"),
                      self.options.get("threshold", 0.2), self.options.get("polarity", "both"),
                      self.options.get("refine", "fit"), self.options.get("radius_step", 0.5),
                      self.options.get("candidate_fraction", 0.5))
        check_choice(self.options.get("backend", "auto"), "backend", BACKENDS)

    def forward(self, input: torch.Tensor) -> HoughResult:
        return hough_circles(input, self.radius_range, **self.options)  # type: ignore[arg-type]

    def extra_repr(self) -> str:
        opts = ", ".join(f"{k}={v!r}" for k, v in self.options.items())
        return f"radius_range={self.radius_range}" + (f", {opts}" if opts else "")


def _empty(b: int, k: int, dtype: torch.dtype, device: torch.device) -> HoughResult:
    return HoughResult(torch.zeros(b, k, 3, dtype=dtype, device=device), torch.zeros(b, k, dtype=dtype, device=device),
                       torch.zeros(b, k, dtype=torch.bool, device=device))


def _merge(parts: List[EdgePoints], h: int, w: int, sizes: List[int]) -> EdgePoints:
    """Concatenate the edge points of sub-batches (image indices shifted; still sorted by flat pixel index)."""
    if len(parts) == 1:
        return parts[0]
    fields: List[List[torch.Tensor]] = [[] for _ in EdgePoints._fields]
    b0 = 0
    for p, nb in zip(parts, sizes):
        for i, name in enumerate(EdgePoints._fields):
            t = getattr(p, name)
            if name == "batch":
                t = t + b0
            elif name == "flat":
                t = t + b0 * h * w
            fields[i].append(t)
        b0 += nb
    return EdgePoints(*(torch.cat(f) for f in fields))


def locate(pts: EdgePoints, h: int, w: int, c0: torch.Tensor, lo: float, hi: float, sign: float, coarse: bool,
           refine: str, edge_sigma: Optional[float],
           r0: Optional[torch.Tensor] = None) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Stages 4-6 from approximate centres ``c0`` (B, C, 2): radius, fit, score.

    ``coarse``: ``c0`` is only good to about a pixel (a downsampled
    accumulator or a coarser image): two rounds of the fit with wide bands
    first. ``refine``: ``"fit"`` (then the final fit), ``"centroid"`` (no
    fit) or ``"coarse"`` (the wide rounds only: the coarse stage of
    ``downsample > 1``). ``r0`` (B, C): a known approximate radius, instead of
    the radial histogram's. Returns ``(centres (B, C, 2), radii (B, C), scores (B, C))``.
    """
    margin = 4.0 if coarse else 3.0
    win = gather_windows(pts, h, w, c0, lo - margin, hi + margin)
    if r0 is None:
        r0, _ = radial_histogram_radius(win, c0, lo, hi, sign)
    if coarse:
        c0, r0, _ = fit_circle(win, c0, r0, sign, bands=(3.0, 2.0))
    if refine == "fit":
        c1, r1, _ = fit_circle(win, c0, r0, sign)
    else:
        c1, r1 = c0, r0
    if edge_sigma is not None:
        # the gradient-magnitude ridge of a blurred disk lies inside the true
        # edge by about (sigma^2 + 0.5) / (2 r) (0.5: the Sobel's own blur)
        r1 = r1 + (edge_sigma ** 2 + 0.5) / (2.0 * r1.clamp_min(1.0))
    score = circle_support(win, c1, r1, sign, max(8, int(math.ceil(math.pi * (hi + 1.0)))))
    return c1, r1, score


def _search(pts: EdgePoints, b: int, h: int, w: int, r_min: float, r_max: float, k: int, min_distance: float,
            threshold: float, polarity: str, refine: str, radius_step: float, candidate_fraction: float,
            edge_sigma: Optional[float]) -> HoughResult:
    """Stages 1-6 on edge points sorted by flat pixel index (see the module doc).

    ``refine="coarse"`` is the coarse stage of ``downsample > 1``, which only finds and scores the circles
    (the fine stage locates them again): its votes are spaced ``radius_step`` accumulator pixels apart
    (``f * radius_step`` pixels of the downsampled image in a band with an accumulator downsampled by f:
    half an accumulator pixel by default), and the fit stops after its wide rounds.
    ``tools/accuracy_hough.py`` gives the same RMSE as with half-pixel votes and the final fit.
    """
    dtype, dev = pts.x.dtype, pts.x.device
    signs, sign = _SIGNS[polarity]
    n_cand = max(4 * k, k + 16)
    n_keep = 2 * k + 8
    cs, rs, ss, oks = [], [], [], []
    for lo, hi in radius_bands(r_min, r_max):
        f = accumulator_factor(lo) if refine in ("fit", "coarse") else 1
        radii = radius_samples(lo, hi, radius_step * f if refine == "coarse" else radius_step)
        acc = vote_centres(pts, b, h, w, radii, signs, factor=f)
        if f == 1:  # 3x3 box sums, local maxima over 5x5 (see accumulator_peaks)
            full, box, nms = min(3.0, (hi - lo) + 1.0), 3, 2
        else:  # f = 2: the accumulator pixel (2x2 image pixels, bilinear), local maxima over 3x3;
            # ``full`` measured on ideal circles so that scores match those of f = 1
            full, box, nms = min(1.6, 0.75 + 0.6 * (hi - lo)), 1, 1
        xi, yi, sc, alive = accumulator_peaks(acc, n_cand, candidate_fraction * threshold, scale=1.0 / full,
                                              box=box, radius=nms)
        c0 = acc_to_image(centroid3(acc, xi, yi), f)
        del acc
        keep = greedy_min_distance(c0, sc, alive, max(0.0, min_distance - 2.0))
        top_s, top = torch.topk(torch.where(keep, sc, torch.full_like(sc, -1.0)), min(n_keep, sc.shape[1]), dim=1)
        alive = top_s > 0
        if dev.type == "cpu":
            # the live candidates come first (sorted by score): the others are never valid, so only as many
            # columns as the image with the most live ones are located (a host synchronisation: free on CPU,
            # a stall on an accelerator, where the padded columns cost less)
            n_live = max(1, int(alive.sum(1).max())) if alive.numel() else 1
            top, alive = top[:, :n_live], alive[:, :n_live]
        c0 = torch.gather(c0, 1, top[..., None].expand(-1, -1, 2))
        c1, r1, score = locate(pts, h, w, c0, lo, hi, sign, f > 1, refine, edge_sigma)
        ok = alive & (score >= threshold) & (r1 >= lo - 1.0) & (r1 <= hi + 1.0)
        ok = ok & torch.isfinite(c1).all(-1) & torch.isfinite(r1)
        cs.append(c1)
        rs.append(r1)
        ss.append(score)
        oks.append(ok)
    c = torch.cat(cs, 1)
    r = torch.cat(rs, 1)
    s = torch.cat(ss, 1)
    ok = torch.cat(oks, 1)
    keep = greedy_min_distance(c, s, ok, min_distance)
    n = c.shape[1]
    kk = min(k, n)
    top_s, top = torch.topk(torch.where(keep, s.detach(), torch.full_like(s.detach(), -1.0)), kk, dim=1)
    valid = torch.gather(keep, 1, top)
    circles = torch.cat([torch.gather(c, 1, top[..., None].expand(-1, -1, 2)), torch.gather(r, 1, top)[..., None]], -1)
    score = torch.gather(s, 1, top)
    circles = torch.where(valid[..., None], circles, torch.zeros_like(circles))
    score = torch.where(valid, score, torch.zeros_like(score))
    if kk < k:
        pad = _empty(b, k - kk, dtype, dev)
        circles = torch.cat([circles, pad.circles], 1)
        score = torch.cat([score, pad.score], 1)
        valid = torch.cat([valid, pad.valid], 1)
    return HoughResult(circles, score, valid)
