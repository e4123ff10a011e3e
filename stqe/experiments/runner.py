"""One run of a sweep, the unit of work of every backend: :func:`run_one` brings a run
directory to its config's ``steps`` (skip, resume, restart or start) and never raises; and the
config checks that decide whether an existing run directory may be continued (docs/sweep.md).
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import time
from pathlib import Path
from typing import Any

from stqe.config import Config
from stqe.errors import StqeError
from stqe.rundir import RUNTIME_FIELDS, check_existing, config_conflicts, decide, gather
from stqe.status import read_status

__all__ = ["RUNTIME_FIELDS", "check_existing", "config_conflicts", "run_one"]


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    if not isinstance(exc, StqeError):
        text = f"{type(exc).__name__}: {text}" if text else type(exc).__name__
    return text[:500]


def run_one(
    run_dir: str, config_dict: dict[str, Any], threads: int, tensorboard: bool = True
) -> dict[str, Any]:
    """Bring one run directory to its config's ``steps``; the unit of work of every backend.

    Carries out :func:`stqe.rundir.decide`: skip (finished), resume from ``checkpoint.pt``
    (steps may have grown: config.json follows), restart (config.json but no checkpoint, not
    finished), start, or fail with the reason (busy, refused: e.g. a finished run without its
    checkpoint asked for more steps). Sets torch's threads (``threads``, unless the config sets
    its own) before training. Never raises:
    returns ``{run_dir, status, env_step, reason, wall_s, action, worker}`` with status
    finished, interrupted (SIGINT/SIGTERM: a checkpoint was written) or failed (the one-line
    reason); ``worker`` says which process ran it (host and pid; a backend may add to it).
    """
    t0 = time.perf_counter()
    res: dict[str, Any] = {
        "run_dir": str(run_dir),
        "status": "failed",
        "env_step": 0,
        "reason": "",
        "wall_s": 0.0,
        "action": "none",
        "worker": f"{socket.gethostname()} pid {os.getpid()}",
    }
    path = Path(run_dir)
    trainer: Any = None
    try:
        cfg = Config.from_dict(config_dict)
        steps = cfg.run.steps
        # the one run-directory decision, from what is on disk (reads only: stqe/rundir.py)
        decision = decide(gather(path, steps, cfg.to_dict(), name=str(path)))
        if decision.action == "skip":
            res.update(status="finished", env_step=decision.facts.env_step, action="skipped")
            return res
        if decision.action == "busy":
            st = read_status(path) or {}
            raise StqeError(
                f"{path} is running in another process (pid {st.get('pid')} on "
                f"{st.get('host')}); let it finish or stop it, then run the sweep again"
            )
        if decision.action == "refuse":
            raise StqeError(decision.reason)

        import torch

        from stqe.errors import RunInterrupted
        from stqe.runtime import configure_cpu
        from stqe.trainer import Trainer

        n = cfg.run.threads if cfg.run.threads > 0 else threads
        configure_cpu(n)  # denormal flush before the thread pool exists (runtime.py)
        if decision.action == "resume":
            trainer = Trainer.resume(
                path, device=cfg.run.device, tensorboard=tensorboard, threads=cfg.run.threads
            )
            if n > 0:
                torch.set_num_threads(n)
            trainer.continue_to(steps)  # config.json follows (e.g. steps grew)
            res["action"] = "resumed"
        else:  # restart (outputs deleted only after every check passed) or start
            restart = decision.action == "restart"
            res["action"] = "restarted" if restart else "started"
            trainer = Trainer(
                cfg, run_dir=path, tensorboard=tensorboard, check_length=True, replace=restart
            )
        res["env_step"] = trainer.env_step
        try:
            trainer.run_until(steps)
        except RunInterrupted as exc:
            res.update(
                status="interrupted",
                env_step=exc.env_step,
                reason=f"stopped by {signal.Signals(exc.signum).name}; checkpoint at env step "
                f"{exc.checkpoint_step}",
            )
            return res
        trainer.finish()
        res.update(status="finished", env_step=trainer.env_step)
    except KeyboardInterrupt:
        res.update(status="interrupted", reason="interrupted; the last checkpoint is kept")
        if trainer is not None:
            res["env_step"] = trainer.env_step
        try:  # interrupted while wrapping up a run that had finished
            done = read_status(path)
            if done is not None and done.get("status") == "finished":
                res.update(status="finished", env_step=int(done.get("env_step", 0)), reason="")
        except StqeError:
            pass
    except Exception as exc:
        res.update(status="failed", reason=_one_line(exc))
        if trainer is not None:
            res["env_step"] = trainer.env_step
    finally:
        if trainer is not None:
            with contextlib.suppress(Exception):  # the run's own outcome is what gets reported
                trainer.close()
        res["wall_s"] = round(time.perf_counter() - t0, 3)
    return res
