"""Tanh-squashed Gaussian policy acting in [−1, 1] (ALGORITHMS.md §0.3)."""

from __future__ import annotations

import itertools
import math

import torch
from torch import Tensor, nn

from stqe.nn.mixed import affine

LOG_STD_MIN, LOG_STD_MAX = -20.0, 2.0  # §0.3: the clamp of REDQ, TQC, ACC and RL-X
_EPS = 1e-6  # §0.3: ε inside log(1 − tanh²(u) + ε)
_HALF_LOG_2PI = 0.5 * math.log(2 * math.pi)


def gaussian_head(out: Tensor) -> tuple[Tensor, Tensor]:
    """Network output (…, 2A) -> (μ, clamped log σ), in fp32 even under bf16 autocast."""
    mu, log_std = out.float().chunk(2, dim=-1)
    return mu, log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)


def tanh_gaussian_sample(mu: Tensor, log_std: Tensor, noise: Tensor) -> tuple[Tensor, Tensor]:
    """a = tanh(μ + σ·noise) and log π(a|s) summed over action dims (…, 1) (§0.3)."""
    std = log_std.exp()
    u = mu + std * noise
    a = torch.tanh(u)
    # log N(u; μ, σ) with (u − μ)/σ = noise, minus the tanh Jacobian.
    logp = -0.5 * noise.pow(2) - log_std - _HALF_LOG_2PI - torch.log(1.0 - a.pow(2) + _EPS)
    return a, logp.sum(dim=-1, keepdim=True)


def mlp(sizes: list[int]) -> nn.Sequential:
    """ReLU MLP with a linear output layer."""
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(itertools.pairwise(sizes)):
        layers.append(nn.Linear(a, b))
        if i < len(sizes) - 2:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


def mlp_forward(net: nn.Sequential, x: Tensor) -> Tensor:
    """``net(x)`` for an :func:`mlp`; under bf16 autocast its first and last Linear layers run
    in fp32 (nn/mixed.py)."""
    if not torch.is_autocast_enabled(x.device.type):
        return net(x)
    linears = [m for m in net if isinstance(m, nn.Linear)]
    i, n = 0, len(linears)
    for m in net:
        if isinstance(m, nn.Linear):
            x = affine(i, n, m, x)
            i += 1
        else:
            x = m(x)
    return x


class TanhGaussianActor(nn.Module):
    """π(a|s): a = tanh(u), u ~ N(μ(s), σ(s)²), log-density of the normalized action.

    No ``log c`` action-scale term: the policy acts in [−1, 1] and an environment wrapper rescales
    (the REDQ/TQC/SB3 convention of §0.3).
    """

    def __init__(self, obs_dim: int, act_dim: int, hidden: list[int]) -> None:
        super().__init__()
        self.act_dim = act_dim
        self.net = mlp([obs_dim, *hidden, 2 * act_dim])

    def _dist(self, obs: Tensor) -> tuple[Tensor, Tensor]:
        return gaussian_head(mlp_forward(self.net, obs))

    def sample(
        self, obs: Tensor, generator: torch.Generator | None = None
    ) -> tuple[Tensor, Tensor]:
        """Reparameterized action (B, A) in (−1, 1) and its log-probability (B, 1).

        ``generator`` draws the Gaussian noise (the agent's own stream; torch's global RNG when
        ``None``), so training, evaluation and the bias probe never share a random stream."""
        mu, log_std = self._dist(obs)
        noise = torch.randn(mu.shape, generator=generator, device=mu.device, dtype=mu.dtype)
        return tanh_gaussian_sample(mu, log_std, noise)

    def deterministic(self, obs: Tensor) -> Tensor:
        """The mean action tanh(μ(s)) used for evaluation (§1 pitfall 5)."""
        mu, _ = self._dist(obs)
        return torch.tanh(mu)
