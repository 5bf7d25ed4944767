"""Canny edges with OpenCV's kernels: the CPU inference kernel of :func:`e2h_torch.edges.edge_features`.

Image by image: ``cv2.sepFilter2D`` (the Gaussian), ``cv2.Sobel`` and
``cv2.Canny`` on int16 Sobel sums, which runs non-maximum suppression (NMS),
the two thresholds and hysteresis in one pass. The int16 sums are the float
Sobel sums rounded to ``1 / q`` (:func:`gradient_scale`); for uint8 grey
without smoothing they are ``cv2.Sobel``'s exact integer sums of 0..255. The
same per-image step (:func:`sobel_canny`) serves the circle Hough transform's
OpenCV edge points (``_edges_opencv``).

How the outputs compare with the torch kernel (tested in
``tests/test_canny_opencv.py``):

* ``edges``: ``cv2.Canny``'s. It keeps a pixel on a diagonal only when it is
  strictly greater than both neighbours (the torch kernel: greater or equal
  to the lower one), quantises the direction in fixed point, and sees the
  Sobel sums rounded to ``1 / q`` (exact for uint8 grey without smoothing).
  The masks differ only at such ties: under 0.1 % of the pixels of smooth and
  noisy frames.
* ``magnitude``: the L2 gradient magnitude on the **edge** pixels, 0
  elsewhere (the torch kernel keeps it on the whole NMS ridge, weak pixels
  below the low threshold included: ``cv2.Canny`` does not give that ridge).
  Where both keep a pixel the values agree to float rounding (relative
  1e-5, tested; 6e-6 measured).
* ``gx``, ``gy``: ``cv2.Sobel``'s float derivatives, equal to float rounding.

Not differentiable (NumPy arrays); CPU tensors only. Private to
:mod:`e2h_torch.edges`, and shared with ``_edges_opencv``.
"""
from __future__ import annotations

from typing import List, Optional, Tuple

import numpy as np
import torch

from . import _backends
from .colour import rgb_to_grey
from .filters import gaussian_taps

#: The largest fixed-point scale of the int16 gradients: for images within
#: [0, 1] a Sobel sum is at most 4, and 4 * 8000 = 32 000 < 32 767.
_Q_MAX = 8000.0
_INT16_SUM = 32000.0
#: cv2.Canny clips its L2 thresholds at 32 767 (in the int16 units).
_MAX_THRESHOLD = 32767.0
#: From the Sobel sums of a 0..255 image to derivatives of its [0, 1] image.
_U8_SCALE = 1.0 / (8.0 * 255.0)


def opencv_rule(x: torch.Tensor, relative: bool) -> Optional[str]:
    """Why OpenCV's edge kernels do not apply to images ``x``, or None (the rule of ``edge_features`` and
    ``edge_points``)."""
    if x.device.type != "cpu":
        return f"CPU tensors, got input on {x.device}"
    if _backends.records_autograd(x):
        return "no autograd (it is not differentiable), but input requires grad"
    if relative:
        return "absolute thresholds (relative=False)"
    if x.dtype not in (torch.uint8, torch.float32):
        return f"uint8 or float32 input, got {str(x.dtype).replace('torch.', '')}"
    return None


def _edge_features_rule(x: torch.Tensor, relative: bool) -> Optional[str]:
    """:func:`opencv_rule`, and eager execution: under ``torch.compile`` the torch kernel is traced (dynamo
    would trace this kernel's NumPy code as torch operations, which do not give its results)."""
    if torch.compiler.is_compiling():
        return "eager execution, not torch.compile (which traces the torch kernel)"
    return opencv_rule(x, relative)


_backends.register_opencv_rule("edge_features", _edge_features_rule)


def gradient_scale(grey: torch.Tensor, low: float, high: float) -> float:
    """The fixed-point scale q of the int16 Sobel sums of float ``grey`` for thresholds ``low``, ``high``.

    The largest of at most 8000 with which every Sobel sum (at most 4 x the
    image's range) and the thresholds (a magnitude is a Sobel sum / 8) fit
    in int16: 8000 for images in [0, 1] (uint8 included: its values / 255)
    and thresholds up to 0.5.
    """
    if grey.dtype == torch.uint8:
        span = 1.0
    else:
        lo, hi = torch.aminmax(grey)
        span = float(hi) - float(lo)
    q = _Q_MAX
    if span > 1.0:
        q = min(q, _INT16_SUM / (4.0 * span))
    top = max(low, high)
    if top > 0:
        q = min(q, _MAX_THRESHOLD / (8.0 * top))
    return q


def sobel_canny(g: np.ndarray, taps: Optional[np.ndarray], scale: float, q: float, low_c: float, high_c: float,
                sx: np.ndarray, sy: np.ndarray, edges: Optional[np.ndarray] = None) -> np.ndarray:
    """Float Sobel sums of one (H, W) image into ``sx``, ``sy``, and ``cv2.Canny`` of their int16 copies.

    Args:
        g: the (H, W) image, float32 or uint8.
        taps: the 1-D Gaussian kernel (float32; None: no smoothing).
        scale: the factor of ``g``'s values to the thresholds' intensity (1 / 255 for uint8).
        q: the fixed-point scale of the int16 sums (:func:`gradient_scale`).
        low_c, high_c: the thresholds in int16 units (8 q x the magnitude thresholds).
        sx, sy: (H, W) float32 outputs: the Sobel sums (8 x the derivatives).
        edges: (H, W) uint8 output of the edge mask (None: a new array).

    Returns:
        The (H, W) uint8 edge mask (0 / 255): ``edges`` where given.
    """
    cv2 = _backends.cv2()
    if taps is None:
        src, sc = g, scale  # the Sobel scales uint8 by 1 / 255
    else:  # the blur does
        src, sc = cv2.sepFilter2D(g, cv2.CV_32F, taps * np.float32(scale), taps, borderType=cv2.BORDER_REPLICATE), 1.0
    cv2.Sobel(src, cv2.CV_32F, 1, 0, dst=sx, ksize=3, scale=sc, borderType=cv2.BORDER_REPLICATE)
    cv2.Sobel(src, cv2.CV_32F, 0, 1, dst=sy, ksize=3, scale=sc, borderType=cv2.BORDER_REPLICATE)
    # the fixed-point copies cv2.Canny needs: round(q * sum), saturated (never reached: see gradient_scale)
    dx = cv2.multiply(sx, q, dtype=cv2.CV_16S)
    dy = cv2.multiply(sy, q, dtype=cv2.CV_16S)
    return cv2.Canny(dx, dy, low_c, high_c, edges=edges, L2gradient=True)


def _canny_u8(g: np.ndarray, low_c: float, high_c: float, mag: Optional[np.ndarray],
              edges: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """Edges and edge magnitudes of one (H, W) uint8 image without smoothing, into ``edges`` and ``mag`` (None:
    the edges only).

    ``cv2.Sobel``'s int16 sums of 0..255 (exact) and ``cv2.Canny`` of them
    (what ``cv2.Canny`` computes from the image itself); the magnitude is
    their L2 norm / (8 x 255) at the edge pixels. Returns the sums ``(dx, dy)``.
    """
    cv2 = _backends.cv2()
    dx = cv2.Sobel(g, cv2.CV_16S, 1, 0, ksize=3, borderType=cv2.BORDER_REPLICATE)
    dy = cv2.Sobel(g, cv2.CV_16S, 0, 1, ksize=3, borderType=cv2.BORDER_REPLICATE)
    _edges_and_values(cv2.Canny(dx, dy, low_c, high_c, edges=edges, L2gradient=True), mag, dx, dy,
                      np.float32(_U8_SCALE))
    return dx, dy


def nonzero_flat(mask: np.ndarray) -> np.ndarray:
    """The row-major flat indices (int64) of the nonzero pixels of a C-contiguous (H, W) uint8 ``mask``.

    Word by word: the 8-byte words of the mask that are not zero (one
    vectorised comparison of a uint64 view), then the bytes of those words.
    Edge masks are sparse, so this reads most of the mask 8 bytes at a time,
    faster than ``cv2.findNonZero`` and much faster than ``np.flatnonzero``
    of the uint8 mask. Masks whose size is not a multiple of 8 go through
    ``cv2.findNonZero``.
    """
    flat = mask.reshape(-1)
    if flat.size % 8:
        xy = _backends.cv2().findNonZero(mask)  # x, y of each pixel, (N, 1, 2); None for none
        if xy is None:
            return np.zeros(0, np.int64)
        xy = xy.reshape(-1, 2).astype(np.int64)
        return xy[:, 1] * mask.shape[1] + xy[:, 0]
    words = np.flatnonzero(flat.view(np.uint64) != 0)
    inside = np.flatnonzero(flat.reshape(-1, 8).take(words, axis=0).view(bool))  # bytes 0 / nonzero as bool
    return words[inside >> 3] * 8 + (inside & 7)


def _edges_and_values(edges: np.ndarray, out: Optional[np.ndarray], sx: np.ndarray, sy: np.ndarray,
                      scale: np.float32) -> None:
    """``cv2.Canny``'s (H, W) ``edges`` (0 / 255) made 0 / 1 in place, and ``out = scale * sqrt(sx^2 + sy^2)``
    at the edge pixels, 0 elsewhere, in float32 (``out`` is overwritten: zeroed here, after ``cv2.Canny``, so
    that it is in cache for the values; None: the edges only).
    """
    cv2 = _backends.cv2()
    if out is None:
        cv2.bitwise_and(edges, 1, dst=edges)
        return
    idx = nonzero_flat(edges)
    cv2.bitwise_and(edges, 1, dst=edges)
    out.fill(0.0)
    if idx.size == 0:
        return
    a = sx.reshape(-1).take(idx).astype(np.float32)
    b = sy.reshape(-1).take(idx).astype(np.float32)
    a *= a
    b *= b
    a += b
    np.sqrt(a, out=a)
    a *= scale
    out.reshape(-1)[idx] = a  # index assignment: faster than ndarray.put for these sizes


def _grey(input: torch.Tensor) -> torch.Tensor:
    """(B, 1, H, W) uint8 grey as it is, else the float32 grey image (BT.601 for RGB)."""
    if input.shape[1] == 1 and input.dtype == torch.uint8:
        return input
    return rgb_to_grey(input).float() if input.shape[1] == 3 else input.float()


@_backends.register_kernel("edge_features", "opencv")
def opencv_edge_features(input: torch.Tensor, low: float, high: float, sigma: float, relative: bool,
                         hysteresis: bool, gradients: bool, magnitude: bool = True):
    """``(magnitude, edges, gx, gy)`` of finite (B, C, H, W) uint8 / float32 CPU ``input`` (B >= 1), as the
    torch kernel's (``gx``, ``gy`` None unless ``gradients``, ``magnitude`` None unless ``magnitude``: the
    dense float32 output and its values cost about as much again as the edges); ``relative`` must be False."""
    grey = _grey(input.detach())
    b, _, h, w = grey.shape
    g = grey.reshape(b, h, w).contiguous().numpy()
    if not hysteresis:
        high = low  # every candidate is strong: the edges are the candidates
    # zeroed image by image in the workers (in parallel, while in cache, see _edges_and_values), not as a whole
    # batch on one thread first
    mag = _backends.empty_cpu((b, 1, h, w), torch.float32) if magnitude else None
    edges = _backends.empty_cpu((b, 1, h, w), torch.bool)
    mag_np = None if mag is None else mag.numpy()[:, 0]
    edges_np = edges.numpy()[:, 0].view(np.uint8)
    gx = gy = None
    if grey.dtype == torch.uint8 and sigma == 0:
        cv2 = _backends.cv2()
        # exact integer Sobel sums of 0..255: thresholds low * 8 * 255, derivatives sum / (8 * 255)
        if gradients:
            gx = _backends.empty_cpu((b, 1, h, w), torch.float32)
            gy = _backends.empty_cpu((b, 1, h, w), torch.float32)
            gx_np, gy_np = gx.numpy()[:, 0], gy.numpy()[:, 0]

        def exact(i: int) -> None:
            if mag_np is None and gx is None and cv2.getNumThreads() > 1:
                # the edges alone where OpenCV's pool has several threads (map_images runs a single image in
                # the calling thread with the user's count): cv2.Canny of the image, the same edges as of its
                # Sobel sums, and OpenCV's parallel Canny is faster there than the pair. On one thread OpenCV
                # runs IPP's Canny, slower than the pair (docs/benchmarks.md, the 1-thread rows).
                cv2.bitwise_and(cv2.Canny(g[i], low / _U8_SCALE, high / _U8_SCALE, edges=edges_np[i],
                                          L2gradient=True), 1, dst=edges_np[i])
                return
            dx, dy = _canny_u8(g[i], low / _U8_SCALE, high / _U8_SCALE, None if mag_np is None else mag_np[i],
                               edges_np[i])
            if gx is not None:  # NumPy: one thread per image, no nested thread pool
                np.multiply(dx, np.float32(_U8_SCALE), out=gx_np[i], dtype=np.float32)
                np.multiply(dy, np.float32(_U8_SCALE), out=gy_np[i], dtype=np.float32)

        _backends.map_images(exact, b)
        return mag, edges, gx, gy
    q = gradient_scale(grey, low, high)
    taps = as_taps(gaussian_taps(sigma) if sigma > 0 else None)
    scale = 1.0 / 255.0 if grey.dtype == torch.uint8 else 1.0
    # the Sobel sums of the batch for gx, gy, else of each image while it is processed (canny needs them at
    # its edges only)
    sx = np.empty((b, h, w), np.float32) if gradients else None
    sy = np.empty((b, h, w), np.float32) if gradients else None

    def smoothed(i: int) -> None:
        ax = np.empty((h, w), np.float32) if sx is None else sx[i]
        ay = np.empty((h, w), np.float32) if sy is None else sy[i]
        e = sobel_canny(g[i], taps, scale, q, 8.0 * low * q, 8.0 * high * q, ax, ay, edges_np[i])
        _edges_and_values(e, None if mag_np is None else mag_np[i], ax, ay, np.float32(0.125))

    _backends.map_images(smoothed, b)
    if sx is not None and sy is not None:
        gx = torch.from_numpy(sx).mul_(0.125).view(b, 1, h, w)
        gy = torch.from_numpy(sy).mul_(0.125).view(b, 1, h, w)
    return mag, edges, gx, gy


def as_taps(taps: Optional[List[float]]) -> Optional[np.ndarray]:
    """Gaussian taps (None: no smoothing) as :func:`sobel_canny` takes them: float32."""
    return None if taps is None else np.asarray(taps, np.float32)
