"""Networks for a Discrete(n) action space: a categorical actor and a per-action critic head.

SAC-discrete (Christodoulou 2019, arXiv:1910.07207): the actor outputs π(·|s) over the n
actions, and each critic member outputs Q(s, ·) for all n actions at once (one forward pass of
the state), so the soft value Σ_a π(a|s)(Q(s, a) − α log π(a|s)) is an exact expectation.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor, nn

from stqe.nn.actor import mlp, mlp_forward
from stqe.nn.ensemble import EnsembleCritic


class CategoricalActor(nn.Module):
    """π(a|s) = softmax(logits(s))_a over n actions."""

    def __init__(self, obs_dim: int, n_actions: int, hidden: list[int]) -> None:
        super().__init__()
        self.n_actions = n_actions
        self.net = mlp([obs_dim, *hidden, n_actions])

    def probs(self, obs: Tensor) -> tuple[Tensor, Tensor]:
        """(π(·|s), log π(·|s)), each (B, n), in fp32 even under bf16 autocast."""
        logp = torch.log_softmax(mlp_forward(self.net, obs).float(), dim=-1)
        return logp.exp(), logp

    def sample(
        self, obs: Tensor, generator: torch.Generator | None = None
    ) -> tuple[Tensor, Tensor]:
        """A sampled action index (B,) and its log-probability (B, 1); ``generator`` as for
        the tanh-Gaussian actor (the caller's own random stream)."""
        p, logp = self.probs(obs)
        a = torch.multinomial(p, 1, generator=generator)  # (B, 1)
        return a.squeeze(-1), logp.gather(-1, a)

    def deterministic(self, obs: Tensor) -> Tensor:
        """The most probable action (B,), used for evaluation."""
        return self.net(obs).argmax(dim=-1)


class DiscreteEnsembleCritic(EnsembleCritic):
    """E members, each Q(s, ·) with ``outputs`` values per action: (E, B, n, outputs).

    The continuous critic with no action input and n·outputs units in its last layer, so the
    target copy, the Polyak update and the optimiser's parameters are the same code."""

    def __init__(
        self, obs_dim: int, n_actions: int, members: int, outputs: int, hidden: list[int]
    ) -> None:
        super().__init__(obs_dim, 0, members, n_actions * outputs, hidden)
        self.outputs, self.n_actions = outputs, n_actions

    def split(self, flat: Tensor) -> Tensor:
        """(E, B, n·outputs) network output -> (E, B, n, outputs)."""
        e, b, _ = flat.shape
        return flat.view(e, b, self.n_actions, self.outputs)

    def all_actions(self, obs: Tensor, members: Tensor | None = None) -> Tensor:
        """Online values of every action (E', B, n, outputs)."""
        return self.split(self.online(obs, members))


def at_actions(q: Tensor, act: Tensor) -> Tensor:
    """Values at given actions: q (E, B, n, K), act (B,) or (B, 1) indices (any dtype holding
    whole numbers, e.g. the float replay column) -> (E, B, K)."""
    e, b, _, k = q.shape
    idx = act.reshape(1, b, 1, 1).long().expand(e, b, 1, k)
    return q.gather(2, idx).squeeze(2)


def per_action(fn: Callable[[Tensor], Tensor], q: Tensor) -> Tensor:
    """Apply a member-reducing rule function (E, B', K) -> (B', …) to every action separately:
    q (E, B, n, K) is viewed as (E, B·n, K), so the rule reduces over members (and heads) for
    each (sample, action) pair; returns (B, n, …)."""
    e, b, n, k = q.shape
    out = fn(q.reshape(e, b * n, k))
    return out.reshape(b, n, *out.shape[1:])
