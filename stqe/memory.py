"""Does the replay buffer fit? Its size in bytes and the free memory of its device.

Torch-free at import: torch is asked for a CUDA device's free memory inside
:func:`_available_memory` only (the CPU's comes from /proc/meminfo).
"""

from __future__ import annotations

import os
from typing import TYPE_CHECKING

from stqe.errors import StqeError

if TYPE_CHECKING:
    from stqe.config import Config


def replay_bytes(buffer_size: int, obs_dim: int, act_dim: int) -> int:
    """Bytes of the float32 replay buffer: obs, act, rew, next_obs, terminated, truncated."""
    return int(buffer_size) * (2 * int(obs_dim) + int(act_dim) + 3) * 4


def _available_memory(device_type: str, device: str = "") -> int | None:
    """Free memory in bytes on ``device_type`` (cpu: MemAvailable; cuda: mem_get_info), or None."""
    if device_type == "cpu":
        try:
            with open("/proc/meminfo") as fh:
                for line in fh:
                    if line.startswith("MemAvailable:"):
                        return int(line.split()[1]) * 1024
        except (OSError, ValueError, IndexError):
            pass
        try:
            return int(os.sysconf("SC_AVPHYS_PAGES")) * int(os.sysconf("SC_PAGE_SIZE"))
        except (AttributeError, OSError, ValueError):
            return None
    if device_type == "cuda":
        try:
            import torch

            index = int(device.split(":", 1)[1]) if device.startswith("cuda:") else None
            return int(torch.cuda.mem_get_info(index)[0])
        except (ImportError, RuntimeError, AssertionError, ValueError):
            return None
    return None


def check_buffer_memory(
    cfg: Config,
    obs_dim: int,
    act_dim: int,
    device_type: str,
    available: int | None = None,
    copies: int = 1,
) -> None:
    """Refuse a replay buffer (``copies`` of them: the seeds of one ``--seeds`` group) larger
    than the free memory of its device.

    ``available`` (bytes) overrides the measured free memory (tests); when it cannot be measured
    the check is skipped.
    """
    n = cfg.optim.buffer_size
    need = copies * replay_bytes(n, obs_dim, act_dim)
    if available is None:
        available = _available_memory(device_type, cfg.run.device)
    if available is None or need <= available:
        return
    what = f"replay buffer of {n} transitions needs"
    fix = "lower --buffer-size"
    if copies > 1:
        what = f"replay buffers of {copies} seeds x {n} transitions need"
        fix = "lower --buffer-size or train fewer seeds at once"
    raise StqeError(
        f"{what} {need / 2**30:.1f} GiB but only {available / 2**30:.1f} GiB of memory is "
        f"available; {fix}"
    )
