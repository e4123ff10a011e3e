"""The lifecycle around the training loop (docs/checkpoints.md): a run directory's lock,
status.json, segments.jsonl, checkpoint.pt, model.pt and error.log (:class:`RunFiles`), and
:func:`run_loop`, which wraps :func:`stqe.loop.train` once: open (lock, logs, status
"running") → signals, progress bar and callbacks → the loop → the final evaluation → finish
(checkpoint, model.pt, status) → failures mapped to a run status and one error."""

from __future__ import annotations

import signal
import sys
import traceback
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

import torch
from tqdm.auto import tqdm

from stqe.build import Run
from stqe.checkpoint import CHECKPOINT_FILE, save_bytes
from stqe.errors import RunFailed, RunInterrupted, StqeError
from stqe.loop import Update, evaluate_now, train
from stqe.rundir import ERROR_LOG, MODEL_FILE
from stqe.segments import append_segment, segment_row
from stqe.snapshot import save_model, snapshot_step, write_checkpoint_to
from stqe.status import STATUS_FILE, RunLock, write_status


class RunFiles:
    """The files of one run's directory that change while it trains (none without one)."""

    def __init__(self, run: Run, lock: RunLock | None = None) -> None:
        self.run, self.lock = run, lock
        self.segment_written = False
        # status, reason (and steps) of this process's last explicit status: every heartbeat
        # writes them again, so a status.json replaced under the run (a git checkout) heals
        self.status_fixed: dict[str, Any] = {}

    def begin(self, end: int) -> None:
        """Take the lock, open every CSV (cut back first when resuming), say "running" and
        record this process in segments.jsonl (once per process)."""
        run = self.run
        if run.run_dir is None:
            return
        if self.lock is None:
            self.lock = RunLock(run.run_dir)
        run.logger.open()
        self.set_status("running", "", steps=end)
        if not self.segment_written:
            threads = torch.get_num_threads()
            device = str(run.envs.device)
            append_segment(
                run.run_dir, segment_row(device, threads, run.env_step, torch.__version__)
            )
            self.segment_written = True

    def set_status(self, status: str | None, reason: str | None, **extra: Any) -> None:
        """Write status.json; ``status=None`` is a heartbeat (counters only)."""
        run = self.run
        if run.run_dir is None:
            return
        fields: dict[str, Any] = {
            "env_step": run.env_step,
            "checkpoint_step": run.checkpoint_step,
            "algo": run.cfg.algo,
            "env": run.cfg.run.env,
            **extra,
        }
        if status is not None:
            steps = extra.get("steps", self.status_fixed.get("steps"))
            self.status_fixed = {"status": status, "reason": reason or ""}
            if steps is not None:
                self.status_fixed["steps"] = steps
        fields.update(self.status_fixed)
        if not (run.run_dir / STATUS_FILE).exists():
            fields.setdefault("status", "running")
            fields.setdefault("steps", run.cfg.run.steps)
        write_status(run.run_dir, **fields)

    def write_checkpoint(self) -> int | None:
        """Write the last episode-end snapshot to ``checkpoint.pt``; returns its env step."""
        run = self.run
        step = snapshot_step(run)
        if run.run_dir is None or step is None:
            return None
        if step == run.checkpoint_step and (run.run_dir / CHECKPOINT_FILE).exists():
            return step
        write_checkpoint_to(run, run.run_dir / CHECKPOINT_FILE)
        run.checkpoint_step = step
        self.set_status(None, None)
        return step

    def finish(self, stopped: int | None, by_callback: bool = False) -> None:
        """After the loop: the checkpoint, then model.pt and "finished", or "interrupted"."""
        run = self.run
        self.write_checkpoint()
        if by_callback:
            self.set_status("interrupted", f"stopped by a callback at env step {run.env_step}")
        elif stopped is not None:
            self.set_status("interrupted", f"stopped by {signal.Signals(stopped).name}")
        else:
            if run.run_dir is not None:
                save_model(run, run.run_dir / MODEL_FILE)
            self.set_status("finished", "")
        run.logger.flush()

    def fail(self, reason: str, exc: BaseException) -> str | None:
        """Mark the run failed and write the traceback to RUN_DIR/error.log (its path)."""
        run = self.run
        if run.run_dir is None:
            return None
        log = run.run_dir / ERROR_LOG
        try:
            text = "".join(traceback.format_exception(type(exc), exc, exc.__traceback__))
            save_bytes(f"env step {run.env_step}: {reason}\n\n{text}".encode(), log)
            self.set_status("failed", reason)
            run.logger.flush()
        except (OSError, StqeError):  # e.g. the disk is full: the error itself is reported
            return None
        return str(log)

    def release(self) -> None:
        if self.lock is not None:
            self.lock.release()
            self.lock = None


class FileHooks:
    """The loop's hooks outside :func:`run_loop` (``Trainer.step``): heartbeats and due
    checkpoints only."""

    def __init__(self, files: list[RunFiles]) -> None:
        self.files = {id(f.run): f for f in files}

    def stop_requested(self) -> bool:
        return False

    def on_log(self, run: Run) -> None:
        self.files[id(run)].set_status(None, None)  # status.json's env_step follows the logs

    def on_checkpoint_due(self, run: Run) -> None:
        self.files[id(run)].write_checkpoint()

    def on_step(self, run: Run) -> bool:
        return True


class _LoopHooks(FileHooks):
    """:class:`FileHooks` plus the signal flag, the progress bar and a user callback."""

    def __init__(
        self,
        files: list[RunFiles],
        flag: dict[str, Any],
        bar: Any,
        callback: Any,
        callback_locals: Callable[[], dict[str, Any]],
        end: int,
    ) -> None:
        super().__init__(files)
        self.flag, self.bar, self.callback, self.locals = flag, bar, callback, callback_locals
        self.end, self.by_callback = end, False

    def stop_requested(self) -> bool:
        return self.flag["signum"] is not None

    def on_step(self, run: Run) -> bool:
        self.bar.update(1)
        row = run.logger.latest.get("eval")
        if row is not None and row["env_step"] == run.env_step:
            self.bar.set_postfix(ret=f"{row['return_mean']:.1f}", drop=row["drop"])
        if self.callback is not None and not self.callback.on_step(self.locals()):
            self.by_callback = run.env_step < self.end
            return False
        return True


@contextmanager
def _stop_on_signals() -> Iterator[dict[str, int | None]]:
    """SIGINT/SIGTERM set a flag that the loop checks after each env step (a second signal
    interrupts at once). Outside the main thread no handlers can be installed: no-op."""
    flag: dict[str, int | None] = {"signum": None}
    previous: dict[signal.Signals, Any] = {}

    def handler(signum: int, frame: Any) -> None:
        if flag["signum"] is not None:
            raise KeyboardInterrupt
        flag["signum"] = signum

    try:
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, handler)
    except ValueError:  # not the main thread
        pass
    try:
        yield flag
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)


#: Seconds between progress-bar refreshes when stderr is not a terminal (a log file, a pipe):
#: tqdm's default 0.1 s writes one carriage-return update per env step at this project's
#: speeds (a few steps/s), which is megabytes of log over a long run.
LOG_REFRESH_S = 30.0


def bar_interval(stream: Any) -> float:
    """tqdm's ``mininterval`` for ``stream``: its default on a terminal, else
    :data:`LOG_REFRESH_S`."""
    isatty = getattr(stream, "isatty", None)
    return 0.1 if callable(isatty) and isatty() else LOG_REFRESH_S


def run_loop(
    files: list[RunFiles],
    end: int,
    update: Update,
    progress_bar: bool = False,
    callback: Any = None,
    callback_locals: Callable[[], dict[str, Any]] = dict,
) -> None:
    """Train every run of ``files`` to env step ``end`` (one run, or a seed group stepped
    together), unless a signal arrives or the callback returns False; evaluate at the end, and
    write each run's checkpoint, model.pt and status. An error marks every run failed."""
    runs = [f.run for f in files]
    lead = runs[0]
    stopped: int | None = None
    by_callback = False
    try:
        with (
            _stop_on_signals() as flag,
            tqdm(
                total=max(end - lead.env_step, 0),
                disable=not progress_bar,
                unit="step",
                dynamic_ncols=True,
                desc=lead.cfg.algo,
                mininterval=bar_interval(sys.stderr),
            ) as bar,
        ):
            hooks = _LoopHooks(files, flag, bar, callback, callback_locals, end)
            for f in files:
                f.begin(end)
            if callback is not None:
                callback.on_training_start(callback_locals())
            train(runs, end, update, hooks)
            stopped, by_callback = flag["signum"], hooks.by_callback
            if stopped is None and not by_callback and lead.env_step % lead.cfg.run.eval_every:
                for r in runs:
                    evaluate_now(r)
    except RunFailed as exc:
        for f in files:
            f.fail(str(exc), exc)
        raise
    except StqeError as exc:
        for f in files:
            f.fail(str(exc), exc)
        raise RunFailed(str(exc)) from None
    except KeyboardInterrupt:  # a second signal: stop at once, keep the last checkpoint
        for f in files:
            f.set_status("interrupted", "interrupted twice: stopped without a new checkpoint")
        raise
    except Exception as exc:
        wheres = [f.fail(f"{type(exc).__name__}: {exc}", exc) for f in files]
        where = wheres[0]
        raise RunFailed(
            f"training stopped in env step {lead.env_step + 1}: {type(exc).__name__}: {exc}"
            + (f" (traceback in {where})" if where else "")
        ) from exc
    for f in files:
        f.finish(stopped, by_callback and stopped is None)
    if callback is not None:
        callback.on_training_end()
    if stopped is not None:
        raise RunInterrupted(stopped, lead.env_step, lead.checkpoint_step)
