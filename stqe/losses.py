"""Critic losses as pure functions (ALGORITHMS.md §1–4)."""

from __future__ import annotations

import torch
from torch import Tensor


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


def quantile_huber_loss(current: Tensor, target: Tensor) -> Tensor:
    """Quantile Huber loss with κ = 1 (§4; the official TQC normalisation: a plain mean).

    current: (E, B, M) online atoms; target: (B, J) kept target atoms (detached).
    L = mean over (E, B, M, J) of |τ_m − 1[δ < 0]| · Huber(δ), δ = target − current.
    """
    if current.dim() != 3:
        raise ValueError(f"current atoms must have shape (E, B, M), got {tuple(current.shape)}")
    if target.dim() != 2 or target.shape[0] != current.shape[1]:
        raise ValueError(
            f"target atoms must have shape (B, J) with B = {current.shape[1]}, "
            f"got {tuple(target.shape)}"
        )
    tau = quantile_fractions(current.shape[2], current.device)
    # target (B, J) -> (1, B, 1, J); current (E, B, M) -> (E, B, M, 1); δ: (E, B, M, J)
    delta = target[None, :, None, :] - current[..., None]
    abs_delta = delta.abs()
    huber = torch.where(abs_delta <= 1.0, 0.5 * delta.pow(2), abs_delta - 0.5)
    # τ (M,) -> (1, 1, M, 1); indicator on the detached δ
    weight = (tau[None, None, :, None] - (delta.detach() < 0).to(delta.dtype)).abs()
    return (weight * huber).mean()
