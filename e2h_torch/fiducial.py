"""Stage 4: the red/blue fiducial, per frame.

:class:`FiducialDetector` turns frames (T, 3, H, W) into the target's pose:

1. *coarse*: the frames area-averaged by ``downsample`` (uint8 stays uint8),
   then the hybrid median filter at that resolution (a ninth of the work
   at the default downsample 3);
2. colour evidence of red and blue ink (:func:`~e2h_torch.colour.colour_evidence`,
   chromaticity based, so intensity changes of the light do not move it);
3. Canny edges of each evidence map and the two-stage circular Hough
   transform (``polarity="bright"``: the ink is the bright side); per frame
   and colour, the best-scoring circle is the disk, if its score (about the
   visible fraction of its perimeter) reaches ``min_score``;
4. *fine*: a crop around each coarse circle at full resolution, batched over
   all frames and both colours, hybrid-median filtered with a margin of the
   filter's radius (so it equals the crop of the full-resolution filtered
   frame, replicate border included); Canny edges of the crop's luma (``refine_on=
   "luma"``, the sharpest signal: chroma is subsampled by video codecs) or of
   its colour evidence (``"colour"``), and a least-squares circle fit to its
   edge points started from the coarse circle (no voting), accepted within
   ``fine_radius_margin`` of the coarse centre and radius, gives the
   sub-pixel centre and radius (the coarse circle is kept otherwise);
   with ``shape="ellipse"`` (the default) an ellipse fit instead
   (:func:`~e2h_torch.ellipse.fit_ellipse`, see ``_ellipse_refine``): disks
   seen by a tilted camera image as ellipses, and a fit that does not match
   the edges (residual, axis ratio, centre standard error, arc coverage, or
   too far from the coarse circle) reports the disk missing;
5. ``theta_deg = atan2(y_red - y_blue, x_red - x_blue)`` in degrees.

``coarse_to_fine=False`` runs steps 1-3 at full resolution (``downsample`` is
ignored; the filter runs once on the whole frame); step 4 is the same. Missing disks have NaN coordinates, radius and
score 0 and ``found`` False; ``theta_deg`` is NaN unless both are found.

Conventions: x = column, y = row, pixels, the top-left pixel's centre is (0, 0).
"""
from __future__ import annotations

import contextlib
import math
import warnings
from typing import Any, Mapping, NamedTuple, Optional, Sequence, Tuple

import torch
from torch import nn
from torch.profiler import record_function

from . import _backends
from ._checks import (IMAGE_DTYPES, check_bool, check_choice, check_image, check_not_meta, check_number,
                      check_odd_kernel_size, check_radius_range, check_thresholds)
from .config import MIN_COARSE_RADIUS
from ._ellipse_refine import blob_circles, locate_ellipses_in_crops
from ._hough_refine import locate_in_crops, to_full_resolution
from .colour import evidence_maps, rgb_to_grey, to_float_image
from .filters import area_downsample, hybrid_median_blur
from .hough import hough_circles

__all__ = ["FiducialResult", "FiducialDetector", "ColourSegmenter"]

COLOURS = ("red", "blue")
#: The fine stage's shapes (``FiducialDetector(shape=...)``).
SHAPES = ("ellipse", "circle")
#: With ``shape="ellipse"`` the coarse stage proposes circles scoring from this fraction of ``min_score``: the
#: circle through a disk seen at 50 degrees of tilt (axis ratio 0.64) meets only 0.5-0.65 of its perimeter
#: within a coarse pixel; the ellipse fit then decides whether the disk is found.
ELLIPSE_PROPOSAL = 0.7
#: Frames per sub-batch of the coarse stage on CPU: larger batches are split, as its
#: whole-frame intermediates then stay in cache. The fine stage runs once on the crops
#: of the whole batch (its cost is mostly per operation, not per crop).
CPU_CHUNK = 8


class _Coarse(NamedTuple):
    """The coarse stage's proposals for the 2T disks (frame i: rows 2i red, 2i + 1 blue), full-resolution px."""

    circles: torch.Tensor  # (2T, 3) x, y, r
    found: torch.Tensor  # (2T,) bool
    score: torch.Tensor  # (2T,)
    start: torch.Tensor  # (2T, 3) the ellipse fit's start circles (blob moments; ``circles`` where not found)
    filtered: Optional[torch.Tensor]  # (T, 3, H, W) the filtered frames where the coarse stage ran at full size


class FiducialResult(NamedTuple):
    """Per-frame pose of the target (T frames; index 0 = red, 1 = blue).

    Attributes:
        red: (T, 2) centre (x, y) of the red disk, px; NaN if not found.
        blue: (T, 2) centre of the blue disk, px; NaN if not found.
        radius: (T, 2) radii (red, blue), px; NaN if not found.
        theta_deg: (T,) ``atan2(y_red - y_blue, x_red - x_blue)`` in degrees,
            NaN unless both disks are found.
        found: (T, 2) bool.
        score: (T, 2) detection score (about the visible fraction of the
            perimeter times the ink's contrast); 0 if not found.
        axes: (T, 2, 2) semi-axes (a, b) of the imaged disks (red, blue),
            px, ``a >= b``; NaN if not found. ``radius`` is ``sqrt(a b)``.
        angle_deg: (T, 2) angle of the major axis from +x towards +y,
            degrees in (-90, 90] (0 for a circle, and with ``shape="circle"``);
            NaN if not found.
    """

    red: torch.Tensor
    blue: torch.Tensor
    radius: torch.Tensor
    theta_deg: torch.Tensor
    found: torch.Tensor
    score: torch.Tensor
    axes: torch.Tensor
    angle_deg: torch.Tensor


class ColourSegmenter(nn.Module):
    """Red and blue ink evidence with learnable parameters.

    Args:
        red, blue: ``{"threshold": ..., "softness": ...}`` of
            :func:`~e2h_torch.colour.colour_evidence` per colour.
        min_brightness: brightness below which colour is not trusted.

    Shape:
        - Input: (B, 3, H, W) RGB, uint8 or float in [0, 1].
        - Output: (B, 2, H, W) evidence of red (channel 0) and blue (channel 1).
    """

    def __init__(self, red: Optional[Mapping[str, float]] = None, blue: Optional[Mapping[str, float]] = None,
                 min_brightness: float = 0.06) -> None:
        super().__init__()
        red = dict(red or {"threshold": 0.2, "softness": 0.04})
        blue = dict(blue or {"threshold": 0.2, "softness": 0.04})
        for name, p in (("red", red), ("blue", blue)):
            check_number(p.get("threshold"), f"{name}.threshold", minimum=0.0)
            check_number(p.get("softness"), f"{name}.softness", minimum=0.0, strict=True)
        check_number(min_brightness, "min_brightness", minimum=0.0, strict=True)
        self.threshold = nn.Parameter(torch.tensor([float(red["threshold"]), float(blue["threshold"])]))
        # Softness is kept positive through its logarithm.
        self.log_softness = nn.Parameter(torch.log(torch.tensor([float(red["softness"]), float(blue["softness"])])))
        self.register_buffer("min_brightness", torch.tensor(float(min_brightness)))

    def forward(self, input: torch.Tensor) -> torch.Tensor:
        check_image(input, "input", dtypes=IMAGE_DTYPES, channels=(3,))
        soft = self.log_softness.exp()
        return evidence_maps(input, COLOURS, self.threshold.unbind(), soft.unbind(), float(self.min_brightness))


class FiducialDetector(nn.Module):
    """Red and blue disks in frames, batched over time.

    Args:
        radius_range: (r_min, r_max) disk radius in pixels at full resolution.
        kernel_size: hybrid median window (odd >= 3), or 0 for no filter.
        coarse_to_fine: detect on a downsampled frame, refine in full-resolution crops.
        downsample: the coarse stage's factor (integer >= 1). The default 3
            was measured with the default ``radius_range`` (coarse radii from
            5 px; ``tools/accuracy_tracker.py``: the same centre RMSE to 4
            digits as 2, 124-143 against 84-111 frames per second); for
            smaller disks keep ``r_min / downsample`` at 5 px or more.
        min_score: minimum Hough score of a disk (about the visible fraction
            of its perimeter); below it the disk is reported missing. With
            ``shape="ellipse"`` the coarse stage proposes disks from
            :data:`ELLIPSE_PROPOSAL` times it (a circle meets a narrow ellipse
            on part of its perimeter only) and ``min_arc`` applies to the fit.
        refine_on: ``"luma"`` or ``"colour"`` (which image the fine circle fit uses).
        fine_radius_margin: the fine stage's fit is accepted within this
            many pixels of the coarse centre and radius (for an ellipse:
            plus half the difference of its axes).
        shape: ``"ellipse"`` (the fine stage fits an ellipse: disks seen at
            a slant, the circle its special case) or ``"circle"``.
        min_axis_ratio: ``shape="ellipse"``: the smallest accepted ``b / a``
            (0.6 is a disk seen at about 53 degrees of tilt); a narrower
            fit reports the disk missing.
        max_fit_rms_px: ``shape="ellipse"``: the largest accepted RMS
            distance (Sampson) of the edge points from the fitted ellipse, px.
        max_centre_se_px: ``shape="ellipse"``: the largest accepted standard
            error of the fitted centre (from the residual scatter), px.
        min_arc: ``shape="ellipse"``: the smallest fraction of the
            ellipse's perimeter (36 sectors) that its edge points must cover.
        sigma: Gaussian sigma (px) of the edge detector, at each stage's resolution.
        low_threshold, high_threshold: Canny thresholds on the evidence maps
            (evidence per pixel).
        luma_low_threshold, luma_high_threshold: Canny thresholds on luma in
            the fine stage (intensity per pixel).
        segmenter: a :class:`ColourSegmenter` (default parameters if None).

    Shape:
        - Input: (T, 3, H, W) RGB frames, uint8 or float in [0, 1], any device.
          On CPU, the coarse stage of batches of more than :data:`CPU_CHUNK`
          frames runs in sub-batches of that size (the same values; their
          intermediates then stay in cache), the fine stage on the whole batch.
        - Output: :class:`FiducialResult` with tensors on the input's device.

    With autograd on (the default grad mode), a call records the operations
    that depend on the segmenter's parameters and on float frames that require
    grad. Under ``torch.no_grad()`` it runs in ``torch.inference_mode()``
    inside (less bookkeeping for each of its many small operations) and
    returns ordinary tensors; under ``torch.inference_mode()`` it returns
    inference tensors.
    """

    def __init__(
        self,
        radius_range: Sequence[float] = (15.0, 35.0),
        *,
        kernel_size: int = 5,
        coarse_to_fine: bool = True,
        downsample: int = 3,
        min_score: float = 0.45,
        refine_on: str = "luma",
        fine_radius_margin: float = 3.0,
        shape: str = "ellipse",
        min_axis_ratio: float = 0.55,
        max_fit_rms_px: float = 0.3,
        max_centre_se_px: float = 0.25,
        min_arc: float = 0.45,
        sigma: float = 1.0,
        low_threshold: float = 0.05,
        high_threshold: float = 0.12,
        luma_low_threshold: float = 0.02,
        luma_high_threshold: float = 0.05,
        segmenter: Optional[ColourSegmenter] = None,
    ) -> None:
        super().__init__()
        r_min, r_max = check_radius_range(radius_range)
        if kernel_size != 0:
            check_odd_kernel_size(kernel_size, "kernel_size")
        check_number(downsample, "downsample", minimum=1, integer=True)
        check_number(min_score, "min_score", minimum=0.0)
        check_choice(refine_on, "refine_on", ("luma", "colour"))
        check_number(fine_radius_margin, "fine_radius_margin", minimum=0.0, strict=True)
        check_choice(shape, "shape", SHAPES)
        check_number(min_axis_ratio, "min_axis_ratio", minimum=0.0, strict=True, maximum=1)
        check_number(max_fit_rms_px, "max_fit_rms_px", minimum=0.0, strict=True)
        check_number(max_centre_se_px, "max_centre_se_px", minimum=0.0, strict=True)
        check_number(min_arc, "min_arc", minimum=0.0, maximum=1)
        check_number(sigma, "sigma", minimum=0.0)
        check_thresholds(low_threshold, high_threshold)
        check_thresholds(luma_low_threshold, luma_high_threshold, "luma_low_threshold", "luma_high_threshold")
        check_bool(coarse_to_fine, "coarse_to_fine")
        if coarse_to_fine and r_min / downsample < MIN_COARSE_RADIUS:
            raise ValueError(f"downsample={downsample} is too coarse for radius_range r_min={r_min:g}: the coarse "
                             f"stage's smallest radius r_min / downsample must be >= {MIN_COARSE_RADIUS:g} px (at "
                             f"most downsample {max(1, int(r_min // MIN_COARSE_RADIUS))})")
        self.radius_range = (r_min, r_max)
        self._warned: set = set()
        self.kernel_size = kernel_size
        self.coarse_to_fine = coarse_to_fine
        self.downsample = int(downsample) if coarse_to_fine else 1
        self.min_score = float(min_score)
        self.refine_on = refine_on
        self.fine_radius_margin = float(fine_radius_margin)
        self.shape = shape
        self.min_axis_ratio = float(min_axis_ratio)
        self.max_fit_rms_px = float(max_fit_rms_px)
        self.max_centre_se_px = float(max_centre_se_px)
        self.min_arc = float(min_arc)
        self.sigma = float(sigma)
        self.low_threshold, self.high_threshold = float(low_threshold), float(high_threshold)
        self.luma_low_threshold, self.luma_high_threshold = float(luma_low_threshold), float(luma_high_threshold)
        self.segmenter = segmenter if segmenter is not None else ColourSegmenter()

    @classmethod
    def from_config(cls, config: Mapping[str, Any]) -> "FiducialDetector":
        """Build from a config dict (see :mod:`e2h_torch.config`)."""
        f = dict(config["fiducial"])
        seg = config["colour"]
        segmenter = ColourSegmenter(seg["red"], seg["blue"], seg["min_brightness"])
        return cls(tuple(f.pop("radius_range")), kernel_size=config["filter"]["kernel_size"], segmenter=segmenter, **f)

    def extra_repr(self) -> str:
        return (f"radius_range={self.radius_range}, kernel_size={self.kernel_size}, "
                f"coarse_to_fine={self.coarse_to_fine}, downsample={self.downsample}, refine_on={self.refine_on!r}, "
                f"shape={self.shape!r}")

    def forward(self, frames: torch.Tensor) -> FiducialResult:
        check_image(frames, "frames", dtypes=IMAGE_DTYPES, channels=(3,))
        check_not_meta(frames, "frames")
        if not torch.is_grad_enabled() and not torch.is_inference_mode_enabled() and not torch.compiler.is_compiling():
            # under no_grad nothing is recorded either way: inference mode also skips the version counters and
            # views' bookkeeping of the call's thousands of small operations.
            # The outputs are copied out of it: ordinary tensors, usable with autograd afterwards.
            with torch.inference_mode():
                result = self._detect(frames)
            return FiducialResult(*(v.clone() for v in result))
        return self._detect(frames)

    def _detect(self, frames: torch.Tensor) -> FiducialResult:
        """:meth:`forward` on checked ``frames``."""
        t, _, h, w = frames.shape
        dev = frames.device
        fdt = torch.float64 if frames.dtype == torch.float64 else torch.float32
        if t == 0:
            z2 = torch.zeros(0, 2, dtype=fdt, device=dev)
            return FiducialResult(z2, z2.clone(), z2.clone(), torch.zeros(0, dtype=fdt, device=dev),
                                  torch.zeros(0, 2, dtype=torch.bool, device=dev), z2.clone(),
                                  torch.zeros(0, 2, 2, dtype=fdt, device=dev), z2.clone())
        radii = self.radii_for(h, w)
        if frames.is_floating_point() and frames.dtype != fdt:
            frames = frames.to(fdt)
        eager_cpu = dev.type == "cpu" and not torch.compiler.is_compiling()
        # on CPU, OpenCV's pool at one thread for the whole call (its kernels run one image per worker of
        # _backends.map_images, and each change of its thread count restarts its threads), and threads by the
        # frames' size (_backends.threads_by_size), the torch threads counted on one coarse sub-batch (the most
        # one of its operations holds): one for 720p or 1080p frames, two for eight 4K frames
        scope = contextlib.ExitStack()
        if eager_cpu:
            scope.enter_context(_backends.opencv_per_image())
            scope.enter_context(_backends.threads_by_size(frames, torch_frames=CPU_CHUNK))
        with scope:
            if eager_cpu and t > CPU_CHUNK:
                # on CPU, coarse sub-batches whose intermediates stay in cache (each frame's proposals are
                # independent of the others in its batch: the same values, tested)
                parts = [self._coarse(frames[i : i + CPU_CHUNK], fdt, radii) for i in range(0, t, CPU_CHUNK)]
                coarse = _Coarse(*(None if v[0] is None else torch.cat(v) for v in zip(*parts)))
            else:
                coarse = self._coarse(frames, fdt, radii)
            return self._fine(frames, coarse, fdt)

    def radii_for(self, height: int, width: int) -> Tuple[float, float]:
        """``radius_range`` bounded by a frame of ``height`` x ``width`` px: r_max at most half its smaller side.

        Raises:
            ValueError: the frame is too small for ``r_min`` (its smaller side below ``2 * r_min``).
        """
        r_min, r_max = self.radius_range
        bound = min(height, width) / 2.0
        if r_min > bound:
            raise ValueError(f"frames of {width}x{height} px are too small for radius_range r_min = {r_min:g} px: "
                             f"a disk of that radius needs frames of at least {math.ceil(2 * r_min)} px on each side")
        if r_max > bound:
            if (height, width) not in self._warned:
                self._warned.add((height, width))
                warnings.warn(f"radius_range r_max = {r_max:g} px is more than half the {width}x{height} px frame; "
                              f"disks up to {bound:g} px are searched", stacklevel=3)
            r_max = bound
        return r_min, r_max

    def _coarse(self, frames: torch.Tensor, fdt: torch.dtype, radii: Tuple[float, float]) -> _Coarse:
        """Steps 1-3 on (T, 3, H, W) ``frames``: the proposals of both colours of every frame."""
        t = frames.shape[0]
        r_min, r_max = radii
        k = self.kernel_size
        # The filter on the area-downsampled frames (a quarter of the work at downsample 2), then both
        # colours of all frames in one batch (2T, 1, h, w).
        f = self.downsample
        with record_function("e2h.fiducial.downsample"):
            small = area_downsample(frames, f)
        with record_function("e2h.fiducial.filter"):
            small = hybrid_median_blur(small, k) if k else small
        with record_function("e2h.fiducial.colour"):
            evidence = self.segmenter(small if small.dtype == torch.uint8 else small.to(fdt))  # (T, 2, h, w)
        ev = evidence.reshape(2 * t, 1, *evidence.shape[-2:])
        threshold = self.min_score * (ELLIPSE_PROPOSAL if self.shape == "ellipse" else 1.0)
        with record_function("e2h.fiducial.coarse_hough"):
            # evidence maps are flat away from the ink: edges only where they can be (same result)
            res = hough_circles(ev, (r_min / f, r_max / f), max_circles=2, threshold=threshold, polarity="bright",
                                low_threshold=self.low_threshold, high_threshold=self.high_threshold,
                                sigma=self.sigma, skip_flat=True)
        circles, score, valid = res
        best = to_full_resolution(circles[:, 0], f)  # (2T, 3)
        found = valid[:, 0] & (score[:, 0] >= threshold)
        start = best
        if self.shape == "ellipse":
            with record_function("e2h.fiducial.ellipse_start"):
                idx = found.nonzero().squeeze(1)
                if idx.numel() > 0:
                    start = best.clone()
                    start[idx] = blob_circles(ev, idx, circles[idx, 0], f, self.min_axis_ratio).to(best.dtype)
        return _Coarse(best, found, score[:, 0], start, small if f == 1 else None)

    @record_function("e2h.fiducial.fine")
    def _fine(self, frames: torch.Tensor, coarse: _Coarse, fdt: torch.dtype) -> FiducialResult:
        """Steps 4-5: the coarse proposals located in full-resolution crops of (T, 3, H, W) ``frames``."""
        t = frames.shape[0]
        k = self.kernel_size
        f = self.downsample
        best, found, best_score = coarse.circles, coarse.found, coarse.score
        # (2T, 5) cx, cy, a, b, angle_deg: the coarse circle until the fine stage locates it
        shape = torch.cat([best, best[:, 2:], torch.zeros_like(best[:, :1])], 1)

        # Full-resolution crops around the coarse circles that were found, filtered here: with a margin of the
        # filter's radius, the filtered crop equals the crop of the filtered frame (replicate border included).
        idx = found.nonzero().squeeze(1)
        if idx.numel() > 0:
            if self.refine_on == "luma":
                polarity, lo, hi = "both", self.luma_low_threshold, self.luma_high_threshold
            else:
                polarity, lo, hi = "bright", self.low_threshold, self.high_threshold
            # the frames were filtered at full resolution already where f == 1
            source, pad = (coarse.filtered, 0) if coarse.filtered is not None else (frames, k // 2)
            prepare = (lambda crop: self._fine_image(crop, idx, pad, f, fdt))
            shape = shape.clone()
            if self.shape == "circle":
                # The coarse stage decided what is found; the fine circle fit only locates it.
                refined, _, _ = locate_in_crops(source, idx // 2, best[idx], self.fine_radius_margin, self.sigma,
                                                lo, hi, polarity, pad=pad, prepare=prepare)
                shape[idx] = torch.cat([refined, refined[:, 2:], torch.zeros_like(refined[:, :1])], 1)
            else:
                # The coarse stage proposes; a disk is found only where the ellipse matches its edges.
                loc = locate_ellipses_in_crops(
                    source, idx // 2, best[idx], margin=self.fine_radius_margin, sigma=self.sigma, low=lo, high=hi,
                    polarity=polarity, min_axis_ratio=self.min_axis_ratio, max_rms_px=self.max_fit_rms_px,
                    max_centre_se_px=self.max_centre_se_px, min_arc=self.min_arc, pad=pad, prepare=prepare,
                    start=coarse.start[idx])
                shape[idx] = loc.params.to(shape.dtype)
                found = found.clone()
                found[idx] = loc.ok

        nan = torch.full_like(shape, float("nan"))
        shape = torch.where(found[:, None], shape, nan).view(t, 2, 5)
        found = found.view(t, 2)
        sc = torch.where(found.view(-1), best_score, torch.zeros_like(best_score)).view(t, 2)
        red, blue = shape[:, 0, :2], shape[:, 1, :2]
        # atan2 of safe values, then NaN where a disk is missing: NaN must not
        # enter atan2, or its backward turns the masked zero gradient into NaN.
        both = found.all(dim=1)
        d = torch.where(both[:, None], red - blue, torch.ones_like(red))
        theta = torch.rad2deg(torch.atan2(d[:, 1], d[:, 0]))
        theta = torch.where(both, theta, torch.full_like(theta, float("nan")))
        axes = shape[:, :, 2:4]
        radius = axes[..., 0] if self.shape == "circle" else torch.sqrt(axes[..., 0] * axes[..., 1])
        return FiducialResult(red, blue, radius, theta, found, sc, axes, shape[:, :, 4])

    def _fine_image(self, crop: torch.Tensor, idx: torch.Tensor, pad: int, f: int, fdt: torch.dtype) -> torch.Tensor:
        """The (N, 1, S, S) image of the fine fit from (N, 3, S + 2 pad, S + 2 pad) crops of the colours ``idx``:
        filtered (unless the frames were, ``f == 1``), then the luma or the colour's evidence."""
        k = self.kernel_size
        if f != 1 and k:
            crop = hybrid_median_blur(crop, k)[..., pad : crop.shape[-2] - pad, pad : crop.shape[-1] - pad]
        crop = to_float_image(crop, fdt)
        if self.refine_on == "luma":
            return rgb_to_grey(crop)
        ev = self.segmenter(crop)
        colour = (idx % 2).view(-1, 1, 1, 1)
        return torch.where(colour == 0, ev[:, 0:1], ev[:, 1:2])
