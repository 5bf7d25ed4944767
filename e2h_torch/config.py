"""Run configuration: defaults, YAML loading and validation.

``DEFAULTS`` is the single source of truth; ``configs/default.yaml`` in the
repository mirrors it (a test keeps the two equal). A user's YAML file
overrides any subset of keys; unknown keys are errors, so typos never pass
silently.
"""
from __future__ import annotations

import copy
from pathlib import Path
from typing import Any, Dict, Optional, Union

DEFAULTS: Dict[str, Dict[str, Any]] = {
    "filter": {
        # Hybrid median window (odd, >= 3).
        "kernel_size": 5,
    },
    "edges": {
        # Gradient-magnitude thresholds in intensity units ([0, 1] image) per pixel,
        # or fractions of each image's maximum magnitude when relative is true.
        "low_threshold": 0.04,
        "high_threshold": 0.1,
        # Gaussian smoothing before the Sobel gradients, in pixels.
        "sigma": 1.0,
        "relative": False,
    },
}


def _merge(base: Dict[str, Any], override: Dict[str, Any], where: str) -> Dict[str, Any]:
    out = copy.deepcopy(base)
    for key, value in override.items():
        if key not in base:
            known = ", ".join(sorted(base))
            raise ValueError(f"unknown config key {where}{key!r}; known keys: {known}")
        if isinstance(base[key], dict):
            if not isinstance(value, dict):
                raise ValueError(f"config key {where}{key!r} must be a mapping, got {type(value).__name__}")
            out[key] = _merge(base[key], value, f"{where}{key}.")
        else:
            out[key] = value
    return out


def load_config(path: Optional[Union[str, Path]] = None, overrides: Optional[Dict[str, Any]] = None) -> Dict[str, Any]:
    """Return the defaults, updated from a YAML file and then from ``overrides``.

    Args:
        path: a YAML file with any subset of the keys of :data:`DEFAULTS`.
        overrides: a nested dict applied last.

    Raises:
        FileNotFoundError: ``path`` does not exist.
        ValueError: the file is not valid YAML, not a mapping, or has unknown keys.
    """
    config = copy.deepcopy(DEFAULTS)
    if path is not None:
        import yaml

        p = Path(path)
        if not p.is_file():
            raise FileNotFoundError(f"config file not found: {p}")
        try:
            data = yaml.safe_load(p.read_text()) or {}
        except yaml.YAMLError as exc:
            raise ValueError(f"config file {p} is not valid YAML: {exc}") from None
        if not isinstance(data, dict):
            raise ValueError(f"config file {p} must hold a mapping at the top level")
        config = _merge(config, data, "")
    if overrides:
        config = _merge(config, overrides, "")
    return config
