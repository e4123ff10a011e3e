"""Stable-Baselines3-shaped callbacks for ``learn(total_timesteps, callback=...)``.

The hooks and attributes SB3 users write against: ``_on_training_start()``, ``_on_step() ->
bool`` (False stops training), ``_on_training_end()``; ``self.model`` (the algorithm object),
``self.num_timesteps`` (env steps so far, counting earlier ``learn`` calls), ``self.n_calls``
(steps of this callback) and ``self.locals`` (``env_step``, ``episode_end``, ``metrics`` — the
last update's losses — and ``trainer``). ``on_step`` runs after every env step, once its updates,
logging, evaluation and episode-end snapshot are done. A plain function ``f(locals, globals) ->
bool`` and a list of callbacks are accepted as SB3 accepts them.

Stopping from a callback ends ``learn`` normally (no exception): the run keeps the checkpoint of
its last episode end and its status reads ``interrupted`` ("stopped by a callback"), so
``learn`` or ``stqe train --resume`` can continue it.

``EvalCallback`` and ``CheckpointCallback`` are the two SB3 users reach for first; the
checkpoint callback writes this project's resumable checkpoint format (``stqe.load(file)``
continues training from it), not a model-only file.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from stqe.errors import StqeError
from stqe.fsio import save_npz


class BaseCallback:
    """Subclass and override ``_on_step`` (and optionally the start/end hooks)."""

    def __init__(self, verbose: int = 0) -> None:
        self.verbose = verbose
        self.model: Any = None
        self.n_calls = 0
        self.num_timesteps = 0
        self.locals: dict[str, Any] = {}

    # called by the training loop
    def init_callback(self, model: Any) -> None:
        self.model = model
        self._init_callback()

    def on_training_start(self, locals_: dict[str, Any]) -> None:
        self.locals = locals_
        self.num_timesteps = int(locals_["env_step"])
        self._on_training_start()

    def on_step(self, locals_: dict[str, Any]) -> bool:
        self.n_calls += 1
        self.locals = locals_
        self.num_timesteps = int(locals_["env_step"])
        return bool(self._on_step())

    def on_training_end(self) -> None:
        self._on_training_end()

    # to override
    def _init_callback(self) -> None:
        pass

    def _on_training_start(self) -> None:
        pass

    def _on_step(self) -> bool:
        return True

    def _on_training_end(self) -> None:
        pass


class CallbackList(BaseCallback):
    """Several callbacks in order; training stops if any one returns False."""

    def __init__(self, callbacks: Sequence[BaseCallback]) -> None:
        super().__init__()
        self.callbacks = list(callbacks)

    def _init_callback(self) -> None:
        for cb in self.callbacks:
            cb.init_callback(self.model)

    def _on_training_start(self) -> None:
        for cb in self.callbacks:
            cb.on_training_start(self.locals)

    def _on_step(self) -> bool:
        keep = True
        for cb in self.callbacks:
            keep = cb.on_step(self.locals) and keep  # every callback sees every step
        return keep

    def _on_training_end(self) -> None:
        for cb in self.callbacks:
            cb.on_training_end()


class ConvertCallback(BaseCallback):
    """A function ``f(locals, globals) -> bool`` as a callback (None counts as True)."""

    def __init__(self, fn: Callable[[dict[str, Any], dict[str, Any]], Any]) -> None:
        super().__init__()
        self.fn = fn

    def _on_step(self) -> bool:
        out = self.fn(self.locals, globals())
        return True if out is None else bool(out)


def as_callback(callback: Any) -> BaseCallback | None:
    """None, a BaseCallback, a list of them, or a function -> one BaseCallback (or None)."""
    if callback is None or isinstance(callback, BaseCallback):
        return callback
    if isinstance(callback, (list, tuple)):
        return CallbackList([c for c in (as_callback(x) for x in callback) if c is not None])
    if callable(callback):
        return ConvertCallback(callback)
    raise StqeError(
        f"callback must be a stqe.callbacks.BaseCallback, a list of them or a function "
        f"f(locals, globals) -> bool, got {type(callback).__name__}"
    )


def _every(n: Any, name: str) -> int:
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise StqeError(f"{name} must be a positive integer, got {n!r}")
    return int(n)


class EvalCallback(BaseCallback):
    """Every ``eval_freq`` env steps: ``n_eval_episodes`` deterministic episodes (the run's own
    evaluation env and start-state stream, or ``eval_env``); keeps ``last_mean_reward`` and
    ``best_mean_reward``, saves ``best_model.pt`` into ``best_model_save_path`` on a new best,
    and appends to ``log_path/evaluations.npz`` (SB3's arrays: timesteps, results, ep_lengths).
    ``callback_on_new_best`` runs on a new best; returning False from it stops training."""

    def __init__(
        self,
        eval_env: Any = None,
        n_eval_episodes: int = 5,
        eval_freq: int = 10_000,
        best_model_save_path: str | os.PathLike[str] | None = None,
        log_path: str | os.PathLike[str] | None = None,
        callback_on_new_best: BaseCallback | None = None,
        verbose: int = 1,
    ) -> None:
        super().__init__(verbose)
        self.eval_env = eval_env
        self.n_eval_episodes = _every(n_eval_episodes, "n_eval_episodes")
        self.eval_freq = _every(eval_freq, "eval_freq")
        self.best_model_save_path = Path(best_model_save_path) if best_model_save_path else None
        self.log_path = Path(log_path) if log_path else None
        self.callback_on_new_best = callback_on_new_best
        self.best_mean_reward = -np.inf
        self.last_mean_reward = -np.inf
        self.evaluations_timesteps: list[int] = []
        self.evaluations_results: list[list[float]] = []
        self.evaluations_length: list[list[int]] = []

    def _init_callback(self) -> None:
        for d in (self.best_model_save_path, self.log_path):
            if d is not None:
                d.mkdir(parents=True, exist_ok=True)
        if self.callback_on_new_best is not None:
            self.callback_on_new_best.parent = self  # type: ignore[attr-defined]
            self.callback_on_new_best.init_callback(self.model)
        if self.eval_env is not None and not isinstance(self.eval_env, _Prepared):
            self.eval_env = _Prepared(self.eval_env, self.model.trainer)

    def _evaluate(self) -> tuple[list[float], list[int]]:
        from stqe.evaluation import evaluate_policy

        t = self.model.trainer
        env = t.eval_env if self.eval_env is None else self.eval_env.env
        r = t.cfg.run
        res = evaluate_policy(t.agent, env, r.seed, self.n_eval_episodes, r.eval_max_steps)
        return list(res.returns), list(res.lengths)

    def _on_step(self) -> bool:
        if self.num_timesteps % self.eval_freq != 0:
            return True
        returns, lengths = self._evaluate()
        mean = float(np.mean(returns))
        self.last_mean_reward = mean
        self.evaluations_timesteps.append(self.num_timesteps)
        self.evaluations_results.append(returns)
        self.evaluations_length.append(lengths)
        if self.log_path is not None:
            _save_npz(
                self.log_path / "evaluations.npz",
                timesteps=np.array(self.evaluations_timesteps),
                results=np.array(self.evaluations_results),
                ep_lengths=np.array(self.evaluations_length),
            )
        if self.verbose:
            print(
                f"Eval num_timesteps={self.num_timesteps}, episode_reward={mean:.2f} "
                f"+/- {float(np.std(returns)):.2f}"
            )
        if mean > self.best_mean_reward:
            self.best_mean_reward = mean
            if self.best_model_save_path is not None:
                self.model.save(self.best_model_save_path / "best_model.pt")
            if self.callback_on_new_best is not None:
                return self.callback_on_new_best.on_step(self.locals)
        return True


class StopTrainingOnRewardThreshold(BaseCallback):
    """For ``EvalCallback(callback_on_new_best=...)``: stop once the best mean evaluation
    return reaches ``reward_threshold``."""

    def __init__(self, reward_threshold: float, verbose: int = 0) -> None:
        super().__init__(verbose)
        self.reward_threshold = float(reward_threshold)

    def _on_step(self) -> bool:
        parent = getattr(self, "parent", None)
        best = parent.best_mean_reward if parent is not None else -np.inf
        return bool(best < self.reward_threshold)


class CheckpointCallback(BaseCallback):
    """Every ``save_freq`` env steps, write the run's resumable checkpoint (networks, optimisers,
    replay buffer, random streams, calibrator; docs/checkpoints.md) to
    ``save_path/{name_prefix}_{steps}_steps.pt``, where ``steps`` is the env step it holds: the
    last episode end at or before this step. ``stqe.load(file)`` continues training from it
    (logging into the file's directory); ``keep_last`` (default all) prunes older files."""

    def __init__(
        self,
        save_freq: int,
        save_path: str | os.PathLike[str],
        name_prefix: str = "stqe_checkpoint",
        keep_last: int | None = None,
        verbose: int = 0,
    ) -> None:
        super().__init__(verbose)
        self.save_freq = _every(save_freq, "save_freq")
        self.save_path = Path(save_path)
        self.name_prefix = name_prefix
        self.keep_last = None if keep_last is None else _every(keep_last, "keep_last")
        self.saved: list[Path] = []

    def _init_callback(self) -> None:
        self.save_path.mkdir(parents=True, exist_ok=True)
        self.model.trainer.keep_snapshots = True  # a run without a run directory keeps them too

    def _on_step(self) -> bool:
        if self.num_timesteps % self.save_freq != 0:
            return True
        t = self.model.trainer
        step = t.snapshot_step()
        if step is None:  # no episode has ended yet: nothing resumable to write
            return True
        path = self.save_path / f"{self.name_prefix}_{step}_steps.pt"
        t.write_checkpoint_to(path)
        if path not in self.saved:
            self.saved.append(path)
        if self.verbose:
            print(f"Saving checkpoint to {path}")
        if self.keep_last is not None:
            while len(self.saved) > self.keep_last:
                self.saved.pop(0).unlink(missing_ok=True)
        return True


class _Prepared:
    """A user's evaluation env wrapped like the training env (Box actions rescaled from
    [−1, 1]), with spaces checked against the model's."""

    def __init__(self, spec: Any, trainer: Any) -> None:
        from stqe.envs import check_spaces, make_env

        self.env = make_env(spec)
        have = check_spaces(self.env)
        if have != trainer.spaces:
            raise StqeError(
                f"EvalCallback: eval_env has {have.describe()}, the model was built for "
                f"{trainer.spaces.describe()}"
            )


def _save_npz(path: Path, **arrays: Any) -> None:
    """np.savez, atomically (stqe/fsio.py)."""
    save_npz(path, **arrays)
