"""The one explicit training loop: warm-up, act, store, calibrate, update, evaluate, log, save.

Order inside one env step (ALGORITHMS.md §2, §6.2): reset if the last episode ended → act →
store the transition → at an episode end, close its MC returns and run a due calibration (before
this step's critic updates) → G critic updates and one actor/α update once the buffer holds
``warmup`` transitions → log and evaluate on env-step multiples.

Runs survive a stop (docs/checkpoints.md). A checkpoint always describes the state at an
episode end, where no half episode has to be restored: at every episode end the trainer keeps an
in-memory snapshot of its state (networks, optimisers, RNG streams, counters, log row counts;
the replay buffer only marks its fill and keeps the few rows it overwrites afterwards), and
``checkpoint.pt`` is that snapshot written atomically — at the first episode end after every
``checkpoint_every`` env steps, at the end of ``learn``, and on SIGINT/SIGTERM (then the work
since the last episode end is redone on resume). Resuming builds the trainer from the saved
config, loads the snapshot, cuts the CSVs back to its row counts and continues: the logs come
out identical to an uninterrupted run's.
"""

from __future__ import annotations

import errno
import math
import signal
import time
import traceback
import warnings
from contextlib import suppress
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from stqe.agent import Agent
from stqe.build import make_agent
from stqe.checkpoint import (
    CHECKPOINT_FILE,
    CHECKPOINT_FORMAT,
    MODEL_FILE,
    MODEL_FORMAT,
    disk_error,
    load_file,
    save_bytes,
    save_json,
    save_torch,
)
from stqe.config import Config, as_int, check_buffer_memory, check_run_length, resolve
from stqe.envs import (
    EnvSpec,
    check_spaces,
    env_source,
    make_env,
    make_eval_env,
    stored_spaces,
    warn_no_time_limit,
)
from stqe.errors import RunFailed, StqeError, TrainingDiverged
from stqe.errors import RunInterrupted as RunInterrupted  # re-exported (older imports)
from stqe.evaluation import bias_probe, episode_cap, evaluate
from stqe.fsio import NAME_MAX
from stqe.lifecycle import run_loop
from stqe.logger import RunLogger
from stqe.replay import ReplayBuffer
from stqe.rundir import holds_outputs, read_config, resume_config
from stqe.runtime import configure_cpu, resolve_device, resolve_precision
from stqe.seeding import (
    ProbeStreams,
    bitgen_state,
    clone_state,
    eval_seeds,
    global_rng_state,
    seed_everything,
    set_bitgen_state,
    set_global_rng_state,
)
from stqe.status import STATUS_FILE, RunLock, read_status, write_status

ERROR_LOG = "error.log"


def prepare_run_dir(path: Path, resumed: bool = False) -> Path:
    """Create the run directory and check it is writable. On failure the directories it made
    are removed again and the hint fits the case: ``resumed`` runs are written in place (their
    command takes no --out), a name too long is the --name's."""
    made = [p for p in (path, *path.parents) if not p.exists()]
    try:
        path.mkdir(parents=True, exist_ok=True)
        probe = path / ".write-test"
        probe.write_text("ok")
        probe.unlink()
    except OSError as exc:
        _remove_empty(made)
        if exc.errno in (errno.ENOSPC, errno.EDQUOT, errno.EIO):  # another --out won't help
            raise disk_error(exc, path) from None
        raise StqeError(_not_writable(path, exc, resumed)) from None
    return path


def _remove_empty(dirs: list[Path]) -> None:
    """Remove the directories of ``dirs`` (deepest first) that exist and are empty."""
    for p in dirs:
        with suppress(OSError):
            p.rmdir()


def _not_writable(path: Path, exc: OSError, resumed: bool) -> str:
    """Why ``path`` cannot be a run directory, with the one fix that can help."""
    if exc.errno == errno.ENAMETOOLONG and len(path.name.encode()) > NAME_MAX:
        return (
            f"run directory name '{path.name[:40]}...' is {len(path.name.encode())} bytes, "
            f"longer than the file system allows ({NAME_MAX}); choose a shorter --name"
        )
    if resumed:
        return (
            f"run directory '{path}' is not writable ({exc.strerror}); a resumed run is written "
            "in place: make it writable, or copy the run directory elsewhere and resume the copy"
        )
    return f"output directory '{path}' is not writable ({exc.strerror}); choose another with --out"


class Trainer:
    """Owns the environments, replay buffer, agent, logs and checkpoints of one run."""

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
        r = cfg.run
        spec = r.env if env is None else env
        self.env_source = env_source(spec)
        self.device = resolve_device(r.device)
        # config.json and checkpoints record the precision that ran, never "auto"
        cfg.optim.precision = resolve_precision(cfg.optim.precision, self.device)
        self.env = make_env(spec)
        self.eval_env = make_eval_env(spec, self.env)
        self.spaces = check_spaces(self.env)
        obs_dim, act_dim, discrete = self.spaces
        resolve(cfg, act_dim, discrete)  # validate before allocating anything large
        warn_no_time_limit(self.env, cfg.calibrator.calibrate)
        check_buffer_memory(cfg, obs_dim, self.spaces.act_width, self.device.type)
        if check_length:
            check_run_length(cfg)
        resumed = _checkpoint is not None
        run_dir = Path(run_dir) if run_dir is not None else None
        if run_dir is not None and not resumed and not replace and holds_outputs(run_dir):
            st = read_status(run_dir)
            state = f" (status: {st['status']})" if st else ""
            raise StqeError(
                f"run directory '{run_dir}' already holds a run{state}; continue it with "
                f"`stqe train --resume {run_dir}` or stqe.load('{run_dir}'), or choose a new one"
            )
        if self.device.type == "cpu":
            configure_cpu(r.threads)
        elif r.threads > 0:
            torch.set_num_threads(r.threads)
        # config.json and checkpoints record the threads that ran, never 0 (as precision)
        r.threads = torch.get_num_threads()
        seed_everything(r.seed)
        if discrete:  # the env's own first action (ShiftDiscrete adds it; predict returns it)
            self.action_start = int(getattr(self.env, "start", 0))
        else:  # the environment's own bounds (RescaleAction inside)
            raw = self.env.env.action_space  # type: ignore[attr-defined]
            self.action_low = np.asarray(raw.low, np.float64)
            self.action_high = np.asarray(raw.high, np.float64)
        self.obs_shape = tuple(self.env.observation_space.shape or ())
        self.obs_dim, self.act_dim = obs_dim, act_dim
        self.agent = make_agent(cfg, self.spaces, self.device)
        self.replay = ReplayBuffer(
            cfg.optim.buffer_size, obs_dim, self.spaces.act_width, self.device
        )
        self.probe = ProbeStreams(r.seed, self.device)
        self.run_dir = run_dir
        self._lock: RunLock | None = None
        self._segment_written = False
        # status, reason (and steps) of this process's last explicit status: every heartbeat
        # writes them again, so a status.json replaced under the run (a git checkout) heals
        self._status_fixed: dict[str, Any] = {}
        if run_dir is not None and not resumed:
            prepare_run_dir(run_dir, resumed=replace)
            self._lock = RunLock(run_dir)
            if replace:  # everything above passed: only now are the old outputs deleted
                clear_run_dir(run_dir, checkpoint=True)
            save_json(cfg.to_dict(), run_dir / "config.json")
        self.env_step = 0
        self.episodes = 0
        self.evals = 0
        self.last_episode_return = float("nan")
        self.checkpoint_step: int | None = None
        self.new_phase = False  # set by the API when a model file (no buffer) is loaded
        self._ep_return = 0.0
        self._obs: np.ndarray | None = None  # None: the env must be reset before the next step
        self._reset_seed: int | None = r.seed  # the seed of the first reset only
        self.env.action_space.seed(r.seed)
        self._metrics: dict[str, float] | None = None
        self._episode_end = False
        rows = purge = None
        if _checkpoint is not None:
            self._load_checkpoint(_checkpoint)
            rows, purge = _checkpoint["log_rows"], self.env_step + 1
        self.logger = RunLogger(run_dir, tensorboard, rows, purge, calib_columns(cfg))
        # episode-end snapshots: kept for a run directory, or once a CheckpointCallback asks
        self.keep_snapshots = run_dir is not None
        self._boundary = self._capture() if run_dir is not None else None
        self._t_start = time.perf_counter()
        self._t_window = self._t_start
        self._grad_window = 0
        self._env_window = 0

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

    # -------------------------------------------------------------------------------- the loop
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
        run_loop([self], end, self.step, progress_bar, callback)

    def callback_locals(self) -> dict[str, Any]:
        """What a callback sees as ``self.locals`` after an env step."""
        return {
            "env_step": self.env_step,
            "episode_end": self._episode_end,
            "metrics": self._metrics,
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
            stacklevel=5,  # learn()'s caller
        )
        self.new_phase = False

    def finish_run(self, stopped: int | None, by_callback: bool = False) -> None:
        """After the loop: the checkpoint, then model.pt and "finished", or "interrupted"."""
        self.write_checkpoint()
        if by_callback:
            self._set_status("interrupted", f"stopped by a callback at env step {self.env_step}")
            self.logger.flush()
            return
        if stopped is not None:
            name = signal.Signals(stopped).name
            self._set_status("interrupted", f"stopped by {name}")
            self.logger.flush()
            return
        if self.run_dir is not None:
            self.save(self.run_dir / MODEL_FILE)
        self._set_status("finished", "")
        self.logger.flush()

    def _begin(self, end: int) -> None:
        if self.run_dir is None:
            return
        if self._lock is None:
            self._lock = RunLock(self.run_dir)
        self.logger.open()  # every CSV exists from here on (cut back first when resuming)
        self._set_status("running", "", steps=end)
        if not self._segment_written:  # one segments.jsonl row per process that trains it
            self._record_segment()

    def _record_segment(self) -> None:
        """Append this process's row to segments.jsonl (stqe/segments.py)."""
        from stqe.segments import append_segment, segment_row

        assert self.run_dir is not None
        row = segment_row(
            str(self.device), torch.get_num_threads(), self.env_step, torch.__version__
        )
        append_segment(self.run_dir, row)
        self._segment_written = True

    def step(self) -> None:
        """One environment step and its updates."""
        if self.env_part():
            self.take_metrics(self.agent.update(self.replay))
        self.end_step()

    def env_part(self) -> bool:
        """The env side of a step: act, store, close an episode and calibrate; returns whether
        the updates are due (a seed group runs them batched, stqe/multiseed.py)."""
        r, agent = self.cfg.run, self.agent
        if self._obs is None:
            obs, _ = self.env.reset(seed=self._reset_seed)
            self._reset_seed = None
            self._obs = self._checked_obs(obs, "reset observation")
        in_warmup = self.env_step < r.warmup
        bonus = 0.0  # −α·log π of the action, for calib_soft_return's MC returns
        if in_warmup:
            action = self.env.action_space.sample()
            if agent.soft_return:
                bonus = agent.entropy_bonus(agent.uniform_log_prob())
        elif agent.soft_return:
            action, log_prob = agent.act_with_log_prob(self._obs)
            bonus = agent.entropy_bonus(log_prob)
        else:
            action = agent.act(self._obs)
        next_obs, reward, term, trunc, _ = self.env.step(action)
        reward = self._checked_reward(reward, self.env_step + 1)
        next_obs = self._checked_obs(next_obs, "observation", self.env_step + 1)
        transition = self.replay.total
        self.replay.add(self._obs, action, reward, next_obs, bool(term), bool(trunc))
        self.env_step += 1
        self._env_window += 1
        self._ep_return += reward
        if agent.tracker is not None:
            agent.tracker.observe(transition, reward, in_warmup, bonus)
        episode_end = bool(term or trunc)
        if episode_end:
            self.episodes += 1
            self.last_episode_return, self._ep_return = self._ep_return, 0.0
            if agent.tracker is not None:
                agent.end_episode(next_obs, bool(term), bool(trunc))
                try:
                    rec = agent.maybe_calibrate(self.env_step, self.replay)
                except FloatingPointError as exc:
                    raise self._diverged(str(exc)) from None
                if rec is not None:
                    self.logger.log("calibration", rec.row())
            self._obs = None
        else:
            self._obs = next_obs
        self._episode_end = episode_end
        return len(self.replay) >= max(r.warmup, self.cfg.optim.batch_size)

    def take_metrics(self, metrics: dict[str, Tensor]) -> None:
        """Record one env step's update metrics (one host sync; non-finite losses stop)."""
        self._grad_window += self.cfg.optim.utd
        check = float(metrics["critic_loss"] + metrics["actor_loss"])
        if not math.isfinite(check):
            raise self._diverged("a non-finite critic or actor loss")
        self._metrics = {k: float(v) for k, v in metrics.items()}

    def end_step(self) -> None:
        """Log, evaluate and keep the episode-end snapshot on their env-step multiples."""
        r, episode_end = self.cfg.run, self._episode_end
        if self.env_step % r.log_every == 0:
            self._log_train()
        if self.env_step % r.eval_every == 0:
            self.evaluate_now()
        if episode_end and self.keep_snapshots:
            self._boundary = self._capture()
            last = self.checkpoint_step or 0
            if self.env_step // r.checkpoint_every > last // r.checkpoint_every:
                self.write_checkpoint()

    def _checked_obs(self, obs: Any, what: str, step: int | None = None) -> np.ndarray:
        """The observation as an array of the observation space's shape, finite; else the run
        stops (RunFailed) with one line naming the env, reset or the env step, and the fault."""
        arr = np.asarray(obs)
        at = f" at env step {step}" if step is not None else " at reset"
        if arr.shape != self.obs_shape:
            article = "an" if what[0] in "aeiou" else "a"
            raise RunFailed(
                f"environment {self.cfg.run.env} returned {article} {what} of shape "
                f"{arr.shape}{at}, expected {self.obs_shape} (its observation_space); "
                "fix the environment"
            )
        if arr.dtype.kind in "fc" and not np.isfinite(arr).all():
            raise RunFailed(
                f"environment {self.cfg.run.env} returned a non-finite {what}{at} "
                f"({arr.ravel()[:6].tolist()}); fix the environment (stqe does not train on it)"
            )
        return arr

    def _checked_reward(self, reward: Any, step: int) -> float:
        """The reward as a float; a reward that is not a finite real scalar (None, an array of
        shape (1,), NaN) stops the run (RunFailed) with one line naming "reward", env and step."""
        scalar = isinstance(reward, (bool, int, float, np.bool_, np.integer, np.floating))
        if scalar or (
            isinstance(reward, np.ndarray) and reward.shape == () and reward.dtype.kind in "biuf"
        ):
            value = float(reward)
        else:
            got = (
                f"an array of shape {reward.shape}"
                if isinstance(reward, np.ndarray)
                else f"{reward!r:.40} ({type(reward).__name__})"
            )
            raise RunFailed(
                f"environment {self.cfg.run.env} returned a reward that is not a real scalar at "
                f"env step {step}: {got}; return a float from step() (stqe does not train on it)"
            )
        if not math.isfinite(value):
            raise RunFailed(
                f"environment {self.cfg.run.env} returned a non-finite reward ({value}) at env "
                f"step {step}; fix the environment (stqe does not train on it)"
            )
        return value

    def _diverged(self, what: str) -> TrainingDiverged:
        ckpt = (
            f"last good checkpoint at env step {self.checkpoint_step} "
            f"({self.run_dir / CHECKPOINT_FILE})"
            if self.checkpoint_step is not None and self.run_dir is not None
            else "no checkpoint was written"
        )
        return TrainingDiverged(
            f"training diverged at env step {self.env_step} ({what}); {ckpt}; try a smaller "
            "--lr, or check the rewards' scale"
        )

    # ------------------------------------------------------------------------------- logging
    def _log_train(self) -> None:
        now = time.perf_counter()
        dt = max(now - self._t_window, 1e-9)
        row: dict[str, Any] = {
            "env_step": self.env_step,
            "grad_step": self.agent.grad_steps,
            "drop": self.agent.drop,
            "knob": self.agent.knob,
            "train_return": self.last_episode_return,
            "grad_updates_per_s": self._grad_window / dt,
            "env_steps_per_s": self._env_window / dt,
            "wall_time": now - self._t_start,
        }
        if self._metrics is not None:
            row.update(self._metrics)
        self.logger.log("train", row)
        self._set_status(None, None)  # heartbeat: status.json's env_step follows the logs
        self._t_window, self._grad_window, self._env_window = now, 0, 0

    def evaluate_now(self) -> dict[str, Any]:
        """Deterministic evaluation plus the bias probe; one eval.csv row."""
        r = self.cfg.run
        cap = episode_cap(self.eval_env, r.eval_max_steps)
        res = evaluate(self.agent, self.eval_env, eval_seeds(r.seed, r.eval_episodes), cap)
        row: dict[str, Any] = {
            "env_step": self.env_step,
            "return_mean": res.mean,
            "return_std": res.std,
            "return_min": res.min,
            "return_max": res.max,
            "episode_length": res.length,
            "drop": self.agent.drop,
            "knob": self.agent.knob,
        }
        if r.probe_episodes > 0:
            b = bias_probe(
                self.agent,
                self.eval_env,
                self.probe.reset_seeds(r.probe_episodes),
                self.probe.noise,
            )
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
        row["wall_time"] = time.perf_counter() - self._t_start
        self.evals += 1
        self.logger.log("eval", row)
        return row

    # ----------------------------------------------------------------------- state and files
    def _capture(self) -> dict[str, Any]:
        """The state at this episode end (in memory; see the module docstring)."""
        self.replay.mark()
        return {
            "counters": {
                "env_step": self.env_step,
                "episodes": self.episodes,
                "evals": self.evals,
                "last_episode_return": self.last_episode_return,
                "reset_seed": self._reset_seed,
                "metrics": dict(self._metrics) if self._metrics is not None else None,
            },
            "agent": clone_state(self.agent.state_dict()),
            "rng": {
                "global": clone_state(global_rng_state()),
                "env": bitgen_state(self.env.unwrapped.np_random),
                "action_space": bitgen_state(self.env.action_space.np_random),
                "probe": clone_state(self.probe.state_dict()),
            },
            "log_rows": self.logger.rows if hasattr(self, "logger") else {},
        }

    def _load_checkpoint(self, data: dict[str, Any]) -> None:
        if stored_spaces(data) != self.spaces:
            raise StqeError(
                f"the checkpoint was trained with {stored_spaces(data).describe()}, but this env "
                f"has {self.spaces.describe()}"
            )
        load_agent_state(self.agent, data["agent"], "the checkpoint")
        self.replay.load_state_dict(data["replay"])
        c = data["counters"]
        self.env_step, self.episodes, self.evals = c["env_step"], c["episodes"], c["evals"]
        self.last_episode_return = c["last_episode_return"]
        self._reset_seed = c["reset_seed"]
        self._metrics = c["metrics"]
        rng = data["rng"]
        set_global_rng_state(rng["global"])
        set_bitgen_state(self.env.unwrapped.np_random, rng["env"])
        set_bitgen_state(self.env.action_space.np_random, rng["action_space"])
        self.probe.load_state_dict(rng["probe"])
        self.checkpoint_step = self.env_step

    def write_checkpoint(self) -> int | None:
        """Write the last episode-end snapshot to ``checkpoint.pt``; returns its env step."""
        if self.run_dir is None or self._boundary is None:
            return None
        step = self.snapshot_step()
        if step == self.checkpoint_step and (self.run_dir / CHECKPOINT_FILE).exists():
            return step
        self.write_checkpoint_to(self.run_dir / CHECKPOINT_FILE)
        self.checkpoint_step = step
        self._set_status(None, None)
        return step

    def snapshot_step(self) -> int | None:
        """The env step of the last episode-end snapshot (None: none kept yet)."""
        return None if self._boundary is None else int(self._boundary["counters"]["env_step"])

    def write_checkpoint_to(self, path: Path) -> int:
        """Write the last episode-end snapshot as a checkpoint file at ``path``, atomically."""
        snap = self._boundary
        if snap is None:
            raise StqeError("no episode has ended yet, so there is no state to checkpoint")
        if not _all_finite(snap["agent"]):
            raise self._diverged("a non-finite network parameter")
        payload = {
            "format": CHECKPOINT_FORMAT,
            "config": self.cfg.to_dict(),
            "env_source": self.env_source,
            "obs_dim": self.obs_dim,
            "act_dim": self.act_dim,
            "discrete": self.spaces.discrete,
            **snap,
            "replay": self.replay.state_dict(at_mark=True),
        }
        save_torch(payload, Path(path))
        return int(snap["counters"]["env_step"])

    def model_state(self) -> dict[str, Any]:
        return {
            "format": MODEL_FORMAT,
            "config": self.cfg.to_dict(),
            "env_source": self.env_source,
            "obs_dim": self.obs_dim,
            "act_dim": self.act_dim,
            "discrete": self.spaces.discrete,
            "env_step": self.env_step,
            "agent": self.agent.state_dict(with_tracker=False),
        }

    def save(self, path: Path) -> Path:
        """Write the model file (no buffer) to exactly ``path``; never a non-finite model."""
        state = self.model_state()
        if not _all_finite(state["agent"]):
            raise self._diverged("a non-finite network parameter")
        save_torch(state, Path(path))
        return Path(path)

    def _set_status(self, status: str | None, reason: str | None, **extra: Any) -> None:
        if self.run_dir is None:
            return
        fields: dict[str, Any] = {
            "env_step": self.env_step,
            "checkpoint_step": self.checkpoint_step,
            "algo": self.cfg.algo,
            "env": self.cfg.run.env,
            **extra,
        }
        if status is not None:
            steps = extra.get("steps", self._status_fixed.get("steps"))
            self._status_fixed = {"status": status, "reason": reason or ""}
            if steps is not None:
                self._status_fixed["steps"] = steps
        fields.update(self._status_fixed)
        if not (self.run_dir / STATUS_FILE).exists():
            fields.setdefault("status", "running")
            fields.setdefault("steps", self.cfg.run.steps)
        write_status(self.run_dir, **fields)

    def _fail(self, reason: str, exc: BaseException) -> str | None:
        """Mark the run failed and write the traceback to RUN_DIR/error.log (its path)."""
        if self.run_dir is None:
            return None
        log = self.run_dir / ERROR_LOG
        try:
            text = "".join(traceback.format_exception(type(exc), exc, exc.__traceback__))
            save_bytes(f"env step {self.env_step}: {reason}\n\n{text}".encode(), log)
            self._set_status("failed", reason)
            self.logger.flush()
        except (OSError, StqeError):  # e.g. the disk is full: the error itself is reported
            return None
        return str(log)

    def finish(self) -> None:
        """Close the logs and draw the plots (the CLI's end of a run)."""
        self.logger.close()
        if self.run_dir is not None and self.cfg.run.plots:
            from stqe.plotting import plot_runs

            plot_runs([self.run_dir], self.run_dir / "plots")

    def close(self) -> None:
        """Close the logs and release the run directory."""
        self.logger.close()
        if self._lock is not None:
            self._lock.release()
            self._lock = None


def calib_columns(cfg: Config) -> tuple[str, ...]:
    """calibration.csv's columns beyond the ACC ones: ``tail_weight`` with ``calib_tail``
    (default runs keep the original header, so their files stay byte-identical)."""
    return ("tail_weight",) if cfg.calibrator.calib_tail != "none" else ()


def clear_run_dir(run_dir: Path, checkpoint: bool = False) -> None:
    """Remove a run's outputs but its config.json (and its checkpoint.pt unless
    ``checkpoint``): a restart from step 0."""
    import shutil

    from stqe.segments import SEGMENTS_FILE  # a restart's own segment is written as it begins

    names = ["train.csv", "eval.csv", "calibration.csv", STATUS_FILE, MODEL_FILE, ERROR_LOG]
    names.append(SEGMENTS_FILE)
    for name in names + ([CHECKPOINT_FILE] if checkpoint else []):
        (run_dir / name).unlink(missing_ok=True)
    for name in ("tb", "plots"):
        shutil.rmtree(run_dir / name, ignore_errors=True)


def _all_finite(state: Any) -> bool:
    """Whether every floating tensor of a nested state is finite."""
    if isinstance(state, torch.Tensor):
        return not state.is_floating_point() or bool(torch.isfinite(state).all())
    if isinstance(state, dict):
        return all(_all_finite(v) for v in state.values())
    if isinstance(state, (list, tuple)):
        return all(_all_finite(v) for v in state)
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
