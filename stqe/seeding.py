"""Independent random streams of one run, all derived from its seed.

Training uses ``seed`` directly (the env's first reset, the action space, the agent's torch
generator). Evaluation and the bias probe get their own streams spawned from
``numpy.random.SeedSequence(seed)``, so (a) changing ``eval_every`` or ``probe_episodes`` never
changes training, and (b) different run seeds never share evaluation start states: each run's
evaluation episodes start from 64-bit reset seeds hashed from its own seed (the old scheme,
``seed + 100000 + i``, made seeds 0, 1 and 2 share 8 of their 10 start states).
"""

from __future__ import annotations

import random
from typing import Any

import numpy as np
import torch

_EVAL, _PROBE_ENV, _PROBE_NOISE = 0, 1, 2


def _children(seed: int) -> list[np.random.SeedSequence]:
    return np.random.SeedSequence(seed).spawn(3)


def eval_seeds(seed: int, episodes: int) -> list[int]:
    """Reset seeds of the evaluation episodes: the same start states at every evaluation of a
    run (so its curve compares policies, not start states), different between run seeds."""
    state = _children(seed)[_EVAL].generate_state(episodes, np.uint64)
    return [int(s) for s in state]


class ProbeStreams:
    """The bias probe's env reset seeds (numpy) and action noise (torch), saved in checkpoints."""

    def __init__(self, seed: int, device: torch.device) -> None:
        kids = _children(seed)
        self.rng = np.random.default_rng(kids[_PROBE_ENV])
        self.noise = torch.Generator(device=device)
        self.noise.manual_seed(int(kids[_PROBE_NOISE].generate_state(1, np.uint64)[0]))

    def reset_seeds(self, episodes: int) -> list[int]:
        return [int(s) for s in self.rng.integers(0, 2**63, size=episodes, dtype=np.int64)]

    def state_dict(self) -> dict[str, Any]:
        return {"rng": bitgen_state(self.rng), "noise": self.noise.get_state()}

    def load_state_dict(self, s: dict[str, Any]) -> None:
        set_bitgen_state(self.rng, s["rng"])
        self.noise.set_state(s["noise"])


def bitgen_state(rng: np.random.Generator) -> dict[str, Any]:
    """A numpy Generator's state as plain Python values (safe for ``weights_only`` loading)."""
    return dict(rng.bit_generator.state)


def set_bitgen_state(rng: np.random.Generator, state: dict[str, Any]) -> None:
    rng.bit_generator.state = state


def seed_everything(seed: int) -> None:
    """Seed Python's, numpy's and torch's global generators from the run seed."""
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def clone_state(obj: Any) -> Any:
    """A deep copy of nested state (tensors cloned), so later updates cannot change it."""
    if isinstance(obj, torch.Tensor):
        return obj.detach().clone()
    if isinstance(obj, np.ndarray):
        return obj.copy()
    if isinstance(obj, dict):
        return {k: clone_state(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(clone_state(v) for v in obj)
    return obj


def global_rng_state() -> dict[str, Any]:
    """The global generators' state (Python, numpy, torch, CUDA) in checkpoint form."""
    np_state = np.random.get_state(legacy=False)
    np_state["state"] = dict(np_state["state"])
    np_state["state"]["key"] = torch.from_numpy(np_state["state"]["key"].astype(np.int64))
    out: dict[str, Any] = {
        "python": random.getstate(),
        "numpy": np_state,
        "torch": torch.get_rng_state(),
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        out["cuda"] = torch.cuda.get_rng_state_all()
    return out


def set_global_rng_state(s: dict[str, Any]) -> None:
    """Restore what :func:`global_rng_state` captured."""
    version, internal, gauss = s["python"]
    random.setstate((version, tuple(internal), gauss))
    np_state = dict(s["numpy"])
    np_state["state"] = dict(np_state["state"])
    np_state["state"]["key"] = np.asarray(np_state["state"]["key"]).astype(np.uint32)
    np.random.set_state(np_state)
    torch.set_rng_state(s["torch"])
    if "cuda" in s and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(s["cuda"])
