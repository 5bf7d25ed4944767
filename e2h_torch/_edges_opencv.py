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

from typing import List, Optional

import numpy as np
import torch

from . import _backends
from ._canny_opencv import as_taps, gradient_scale, opencv_rule, sobel_canny
from ._checks import check_finite
from ._hough_vote import EdgePoints, edge_points, get_edge_features, points_at
from .colour import to_float_image
from .filters import gaussian_taps

_backends.register_opencv_rule("edge_points", opencv_rule)


def dense_edge_points(grey: torch.Tensor, low: float, high: float, sigma: float, relative: bool, unit: float,
                      backend: str, subpixel: bool = True) -> EdgePoints:
    """Edge points of (B, 1, H, W) float or uint8 ``grey`` by the torch ops or OpenCV's kernels.

    ``backend``: ``"torch"`` or ``"opencv"`` (resolved by the caller, see
    :func:`e2h_torch._backends.resolve`). uint8 stands for its values / 255:
    OpenCV's kernels scale it themselves (no float copy, and no finiteness or
    range pass); the torch ops get the float image. ``subpixel`` False: the
    points stay at their pixel centres (no log-parabola offset). Non-finite
    input raises ``ValueError`` on either path.
    """
    return _backends.registered("edge_points", backend)(grey, low, high, sigma, relative, unit, subpixel)


@_backends.register_kernel("edge_points", "torch")
def _torch_edge_points(grey: torch.Tensor, low: float, high: float, sigma: float, relative: bool, unit: float,
                       subpixel: bool) -> EdgePoints:
    if grey.dtype == torch.uint8:
        grey = to_float_image(grey)
    mag, edges, gx, gy = get_edge_features(grey, low, high, sigma, relative, True)
    return edge_points(mag, gx, gy, edges, unit=unit, subpixel=subpixel)


@_backends.register_kernel("edge_points", "opencv")
def _opencv_dense_edge_points(grey: torch.Tensor, low: float, high: float, sigma: float, relative: bool,
                              unit: float, subpixel: bool) -> EdgePoints:
    if grey.dtype != torch.uint8:
        check_finite(grey, "input")
        grey = grey.float()
    q = gradient_scale(grey, low, high)
    return opencv_edge_points(grey, low, high, gaussian_taps(sigma) if sigma > 0 else None, unit, q,
                              subpixel=subpixel)


def opencv_edge_points(grey: torch.Tensor, low: float, high: float, taps: Optional[List[float]], unit: float,
                       q: float, *, subpixel: bool = True) -> EdgePoints:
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

    Returns:
        :class:`~e2h_torch._hough_vote.EdgePoints` sorted by flat pixel
        index, float32.
    """
    cv2 = _backends.cv2()
    b, _, h, w = grey.shape
    g = grey.detach().reshape(b, h, w).contiguous().numpy()
    sx = np.empty((b, h, w), np.float32)  # Sobel sums (8 x the derivative), float
    sy = np.empty((b, h, w), np.float32)
    scale = 1.0 / 255.0 if grey.dtype == torch.uint8 else 1.0
    k = as_taps(taps)
    # thresholds in int16 units: the magnitude is the Sobel sum / 8
    lo_c, hi_c = 8.0 * low * q, 8.0 * high * q
    per_image: List[Optional[np.ndarray]] = [None] * b

    def image(i: int) -> None:
        edges = sobel_canny(g[i], k, scale, q, lo_c, hi_c, sx[i], sy[i])
        xy = cv2.findNonZero(edges)  # (N, 1, 2) x, y; row-major
        if xy is not None:
            per_image[i] = xy.reshape(-1, 2)

    _backends.map_images(image, b)
    owners = [i for i, xy in enumerate(per_image) if xy is not None]
    found = [per_image[i] for i in owners]
    if found:
        xy_t = torch.from_numpy(np.concatenate(found)).long()
        counts = torch.tensor([len(f) for f in found])
        batch = torch.repeat_interleave(torch.tensor(owners), counts)
    else:
        xy_t = torch.zeros(0, 2, dtype=torch.long)
        batch = torch.zeros(0, dtype=torch.long)
    xi, yi = xy_t[:, 0].contiguous(), xy_t[:, 1].contiguous()
    flat = (batch * h + yi) * w + xi
    # positions, directions and weights from the float gradients (as the torch path's, up to float rounding)
    return points_at(None, torch.from_numpy(sx).view(-1), torch.from_numpy(sy).view(-1), flat, w, batch, flat, xi, yi,
                     h, w, unit=unit, subpixel=subpixel, grad_scale=0.125)
