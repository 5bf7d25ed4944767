"""Stage 2: two-threshold (Canny-style) edges.

Conventions: x = column, y = row; ``gx`` is the derivative along x (positive
where intensity grows to the right), ``gy`` along y (positive where it grows
downwards). Gradients are true derivatives in intensity units per pixel: the
3x3 Sobel kernel is divided by 8, so a ramp of slope s gives magnitude s.
"""
from __future__ import annotations

import math
from typing import Tuple

import torch
import torch.nn.functional as F

from ._checks import FLOAT_DTYPES, check_image, check_number


def gaussian_kernel1d(sigma: float, truncate: float = 3.0, *, dtype: torch.dtype = torch.float32,
                      device: torch.device | str | None = None) -> torch.Tensor:
    """Normalised 1-D Gaussian of radius ``ceil(truncate * sigma)`` (at least 1).

    Returns:
        (2 * radius + 1,) tensor summing to one.
    """
    radius = max(1, int(math.ceil(truncate * sigma)))
    t = torch.arange(-radius, radius + 1, dtype=torch.float64)
    k = torch.exp(-0.5 * (t / sigma) ** 2)
    return (k / k.sum()).to(dtype=dtype, device=device)


def gaussian_blur(input: torch.Tensor, sigma: float, truncate: float = 3.0) -> torch.Tensor:
    """Separable Gaussian smoothing with replicate border.

    Args:
        input: (B, C, H, W) float tensor.
        sigma: standard deviation in pixels; 0 returns the input unchanged.
        truncate: kernel radius in units of ``sigma``.

    Returns:
        (B, C, H, W) tensor, same dtype. Differentiable.
    """
    check_image(input, "input", dtypes=FLOAT_DTYPES)
    check_number(sigma, "sigma", minimum=0.0)
    if sigma == 0 or input.shape[0] == 0:
        return input
    b, c, h, w = input.shape
    k = gaussian_kernel1d(float(sigma), truncate, dtype=input.dtype, device=input.device)
    r = (k.numel() - 1) // 2
    x = input.reshape(b * c, 1, h, w)
    x = F.pad(x, (r, r, r, r), mode="replicate")
    x = F.conv2d(x, k.view(1, 1, 1, -1))
    x = F.conv2d(x, k.view(1, 1, -1, 1))
    return x.reshape(b, c, h, w)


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
    p = F.pad(input, (1, 1, 1, 1), mode="replicate")
    dx = p[:, :, :, 2:] - p[:, :, :, :-2]  # (B, 1, H + 2, W)
    dy = p[:, :, 2:, :] - p[:, :, :-2, :]  # (B, 1, H, W + 2)
    gx = (dx[:, :, :-2] + 2.0 * dx[:, :, 1:-1] + dx[:, :, 2:]) * 0.125
    gy = (dy[:, :, :, :-2] + 2.0 * dy[:, :, :, 1:-1] + dy[:, :, :, 2:]) * 0.125
    return gx, gy
