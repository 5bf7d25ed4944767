"""Colour conversions.

Colour segmentation of the red and blue disks lands here too (tracker issue).
"""
from __future__ import annotations

import torch

from ._checks import IMAGE_DTYPES, check_image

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
