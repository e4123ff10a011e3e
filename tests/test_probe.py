"""The critic-bias probe's numbers on a hand-built critic (ALGORITHMS.md §2, REDQ's metric):
soft and plain MC returns in closed form on a constant-reward env with a time limit, the
normalisation max(|mean G|, 10), and ``probe_mc_cutoff`` (REDQ's ``n_mc_cutoff``): only the first
c pairs of each rollout, their returns still summed to the rollout's end."""

from __future__ import annotations

import csv
from pathlib import Path
from types import SimpleNamespace

import gymnasium as gym
import numpy as np
import pytest
import torch

from stqe import SAC
from stqe.errors import StqeError
from stqe.evaluation import bias_probe

GAMMA, ALPHA, LOGP, Q, T = 0.9, 0.5, -1.0, 5.0, 10


class ConstantReward(gym.Env):
    """Reward 1 at every step, never terminates: a TimeLimit cuts it."""

    observation_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return np.zeros(1, np.float32), {}

    def step(self, action):
        return np.zeros(1, np.float32), 1.0, False, False, {}


class HandBuiltAgent:
    """What the probe reads of an agent: γ, α, a policy with log π = LOGP at every action, and
    the mean of all online critics, here Q at every pair."""

    def __init__(self) -> None:
        self.cfg = SimpleNamespace(optim=SimpleNamespace(gamma=GAMMA))
        self.alpha = torch.tensor(ALPHA)
        self.device = torch.device("cpu")
        self.actor = SimpleNamespace(
            sample=lambda x, noise: (torch.zeros(1, 1), torch.tensor([LOGP]))
        )

    def q_estimate(self, obs: torch.Tensor, act: torch.Tensor, how: str) -> torch.Tensor:
        assert how == "all"
        return torch.full((obs.shape[0],), Q)


def _want(pairs: int) -> dict[str, float]:
    """The probe's normalised bias over the first ``pairs`` of a T-step episode, worked out in
    closed form: plain G_t = Σ_{k<T−t} γ^k; soft G_t adds −α·log π of each later action,
    Σ_{1≤k<T−t} α·γ^k; mean and population std of Q − G over max(|mean G|, 10)."""
    left = T - np.arange(pairs)
    plain = (1 - GAMMA**left) / (1 - GAMMA)
    soft = plain + (-ALPHA * LOGP) * (plain - 1)  # Σ_{k=1}^{n-1} γ^k = plain − 1
    out = {}
    for name, g in (("soft", soft), ("plain", plain)):
        scale = max(abs(g.mean()), 10.0)
        out[f"{name}_mean"] = float((Q - g).mean() / scale)
        out[f"{name}_std"] = float((Q - g).std() / scale)
    return out


@pytest.mark.parametrize("cutoff", [0, 4, T, 50])
def test_probe_bias_on_a_hand_built_critic_matches_the_closed_form(cutoff: int) -> None:
    env = gym.wrappers.TimeLimit(ConstantReward(), max_episode_steps=T)
    res = bias_probe(HandBuiltAgent(), env, [0, 1, 2], cutoff=cutoff)  # type: ignore[arg-type]
    pairs = min(cutoff, T) if cutoff else T
    want = _want(pairs)
    assert res.pairs == 3 * pairs  # three rollouts, the same pairs each
    assert res.bias_mean == pytest.approx(want["soft_mean"], rel=1e-12)
    assert res.bias_std == pytest.approx(want["soft_std"], rel=1e-12)
    assert res.bias_mean_plain == pytest.approx(want["plain_mean"], rel=1e-12)
    assert res.bias_std_plain == pytest.approx(want["plain_std"], rel=1e-12)
    assert res.q_mean == pytest.approx(Q)
    # the cutoff keeps early pairs, whose returns miss less of the cut tail: less bias
    if 0 < cutoff < T:
        assert res.bias_mean_plain < _want(T)["plain_mean"]


def test_probe_cutoff_in_a_run_keeps_that_many_pairs_per_rollout(tmp_path: Path) -> None:
    """``probe_mc_cutoff`` reaches the probe from the config: Pendulum-v1 rollouts are 200 steps,
    so 2 rollouts with c = 30 give 60 pairs at every evaluation (400 without it)."""
    kw = dict(seed=0, warmup=64, batch_size=32, critic_hidden=[16], actor_hidden=[16],
              eval_every=100, eval_episodes=1, probe_episodes=2, threads=1, device="cpu",
              tensorboard=False, plots=False)  # fmt: skip
    for cutoff, pairs in ((30, 60), (0, 400)):
        run = tmp_path / f"c{cutoff}"
        SAC("Pendulum-v1", probe_mc_cutoff=cutoff, run_dir=str(run), **kw).learn(200)
        with open(run / "eval.csv", newline="") as fh:
            got = [float(r["probe_pairs"]) for r in csv.DictReader(fh)]
        assert got and all(p == pairs for p in got), got


def test_negative_probe_cutoff_is_refused_with_the_fix() -> None:
    with pytest.raises(StqeError, match="probe_mc_cutoff must be >= 0"):
        SAC("Pendulum-v1", probe_mc_cutoff=-1)
