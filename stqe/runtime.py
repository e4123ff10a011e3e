"""Process-level performance settings for CPU training.

Large temporary tensors (the (E, B, 256) activations of a 10-member ensemble are 2.6 MB) exceed
glibc's default mmap threshold, so every allocation maps fresh pages and pays page faults on
first touch; on a 2-core machine that was about a quarter of a critic update. Raising the mmap
and trim thresholds lets freed blocks be reused (the effect PyTorch's CPU tuning guide gets from
jemalloc/tcmalloc). Set ``STQE_MALLOC_TUNING=0`` to leave the allocator alone.

Denormal floats: Adam's first moment of a dead ReLU unit decays by β₁ = 0.9 per step through
the subnormal range (below 1.2e-38) before it reaches zero, and x86 cores take a microcode
assist on every subnormal operand. With a few percent of such entries the fused Adam step of a
10-member critic took 1.8 ms instead of 0.34 ms. ``configure_cpu`` turns on flush-to-zero and
denormals-are-zero (what TensorFlow does on its CPU threads), so subnormals read and write as 0;
values that small (|x| < 1.2e-38) have no effect on a network whose weights are ~1e-2 (STQE
runs on Pendulum evaluated bit-identically with and without the flush). The flag
is per thread and torch's intra-op threads inherit it only when they are created, so it is set
before ``torch.set_num_threads``; a process that already ran parallel torch ops keeps subnormal
arithmetic on its existing worker threads (slower, same results to ~1e-38). Set
``STQE_FLUSH_DENORMAL=0`` to leave the floating-point mode alone.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import sys

import torch

from stqe.errors import StqeError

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


def flush_denormals() -> bool:
    """Turn on flush-to-zero / denormals-are-zero for this thread (and threads created after
    it); returns whether it is on. ``STQE_FLUSH_DENORMAL=0`` leaves the mode alone."""
    if os.environ.get("STQE_FLUSH_DENORMAL") == "0":
        return False
    return bool(torch.set_flush_denormal(True))


def configure_cpu(threads: int = 0) -> None:
    """The process settings of a CPU training run, in the order that makes them stick:
    flush denormals, then the intra-op thread count (``threads`` > 0), then the allocator."""
    flush_denormals()
    if threads > 0:
        torch.set_num_threads(threads)
    tune_malloc()


# ---------------------------------------------------------------------------- precision "auto"
#: oneDNN ISA caps (ONEDNN_MAX_CPU_ISA) that still allow AMX tiles
_AMX_CAPS = ("ALL", "DEFAULT", "AVX512_CORE_AMX", "AVX512_CORE_AMX_FP16", "AVX10_1_512_AMX")


def cpu_has_amx() -> bool:
    """Whether this CPU runs bf16 matmuls on AMX tiles (Intel Sapphire Rapids and later) and
    oneDNN is not capped below them with ``ONEDNN_MAX_CPU_ISA``."""
    cap = os.environ.get("ONEDNN_MAX_CPU_ISA", "ALL").upper()
    if cap not in _AMX_CAPS:
        return False
    probe = getattr(torch.cpu, "_is_amx_tile_supported", None)  # torch >= 2.2; private
    try:
        return bool(probe()) if probe is not None else False
    except RuntimeError:
        return False


def resolve_precision(precision: str, device: torch.device) -> str:
    """The precision a run uses: ``auto`` is bf16 on a CPU with AMX, else fp32.

    Measured (benchmarks/precision_isa.py, STQE env step on one machine with oneDNN capped):
    bf16 is 1.4–1.6× faster than fp32 with AMX, 0.66–0.74× with AVX512-BF16 only, 0.31–0.36×
    with AVX-512 only, and a bf16 batched matmul is 100–140× slower than fp32 on AVX2, where torch
    runs it in its own fallback kernel. On CUDA ``auto`` is fp32: bf16 speed there is not
    measured yet (``--precision bf16`` uses the tensor cores of sm80+ GPUs)."""
    if precision != "auto":
        return precision
    return "bf16" if device.type == "cpu" and cpu_has_amx() else "fp32"


def resolve_device(name: str) -> torch.device:
    """'auto' → CUDA when available, else CPU; clear error for an unusable device."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        dev = torch.device(name)
    except RuntimeError:
        raise StqeError(f"unknown device '{name}'; use auto, cpu or cuda[:N]") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise StqeError(f"device '{name}' requested but CUDA is not available; use --device cpu")
    return dev
