"""Stage 2: two-threshold (Canny-style) edges.

Conventions: x = column, y = row; ``gx`` is the derivative along x (positive
where intensity grows to the right), ``gy`` along y (positive where it grows
downwards). Gradients are true derivatives in intensity units per pixel: the
3x3 Sobel kernel is divided by 8, so a ramp of slope s gives magnitude s.

Pipeline of :func:`canny` / :func:`edge_features`: grey conversion, Gaussian
smoothing, Sobel gradients, non-maximum suppression (NMS), two thresholds and
:func:`hysteresis`. Every step is built from slicing and elementwise ops (no
convolutions), so one implementation serves the differentiable path and the
fast path, on any device. On CPU, inference runs the same operations strip by
strip into reused, cache-sized buffers (``_edges_strips``); with autograd
recording, blur and Sobel run on the whole image and only masks and magnitude
values come from the strips. Both give bit-identical outputs. The Gaussian
smoothing is :func:`e2h_torch.filters.gaussian_blur`'s.
"""
from __future__ import annotations

from typing import Literal, NamedTuple, Optional, Tuple, overload

import torch
import torch.nn as nn
import torch.nn.functional as F

from . import _backends, _canny_opencv  # _canny_opencv registers the OpenCV kernel
from ._checks import (FLOAT_DTYPES, IMAGE_DTYPES, check_bool, check_choice, check_finite, check_image, check_number,
                      check_same_device, check_thresholds)
from ._edges_strips import Scratch, edge_features_core, nms_padded, sobel_sums
from ._hysteresis import hysteresis

__all__ = [
    "Canny",
    "EdgeFeatures",
    "canny",
    "edge_features",
    "hysteresis",
    "non_maximum_suppression",
    "sobel_gradients",
]


def sobel_gradients(input: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
    """3x3 Sobel derivatives, normalised to intensity units per pixel.

    ``gx = ([-1, 0, 1] along x) * ([1, 2, 1] along y) / 8``, and ``gy`` the
    transpose; replicate border (as OpenCV's Canny).

    Args:
        input: (B, 1, H, W) float tensor.

    Returns:
        ``(gx, gy)``, each (B, 1, H, W), same dtype. Differentiable.
    """
    check_image(input, "input", dtypes=FLOAT_DTYPES, channels=(1,))
    gx, gy = sobel_sums(F.pad(input, (1, 1, 1, 1), mode="replicate"))
    return gx * 0.125, gy * 0.125


# --------------------------------------------------------------------------- NMS


def _nms(mag: torch.Tensor, gx: torch.Tensor, gy: torch.Tensor) -> torch.Tensor:
    """NMS mask (no checks). ``mag`` may be any increasing function of the magnitude."""
    b, _, h, w = mag.shape
    scratch = Scratch(mag.dtype, mag.device)
    keep = nms_padded(F.pad(mag, (1, 1, 1, 1)).view(b, h + 2, w + 2), gx.reshape(b, h, w), gy.reshape(b, h, w),
                       scratch, "E")
    return keep.view(b, 1, h, w) > 0


def non_maximum_suppression(magnitude: torch.Tensor, gx: torch.Tensor, gy: torch.Tensor) -> torch.Tensor:
    r"""Non-maximum suppression along the gradient direction, quantised to 4 axes.

    The gradient direction ``atan2(gy, gx)`` is quantised as in OpenCV's Canny:
    horizontal when :math:`|g_y| < \tan(22.5^\circ)|g_x|` (compare with the
    left and right neighbours), vertical when
    :math:`|g_y| > \tan(67.5^\circ)|g_x|` (up and down), otherwise diagonal:
    up-left / down-right when ``gx`` and ``gy`` have the same sign (y points
    down), up-right / down-left otherwise. A pixel is kept when its magnitude
    is **strictly greater** than the neighbour on the upper (for horizontal:
    left) side and **greater or equal** to the one on the lower (right) side,
    so of a ridge two pixels wide with equal magnitudes exactly one pixel
    survives (OpenCV uses the same rule for the horizontal and vertical axes
    and ``>`` on both sides for the diagonals). The magnitude outside the image
    counts as 0, so border pixels can be kept (as in OpenCV). For a
    non-negative magnitude, kept pixels have magnitude > 0; NaN is never kept.

    Args:
        magnitude: gradient magnitude of shape :math:`(B, 1, H, W)`, float,
            >= 0 (or any increasing function of it, e.g. its square, which
            :func:`edge_features` uses).
        gx: derivative along x (columns), :math:`(B, 1, H, W)`, float.
        gy: derivative along y (rows), :math:`(B, 1, H, W)`, float.

    Returns:
        Bool mask of shape :math:`(B, 1, H, W)`. Not differentiable.

    Raises:
        TypeError: if an argument is not a float tensor.
        ValueError: on wrong or mismatched shapes or devices.
    """
    check_image(magnitude, "magnitude", dtypes=FLOAT_DTYPES, channels=(1,))
    for name, t in (("gx", gx), ("gy", gy)):
        check_image(t, name, dtypes=FLOAT_DTYPES, channels=(1,))
        if t.shape != magnitude.shape:
            raise ValueError(f"{name} must have the shape of magnitude {tuple(magnitude.shape)}, got {tuple(t.shape)}")
    check_same_device(magnitude=magnitude, gx=gx, gy=gy)
    return _nms(magnitude.detach(), gx.detach(), gy.detach())


# --------------------------------------------------------------------------- Canny


class EdgeFeatures(NamedTuple):
    """Outputs of :func:`edge_features`, each of shape :math:`(B, 1, H, W)`.

    Attributes:
        magnitude: L2 gradient magnitude on the NMS ridge, 0 elsewhere;
            intensity per pixel; float, differentiable.
        edges: bool edge mask (after hysteresis, or thresholded at the low
            threshold when ``hysteresis=False``).
        gx: smoothed Sobel derivative along x (columns), intensity per pixel;
            differentiable.
        gy: smoothed Sobel derivative along y (rows, downwards); differentiable.
    """

    magnitude: torch.Tensor
    edges: torch.Tensor
    gx: torch.Tensor
    gy: torch.Tensor


def _check_params(low_threshold: object, high_threshold: object, sigma: object, relative: object,
                  hysteresis: object) -> None:
    check_number(low_threshold, "low_threshold", minimum=0.0)
    check_number(high_threshold, "high_threshold", minimum=0.0)
    check_bool(relative, "relative")
    check_bool(hysteresis, "hysteresis")
    if relative:
        for name, value in (("low_threshold", low_threshold), ("high_threshold", high_threshold)):
            if value > 1:  # type: ignore[operator]
                raise ValueError(f"{name} must be <= 1 with relative=True (a fraction of the maximum), got {value}")
    check_thresholds(low_threshold, high_threshold)
    check_number(sigma, "sigma", minimum=0.0)


def edge_features(
    input: torch.Tensor,
    low_threshold: float = 0.1,
    high_threshold: float = 0.2,
    sigma: float = 1.0,
    *,
    relative: bool = False,
    hysteresis: bool = True,
    backend: str = "torch",
) -> EdgeFeatures:
    r"""Canny edges together with the gradients they come from.

    Steps:

    1. Grey: one channel is used as is; three channels are RGB, converted by
       :func:`~e2h_torch.colour.rgb_to_grey` (BT.601:
       ``0.299 R + 0.587 G + 0.114 B``). uint8 is scaled to [0, 1]; float
       input is used at the scale given (normally [0, 1]).
    2. Gaussian smoothing of standard deviation ``sigma`` pixels (kernel
       radius ``ceil(3 sigma)``, replicate border; ``sigma=0``: none).
    3. 3x3 Sobel derivatives ``gx``, ``gy`` divided by 8 (true derivatives,
       intensity per pixel), replicate border; magnitude
       :math:`\sqrt{g_x^2 + g_y^2}` (L2).
    4. :func:`non_maximum_suppression` along the gradient quantised to
       0/45/90/135 degrees, ties broken asymmetrically (of a 2-pixel-wide ridge
       of equal magnitude one pixel survives).
    5. Candidates: NMS pixels with magnitude **>** ``low_threshold``; strong:
       magnitude **>** ``high_threshold`` (strict, as OpenCV). ``edges`` are the
       candidates 8-connected to a strong one (:func:`hysteresis`, exact), or
       all candidates when ``hysteresis=False``.

    Thresholds are in units of the gradient magnitude: intensity of the [0, 1]
    image per pixel (a step from 0 to 1 gives about 0.5 after the Sobel
    smoothing). With ``relative=True`` they are fractions of each image's
    maximum gradient magnitude (before NMS), per image of the batch. To
    reproduce ``cv2.Canny(u8, t1, t2, L2gradient=True)`` (unnormalised Sobel
    on 0..255), use ``low_threshold = t1 / (8 * 255)``,
    ``high_threshold = t2 / (8 * 255)`` and ``sigma=0`` (OpenCV does not
    smooth). On uint8 grey input the squared Sobel sums are then exact
    integers compared as OpenCV compares them, so the edges equal OpenCV's
    except at diagonal ties, where OpenCV drops both pixels and this keeps one:
    the edges are a superset of OpenCV's (identical on more than 99.8 % of the
    pixels in the tests).

    Hysteresis uses :func:`hysteresis` with ``backend="auto"``
    (``cv2.connectedComponents`` for CPU tensors, the pure-torch backend on
    other devices); both are exact.

    The OpenCV kernel (``backend="opencv"``, and ``"auto"`` for CPU
    inference; the default here is ``"torch"``, whose ``magnitude`` is the
    whole NMS ridge on every device and with or without autograd) runs
    ``cv2.Sobel`` and ``cv2.Canny`` on int16 Sobel sums, the images of a batch
    in parallel
    (exact for uint8 grey without smoothing, else rounded to 1/8000 of a
    Sobel sum on a [0, 1] image). Its outputs against the torch kernel's:
    ``edges`` differ only where a comparison ties (diagonal NMS ties, where
    OpenCV drops both pixels, and comparisons within the int16 rounding):
    on at most 0.1 % of the pixels of the tested frames (synthetic fiducial
    frames, smooth texture with noise, uniform noise); ``magnitude`` is the
    magnitude on the edge pixels and 0 elsewhere (``cv2.Canny`` gives no NMS
    ridge below the low threshold), equal to the torch kernel's to float
    rounding where both keep a pixel; ``gx``, ``gy`` equal to float rounding.
    With ``sigma=0`` on uint8 grey its edges are exactly
    ``cv2.Canny(u8, t1, t2, L2gradient=True)``'s.

    Args:
        input: images of shape :math:`(B, 1, H, W)` (grey) or
            :math:`(B, 3, H, W)` (RGB), uint8 or float16 / bfloat16 / float32 /
            float64. Must be finite.
        low_threshold: low threshold, >= 0.
        high_threshold: high threshold, >= ``low_threshold``.
        sigma: Gaussian standard deviation in pixels, >= 0.
        relative: thresholds are fractions (in [0, 1]) of each image's maximum
            magnitude.
        hysteresis: link weak edges to strong ones; ``False`` returns all
            candidates (magnitude > low on the NMS ridge).
        backend: ``"torch"`` (default: the steps above as torch ops, any
            device, differentiable), ``"opencv"`` (OpenCV's kernels, image by image:
            CPU uint8 / float32 input without autograd, absolute thresholds),
            or ``"auto"``: ``"opencv"`` where it applies (and not under
            ``torch.compile``, which traces the torch kernel), else ``"torch"``.
            The OpenCV kernel's ``magnitude`` is kept on the **edge** pixels
            only (not on the whole NMS ridge), and its edges follow
            ``cv2.Canny``'s tie rules (see the note below).

    Returns:
        :class:`EdgeFeatures` ``(magnitude, edges, gx, gy)``, each
        :math:`(B, 1, H, W)`. Float outputs are float32 for uint8 input and
        the input's dtype otherwise (16-bit floats are computed in float32).
        ``magnitude``, ``gx`` and ``gy`` are differentiable with respect to a
        float ``input`` (``magnitude``'s gradient is 0 off the NMS ridge; the
        mask itself is piecewise constant). ``edges`` is bool.

    Raises:
        TypeError: wrong type or dtype (e.g. int32 input), non-bool flags.
        ValueError: wrong shape, empty H or W, channel count not 1 or 3, NaN or
            infinite input (checked with one host-device synchronisation),
            negative thresholds, ``low_threshold > high_threshold``, relative
            thresholds > 1, negative ``sigma``, an unknown ``backend``, or
            ``backend="opencv"`` where it does not apply (the message says
            why).

    Example:
        >>> img = torch.zeros(2, 1, 16, 16)
        >>> img[:, :, 4:12, 4:12] = 1.0  # a bright square
        >>> f = edge_features(img, 0.1, 0.2, sigma=1.0)
        >>> f.magnitude.shape, f.edges.dtype, f.gx.shape
        (torch.Size([2, 1, 16, 16]), torch.bool, torch.Size([2, 1, 16, 16]))
        >>> int(f.edges[0].sum())  # the closed 8 x 8 contour of the square
        28
    """
    check_image(input, "input", dtypes=IMAGE_DTYPES, channels=(1, 3))
    _check_params(low_threshold, high_threshold, sigma, relative, hysteresis)
    kernel = _backends.get_kernel("edge_features", backend, input, relative=relative)
    check_finite(input, "input")
    out_dtype = torch.float32 if input.dtype == torch.uint8 else input.dtype
    if input.shape[0] == 0:
        b, _, h, w = input.shape
        z = input.new_zeros((0, 1, h, w), dtype=out_dtype)
        return EdgeFeatures(z, z.bool(), z.clone(), z.clone())

    f = kernel(input, float(low_threshold), float(high_threshold), float(sigma), relative, hysteresis, True)
    return EdgeFeatures(*f)


@_backends.register_kernel("edge_features", "torch")
def _torch_edge_features(input: torch.Tensor, low: float, high: float, sigma: float, relative: bool,
                         hysteresis: bool, gradients: bool, magnitude: bool = True):
    """The torch kernel: the strip engine's :func:`~e2h_torch._edges_strips.edge_features_core`
    (``magnitude`` False: None for it, which NMS computes anyway)."""
    mag, edges, gx, gy = edge_features_core(input, low, high, sigma, relative, hysteresis, gradients=gradients)
    return (mag if magnitude else None), edges, gx, gy


@overload
def canny(input: torch.Tensor, low_threshold: float = ..., high_threshold: float = ..., sigma: float = ..., *,
          relative: bool = ..., hysteresis: bool = ..., backend: str = ...,
          magnitude: Literal[True] = ...) -> Tuple[torch.Tensor, torch.Tensor]: ...


@overload
def canny(input: torch.Tensor, low_threshold: float = ..., high_threshold: float = ..., sigma: float = ..., *,
          relative: bool = ..., hysteresis: bool = ..., backend: str = ...,
          magnitude: Literal[False]) -> Tuple[None, torch.Tensor]: ...


@overload
def canny(input: torch.Tensor, low_threshold: float = ..., high_threshold: float = ..., sigma: float = ..., *,
          relative: bool = ..., hysteresis: bool = ..., backend: str = ...,
          magnitude: bool = ...) -> Tuple[Optional[torch.Tensor], torch.Tensor]: ...


def canny(
    input: torch.Tensor,
    low_threshold: float = 0.1,
    high_threshold: float = 0.2,
    sigma: float = 1.0,
    *,
    relative: bool = False,
    hysteresis: bool = True,
    backend: str = "auto",
    magnitude: bool = True,
) -> Tuple[Optional[torch.Tensor], torch.Tensor]:
    r"""Canny edge detector with exact hysteresis.

    A thin wrapper of :func:`edge_features` (see there for the steps, the
    units of the thresholds and the conversion from OpenCV's thresholds:
    ``t = t_cv / (8 * 255)`` with ``sigma=0``).

    Args:
        input: :math:`(B, 1, H, W)` grey or :math:`(B, 3, H, W)` RGB, uint8 or
            float in [0, 1]; RGB is converted with BT.601 weights
            (0.299, 0.587, 0.114). Must be finite.
        low_threshold: candidates need magnitude > this (intensity per pixel).
        high_threshold: strong pixels need magnitude > this.
        sigma: Gaussian smoothing in pixels (0: none).
        relative: thresholds are fractions of each image's maximum magnitude.
        hysteresis: if ``False``, ``edges`` are all NMS pixels with magnitude
            > ``low_threshold``.
        backend: ``"auto"`` (default: OpenCV's kernels for CPU uint8 /
            float32 input without autograd and with absolute thresholds, the
            torch kernel elsewhere: other devices, float64, autograd,
            ``torch.compile``), ``"torch"`` or ``"opencv"``, as
            :func:`edge_features`. The outputs mean the same with every
            kernel: the edges differ only at comparison ties (under 0.1 % of
            the pixels, see :func:`edge_features`), the magnitudes agree to
            float rounding. On CPU the OpenCV kernel runs the images of a
            batch in parallel (``torch.get_num_threads()`` threads).
        magnitude: return the magnitude (default). ``False``: ``None`` in its
            place, the edges alone, as ``cv2.Canny`` gives them. The
            magnitude is a dense float32 image (four bytes per pixel, zero
            off the edges); with the OpenCV kernel, writing it costs about as
            much as finding the edges (see ``docs/benchmarks.md``).

    Returns:
        ``(magnitude, edges)``, each :math:`(B, 1, H, W)`: the L2 gradient
        magnitude on the edge pixels and 0 elsewhere (float32 for uint8 input,
        else the input dtype; differentiable with the torch kernel; ``None``
        with ``magnitude=False``), and the bool edge mask. (:func:`edge_features`
        keeps the torch kernel's magnitude on the whole NMS ridge, and the
        gradients.)

    Raises:
        TypeError, ValueError: as :func:`edge_features` (bad dtype, shape,
            thresholds, ``sigma``, NaN / infinite input, an unknown
            ``backend`` or ``"opencv"`` where it does not apply).

    Example:
        >>> img = torch.zeros(1, 1, 6, 8)
        >>> img[..., 4:] = 1.0
        >>> magnitude, edges = canny(img, 0.1, 0.2, sigma=0.0)
        >>> edges[0, 0].int()
        tensor([[0, 0, 0, 1, 0, 0, 0, 0],
                [0, 0, 0, 1, 0, 0, 0, 0],
                [0, 0, 0, 1, 0, 0, 0, 0],
                [0, 0, 0, 1, 0, 0, 0, 0],
                [0, 0, 0, 1, 0, 0, 0, 0],
                [0, 0, 0, 1, 0, 0, 0, 0]], dtype=torch.int32)
        >>> magnitude[0, 0, 0, 3].item()
        0.5
    """
    check_image(input, "input", dtypes=IMAGE_DTYPES, channels=(1, 3))
    _check_params(low_threshold, high_threshold, sigma, relative, hysteresis)
    check_bool(magnitude, "magnitude")
    kernel = _backends.get_kernel("edge_features", backend, input, relative=relative)
    check_finite(input, "input")
    if input.shape[0] == 0:
        f = edge_features(input, low_threshold, high_threshold, sigma, relative=relative, hysteresis=hysteresis,
                          backend=backend)
        return (f.magnitude if magnitude else None), f.edges
    # same computation as edge_features, without the gx, gy that canny does not return
    mag, edges, _, _ = kernel(input, float(low_threshold), float(high_threshold), float(sigma), relative,
                              hysteresis, False, magnitude)
    if mag is not None and kernel is not _canny_opencv.opencv_edge_features:
        mag = mag * edges  # the torch kernel keeps the NMS ridge: the magnitude on the edges only
    return mag, edges


class Canny(nn.Module):
    r"""Module form of :func:`canny`.

    Args:
        low_threshold, high_threshold, sigma, relative, hysteresis, backend,
            magnitude: as in :func:`canny` (validated here).

    Shape:
        - Input: :math:`(B, 1, H, W)` or :math:`(B, 3, H, W)`, uint8 or float.
        - Output: ``(magnitude, edges)``, each :math:`(B, 1, H, W)`
          (``magnitude`` None with ``magnitude=False``).
    """

    def __init__(self, low_threshold: float = 0.1, high_threshold: float = 0.2, sigma: float = 1.0,
                 relative: bool = False, hysteresis: bool = True, backend: str = "auto",
                 magnitude: bool = True) -> None:
        super().__init__()
        _check_params(low_threshold, high_threshold, sigma, relative, hysteresis)
        check_choice(backend, "backend", _backends.BACKENDS)
        check_bool(magnitude, "magnitude")
        self.backend = backend
        self.magnitude = magnitude
        self.low_threshold = low_threshold
        self.high_threshold = high_threshold
        self.sigma = sigma
        self.relative = relative
        self.hysteresis = hysteresis

    def forward(self, input: torch.Tensor) -> Tuple[Optional[torch.Tensor], torch.Tensor]:
        return canny(input, self.low_threshold, self.high_threshold, self.sigma, relative=self.relative,
                     hysteresis=self.hysteresis, backend=self.backend, magnitude=self.magnitude)

    def extra_repr(self) -> str:
        return (f"low_threshold={self.low_threshold}, high_threshold={self.high_threshold}, sigma={self.sigma}, "
                f"relative={self.relative}, hysteresis={self.hysteresis}, backend={self.backend!r}, "
                f"magnitude={self.magnitude}")
