"""What a checkpoint and a model file hold, captured from and restored into a :class:`Run`:
the bit-exact resume contract in one file (docs/checkpoints.md; TorchRL's named-components
``Checkpoint`` as the shape).

A checkpoint always describes an episode end, where no half episode has to be restored. At every
episode end the loop keeps an in-memory snapshot (:func:`capture`): networks, optimisers and
calibrator (the agent's state), every random stream, the counters and the log row counts; the
replay buffer only marks its fill and keeps the few rows it overwrites afterwards, so the buffer
can be written as it was at the mark. ``checkpoint.pt`` is that snapshot written atomically
(:func:`write_checkpoint_to`). :func:`restore` loads one into a freshly built run.
``CHECKPOINT_FORMAT`` stays ``stqe-checkpoint-v1``: checkpoints of earlier versions load.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from stqe.agent import Agent
from stqe.build import Run
from stqe.checkpoint import CHECKPOINT_FILE, CHECKPOINT_FORMAT, MODEL_FORMAT, save_torch
from stqe.envs import stored_spaces
from stqe.errors import StqeError, TrainingDiverged
from stqe.seeding import (
    bitgen_state,
    clone_state,
    global_rng_state,
    set_bitgen_state,
    set_global_rng_state,
)


def capture(run: Run) -> dict[str, Any]:
    """The state at this episode end, in memory (the replay buffer is marked, not copied)."""
    run.replay.mark()
    return {
        "counters": {
            "env_step": run.env_step,
            "episodes": run.episodes,
            "evals": run.evals,
            "last_episode_return": run.last_episode_return,
            "reset_seed": run.reset_seed,
            "metrics": dict(run.metrics) if run.metrics is not None else None,
        },
        "agent": clone_state(run.agent.state_dict()),
        "rng": {
            "global": clone_state(global_rng_state()),
            "env": bitgen_state(run.env.unwrapped.np_random),
            "action_space": bitgen_state(run.env.action_space.np_random),
            "probe": clone_state(run.probe.state_dict()),
        },
        "log_rows": run.logger.rows,
    }


def restore(run: Run, data: dict[str, Any]) -> None:
    """Load a checkpoint's state into a run built from its config (not its logs: the caller
    builds the logger from ``data["log_rows"]``)."""
    if stored_spaces(data) != run.spaces:
        raise StqeError(
            f"the checkpoint was trained with {stored_spaces(data).describe()}, but this env "
            f"has {run.spaces.describe()}"
        )
    load_agent_state(run.agent, data["agent"], "the checkpoint")
    run.replay.load_state_dict(data["replay"])
    c = data["counters"]
    run.env_step, run.episodes, run.evals = c["env_step"], c["episodes"], c["evals"]
    run.last_episode_return = c["last_episode_return"]
    run.reset_seed = c["reset_seed"]
    run.metrics = c["metrics"]
    rng = data["rng"]
    set_global_rng_state(rng["global"])
    set_bitgen_state(run.env.unwrapped.np_random, rng["env"])
    set_bitgen_state(run.env.action_space.np_random, rng["action_space"])
    run.probe.load_state_dict(rng["probe"])
    run.checkpoint_step = run.env_step


def _header(run: Run, fmt: str) -> dict[str, Any]:
    return {
        "format": fmt,
        "config": run.cfg.to_dict(),
        "env_source": run.envs.source,
        "obs_dim": run.spaces.obs_dim,
        "act_dim": run.spaces.act_dim,
        "discrete": run.spaces.discrete,
    }


def snapshot_step(run: Run) -> int | None:
    """The env step of the run's last episode-end snapshot (None: none kept yet)."""
    return None if run.boundary is None else int(run.boundary["counters"]["env_step"])


def write_checkpoint_to(run: Run, path: Path) -> int:
    """Write the last episode-end snapshot as a checkpoint file at ``path``, atomically;
    returns the env step it holds."""
    snap = run.boundary
    if snap is None:
        raise StqeError("no episode has ended yet, so there is no state to checkpoint")
    if not all_finite(snap["agent"]):
        raise diverged(run, "a non-finite network parameter")
    payload = {
        **_header(run, CHECKPOINT_FORMAT),
        **snap,
        "replay": run.replay.state_dict(at_mark=True),
    }
    save_torch(payload, Path(path))
    return int(snap["counters"]["env_step"])


def model_payload(run: Run) -> dict[str, Any]:
    """The model file's content: config and networks, no replay buffer or random streams."""
    return {
        **_header(run, MODEL_FORMAT),
        "env_step": run.env_step,
        "agent": run.agent.state_dict(with_tracker=False),
    }


def save_model(run: Run, path: Path) -> Path:
    """Write the model file to exactly ``path``, atomically; never a non-finite model."""
    state = model_payload(run)
    if not all_finite(state["agent"]):
        raise diverged(run, "a non-finite network parameter")
    save_torch(state, Path(path))
    return Path(path)


def diverged(run: Run, what: str) -> TrainingDiverged:
    """The error of a run whose training produced non-finite numbers, with its last good
    checkpoint."""
    ckpt = (
        f"last good checkpoint at env step {run.checkpoint_step} ({run.run_dir / CHECKPOINT_FILE})"
        if run.checkpoint_step is not None and run.run_dir is not None
        else "no checkpoint was written"
    )
    return TrainingDiverged(
        f"training diverged at env step {run.env_step} ({what}); {ckpt}; try a smaller "
        "--lr, or check the rewards' scale"
    )


def all_finite(state: Any) -> bool:
    """Whether every floating tensor of a nested state is finite."""
    if isinstance(state, torch.Tensor):
        return not state.is_floating_point() or bool(torch.isfinite(state).all())
    if isinstance(state, dict):
        return all(all_finite(v) for v in state.values())
    if isinstance(state, (list, tuple)):
        return all(all_finite(v) for v in state)
    return True


def load_agent_state(agent: Agent, state: dict[str, Any], what: str) -> None:
    """Load agent weights; a file whose weights do not fit its own config gets one line."""
    try:
        agent.load_state_dict(state)
    except (RuntimeError, KeyError, ValueError, TypeError) as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise StqeError(
            f"{what}'s weights do not match its config (ensemble_size, outputs, hidden sizes): "
            f"{first[:200]}"
        ) from None
