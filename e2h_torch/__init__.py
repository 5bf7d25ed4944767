"""e2h_torch: eye-to-hand camera pose drift detection and correction.

The pipeline, one module per stage::

    filters (hybrid median) -> edges (Canny) -> hough (circles)
        -> fiducial (red/blue disks) -> pose (reference, correction)

Every op takes batched tensors, (B, C, H, W) images or (T, ...) series, and
runs on any torch device.
"""
from __future__ import annotations

from .colour import rgb_to_grey
from .filters import HybridMedianBlur, hybrid_median_blur

__all__ = [
    "HybridMedianBlur",
    "hybrid_median_blur",
    "rgb_to_grey",
]

__version__ = "0.1.0"
