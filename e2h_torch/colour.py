"""Colour: grey conversion, and segmentation of the red and blue ink.

Segmentation works on chromaticity (normalised RGB), which a change of the
light's intensity does not move; see :func:`colour_evidence`.
"""
from __future__ import annotations

from typing import Sequence, Tuple

import torch

from ._checks import IMAGE_DTYPES, check_choice, check_image, check_number

#: ITU-R BT.601 luma weights for (R, G, B), the weights of OpenCV's
#: ``cv2.cvtColor(..., cv2.COLOR_RGB2GRAY)``.
BT601_WEIGHTS = (0.299, 0.587, 0.114)


def to_float_image(input: torch.Tensor, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """Return ``input`` as a float image in [0, 1].

    uint8 input is divided by 255 and cast to ``dtype``; float input is
    returned unchanged (no copy, same dtype, gradients flow).
    """
    if input.dtype == torch.uint8:
        return input.to(dtype) / 255.0
    return input


def rgb_to_grey(input: torch.Tensor) -> torch.Tensor:
    """Convert RGB images to grey with the BT.601 luma weights.

    ``grey = 0.299 R + 0.587 G + 0.114 B`` (the weights of OpenCV's
    ``COLOR_RGB2GRAY``). One-channel input is passed through.

    Args:
        input: (B, 3, H, W) RGB or (B, 1, H, W) grey, uint8 or float. uint8
            is scaled to [0, 1]; float is used at the scale given.

    Returns:
        (B, 1, H, W) float tensor: float32 for uint8 input, else the input's
        dtype. Differentiable for float input.
    """
    check_image(input, "input", dtypes=IMAGE_DTYPES, channels=(1, 3))
    x = to_float_image(input)
    if x.shape[1] == 1:
        return x
    r, g, b = x[:, 0:1], x[:, 1:2], x[:, 2:3]
    return BT601_WEIGHTS[0] * r + BT601_WEIGHTS[1] * g + BT601_WEIGHTS[2] * b


#: Pixels per sub-batch of :func:`evidence_maps` on CPU (one 720p frame, or four at half resolution).
_CPU_CHUNK_PIXELS = 720 * 1280

#: The ``eps`` of :func:`chromaticity`.
_CHROMA_EPS = 1e-3

#: Which chromaticity channel each target colour is, and the two it must beat.
_COLOUR_CHANNELS = {"red": (0, (1, 2)), "blue": (2, (0, 1))}


def chromaticity(input: torch.Tensor, eps: float = _CHROMA_EPS) -> Tuple[torch.Tensor, torch.Tensor]:
    """Normalised RGB: each channel divided by R + G + B.

    Chromaticity does not change when the illumination's intensity does (a
    gain on all channels), which is what uneven, drifting and flickering
    light mostly is.

    Args:
        input: (B, 3, H, W) RGB, uint8 or float in [0, 1].
        eps: added to the sum, so black pixels have a defined (grey) chromaticity.

    Returns:
        ``(chroma, brightness)``: (B, 3, H, W) chromaticity summing to about one,
        and (B, 1, H, W) brightness ``(R + G + B) / 3`` in [0, 1]. Float32 for
        uint8 input, else the input's dtype. Differentiable.
    """
    check_image(input, "input", dtypes=IMAGE_DTYPES, channels=(3,))
    x = to_float_image(input)
    s = x.sum(dim=1, keepdim=True)
    return (x + eps / 3) / (s + eps), s / 3


def colour_evidence(
    input: torch.Tensor,
    colour: str,
    *,
    threshold: float = 0.2,
    softness: float = 0.04,
    min_brightness: float = 0.06,
) -> torch.Tensor:
    """Soft evidence that a pixel shows red (or blue) ink.

    With chromaticity ``(r, g, b)`` (:func:`chromaticity`), the excess of the
    colour's own channel over the larger of the other two, e.g. for red
    ``d = r - max(g, b)``, is about 0.7 on red ink, 0.55 on blue ink for blue,
    and near 0 on white paper, grey metal and black. The evidence is

        ``sigmoid((d - threshold) / softness) * sigmoid((v - min_brightness) / (min_brightness / 4))``

    where ``v`` is the brightness: very dark pixels have no reliable colour.

    Args:
        input: (B, 3, H, W) RGB, uint8 or float in [0, 1].
        colour: ``"red"`` or ``"blue"``.
        threshold: chromaticity excess at which the evidence is 0.5.
        softness: width of the transition (> 0); smaller is sharper.
        min_brightness: brightness (0..1) below which colour is not trusted.

    Returns:
        (B, 1, H, W) evidence in [0, 1]; float32 for uint8 input, else the
        input's dtype. Differentiable in the input and in the parameters
        (when given as tensors).
    """
    check_choice(colour, "colour", tuple(_COLOUR_CHANNELS))
    for name, v in (("threshold", threshold), ("softness", softness), ("min_brightness", min_brightness)):
        if not isinstance(v, torch.Tensor):
            check_number(v, name, minimum=0.0, strict=name != "threshold")
    check_image(input, "input", dtypes=IMAGE_DTYPES, channels=(3,))
    return evidence_maps(input, (colour,), (threshold,), (softness,), min_brightness)


def evidence_maps(input: torch.Tensor, colours: Sequence[str], thresholds: Sequence, softnesses: Sequence,
                  min_brightness: float) -> torch.Tensor:
    """:func:`colour_evidence` of several colours at once (unchecked): (B, len(colours), H, W).

    The brightness term and ``R + G + B`` are shared. The chromaticity excess
    ``(c_own + e/3) / (s + e) - (c_other + e/3) / (s + e)`` is
    ``(c_own - c_other) / (s + e)``: one division, no (B, 3, H, W)
    chromaticity. uint8 input is not converted to float as a whole: sums and
    differences of its channels are exact in int16 and the scale 1/255 is
    folded into the constants (the same values up to float rounding).
    """
    b, _, h, w = input.shape
    if input.device.type == "cpu" and b > 1 and b * h * w > _CPU_CHUNK_PIXELS and not torch.compiler.is_compiling():
        # sub-batches whose (B, 1, H, W) float intermediates stay in cache: several times faster on CPU
        step = max(1, _CPU_CHUNK_PIXELS // (h * w))
        return torch.cat([evidence_maps(input[i : i + step], colours, thresholds, softnesses, min_brightness)
                          for i in range(0, b, step)], dim=0)
    if input.dtype == torch.uint8:
        # float32 of the exact int16 sums: torch's float arithmetic on an integer operand converts element by
        # element, several times slower than converting once
        scale = 255.0
        planes = [input[:, i : i + 1] for i in range(3)]
        total = input.sum(dim=1, keepdim=True, dtype=torch.int16).to(torch.float32)
        lit = torch.sigmoid((total * (1.0 / (3.0 * scale)) - min_brightness) * (4.0 / min_brightness))
        denom = total.add_(_CHROMA_EPS * scale)

        def difference(own: int, other1: int, other2: int) -> torch.Tensor:
            diff = planes[own].to(torch.int16).sub_(torch.maximum(planes[other1], planes[other2]))
            return diff.to(torch.float32)
    else:
        scale = 1.0
        total = input.sum(dim=1, keepdim=True)
        denom = total + _CHROMA_EPS
        lit = torch.sigmoid((total * (1.0 / (3.0 * scale)) - min_brightness) * (4.0 / min_brightness))

        def difference(own: int, other1: int, other2: int) -> torch.Tensor:
            return input[:, own : own + 1] - torch.maximum(input[:, other1 : other1 + 1], input[:, other2 : other2 + 1])
    maps = []
    for colour, threshold, softness in zip(colours, thresholds, softnesses):
        own, others = _COLOUR_CHANNELS[colour]
        excess = difference(own, *others) / denom
        maps.append(torch.sigmoid((excess - threshold) / softness) * lit)
    return maps[0] if len(maps) == 1 else torch.cat(maps, dim=1)
