"""``Trainer``: one run, as the API, the CLI and the sweep use it — a facade over the run's
state (:class:`stqe.build.Run`), its loop (stqe/loop.py), its snapshots (stqe/snapshot.py)
and its files (:class:`stqe.lifecycle.RunFiles`).

Runs survive a stop (docs/checkpoints.md): ``checkpoint.pt`` is the last episode-end snapshot,
written at the first episode end after every ``checkpoint_every`` env steps, at the end of
``learn`` and on SIGINT/SIGTERM. Resuming builds the trainer from the saved config, loads the
snapshot, cuts the CSVs back to its row counts and continues: the logs come out identical to an
uninterrupted run's.
"""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Any

import torch

from stqe import loop, snapshot
from stqe.build import Run, action_bounds, build_run, open_envs
from stqe.checkpoint import CHECKPOINT_FILE, CHECKPOINT_FORMAT, load_file, save_json
from stqe.config import Config, as_int
from stqe.envs import EnvSpec
from stqe.errors import RunFailed as RunFailed  # re-exported (older imports)
from stqe.errors import RunInterrupted as RunInterrupted
from stqe.errors import StqeError
from stqe.errors import TrainingDiverged as TrainingDiverged
from stqe.lifecycle import FileHooks, RunFiles, run_loop
from stqe.logger import RunLogger, Throughput, calib_columns
from stqe.rundir import clear_run_dir, holds_outputs, prepare_run_dir, read_config, resume_config
from stqe.runtime import configure_cpu
from stqe.runtime import resolve_device as resolve_device  # re-exported (older imports)
from stqe.seeding import seed_everything
from stqe.snapshot import load_agent_state as load_agent_state  # re-exported (the API's)
from stqe.status import RunLock, read_status


def _on_run(name: str, doc: str) -> Any:
    """A Trainer attribute that is the run's (read and write)."""
    return property(
        lambda self: getattr(self.run, name),
        lambda self, value: setattr(self.run, name, value),
        doc=doc,
    )


class Trainer:
    """The environments, replay buffer, agent, logs and checkpoints of one run."""

    env = _on_run("env", "The training env (Box actions rescaled to [-1, 1]).")
    eval_env = _on_run("eval_env", "The evaluation and bias-probe env.")
    spaces = _on_run("spaces", "The checked spaces (stqe.envs.Spaces).")
    agent = _on_run("agent", "The learner (stqe.agent.Agent or DiscreteAgent).")
    replay = _on_run("replay", "The replay buffer.")
    probe = _on_run("probe", "The bias probe's random streams.")
    logger = _on_run("logger", "The run's CSV / TensorBoard logger.")
    run_dir = _on_run("run_dir", "The run directory (None: nothing is written).")
    env_step = _on_run("env_step", "Env steps taken so far.")
    episodes = _on_run("episodes", "Episodes finished so far.")
    evals = _on_run("evals", "Evaluations so far.")
    last_episode_return = _on_run("last_episode_return", "The last training episode's return.")
    checkpoint_step = _on_run("checkpoint_step", "The env step of the last checkpoint.")
    keep_snapshots = _on_run("keep_snapshots", "Whether episode-end snapshots are kept.")
    obs_shape = _on_run("obs_shape", "The observation space's shape.")

    @property
    def device(self) -> torch.device:
        return self.run.envs.device

    @property
    def env_source(self) -> str:
        return self.run.envs.source

    @property
    def obs_dim(self) -> int:
        return self.spaces.obs_dim

    @property
    def act_dim(self) -> int:
        return self.spaces.act_dim

    def __init__(
        self,
        cfg: Config,
        env: EnvSpec | None = None,
        run_dir: Path | None = None,
        tensorboard: bool = True,
        _checkpoint: dict[str, Any] | None = None,
        check_length: bool = False,
        replace: bool = False,
    ) -> None:
        """``check_length``: also refuse a run whose ``steps`` end inside the warm-up (the CLI,
        where the run's total is known; ``learn(n)`` of the API only warns). ``replace``: a
        restart: the run directory's outputs are deleted, but only once everything else (env,
        config, memory, writability, the lock) has been checked."""
        self.cfg = cfg
        envs = open_envs(cfg, env, check_length)  # the config is checked before anything big
        resumed = _checkpoint is not None
        run_dir = Path(run_dir) if run_dir is not None else None
        if run_dir is not None and not resumed and not replace and holds_outputs(run_dir):
            st = read_status(run_dir)
            state = f" (status: {st['status']})" if st else ""
            raise StqeError(
                f"run directory '{run_dir}' already holds a run{state}; continue it with "
                f"`stqe train --resume {run_dir}` or stqe.load('{run_dir}'), or choose a new one"
            )
        r = cfg.run
        if envs.device.type == "cpu":
            configure_cpu(r.threads)
        elif r.threads > 0:
            torch.set_num_threads(r.threads)
        # config.json and checkpoints record the threads that ran, never 0 (as precision)
        r.threads = torch.get_num_threads()
        seed_everything(r.seed)  # before the networks' initial weights are drawn
        self.run: Run = build_run(cfg, envs, run_dir)
        if self.spaces.discrete:  # the env's own first action (ShiftDiscrete adds it)
            self.action_start = int(getattr(self.env, "start", 0))
        else:  # the environment's own bounds, for predict
            self.action_low, self.action_high = action_bounds(self.env)
        lock = None
        if run_dir is not None and not resumed:
            prepare_run_dir(run_dir, resumed=replace)
            lock = RunLock(run_dir)
            if replace:  # everything above passed: only now are the old outputs deleted
                clear_run_dir(run_dir, checkpoint=True)
            save_json(cfg.to_dict(), run_dir / "config.json")
        self.files = RunFiles(self.run, lock)
        self._hooks = FileHooks([self.files])
        self.new_phase = False  # set by the API when a model file (no buffer) is loaded
        rows = purge = None
        if _checkpoint is not None:
            snapshot.restore(self.run, _checkpoint)
            rows, purge = _checkpoint["log_rows"], self.env_step + 1
        self.run.logger = RunLogger(run_dir, tensorboard, rows, purge, calib_columns(cfg))
        # episode-end snapshots: kept for a run directory, or once a CheckpointCallback asks
        self.run.keep_snapshots = run_dir is not None
        self.run.boundary = snapshot.capture(self.run) if run_dir is not None else None
        self.run.meter = Throughput()

    @classmethod
    def resume(
        cls,
        path: str | Path,
        env: EnvSpec | None = None,
        device: str | None = None,
        tensorboard: bool = True,
        threads: int | None = None,
    ) -> Trainer:
        """Rebuild a run from its ``checkpoint.pt`` (a run directory or the file itself),
        checked against the run's config.json (:func:`stqe.rundir.resume_config`); writes
        nothing (:meth:`continue_to` records a new total)."""
        file, data = load_file(Path(path) / CHECKPOINT_FILE if Path(path).is_dir() else path)
        if data.get("format") != CHECKPOINT_FORMAT:
            raise StqeError(f"'{file}' is a model file, not a checkpoint; it cannot be resumed")
        if env is None and data.get("env_source", "id") != "id":
            raise StqeError(
                f"'{file}' was trained on a user-supplied environment "
                f"({data['config'].get('run', {}).get('env')}); pass the same env to "
                "stqe.load(path, env=...) to resume it"
            )
        cfg = resume_config(file, data["config"], device, threads, user_env=env is not None)
        return cls(cfg, env, file.parent, tensorboard, _checkpoint=data)

    def continue_to(self, steps: int | None = None, write: bool = True) -> int:
        """Set the resumed run's total to ``steps`` (default: its config's) and, with ``write``,
        record it (and the threads, the device) in config.json when they changed; returns the
        total."""
        steps = self.cfg.run.steps if steps is None else steps
        if steps < self.env_step:
            raise StqeError(
                f"steps={steps} is below the checkpoint's env step {self.env_step} in "
                f"{self.run_dir}; give a larger --steps"
            )
        self.cfg.run.steps = steps
        if write and self.run_dir is not None:
            path = self.run_dir / "config.json"
            if not path.is_file() or read_config(path) != self.cfg.to_dict():
                save_json(
                    self.cfg.to_dict(), prepare_run_dir(self.run_dir, resumed=True) / "config.json"
                )
        return steps

    # -------------------------------------------------------------------------------- training
    def learn(self, steps: int, progress_bar: bool = False, callback: Any = None) -> None:
        """Run ``steps`` more environment steps (checkpointing and guarded; see the module)."""
        steps = as_int(steps, "total_timesteps")
        if steps < 1:
            raise StqeError(f"total_timesteps must be a positive integer, got {steps}")
        if self.env_step + steps <= self.cfg.run.warmup:
            warnings.warn(
                f"learn({steps}) ends at env step {self.env_step + steps}, inside the "
                f"{self.cfg.run.warmup}-step random warm-up: no gradient step will be taken",
                stacklevel=2,
            )
        self.run_until(self.env_step + steps, progress_bar, callback)

    def run_until(self, end: int, progress_bar: bool = False, callback: Any = None) -> None:
        """Train until env step ``end`` (``learn`` counts from the current step), evaluate at
        the end, write the checkpoint, model.pt and status.json. ``callback``: a
        stqe.callbacks.BaseCallback already bound to its model (stqe/callbacks.py)."""
        self.warn_new_phase()
        run_loop(
            [self.files], end, loop.single_update, progress_bar, callback, self.callback_locals
        )

    def step(self) -> None:
        """One environment step and its updates (stqe/loop.py)."""
        loop.step([self.run], loop.single_update, self._hooks)

    def callback_locals(self) -> dict[str, Any]:
        """What a callback sees as ``self.locals`` after an env step."""
        return {
            "env_step": self.env_step,
            "episode_end": self.run.episode_end,
            "metrics": self.run.metrics,
            "trainer": self,
        }

    def warn_new_phase(self) -> None:
        """A model loaded from a model file starts a new phase: say so once."""
        if not self.new_phase:
            return
        need = max(self.cfg.run.warmup, self.cfg.optim.batch_size)
        warnings.warn(
            "this model was loaded from a model file, which holds no replay buffer: learn() "
            "starts a new training phase with an empty buffer and a fresh return tracker "
            f"(updates resume once it holds {need} transitions). Load the run directory or "
            "its checkpoint.pt to resume exactly.",
            stacklevel=4,  # learn()'s caller
        )
        self.new_phase = False

    def evaluate_now(self) -> dict[str, Any]:
        """Deterministic evaluation plus the bias probe; one eval.csv row."""
        return loop.evaluate_now(self.run)

    # ----------------------------------------------------------------------- state and files
    def write_checkpoint(self) -> int | None:
        """Write the last episode-end snapshot to ``checkpoint.pt``; returns its env step."""
        return self.files.write_checkpoint()

    def snapshot_step(self) -> int | None:
        """The env step of the last episode-end snapshot (None: none kept yet)."""
        return snapshot.snapshot_step(self.run)

    def write_checkpoint_to(self, path: Path) -> int:
        """Write the last episode-end snapshot as a checkpoint file at ``path``, atomically."""
        return snapshot.write_checkpoint_to(self.run, Path(path))

    def model_state(self) -> dict[str, Any]:
        return snapshot.model_payload(self.run)

    def save(self, path: Path) -> Path:
        """Write the model file (no buffer) to exactly ``path``; never a non-finite model."""
        return snapshot.save_model(self.run, Path(path))

    def finish(self) -> None:
        """Close the logs and draw the plots (the CLI's end of a run)."""
        self.logger.close()
        if self.run_dir is not None and self.cfg.run.plots:
            from stqe.plotting import plot_runs

            plot_runs([self.run_dir], self.run_dir / "plots")

    def close(self) -> None:
        """Close the logs and release the run directory."""
        self.logger.close()
        self.files.release()
