"""Construction: the agent for an env's spaces (the first piece of the redesign's ``build.py``,
which is to gather the rest of a run's construction from trainer.py). It sits above both agent
classes, so ``agent.py`` no longer imports ``discrete.py`` (no cycle)."""

from __future__ import annotations

from typing import Any

import torch

from stqe.agent import Agent
from stqe.config import Config
from stqe.discrete import DiscreteAgent


def make_agent(cfg: Config, spaces: Any, device: torch.device) -> Agent:
    """The agent for an env's :class:`stqe.envs.Spaces`: Box or Discrete actions."""
    if spaces.discrete:
        return DiscreteAgent(cfg, spaces.obs_dim, spaces.act_dim, device)
    return Agent(cfg, spaces.obs_dim, spaces.act_dim, device)
