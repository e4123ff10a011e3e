"""The ``compile`` setting: ``torch.compile`` of the critic networks with an eager fallback.

Only the critic passes of the critic steps are compiled (the online forward with its backward,
and the target forward): fixed shapes (B, in) every step, so each compiles once. The modules
themselves stay eager (state dicts, evaluation, the calibration's 8192-row estimates and the
actor step's frozen-critic pass would each need graphs of their own); the compiled wrappers
share their parameters. Compilation is lazy in torch and its failures (no C++ compiler, an
unsupported platform) surface at the first forward or backward, so ``compile_critic`` runs both
passes once on the first minibatch's shapes and falls back to the eager modules with a warning
if anything fails.
"""

from __future__ import annotations

import contextlib
import warnings
from typing import Any

import torch
from torch import Tensor, nn


def compile_critic(
    online: nn.Module,
    target: nn.Module,
    x: Tensor,
    x_next: Tensor,
    members: Tensor | None,
    autocast: contextlib.AbstractContextManager[Any],
) -> tuple[Any, Any]:
    """(online, target) callables: compiled and tried once on these inputs, else the modules.

    The trial's gradients are left in ``online``'s ``.grad``; the caller zeroes them."""
    try:
        c_online = torch.compile(online, dynamic=False)
        c_target = torch.compile(target, dynamic=False)
        with autocast:
            c_online(x).float().sum().backward()
            with torch.no_grad():
                c_target(x_next, members)
    except Exception as exc:  # any compiler failure: the same update, eagerly
        first = " ".join(str(exc).split())[:200]
        warnings.warn(
            f"compile: torch.compile of the critic failed ({type(exc).__name__}: {first}); "
            "training continues eagerly (set compile=False to skip the attempt)",
            RuntimeWarning,
            stacklevel=3,
        )
        return online, target
    return c_online, c_target
