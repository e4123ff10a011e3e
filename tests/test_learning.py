"""Learning checks (slow; excluded by default, run with ``python -m pytest -m learning``).

Thresholds are looser than the benchmark targets (benchmarks/learning.py) because one seed is
used here: they catch an agent that stopped learning, not a small regression.
"""

from __future__ import annotations

import pytest

from stqe import SAC, STQE, TQC

pytestmark = pytest.mark.learning


@pytest.mark.parametrize(
    ("cls", "steps", "threshold", "extra"),
    [
        (SAC, 10_000, -400.0, {}),
        (STQE, 12_000, -400.0, {}),
        (TQC, 12_000, -400.0, {}),
    ],
)
def test_pendulum_learns(cls, steps, threshold, extra):
    model = cls("Pendulum-v1", seed=0, device="cpu", probe_episodes=0, **extra)
    model.learn(steps)
    mean, _ = model.evaluate(episodes=10)
    assert mean >= threshold, f"{cls.__name__} reached only {mean:.1f} after {steps} steps"


def test_stqe_drop_count_moves():
    """K must leave its start value during a short STQE run (the calibrator is live)."""
    model = STQE("Pendulum-v1", seed=0, device="cpu", probe_episodes=0, precision="fp32")
    seen = set()
    for _ in range(8):
        model.learn(1000)
        seen.add(model.agent.drop)
    assert model.agent.calibrator is not None and model.agent.calibrator.count > 0
    assert len(seen) > 1, f"K never moved: {seen}"


def test_discrete_sac_learns_cartpole():
    """SAC-discrete balances CartPole-v1 (docs/discrete.md): well above the ~22 of a random
    policy after 15k steps with the preset's defaults and a 1000-step warm-up."""
    model = SAC(
        "CartPole-v1", seed=0, device="cpu", probe_episodes=0, warmup=1000, precision="fp32"
    )
    model.learn(15_000)
    mean, _ = model.evaluate(episodes=10)
    assert mean >= 200.0, f"SAC reached only {mean:.1f} on CartPole-v1 after 15000 steps"
