"""e2h_torch: eye-to-hand camera pose drift detection and correction.

The pipeline, one module per stage::

    filters (hybrid median) -> edges (Canny) -> hough (circles)
        -> fiducial (red/blue disks) -> tracking (Track per video)
        -> pose (time alignment, reference, correction) -> report

Every op takes batched tensors, (B, C, H, W) images or (T, ...) series, and
runs on any torch device.

The names below load their module on first use (``e2h_torch.canny`` imports
``e2h_torch.edges``), so that ``import e2h_torch`` and the command line's
``--help`` do not pay for torch and the stages they do not touch.
"""
from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any, Dict, List, Tuple

from . import _threads  # noqa: F401  (first: OpenMP's wait policy is read when torch loads)
from . import _allocator  # noqa: F401  (glibc malloc thresholds; see its docstring)

__version__ = "0.1.0"

#: Public names of the package, per module that defines them.
_EXPORTS: Dict[str, Tuple[str, ...]] = {
    "calibration": ("Calibration",),
    "changes": ("CameraChange", "OnlineChangeDetector", "detect_changes"),
    "colour": ("chromaticity", "colour_evidence", "rgb_to_grey"),
    "edges": ("Canny", "EdgeFeatures", "canny", "edge_features", "hysteresis", "non_maximum_suppression",
              "sobel_gradients"),
    "filters": ("AreaDownsample", "GaussianBlur", "HybridMedianBlur", "area_downsample", "gaussian_blur",
                "hybrid_median_blur"),
    "fiducial": ("ColourSegmenter", "FiducialDetector", "FiducialResult"),
    "geometry": ("apply_rigid", "rigid_from_pairs"),
    "hough": ("CircleHough", "HoughResult", "hough_circles", "hough_circles_from_gradients"),
    "pipeline": ("CameraCorrection", "CorrectionOutput"),
    "pose": ("PoseResult", "ReferencePose", "correct_points", "estimate_offset", "pose_errors", "warp_frames"),
    "report": ("CorrectionReport", "run_correction"),
    "track": ("Track",),
    "tracking": ("track_video",),
}
_MODULE_OF: Dict[str, str] = {name: module for module, names in _EXPORTS.items() for name in names}

__all__ = sorted(_MODULE_OF)

if TYPE_CHECKING:  # the same names for type checkers and IDEs, which do not run __getattr__
    from .calibration import Calibration
    from .changes import CameraChange, OnlineChangeDetector, detect_changes
    from .colour import chromaticity, colour_evidence, rgb_to_grey
    from .edges import (Canny, EdgeFeatures, canny, edge_features, hysteresis, non_maximum_suppression,
                        sobel_gradients)
    from .fiducial import ColourSegmenter, FiducialDetector, FiducialResult
    from .filters import AreaDownsample, GaussianBlur, HybridMedianBlur, area_downsample, gaussian_blur, hybrid_median_blur
    from .geometry import apply_rigid, rigid_from_pairs
    from .hough import CircleHough, HoughResult, hough_circles, hough_circles_from_gradients
    from .pipeline import CameraCorrection, CorrectionOutput
    from .pose import PoseResult, ReferencePose, correct_points, estimate_offset, pose_errors, warp_frames
    from .report import CorrectionReport, run_correction
    from .track import Track
    from .tracking import track_video


def __getattr__(name: str) -> Any:
    module = _MODULE_OF.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{module}", __name__), name)
    globals()[name] = value
    return value


def __dir__() -> List[str]:
    return sorted(set(globals()) | set(__all__))
