"""bf16 autocast with fp32 thin layers: the first and last affine layer of every network.

Under ``precision = "bf16"`` the updates run inside ``torch.autocast(bfloat16)``. Rounding the
*thin* layers to bf16 buys no speed (their matmuls are a few percent of the FLOPs: the input
layer reads obs + action, the output layer writes one value per member) but costs accuracy where
it matters most: bf16 keeps 8 significant bits, so the raw observations enter the critics with
~0.4 % error and the values the target rule sorts come out rounded. That rounding noise is
independent across members, and a mean of the *lowest* N − K member values (AQE, STQE) picks
the members whose noise is negative: measured on ten trained fp32 checkpoints, the target of an
all-bf16 pass came out 0.10–0.23 lower than fp32 from the same weights while the all-member mean
was unbiased (benchmarks/results/bf16_target_bias_all_layers.md). So these two layers run in
fp32 (autocast off, fp32 input); the square hidden layers, almost all of the FLOPs, stay bf16.
That cut the bias to a third (benchmarks/results/bf16_target_bias.md) but did not remove the
lower κ that bf16 STQE runs end with (docs/speed.md, "bf16 precision").
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor


def is_thin(i: int, n: int) -> bool:
    """Whether affine layer ``i`` of ``n`` is the first or the last."""
    return i == 0 or i == n - 1


def affine(i: int, n: int, f: Callable[[Tensor], Tensor], x: Tensor) -> Tensor:
    """``f(x)`` for affine layer ``i`` of ``n``: in fp32 if it is thin and autocast is on."""
    if is_thin(i, n) and torch.is_autocast_enabled(x.device.type):
        with torch.autocast(x.device.type, enabled=False):
            return f(x.float())
    return f(x)
