"""Deterministic evaluation episodes and the critic-bias probe (ALGORITHMS.md §2).

Bias probe (REDQ's metric): roll out episodes with the current *stochastic* policy on a separate
env, compute per-pair MC returns, and compare the mean of all online critics at the visited
(s, a). Two returns are reported:
- ``soft``: REDQ's entropy-augmented return G_t = r_t + γ(G_{t+1} − α·log π(a_{t+1}|s_{t+1})) with
  the agent's *current learned* α (REDQ's code used a fixed 0.2; §2 pitfall 4);
- ``plain``: the discounted return without entropy, the quantity the ACC calibrator uses.
Normalised bias = bias / max(|mean return|, 10); std is the population std (np.std).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from stqe.agent import Agent
from stqe.calibration import discounted_returns
from stqe.config import RunConfig
from stqe.envs import time_limit
from stqe.seeding import ProbeStreams, eval_seeds


@dataclass
class EvalResult:
    mean: float
    std: float
    min: float
    max: float
    length: float
    returns: list[float] = field(default_factory=list)  # per episode
    lengths: list[int] = field(default_factory=list)


def episode_cap(env: gym.Env, default: int) -> int:
    """Steps after which an evaluation episode is cut: the env's time limit if it has one
    (:func:`time_limit`), else ``default`` (``eval_max_steps``), so an env that never
    ends cannot hang."""
    limit = time_limit(env)
    return limit if limit is not None else int(default)


def evaluate(
    agent: Agent, env: gym.Env, seeds: Sequence[int | None], max_steps: int = 10_000
) -> EvalResult:
    """Mean undiscounted return of deterministic episodes (tanh(μ), §1 pitfall 5), one episode
    per reset seed; each episode is cut after ``max_steps`` steps."""
    returns, lengths = [], []
    for seed in seeds:
        obs, _ = env.reset(seed=seed)
        done, ret, n = False, 0.0, 0
        while not done and n < max_steps:
            obs, r, term, trunc, _ = env.step(agent.act(obs, deterministic=True))
            ret, n, done = ret + float(r), n + 1, bool(term or trunc)
        returns.append(ret)
        lengths.append(n)
    a = np.asarray(returns)
    return EvalResult(
        float(a.mean()),
        float(a.std()),
        float(a.min()),
        float(a.max()),
        float(np.mean(lengths)),
        [float(x) for x in returns],
        lengths,
    )


def evaluate_policy(
    agent: Agent, env: gym.Env, seed: int, episodes: int, eval_max_steps: int
) -> EvalResult:
    """:func:`evaluate` on the start states of the evaluation stream of ``seed``
    (:func:`stqe.seeding.eval_seeds`), episodes cut at the env's time limit or
    ``eval_max_steps``: the one evaluation call of the trainer, the API and EvalCallback."""
    return evaluate(agent, env, eval_seeds(seed, episodes), episode_cap(env, eval_max_steps))


def eval_row(agent: Agent, env: gym.Env, r: RunConfig, probe: ProbeStreams) -> dict[str, Any]:
    """eval.csv's measured columns: the deterministic evaluation, the drop count and knob, and
    (with ``probe_episodes``) the bias probe on the probe's own streams."""
    res = evaluate_policy(agent, env, r.seed, r.eval_episodes, r.eval_max_steps)
    row: dict[str, Any] = {
        "return_mean": res.mean,
        "return_std": res.std,
        "return_min": res.min,
        "return_max": res.max,
        "episode_length": res.length,
        "drop": agent.drop,
        "knob": agent.knob,
    }
    if r.probe_episodes > 0:
        seeds = probe.reset_seeds(r.probe_episodes)
        b = bias_probe(agent, env, seeds, probe.noise, cutoff=r.probe_mc_cutoff)
        row.update(
            {
                "bias_mean": b.bias_mean,
                "bias_std": b.bias_std,
                "bias_mean_plain": b.bias_mean_plain,
                "bias_std_plain": b.bias_std_plain,
                "probe_q_mean": b.q_mean,
                "probe_return_mean": b.return_mean,
                "probe_pairs": b.pairs,
            }
        )
    return row


@dataclass
class BiasResult:
    bias_mean: float  # normalised mean bias, soft return
    bias_std: float
    bias_mean_plain: float  # normalised mean bias, plain discounted return
    bias_std_plain: float
    q_mean: float
    return_mean: float  # soft
    pairs: int


def _soft_returns(
    rewards: np.ndarray, next_logp: np.ndarray, gamma: float, alpha: float
) -> np.ndarray:
    """G_{T−1} = r_{T−1};  G_t = r_t + γ(G_{t+1} − α·log π(a_{t+1}|s_{t+1})) (REDQ bias_utils)."""
    out = np.empty(len(rewards))
    acc = 0.0
    for t in range(len(rewards) - 1, -1, -1):
        acc = (
            rewards[t]
            if t == len(rewards) - 1
            else rewards[t] + gamma * (acc - alpha * next_logp[t + 1])
        )
        out[t] = acc
    return out


@torch.no_grad()
def bias_probe(
    agent: Agent,
    env: gym.Env,
    seeds: Sequence[int | None],
    noise: torch.Generator | None = None,
    max_pairs_per_episode: int = 1000,
    cutoff: int = 0,
) -> BiasResult:
    """REDQ-style critic-bias probe on fresh stochastic rollouts, one per reset seed; actions
    draw their noise from ``noise`` (the probe's own stream, never the training one).
    ``cutoff`` > 0 keeps only the first ``cutoff`` pairs of each rollout, with returns summed
    to the rollout's end (REDQ's ``n_mc_cutoff``, ALGORITHMS.md §2); 0 keeps every pair."""
    gamma, alpha = agent.cfg.optim.gamma, float(agent.alpha)
    obs_all, act_all, soft_all, plain_all = [], [], [], []
    for seed in seeds:
        obs, _ = env.reset(seed=seed)
        done = False
        o_l: list[np.ndarray] = []
        a_l: list[np.ndarray] = []
        r_l: list[float] = []
        lp_l: list[float] = []
        while not done and len(r_l) < max_pairs_per_episode:
            x = torch.as_tensor(np.asarray(obs, np.float32), device=agent.device)[None]
            a, logp = agent.actor.sample(x, noise)
            a_np = a[0].cpu().numpy()
            next_obs, r, term, trunc, _ = env.step(a_np)
            o_l.append(np.asarray(obs, np.float32))
            a_l.append(a_np)
            r_l.append(float(r))
            lp_l.append(float(logp))
            obs, done = next_obs, bool(term or trunc)
        rew = np.asarray(r_l)
        keep = cutoff if cutoff > 0 else len(r_l)
        soft_all.append(_soft_returns(rew, np.asarray(lp_l), gamma, alpha)[:keep])
        plain_all.append(discounted_returns(rew, gamma)[:keep])
        obs_all.extend(o_l[:keep])
        act_all.extend(a_l[:keep])
    obs_t = torch.as_tensor(np.stack(obs_all), device=agent.device)
    act_t = torch.as_tensor(np.stack(act_all), device=agent.device)
    q = agent.q_estimate(obs_t, act_t, "all").cpu().numpy().astype(np.float64)
    soft, plain = np.concatenate(soft_all), np.concatenate(plain_all)

    def norm(ret: np.ndarray) -> tuple[float, float]:
        scale = max(abs(float(ret.mean())), 10.0)
        b = q - ret
        return float(b.mean() / scale), float(b.std() / scale)

    sm, ss = norm(soft)
    pm, ps = norm(plain)
    return BiasResult(sm, ss, pm, ps, float(q.mean()), float(soft.mean()), len(q))
