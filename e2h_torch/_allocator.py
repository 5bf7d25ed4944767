"""glibc malloc settings that keep freed intermediates for reuse; applied when the package is imported.

A CPU pipeline on video batches makes intermediates of a few MB per
operation (one (8, 1, 240, 426) float32 plane is 3.3 MB). glibc's malloc
serves blocks above its mmap threshold with fresh pages from the kernel and,
whatever the threshold, hands the free top of its heap back to the kernel as
soon as it exceeds the trim threshold (by default twice the mmap threshold,
which grows from 128 KiB with the blocks freed). Whether each such operation
then page-faults and zero-fills its output before computing it depends on
what the process freed before (``docs/benchmarks.md``, "Memory allocator",
has what it costs and the commands that measure it).

On Linux with glibc, importing e2h_torch therefore sets, with ``mallopt``:

- ``M_MMAP_THRESHOLD`` = 32 MiB (glibc's own upper bound for its moving
  threshold): blocks up to that size come from the heap;
- ``M_TRIM_THRESHOLD`` = 128 MiB: up to that much free memory stays at the top
  of the heap, ready for the next call, instead of going back to the kernel.

Memory in use is unchanged; a process keeps up to 128 MiB more of what it
freed. Nothing is changed where the user chose: a threshold variable of
glibc's (``MALLOC_MMAP_THRESHOLD_``, ``MALLOC_TRIM_THRESHOLD_``,
``MALLOC_TOP_PAD_``, ``MALLOC_MMAP_MAX_``), ``GLIBC_TUNABLES`` naming
``glibc.malloc``, a preloaded library (``LD_PRELOAD``, e.g. jemalloc), or
``E2H_TORCH_MALLOC=default``, which keeps glibc's defaults.
"""
from __future__ import annotations

import ctypes
import os
import platform
import sys
from typing import Mapping

#: mallopt parameter numbers (malloc.h).
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
MMAP_THRESHOLD = 32 * 2**20
TRIM_THRESHOLD = 128 * 2**20
_USER_VARIABLES = ("MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_", "MALLOC_TOP_PAD_", "MALLOC_MMAP_MAX_")


def user_chose(environ: Mapping[str, str]) -> bool:
    """Whether the environment ``environ`` sets the allocator itself (then it is left alone)."""
    if environ.get("E2H_TORCH_MALLOC", "").strip().lower() == "default":
        return True
    if any(v in environ for v in _USER_VARIABLES) or "glibc.malloc." in environ.get("GLIBC_TUNABLES", ""):
        return True
    return bool(environ.get("LD_PRELOAD", "").strip())


def apply(environ: Mapping[str, str] = os.environ) -> bool:
    """Set the thresholds (see the module docstring) unless the user chose; True if they were set."""
    if not sys.platform.startswith("linux") or platform.libc_ver()[0] != "glibc" or user_chose(environ):
        return False
    try:
        libc = ctypes.CDLL("libc.so.6")
        return bool(libc.mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD)) and bool(libc.mallopt(_M_TRIM_THRESHOLD,
                                                                                          TRIM_THRESHOLD))
    except (OSError, AttributeError):
        return False


#: Whether importing the package set the thresholds.
APPLIED = apply()
