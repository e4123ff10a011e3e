"""Vectorized critic ensemble: weights stored as (E, in, out), one batched matmul per layer.

The ensemble is one set of batched weights, never a Python list of modules; one optimiser covers
all members; the target copy is owned by the same module (docs/architecture.md, "Performance
notes").
"""

from __future__ import annotations

import copy
import itertools
import math
from typing import cast

import torch
from torch import Tensor, nn

from stqe.nn.mixed import affine


class EnsembleLinear(nn.Module):
    """E independent affine maps ``x_e @ W_e + b_e`` computed with one ``baddbmm``.

    Each member is initialised like ``torch.nn.Linear`` (uniform in ±1/sqrt(in)) from its own
    slice, so member e of an ensemble equals an ``nn.Linear`` with weight ``W_e.T``.
    """

    def __init__(self, members: int, in_features: int, out_features: int) -> None:
        super().__init__()
        self.members, self.in_features, self.out_features = members, in_features, out_features
        self.weight = nn.Parameter(torch.empty(members, in_features, out_features))
        self.bias = nn.Parameter(torch.empty(members, 1, out_features))
        bound = 1.0 / math.sqrt(in_features)
        nn.init.uniform_(self.weight, -bound, bound)
        nn.init.uniform_(self.bias, -bound, bound)

    def forward(self, x: Tensor, members: Tensor | None = None) -> Tensor:
        """x: (E', B, in) or (B, in) shared by all members -> (E', B, out).

        ``members`` (a long tensor of member indices) restricts the pass to a subset, E' = len.
        """
        w: Tensor = self.weight
        b: Tensor = self.bias
        if members is not None:
            w, b = w.index_select(0, members), b.index_select(0, members)
        return ensemble_mlp(x, [(w, b)])  # one layer: the shared baddbmm, no ReLU


def ensemble_mlp(x: Tensor, layers: list[tuple[Tensor, Tensor]]) -> Tensor:
    """E ReLU MLPs over given weights: (B, in) shared, or (E, B, in) per member -> (E, B, out).

    ``layers`` = [(W (E, in, out), b (E, 1, out)), …]; the one implementation of the critic's
    arithmetic (EnsembleMLP and the seed group of stqe/multiseed.py both call it). Under bf16
    autocast the first and last layers run in fp32 (nn/mixed.py)."""
    n = len(layers)
    for i, (w, b) in enumerate(layers):
        if x.dim() == 2:
            x = x.expand(w.shape[0], *x.shape)  # stride-0 view, no copy

        def layer(h: Tensor, w: Tensor = w, b: Tensor = b) -> Tensor:
            return torch.baddbmm(b, h, w)

        x = affine(i, n, layer, x)
        if i < n - 1:
            x = x.relu_()  # in place: baddbmm's backward does not need its output
    return x


class EnsembleMLP(nn.Module):
    """E independent ReLU MLPs in lock-step: (B, in) -> (E, B, out)."""

    def __init__(self, members: int, in_features: int, hidden: list[int], out_features: int):
        super().__init__()
        sizes = [in_features, *hidden, out_features]
        self.layers = nn.ModuleList(
            EnsembleLinear(members, a, b) for a, b in itertools.pairwise(sizes)
        )

    def _linears(self) -> list[EnsembleLinear]:
        return [cast(EnsembleLinear, layer) for layer in self.layers]

    def forward(self, x: Tensor, members: Tensor | None = None) -> Tensor:
        wb: list[tuple[Tensor, Tensor]] = [(lin.weight, lin.bias) for lin in self._linears()]
        if members is not None:
            wb = [(w.index_select(0, members), b.index_select(0, members)) for w, b in wb]
        return ensemble_mlp(x, wb)


class EnsembleCritic(nn.Module):
    """Q-ensemble with its target copy: online(s, a) and target(s, a) -> (E, B, K)."""

    def __init__(
        self, obs_dim: int, act_dim: int, members: int, outputs: int, hidden: list[int]
    ) -> None:
        super().__init__()
        self.members, self.outputs = members, outputs
        self.online = EnsembleMLP(members, obs_dim + act_dim, hidden, outputs)
        self.target = copy.deepcopy(self.online)
        self.target.requires_grad_(False)

    def forward(self, obs: Tensor, act: Tensor, members: Tensor | None = None) -> Tensor:
        """Online values (E', B, K)."""
        return self.online(torch.cat([obs, act], dim=-1), members)

    @torch.no_grad()
    def target_values(self, obs: Tensor, act: Tensor, members: Tensor | None = None) -> Tensor:
        """Target-network values (E', B, K), no graph."""
        return self.target(torch.cat([obs, act], dim=-1), members)

    def online_parameters(self) -> list[nn.Parameter]:
        return list(self.online.parameters())

    @torch.no_grad()
    def polyak_update(self, tau: float) -> None:
        """target ← (1 − τ)·target + τ·online, as one fused foreach op over all tensors."""
        torch._foreach_lerp_(list(self.target.parameters()), list(self.online.parameters()), tau)
