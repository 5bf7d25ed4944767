"""The glibc malloc thresholds set on import (``e2h_torch._allocator``): when, and what they do."""
from __future__ import annotations

import os
import platform
import subprocess
import sys
import textwrap

import pytest

from e2h_torch import _allocator

GLIBC = sys.platform.startswith("linux") and platform.libc_ver()[0] == "glibc"

# In a fresh process: import e2h_torch, then make a 24 MiB torch tensor and free it; print whether the thresholds
# were set, the MiB the block added to mmapped memory, and the MiB of free memory the heap keeps after it.
_CHILD = textwrap.dedent("""
    import ctypes
    import e2h_torch, torch
    from e2h_torch import _allocator
    class Info(ctypes.Structure):
        _fields_ = [(n, ctypes.c_size_t) for n in ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks",
                                                   "fsmblks", "uordblks", "fordblks", "keepcost")]
    libc = ctypes.CDLL("libc.so.6")
    libc.mallinfo2.restype = Info
    before = libc.mallinfo2().hblkhd
    x = torch.empty(24 * 2**20, dtype=torch.uint8).fill_(1)
    mapped = libc.mallinfo2().hblkhd - before
    del x
    print(_allocator.APPLIED, mapped / 2**20, libc.mallinfo2().fordblks / 2**20)
""")


def _child(**env: str):
    clean = {k: v for k, v in os.environ.items()
             if k not in _allocator._USER_VARIABLES + ("E2H_TORCH_MALLOC", "GLIBC_TUNABLES", "LD_PRELOAD")}
    out = subprocess.run([sys.executable, "-c", _CHILD], env={**clean, **env}, capture_output=True, text=True,
                         check=True).stdout.split()
    return out[0] == "True", float(out[1]), float(out[2])


@pytest.mark.parametrize("env", [
    {"E2H_TORCH_MALLOC": "default"}, {"E2H_TORCH_MALLOC": " Default "}, {"MALLOC_MMAP_THRESHOLD_": "65536"},
    {"MALLOC_TRIM_THRESHOLD_": "0"}, {"MALLOC_TOP_PAD_": "0"}, {"MALLOC_MMAP_MAX_": "0"},
    {"GLIBC_TUNABLES": "glibc.malloc.trim_threshold=0"}, {"LD_PRELOAD": "/usr/lib/libjemalloc.so.2"},
])
def test_user_choices_are_left_alone(env):
    assert _allocator.user_chose(env)
    assert not _allocator.apply(env)  # nothing is set


@pytest.mark.parametrize("env", [{}, {"E2H_TORCH_MALLOC": "tuned"}, {"GLIBC_TUNABLES": "glibc.cpu.x86_ibt=on"},
                                 {"LD_PRELOAD": "  "}])
def test_no_user_choice(env):
    assert not _allocator.user_chose(env)


@pytest.mark.skipif(not GLIBC, reason="the thresholds are glibc's (this platform has another C library)")
def test_import_keeps_freed_blocks_for_reuse():
    """With the thresholds a 24 MiB block comes from the heap and stays there, free, after it is freed (the next
    operation reuses it without page faults); with glibc's defaults (opt-out) it is mapped and unmapped."""
    applied, mapped, kept = _child()
    assert applied
    assert mapped == 0.0 and kept >= 24.0
    applied, mapped, kept = _child(E2H_TORCH_MALLOC="default")
    assert not applied
    assert mapped >= 24.0 and kept < 24.0
    applied, _, _ = _child(MALLOC_ARENA_MAX="2")  # a variable that is not a threshold: still applied
    assert applied
