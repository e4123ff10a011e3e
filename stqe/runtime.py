"""Process-level performance settings for CPU training.

Large temporary tensors (the (E, B, 256) activations of a 10-member ensemble are 2.6 MB) exceed
glibc's default mmap threshold, so every allocation maps fresh pages and pays page faults on
first touch; on a 2-core machine that was about a quarter of a critic update. Raising the mmap
and trim thresholds lets freed blocks be reused (the effect PyTorch's CPU tuning guide gets from
jemalloc/tcmalloc). Set ``STQE_MALLOC_TUNING=0`` to leave the allocator alone.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import sys

_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3
_done = False


def tune_malloc(threshold: int = 1 << 30) -> bool:
    """Raise glibc's mmap/trim thresholds once per process; returns whether it was applied."""
    global _done
    if _done:
        return True
    if not sys.platform.startswith("linux") or os.environ.get("STQE_MALLOC_TUNING") == "0":
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        ok = bool(libc.mallopt(_M_MMAP_THRESHOLD, threshold)) and bool(
            libc.mallopt(_M_TRIM_THRESHOLD, threshold)
        )
    except (OSError, AttributeError):  # not glibc (musl, ...): nothing to tune
        return False
    _done = ok
    return ok
