"""Losses as pure functions (ALGORITHMS.md §1–4): the SAC formulas that the single agent
(agent.py, discrete.py) and the seed group (multiseed.py) both call, and the critic losses."""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor


# ----------------------------------------------------------------------------- SAC (§1)
def soft_td_target(rew: Tensor, terminated: Tensor, gamma: float, next_value: Tensor) -> Tensor:
    """y = r + γ·(1 − terminated)·V(s'), with V(s') the soft next value (``soft_value``, or
    its expectation over a Discrete policy). Truncated transitions bootstrap: the mask uses
    ``terminated`` only (§0.2). rew, terminated: (B, 1); next_value: (B, K')."""
    mask = 1.0 - terminated
    return rew + gamma * mask * next_value


def soft_value(backup: Tensor, alpha: Tensor, logp: Tensor) -> Tensor:
    """The soft value of the next action: rule(Q̄(s', ã')) − α·log π(ã'|s')."""
    return backup - alpha * logp


def actor_loss(alpha: Tensor, logp: Tensor, value: Tensor) -> Tensor:
    """E[α·log π(ã|s) − Q̂(s, ã)] with Q̂ the rule's actor value; logp (B, 1), value (B,)."""
    return (alpha * logp.squeeze(-1) - value).mean()


def alpha_loss(log_alpha: Tensor, logp: Tensor, target_entropy: float) -> Tensor:
    """−E[log α·(log π + H̄)]: the temperature rises while the entropy is below its target."""
    return -(log_alpha * (logp.detach() + target_entropy)).mean()


# ------------------------------------------------------------------------- critic losses
def ensemble_mse(current: Tensor, target: Tensor) -> Tensor:
    """Σ_members mean_{B,K} (Q − y)² (§1–3: every member/head regresses to the same y).

    Summing over members makes one Adam over the stacked weights equal to one Adam per member.
    current: (E, B, K); target: (B, 1) or (B, K).
    """
    if current.dim() != 3 or target.dim() != 2 or target.shape[0] != current.shape[1]:
        raise ValueError(
            f"ensemble_mse expects current (E, B, K) and target (B, 1|K), got "
            f"{tuple(current.shape)} and {tuple(target.shape)}"
        )
    # target (B, K') -> (1, B, K') broadcast over members
    return (current - target.unsqueeze(0)).pow(2).mean(dim=(1, 2)).sum()


def quantile_fractions(n: int, device: torch.device | None = None) -> Tensor:
    """Midpoint fractions τ_m = (2m − 1) / (2M), m = 1..M (§4)."""
    return (torch.arange(n, device=device, dtype=torch.float32) + 0.5) / n


class _QuantileHuber(torch.autograd.Function):
    """Exact κ = 1 quantile Huber loss in O(E·B·M·log J) instead of O(E·B·M·J).

    For one current atom θ and the sorted targets y_1 ≤ … ≤ y_J of its sample, δ_j = y_j − θ
    falls into four contiguous ranges of j: δ < −1 (linear, weight 1 − τ), −1 ≤ δ < 0
    (quadratic, 1 − τ), 0 ≤ δ ≤ 1 (quadratic, τ), δ > 1 (linear, τ). The ranges are found by
    binary search and each range's Σ w·Huber(δ) and Σ w·Huber'(δ) follow from prefix sums of
    y and y² (float64, centred per sample to avoid cancellation). Same value and gradient as the
    pairwise form (``quantile_huber_loss_reference``), which is what the tests check.
    """

    @staticmethod
    def forward(ctx: Any, current: Tensor, target: Tensor, tau: Tensor) -> Tensor:
        e, b, m = current.shape
        j = target.shape[1]
        y = target.detach().to(torch.float64).sort(dim=1).values  # (B, J) ascending
        centre = y.mean(dim=1, keepdim=True)  # (B, 1)
        y = y - centre
        theta = (
            current.detach().to(torch.float64).permute(1, 0, 2).reshape(b, e * m) - centre
        ).contiguous()
        zero = y.new_zeros(b, 1)
        s1 = torch.cat([zero, y.cumsum(1)], dim=1)  # (B, J+1) prefix Σ y
        s2 = torch.cat([zero, y.pow(2).cumsum(1)], dim=1)  # (B, J+1) prefix Σ y²
        ys = y.contiguous()
        k1 = torch.searchsorted(ys, theta - 1.0, side="left")  # #{δ < −1}, (B, E·M)
        k2 = torch.searchsorted(ys, theta, side="left")  # #{δ < 0}
        k3 = torch.searchsorted(ys, theta + 1.0, side="right")  # #{δ ≤ 1}
        kj = torch.full_like(k1, j)
        kz = torch.zeros_like(k1)

        def rng(s: Tensor, lo: Tensor, hi: Tensor) -> Tensor:
            return s.gather(1, hi) - s.gather(1, lo)

        n1, n2, n3, n4 = (
            (k1 - kz).double(),
            (k2 - k1).double(),
            (k3 - k2).double(),
            (kj - k3).double(),
        )
        y1, y2, y3, y4 = rng(s1, kz, k1), rng(s1, k1, k2), rng(s1, k2, k3), rng(s1, k3, kj)
        q2, q3 = rng(s2, k1, k2), rng(s2, k2, k3)
        # τ per pooled column: column e·M + m has τ_m; (E·M,) -> (1, E·M)
        t = tau.to(torch.float64).repeat(e)[None, :]
        u = 1.0 - t
        th2 = theta.pow(2)
        loss = (
            u * (theta * n1 - y1 - 0.5 * n1)  # δ < −1: |δ| − ½
            + u * 0.5 * (q2 - 2 * theta * y2 + n2 * th2)  # −1 ≤ δ < 0: ½δ²
            + t * 0.5 * (q3 - 2 * theta * y3 + n3 * th2)  # 0 ≤ δ ≤ 1: ½δ²
            + t * (y4 - theta * n4 - 0.5 * n4)
        )  # δ > 1: δ − ½
        # d/dθ Σ_j w·Huber(y_j − θ) = −Σ_j w·clip(y_j − θ, −1, 1)
        grad = u * n1 + u * (theta * n2 - y2) + t * (theta * n3 - y3) - t * n4
        total = e * b * m * j
        grad = (grad / total).view(b, e, m).permute(1, 0, 2).to(current.dtype)
        ctx.save_for_backward(grad.contiguous())
        return (loss.sum() / total).to(current.dtype)

    @staticmethod
    def backward(ctx: Any, grad: Tensor) -> tuple[Tensor, None, None]:
        (g,) = ctx.saved_tensors
        return g * grad, None, None


def quantile_huber_loss(current: Tensor, target: Tensor) -> Tensor:
    """Quantile Huber loss with κ = 1 (§4; the official TQC normalisation: a plain mean).

    current: (E, B, M) online atoms; target: (B, J) kept target atoms (treated as constants).
    L = mean over (E, B, M, J) of |τ_m − 1[δ < 0]| · Huber(δ), δ = target − current,
    τ_m = (2m − 1)/(2M).
    """
    if current.dim() != 3:
        raise ValueError(f"current atoms must have shape (E, B, M), got {tuple(current.shape)}")
    if target.dim() != 2 or target.shape[0] != current.shape[1]:
        raise ValueError(
            f"target atoms must have shape (B, J) with B = {current.shape[1]}, "
            f"got {tuple(target.shape)}"
        )
    tau = quantile_fractions(current.shape[2], current.device).to(current.dtype)
    return _QuantileHuber.apply(current, target, tau)


def quantile_huber_loss_reference(current: Tensor, target: Tensor) -> Tensor:
    """The same loss written op by op (autograd); the fused version is tested against it."""
    tau = quantile_fractions(current.shape[2], current.device).to(current.dtype)
    delta = target.detach()[None, :, None, :] - current[..., None]
    abs_delta = delta.abs()
    huber = torch.where(abs_delta <= 1.0, 0.5 * delta.pow(2), abs_delta - 0.5)
    weight = (tau[None, None, :, None] - (delta.detach() < 0).to(delta.dtype)).abs()
    return (weight * huber).mean()
