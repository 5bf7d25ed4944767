"""Colour: grey conversion, and segmentation of the red and blue ink.

Segmentation works on chromaticity (normalised RGB), which a change of the
light's intensity does not move; see :func:`colour_evidence`.
"""
from __future__ import annotations

from typing import Dict, Sequence, Tuple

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


def _lit(total: torch.Tensor, scale: float, min_brightness: float) -> torch.Tensor:
    """The brightness term of :func:`colour_evidence` from ``total = R + G + B`` (in units of ``1 / scale``)."""
    return torch.sigmoid((total * (1.0 / (3.0 * scale)) - min_brightness) * (4.0 / min_brightness))


def _evidence(difference: torch.Tensor, denom: torch.Tensor, lit: torch.Tensor, threshold, softness) -> torch.Tensor:
    """:func:`colour_evidence` from the excess ``c_own - max(c_other)`` over ``denom = R + G + B + eps``."""
    return torch.sigmoid((difference / denom - threshold) / softness) * lit


#: uint8 lookup tables of :func:`evidence_maps`: rows ``c_own - max(c_other) + 255`` (511), columns ``R + G + B``
#: (766); at most :data:`_MAX_TABLES` kept, keyed by the parameters' values.
_TABLES: Dict[tuple, torch.Tensor] = {}
_MAX_TABLES = 8
_TABLE_TOTALS = 766


def _uint8_table(threshold, softness, min_brightness: float) -> torch.Tensor:
    """The (511 * 766,) float32 evidence of every (excess, total) pair of uint8 RGB, by :func:`_evidence` itself
    (the same operations on the same float32 values as per pixel; torch's vectorised sigmoid and its scalar tail
    may round one ulp apart)."""
    key = tuple(float(v) if isinstance(v, torch.Tensor) else v for v in (threshold, softness)) + (
        str(getattr(threshold, "dtype", float)), str(getattr(softness, "dtype", float)), float(min_brightness))
    table = _TABLES.get(key)
    if table is None:
        total = torch.arange(_TABLE_TOTALS, dtype=torch.int16).to(torch.float32)[None, :]
        diff = torch.arange(-255, 256, dtype=torch.int16).to(torch.float32)[:, None]
        lit = _lit(total, 255.0, min_brightness)
        table = _evidence(diff, total + _CHROMA_EPS * 255.0, lit, threshold, softness).reshape(-1).contiguous()
        if len(_TABLES) >= _MAX_TABLES:
            _TABLES.pop(next(iter(_TABLES)))
        _TABLES[key] = table
    return table


def _records_grad(values: Sequence) -> bool:
    return torch.is_grad_enabled() and any(isinstance(v, torch.Tensor) and v.requires_grad for v in values)


def evidence_maps(input: torch.Tensor, colours: Sequence[str], thresholds: Sequence, softnesses: Sequence,
                  min_brightness: float) -> torch.Tensor:
    """:func:`colour_evidence` of several colours at once (unchecked): (B, len(colours), H, W).

    The brightness term and ``R + G + B`` are shared. The chromaticity excess
    ``(c_own + e/3) / (s + e) - (c_other + e/3) / (s + e)`` is
    ``(c_own - c_other) / (s + e)``: one division, no (B, 3, H, W)
    chromaticity. uint8 input is not converted to float as a whole: sums and
    differences of its channels are exact in int16 and the scale 1/255 is
    folded into the constants (the same values up to float rounding). uint8
    input on CPU without autograd (thresholds that do not require grad, or
    grad mode off) reads the evidence of each pixel's (excess, sum) pair from a
    table computed by the same operations (the same values to one float32
    rounding, tested): integer index arithmetic and one gather per colour
    instead of the float divisions and sigmoids.
    """
    b, _, h, w = input.shape
    if input.device.type == "cpu" and b > 1 and b * h * w > _CPU_CHUNK_PIXELS and not torch.compiler.is_compiling():
        # sub-batches whose (B, 1, H, W) float intermediates stay in cache: several times faster on CPU
        step = max(1, _CPU_CHUNK_PIXELS // (h * w))
        return torch.cat([evidence_maps(input[i : i + step], colours, thresholds, softnesses, min_brightness)
                          for i in range(0, b, step)], dim=0)
    if input.dtype == torch.uint8:
        planes = [input[:, i : i + 1] for i in range(3)]
        isum = input.sum(dim=1, keepdim=True, dtype=torch.int16)

        def difference(own: int, others: Tuple[int, int]) -> torch.Tensor:
            return planes[own].to(torch.int16).sub_(torch.maximum(planes[others[0]], planes[others[1]]))

        if (input.device.type == "cpu" and not torch.compiler.is_compiling()
                and not _records_grad(list(thresholds) + list(softnesses))):
            # row (excess + 255) * 766 + column (sum), in int32 throughout (mixed-dtype in-place ops are slow)
            offset = isum.to(torch.int32).add_(255 * _TABLE_TOTALS)

            def one(own: int, others: Tuple[int, int], threshold, softness) -> torch.Tensor:
                index = difference(own, others).to(torch.int32).mul_(_TABLE_TOTALS).add_(offset)
                table = _uint8_table(threshold, softness, min_brightness)
                return torch.index_select(table, 0, index.view(-1)).view(index.shape)
        else:
            # float32 of the exact int16 sums: torch's float arithmetic on an integer operand converts element by
            # element, several times slower than converting once
            total = isum.to(torch.float32)
            lit = _lit(total, 255.0, min_brightness)
            denom = total.add_(_CHROMA_EPS * 255.0)

            def one(own: int, others: Tuple[int, int], threshold, softness) -> torch.Tensor:
                return _evidence(difference(own, others).to(torch.float32), denom, lit, threshold, softness)
    else:
        total = input.sum(dim=1, keepdim=True)
        denom = total + _CHROMA_EPS
        lit = _lit(total, 1.0, min_brightness)

        def one(own: int, others: Tuple[int, int], threshold, softness) -> torch.Tensor:
            excess = input[:, own : own + 1] - torch.maximum(input[:, others[0] : others[0] + 1],
                                                             input[:, others[1] : others[1] + 1])
            return _evidence(excess, denom, lit, threshold, softness)
    maps = [one(*_COLOUR_CHANNELS[c], t, s) for c, t, s in zip(colours, thresholds, softnesses)]
    return maps[0] if len(maps) == 1 else torch.cat(maps, dim=1)
