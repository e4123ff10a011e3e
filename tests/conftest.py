"""Shared fixtures: tiny configurations that train in well under a second on a CPU."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import pytest
import torch

from stqe.config import Config
from stqe.presets import make_config

# One intra-op thread: faster for these tiny tensors on a 2-core machine and keeps CPU results
# bit-for-bit reproducible between two runs inside one process.
torch.set_num_threads(1)

#: Overrides that shrink any preset to a few-second run (sizes, warm-up, logging, no plots).
TINY: dict[str, Any] = dict(
    critic_hidden=[32, 32],
    actor_hidden=[32, 32],
    batch_size=32,
    warmup=64,
    buffer_size=10_000,
    eval_every=100_000,
    eval_episodes=1,
    probe_episodes=0,
    log_every=100_000,
    device="cpu",
    plots=False,
    precision="fp32",  # hardware-independent numbers; test_precision covers bf16 and auto
)


@pytest.fixture
def tiny_config() -> Callable[..., Config]:
    """Factory: ``tiny_config("aqe", utd=2)`` is the AQE preset on Pendulum-v1, shrunk."""

    def make(algo: str = "sac", env: str = "Pendulum-v1", **overrides: Any) -> Config:
        return make_config(algo, env, **{**TINY, **overrides})

    return make


@pytest.fixture
def tiny_overrides() -> dict[str, Any]:
    """The TINY overrides as keyword arguments for the SB3-style classes (a fresh copy)."""
    return {k: list(v) if isinstance(v, list) else v for k, v in TINY.items()}
