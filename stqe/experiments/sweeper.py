"""The sweep itself: :class:`Sweep` plans a spec's runs, hands the ones to do to a backend
(:class:`Backend`: stqe.experiments.local or stqe.experiments.ray_backend), records what each
did and keeps ``OUT/sweep.json`` current; signals stop it with checkpoints (docs/sweep.md).

Its command line is :mod:`stqe.experiments.sweep`, which re-exports :class:`Sweep`.
"""

from __future__ import annotations

import math
import signal
import sys
import time
from pathlib import Path
from typing import Any, Protocol

from stqe.errors import StqeError
from stqe.experiments.plan import RunState, plan_runs, sweep_status, todo_order
from stqe.experiments.progress import MoveRate, Progress, _duration, time_left_s
from stqe.experiments.runs import run_timing
from stqe.experiments.spec import SweepSpec
from stqe.fsio import save_json
from stqe.status import RunLock, read_status

SWEEP_FILE = "sweep.json"
SWEEP_FORMAT = "stqe-sweep-v1"
SWEEP_LOCK = ".sweep.lock"
#: What :func:`run_one` did: skipped | resumed | restarted | started (| none: it did nothing).
ACTIONS = ("skipped", "resumed", "restarted", "started", "none")


# ======================================================================= backends and the sweep
class Backend(Protocol):
    """What :class:`Sweep` needs of a backend (local.py, ray_backend.py)."""

    def submit(self, key: int, args: tuple[Any, ...]) -> None:
        """Queue ``run_one(*args)`` under ``key``."""

    def wait(self, timeout: float) -> list[tuple[int, dict[str, Any]]]:
        """Results that arrived within ``timeout`` seconds; ``{"lost": True, ...}`` when a
        run's process died without one."""

    def in_flight(self) -> list[int]:
        """Keys handed to a worker (running, or about to)."""

    def pending(self) -> int:
        """Runs queued or in flight."""

    def interrupt(self, signum: int) -> None:
        """Stop: start nothing more and stop the running runs (which write a checkpoint)."""

    def close(self) -> None:
        """Release the workers."""


class _Stop(KeyboardInterrupt):
    """SIGTERM of the sweep process (handled like Ctrl-C)."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


class Sweep:
    """Expand a spec, skip what is done, run the rest on a backend, keep sweep.json current."""

    def __init__(
        self,
        spec: SweepSpec,
        command: str = "",
        tensorboard: bool = True,
        poll_s: float = 1.0,
        progress: Progress | None = None,
    ) -> None:
        self.spec = spec
        self.command = command or "stqe sweep (Python)"
        self.tensorboard = tensorboard
        self.poll_s = poll_s
        self.progress = progress or Progress()
        self.out = Path(spec.out)
        self.states: list[RunState] = []
        self.jobs = 0
        self.started = ""
        self.outcome = "running"
        self._total_rate = MoveRate()
        self._run_rates: dict[int, MoveRate] = {}
        self._own: dict[int, float | None] = {}  # each polled run's own speed (MoveRate)
        self._speeds: dict[int, float] = {}  # median steps/s of each finished run (train.csv)

    # ------------------------------------------------------------------------------ planning
    def plan(self) -> list[RunState]:
        """Each run's state from its directory (:func:`stqe.experiments.plan.plan_runs`,
        reading only); raises (touching nothing) if a run directory holds another config."""
        self.states = plan_runs(self.spec)
        return self.states

    def threads_for(self, state: RunState) -> int:
        """Torch threads of a run: its config's ``threads``, else the backend's share."""
        own = int(state.config["run"]["threads"])
        if own > 0:
            return own
        if self.spec.backend == "local":
            from stqe.experiments.local import threads_per_job

            return threads_per_job(self.jobs)
        return 1

    def todo(self) -> list[int]:
        """Indices of the planned runs this invocation would hand out, in :func:`run_order`
        (not the finished ones, nor those running elsewhere, nor those refused)."""
        return todo_order(self.spec, self.states)

    # -------------------------------------------------------------------------------- running
    def run(self) -> int:
        """Run the sweep; 0 when every run finished, 1 when any failed (or is busy elsewhere),
        128 + the signal (130 for Ctrl-C) when stopped."""
        from stqe.experiments.local import cpu_count

        states = self.plan()
        todo = self.todo()
        cores = cpu_count()
        if self.spec.backend == "local":
            self.jobs = self.spec.jobs or cores
        else:
            self.jobs = self.spec.jobs or 0
        if todo and self.spec.backend == "ray":  # before OUT, its lock or sweep.json exist
            from stqe.experiments.ray_backend import import_ray

            import_ray()
        lock = self._lock()
        self.started = _now()
        stopped: int | None = None
        try:
            self._write()
            where = self.spec.backend
            if self.spec.backend == "local" and todo:
                where += f", {self.jobs} job(s) x {threads_label(self, todo)} thread(s)"
            print(
                f"stqe sweep: {len(states)} runs, {len(states) - len(todo)} already done or "
                f"busy, {len(todo)} to run ({where}) -> {self.out}",
                file=sys.stderr,
            )
            for i in todo:
                if states[i].lost_checkpoint:
                    print(
                        f"stqe sweep: {states[i].spec.run_dir} {states[i].reason}", file=sys.stderr
                    )
            if todo:
                stopped = self._execute(todo)
        finally:
            self.progress.close()
            self._reconcile()
            self.outcome = self._outcome(stopped)
            self._write()
            lock.release()
        return self._report(stopped)

    def _execute(self, todo: list[int]) -> int | None:
        backend = self._backend()
        stopped: int | None = None
        previous = previous_int = None
        try:
            previous = signal.signal(signal.SIGTERM, _raise_stop)
            # SIGINT explicitly too: a sweep started from a script with `&` inherits SIGINT
            # ignored (POSIX shells ignore it for background commands), and `kill -INT` of
            # the sweep must still stop it with checkpoints
            previous_int = signal.signal(signal.SIGINT, signal.default_int_handler)
        except ValueError:  # not the main thread
            previous = previous_int = None
        try:
            for i in todo:
                s = self.states[i]
                args = (str(s.path.resolve()), s.config, self.threads_for(s), self.tensorboard)
                backend.submit(i, args)
            while backend.pending():
                try:
                    for key, result in backend.wait(self.poll_s):
                        self._record(key, result, stopped is not None)
                    self._poll(backend.in_flight())
                    self._show()
                except KeyboardInterrupt as exc:
                    signum = getattr(exc, "signum", signal.SIGINT)
                    if stopped is None:
                        stopped = signum
                        self.progress.close()
                        print(
                            f"stqe sweep: stopping on {signal.Signals(stopped).name}: the "
                            "running runs write their checkpoints ...",
                            file=sys.stderr,
                        )
                    else:
                        print(
                            "stqe sweep: second signal: the running runs stop at once (each "
                            "keeps its previous checkpoint)",
                            file=sys.stderr,
                        )
                    backend.interrupt(signum)
        finally:
            if previous is not None:
                signal.signal(signal.SIGTERM, previous)
            if previous_int is not None:
                signal.signal(signal.SIGINT, previous_int)
            backend.close()
        return stopped

    def _backend(self) -> Backend:
        if self.spec.backend == "ray":
            from stqe.experiments.ray_backend import RayBackend

            return RayBackend(self.spec.address, self.jobs or None)
        from stqe.experiments.local import LocalBackend, threads_per_job

        return LocalBackend(self.jobs, threads_per_job(self.jobs))

    def _record(self, key: int, res: dict[str, Any], stopping: bool) -> None:
        s = self.states[key]
        s.reported = True
        s.action = str(res.get("action", s.action))
        s.wall_s = res.get("wall_s")
        s.worker = str(res.get("worker", ""))
        if res.get("lost") and stopping:
            self._from_status(s)
        else:
            s.status = str(res.get("status", "failed"))
            s.env_step = int(res.get("env_step") or s.env_step)
            s.reason = str(res.get("reason", ""))
        self._write()

    def _poll(self, keys: list[int]) -> None:
        changed = False
        for key in keys:
            s = self.states[key]
            try:
                st = read_status(s.path)
            except StqeError:
                continue
            if st is None or st.get("status") != "running":
                continue
            step = int(st.get("env_step") or 0)
            if s.status != "running":
                s.status, s.reason, changed = "running", "", True
            if s.seen_step is None or step < s.seen_step:
                s.seen_step = step
            s.env_step = step
            if step >= int(s.config["run"]["warmup"]):
                # its own speed, for time_left, from moves after the warm-up only: the
                # warm-up's steps take no updates and run hundreds of times faster, and a
                # window that still held them read minutes left for hours of work
                speed = self._run_rates.setdefault(key, MoveRate())
                self._own[key] = speed.rate(self.progress.clock(), step)
        if changed:
            self._write()

    def _from_status(self, s: RunState) -> None:
        """Take a run's state from its status.json (no result of this invocation)."""
        try:
            st = read_status(s.path)
        except StqeError as exc:
            s.status, s.reason = "failed", str(exc)
            return
        if st is None:
            s.status, s.reason = "pending", "not started"
            return
        s.status = sweep_status(st, int(s.config["run"]["steps"]))
        s.env_step = int(st.get("env_step") or 0)
        s.reason = str(st.get("reason") or "")

    def _reconcile(self) -> None:
        """Runs with no result of this invocation (stopped before a result came back)."""
        for s in self.states:
            if s.action == "skipped" or s.reported or s.refused:
                continue
            busy = s.status == "running" and s.reason.startswith("running in another")
            if not busy:
                self._from_status(s)

    # -------------------------------------------------------------------------- reporting
    def counts(self) -> dict[str, int]:
        c = {k: 0 for k in ("finished", "running", "failed", "interrupted", "pending")}
        for s in self.states:
            c[s.status if s.status in c else "pending"] += 1
        c["skipped"] = sum(s.action == "skipped" for s in self.states)
        c["total"] = len(self.states)
        return c

    def rate(self) -> float | None:
        """Env steps per second summed over the runs of this invocation (a
        :class:`~stqe.experiments.progress.MoveRate` of their total): None until two moves
        ``RATE_MIN_S`` apart were seen; 0 once nothing moved for a whole window."""
        now = self.progress.clock()
        done = sum(
            max(0, s.env_step - s.seen_step)
            for s in self.states
            if s.seen_step is not None and s.action != "skipped"
        )
        return self._total_rate.rate(now, done)

    def _show(self) -> None:
        c = self.counts()
        text = (
            f"{c['finished']}/{c['total']} done ({c['skipped']} skipped), {c['running']} "
            f"running, {c['failed']} failed, {c['interrupted'] + c['pending']} to go"
        )
        rate = self.rate()
        if rate is None:
            self.progress.show(text, "; measuring steps/s")
            return
        left = self.time_left(rate) if rate > 0 else math.inf
        eta = f", about {_duration(left)} left" if 0 < left < math.inf else ""
        self.progress.show(text, f"; {rate:.0f} steps/s{eta}")

    def time_left(self, rate: float) -> float:
        """Seconds until the unfinished runs are done (:func:`~stqe.experiments.progress.
        time_left_s`) over their steps after the warm-up: a running run past its warm-up at
        its own speed; the others at the median speed of the finished runs of their variant
        (each train.csv read once), else at the summed ``rate`` shared by the running runs."""
        n_running = sum(s.status == "running" for s in self.states)
        todo, measured = [], []
        for i, s in enumerate(self.states):
            if s.status == "finished":
                if i not in self._speeds:
                    self._speeds[i] = run_timing(s.path / "train.csv")[1]
                measured.append((s.spec.label, s.spec.env, self._speeds[i]))
            elif s.status != "failed" and s.action != "skipped":
                # the warm-up's steps take no updates, so many times faster: counted as free
                # (the finished runs' speeds are medians after their warm-up, too)
                warmup = int(s.config["run"]["warmup"])
                left = max(0, int(s.config["run"]["steps"]) - max(s.env_step, warmup))
                own = self._own.get(i) if s.env_step > warmup else None
                todo.append((left, s.spec.label, s.spec.env, own))
        jobs = min(self.jobs or n_running or 1, max(1, len(todo)))
        return time_left_s(todo, measured, rate / max(1, n_running), jobs)

    def summary(self) -> dict[str, Any]:
        """The content of sweep.json."""
        return {
            "format": SWEEP_FORMAT,
            "command": self.command,
            "spec": self.spec.source,
            "out": str(self.out),
            "backend": self.spec.backend,
            "address": self.spec.address,
            "jobs": self.jobs or None,
            "started": self.started,
            "updated": _now(),
            "state": self.outcome,
            "totals": self.counts(),
            "runs": [s.row() for s in self.states],
        }

    def _write(self) -> None:
        save_json(self.summary(), self.out / SWEEP_FILE)

    def _outcome(self, stopped: int | None) -> str:
        """finished | interrupted (the sweep was stopped) | failed (a run failed) | incomplete
        (a run was stopped from outside, or is running in another process)."""
        c = self.counts()
        if stopped is not None:
            return "interrupted"
        if c["finished"] == c["total"]:
            return "finished"
        return "failed" if c["failed"] else "incomplete"

    def _report(self, stopped: int | None) -> int:
        c = self.counts()
        for s in self.states:
            if s.status == "failed" or (stopped is None and s.status in ("running", "interrupted")):
                print(f"stqe sweep: {s.status}: {s.spec.run_dir}: {s.reason}", file=sys.stderr)
        print(
            f"stqe sweep: {c['finished']}/{c['total']} finished ({c['skipped']} skipped), "
            f"{c['failed']} failed, {c['interrupted']} interrupted, {c['pending']} not started"
            f"{', ' + str(c['running']) + ' running elsewhere' if c['running'] else ''}; "
            f"{self.out / SWEEP_FILE}",
            file=sys.stderr,
        )
        if stopped is not None:
            print(f"stqe sweep: stopped; continue with: {self.command}", file=sys.stderr)
            return 128 + stopped
        return 0 if self.outcome == "finished" else 1

    def _lock(self) -> Any:
        """One sweep process per out directory at a time (runs are locked one by one too)."""
        try:
            self.out.mkdir(parents=True, exist_ok=True)
            return RunLock(
                self.out,
                SWEEP_LOCK,
                f"another `stqe sweep` is running in '{self.out}'; wait for it to end",
            )
        except OSError as exc:
            raise StqeError(f"cannot use --out '{self.out}': {exc.strerror or exc}") from None


def threads_label(sweep: Sweep, todo: list[int]) -> str:
    """The threads per run as one number, or a range when the runs' configs differ."""
    values = sorted({sweep.threads_for(sweep.states[i]) for i in todo}) or [0]
    return str(values[0]) if len(values) == 1 else f"{values[0]}-{values[-1]}"


def _raise_stop(signum: int, frame: Any) -> None:
    raise _Stop(signum)


def _now() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%S%z")
