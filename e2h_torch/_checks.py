"""Input validation shared by every public op.

Each helper raises ``TypeError`` (wrong Python / tensor type or dtype) or
``ValueError`` (wrong rank, size, value) with a message that names the
argument, so that users never see a deep stack trace from inside an op.
"""
from __future__ import annotations

import math
from typing import Iterable, Optional, Sequence, Tuple

import torch

FLOAT_DTYPES: Tuple[torch.dtype, ...] = (torch.float16, torch.bfloat16, torch.float32, torch.float64)
IMAGE_DTYPES: Tuple[torch.dtype, ...] = (torch.uint8,) + FLOAT_DTYPES


def _dtype_names(dtypes: Iterable[torch.dtype]) -> str:
    return ", ".join(str(d).replace("torch.", "") for d in dtypes)


def check_tensor(x: object, name: str) -> torch.Tensor:
    """Raise ``TypeError`` unless ``x`` is a ``torch.Tensor``."""
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
    return x


def check_image(
    x: object,
    name: str = "input",
    *,
    dtypes: Sequence[torch.dtype] = IMAGE_DTYPES,
    channels: Optional[Sequence[int]] = None,
    allow_empty_batch: bool = True,
) -> torch.Tensor:
    """Validate a batch of images of shape (B, C, H, W).

    Args:
        x: the object to check.
        name: argument name used in error messages.
        dtypes: accepted dtypes.
        channels: accepted channel counts (``None``: any C >= 1).
        allow_empty_batch: whether B = 0 is accepted (the op then returns an
            empty result of the right shape).

    Returns:
        ``x`` unchanged.
    """
    x = check_tensor(x, name)
    if x.dim() != 4:
        raise ValueError(f"{name} must have shape (B, C, H, W), got {x.dim()} dimensions {tuple(x.shape)}")
    if x.dtype not in dtypes:
        raise TypeError(f"{name} must have dtype in ({_dtype_names(dtypes)}), got {str(x.dtype).replace('torch.', '')}")
    b, c, h, w = x.shape
    if channels is not None and c not in channels:
        allowed = " or ".join(str(v) for v in channels)
        raise ValueError(f"{name} must have {allowed} channel(s), got shape {tuple(x.shape)}")
    if c == 0 or h == 0 or w == 0:
        raise ValueError(f"{name} must have non-zero C, H and W, got shape {tuple(x.shape)}")
    if b == 0 and not allow_empty_batch:
        raise ValueError(f"{name} must have a non-empty batch, got shape {tuple(x.shape)}")
    return x


def check_not_meta(x: torch.Tensor, name: str) -> None:
    """Raise ``ValueError`` for a tensor on the meta device (a shape without data: nothing to compute on)."""
    if x.device.type == "meta":
        raise ValueError(f"{name} is on the meta device, which holds no data; use a cpu, cuda or mps tensor")


def check_channels_first(x: torch.Tensor, name: str) -> None:
    """Raise ``ValueError`` for a (B, H, W, C) image given where (B, C, H, W) is due.

    An image whose last dimension is 1, 3 or 4 and whose second is larger than
    4 is taken for channels-last: such a (B, C, H, W) image would be 1 to 4
    pixels wide with more than 4 channels.
    """
    if x.dim() == 4 and x.shape[-1] in (1, 3, 4) and x.shape[1] > 4:
        raise ValueError(f"{name} looks channels-last (B, H, W, C), shape {tuple(x.shape)}; it must be (B, C, H, W): "
                         f"pass {name}.permute(0, 3, 1, 2)")


def check_finite(x: torch.Tensor, name: str = "input") -> None:
    """Raise ``ValueError`` if a float tensor holds NaN or infinity.

    The test runs on the minimum and maximum (which NaN propagates to): two
    vectorised reductions instead of a bool pass and its reduction, which on
    CPU cost more than the rest of Canny. One host-device synchronisation on
    accelerators.
    """
    if x.is_floating_point() and x.numel() > 0:
        lo, hi = torch.aminmax(x) if x.dtype in (torch.float32, torch.float64) else torch.aminmax(x.float())
        if not bool(torch.isfinite(torch.stack([lo, hi])).all()):
            raise ValueError(f"{name} must be finite; it contains NaN or infinity")


def check_same_device(**tensors: Optional[torch.Tensor]) -> None:
    """Raise ``ValueError`` if the given tensors are not all on one device."""
    items = [(k, v) for k, v in tensors.items() if v is not None]
    if not items:
        return
    first_name, first = items[0]
    for other_name, other in items[1:]:
        if other.device != first.device:
            raise ValueError(
                f"{other_name} is on {other.device} but {first_name} is on {first.device}; "
                "move them to one device"
            )


def check_odd_kernel_size(kernel_size: object, name: str = "kernel_size", minimum: int = 3) -> int:
    """Validate an odd integer kernel size >= ``minimum`` and return it."""
    if isinstance(kernel_size, bool) or not isinstance(kernel_size, int):
        raise TypeError(f"{name} must be an int, got {type(kernel_size).__name__}")
    if kernel_size < minimum or kernel_size % 2 == 0:
        raise ValueError(f"{name} must be an odd integer >= {minimum}, got {kernel_size}")
    return kernel_size


def check_number(
    value: object,
    name: str,
    *,
    minimum: Optional[float] = None,
    strict: bool = False,
    integer: bool = False,
    maximum: Optional[float] = None,
) -> float:
    """Validate a finite real number (optionally an int, optionally bounded below (strictly with ``strict``) and
    above, inclusive)."""
    if isinstance(value, bool):
        raise TypeError(f"{name} must be a number, got bool")
    if integer:
        if not isinstance(value, int):
            raise TypeError(f"{name} must be an int, got {type(value).__name__}")
    elif not isinstance(value, (int, float)):
        raise TypeError(f"{name} must be a number, got {type(value).__name__}")
    if not math.isfinite(float(value)):
        raise ValueError(f"{name} must be finite, got {value}")
    if minimum is not None:
        if strict and not value > minimum:
            raise ValueError(f"{name} must be > {minimum}, got {value}")
        if not strict and not value >= minimum:
            raise ValueError(f"{name} must be >= {minimum}, got {value}")
    if maximum is not None and not value <= maximum:
        raise ValueError(f"{name} must be <= {maximum}, got {value}")
    return value


def check_choice(value: object, name: str, choices: Sequence[str]) -> str:
    """Validate that ``value`` is one of the string ``choices``."""
    if value not in choices:
        raise ValueError(f"{name} must be one of {', '.join(repr(c) for c in choices)}, got {value!r}")
    return value  # type: ignore[return-value]


def check_device(value: object, name: str = "device") -> torch.device:
    """A usable ``torch.device`` from a name such as ``"cpu"``, ``"cuda:1"``, ``"mps"``.

    Raises ``ValueError`` naming ``name`` for an unknown device or one this
    machine does not have (CUDA or MPS not available).
    """
    try:
        dev = torch.device(value)  # type: ignore[arg-type]
    except (RuntimeError, TypeError):
        raise ValueError(f"{name}: unknown device {value!r}") from None
    if dev.type == "meta":
        raise ValueError(f"{name} meta holds no data; use cpu, cuda or mps")
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"{name} {value}: CUDA is not available on this machine")
    if dev.type == "mps" and not torch.backends.mps.is_available():
        raise ValueError(f"{name} {value}: MPS is not available on this machine")
    return dev


def check_bool(value: object, name: str) -> bool:
    """Raise ``TypeError`` unless ``value`` is ``True`` or ``False``."""
    if value is not True and value is not False:
        raise TypeError(f"{name} must be a bool, got {type(value).__name__}")
    return value


def check_radius_range(radius_range: object, name: str = "radius_range") -> Tuple[float, float]:
    """Validate a radius range ``(r_min, r_max)`` in pixels, ``0 < r_min <= r_max``; return it as floats.

    ``TypeError`` for anything but a pair (tuple or list) of real numbers,
    ``ValueError`` for non-finite values, ``r_min <= 0`` or ``r_min > r_max``.
    """
    if not isinstance(radius_range, (tuple, list)) or len(radius_range) != 2:
        raise TypeError(f"{name} must be a pair (r_min, r_max), got {radius_range!r}")
    r_min = float(check_number(radius_range[0], f"{name}[0] (r_min)"))
    r_max = float(check_number(radius_range[1], f"{name}[1] (r_max)"))
    if not r_min > 0:
        raise ValueError(f"{name}: r_min must be > 0, got {r_min}")
    if r_min > r_max:
        raise ValueError(f"{name}: r_min must be <= r_max, got ({r_min}, {r_max})")
    return r_min, r_max


def check_thresholds(low: object, high: object, low_name: str = "low_threshold",
                     high_name: str = "high_threshold") -> Tuple[float, float]:
    """Validate two thresholds ``0 <= low <= high`` (finite numbers) and return them as floats."""
    check_number(low, low_name, minimum=0.0)
    check_number(high, high_name, minimum=0.0)
    if low > high:  # type: ignore[operator]
        raise ValueError(f"{low_name} must be <= {high_name}, got {low_name}={low} > {high_name}={high}")
    return float(low), float(high)  # type: ignore[arg-type]


def check_point_weights(weights: object, mask: object, batch: int, n: int) -> Tuple[Optional[torch.Tensor],
                                                                                   Optional[torch.Tensor]]:
    """Validate optional per-point ``weights`` (float) and ``mask`` (bool), each of shape (B, N); return them."""
    if weights is not None:
        weights = check_tensor(weights, "weights")
        if weights.shape != (batch, n):
            raise ValueError(f"weights must have shape (B, N) = {(batch, n)}, got {tuple(weights.shape)}")
        if not weights.is_floating_point():
            raise TypeError(f"weights must be a float tensor, got {_dtype_names([weights.dtype])}")
    if mask is not None:
        mask = check_tensor(mask, "mask")
        if mask.dtype != torch.bool:
            raise TypeError(f"mask must be a bool tensor, got {_dtype_names([mask.dtype])}")
        if mask.shape != (batch, n):
            raise ValueError(f"mask must have shape (B, N) = {(batch, n)}, got {tuple(mask.shape)}")
    return weights, mask
