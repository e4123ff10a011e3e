"""Construction of one run, shaped like TorchRL's sota ``utils.py`` factories: the env pair and
the config checks (:func:`open_envs`), then the agent, replay buffer and probe streams
(:func:`build_run`), all held by one value, :class:`Run` (walk_in_the_park's "the run's state is
one value", so a snapshot is one call: stqe/snapshot.py).

Neither function touches the disk or a process setting. Between them the caller sets the torch
threads and seeds the global generators (``stqe.trainer.Trainer``): the networks' initial
weights are drawn from torch's global generator, so they must come after ``seed_everything``
for a run to be reproducible (and bit-identical to the runs made before this module existed).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from stqe.agent import Agent
from stqe.config import Config, check_buffer_memory, check_run_length, resolve
from stqe.discrete import DiscreteAgent
from stqe.envs import (
    EnvSpec,
    Spaces,
    check_spaces,
    env_source,
    make_env,
    make_eval_env,
    warn_no_time_limit,
)
from stqe.logger import RunLogger, Throughput
from stqe.replay import ReplayBuffer
from stqe.runtime import resolve_device, resolve_precision
from stqe.seeding import ProbeStreams


def make_agent(cfg: Config, spaces: Any, device: torch.device) -> Agent:
    """The agent for an env's :class:`stqe.envs.Spaces`: Box or Discrete actions."""
    if spaces.discrete:
        return DiscreteAgent(cfg, spaces.obs_dim, spaces.act_dim, device)
    return Agent(cfg, spaces.obs_dim, spaces.act_dim, device)


@dataclass
class Envs:
    """The training and evaluation envs of a run, their checked spaces and the device."""

    env: gym.Env
    eval_env: gym.Env
    spaces: Spaces
    source: str  # "id", or how a user env was given (checkpoints record it)
    device: torch.device


def open_envs(cfg: Config, env: EnvSpec | None = None, check_length: bool = False) -> Envs:
    """Make the env pair for ``cfg`` (``env``: a user env or factory instead of
    ``cfg.run.env``) and check the config against their spaces, before anything large is
    allocated. ``cfg.optim.precision`` becomes the precision that runs (never "auto")."""
    spec = cfg.run.env if env is None else env
    source = env_source(spec)
    device = resolve_device(cfg.run.device)
    cfg.optim.precision = resolve_precision(cfg.optim.precision, device)
    train_env = make_env(spec)
    eval_env = make_eval_env(spec, train_env)
    spaces = check_spaces(train_env)
    resolve(cfg, spaces.act_dim, spaces.discrete)
    warn_no_time_limit(train_env, cfg.calibrator.calibrate)
    check_buffer_memory(cfg, spaces.obs_dim, spaces.act_width, device.type)
    if check_length:
        check_run_length(cfg)
    return Envs(train_env, eval_env, spaces, source, device)


@dataclass(eq=False)
class Run:
    """The state of one run: what it trains with, and where its env step stands."""

    cfg: Config
    envs: Envs
    agent: Agent
    replay: ReplayBuffer
    probe: ProbeStreams
    run_dir: Path | None = None
    logger: RunLogger = field(default_factory=lambda: RunLogger(None, False))
    meter: Throughput = field(default_factory=Throughput)
    # counters (checkpointed: stqe/snapshot.py)
    env_step: int = 0
    episodes: int = 0
    evals: int = 0
    last_episode_return: float = math.nan
    reset_seed: int | None = None  # the seed of the next reset (the first one only)
    metrics: dict[str, float] | None = None  # the last update's, as floats
    # the current episode (not checkpointed: a checkpoint always holds an episode end)
    obs: np.ndarray | None = None  # None: the env must be reset before the next step
    ep_return: float = 0.0
    episode_end: bool = False  # whether the last env step ended an episode
    # the last episode-end snapshot, and the step of the last checkpoint written or loaded
    boundary: dict[str, Any] | None = None
    keep_snapshots: bool = False
    checkpoint_step: int | None = None

    @property
    def env(self) -> gym.Env:
        return self.envs.env

    @property
    def eval_env(self) -> gym.Env:
        return self.envs.eval_env

    @property
    def spaces(self) -> Spaces:
        return self.envs.spaces

    @property
    def obs_shape(self) -> tuple[int, ...]:
        return tuple(self.envs.env.observation_space.shape or ())


def build_run(cfg: Config, envs: Envs, run_dir: Path | None = None) -> Run:
    """The agent, replay buffer and probe streams of a run over ``envs``, at env step 0 (the
    caller has seeded the global generators: see the module docstring)."""
    spaces, device = envs.spaces, envs.device
    agent = make_agent(cfg, spaces, device)
    replay = ReplayBuffer(cfg.optim.buffer_size, spaces.obs_dim, spaces.act_width, device)
    probe = ProbeStreams(cfg.run.seed, device)
    envs.env.action_space.seed(cfg.run.seed)
    return Run(cfg, envs, agent, replay, probe, run_dir, reset_seed=cfg.run.seed)


def action_bounds(env: gym.Env) -> tuple[np.ndarray, np.ndarray]:
    """The low and high bounds of a Box env's own action space (RescaleAction inside)."""
    raw = env.env.action_space  # type: ignore[attr-defined]
    return np.asarray(raw.low, np.float64), np.asarray(raw.high, np.float64)
