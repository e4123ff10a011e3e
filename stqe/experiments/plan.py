"""A sweep's plan: the state of every run of its grid, read from the run directories (never
written), and the order in which the runs are handed out (docs/sweep.md, "Idempotency" and
"Order"). Each run directory's state is :func:`stqe.rundir.decide`'s answer; a run finished in
one of the spec's ``reuse`` directories counts as done there.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from stqe.errors import StqeError
from stqe.experiments.spec import RunSpec, SweepSpec
from stqe.rundir import check_existing, config_conflicts, decide, gather
from stqe.status import read_status


@dataclass
class RunState:
    """What the sweep knows of one run; a row of sweep.json."""

    spec: RunSpec
    path: Path
    config: dict[str, Any]
    status: str = "pending"  # pending | running | finished | interrupted | failed
    env_step: int = 0
    reason: str = ""
    action: str = "none"
    wall_s: float | None = None
    reported: bool = False  # a result of this invocation arrived
    seen_step: int | None = None  # env_step when first seen running (for steps/s)
    lost_checkpoint: bool = False  # interrupted, but its checkpoint.pt is gone
    refused: bool = False  # decide() refused it (e.g. finished, no checkpoint, steps grew)
    worker: str = ""  # the process that ran it in this invocation (host, pid; Ray task, node)

    def row(self) -> dict[str, Any]:
        s = self.spec
        return {
            "run_dir": s.run_dir,
            "label": s.label,
            "algo": s.algo,
            "env": s.env,
            "seed": s.seed,
            "status": self.status,
            "env_step": self.env_step,
            "steps": self.config["run"]["steps"],
            "reason": self.reason,
            "action": self.action,
            "wall_s": self.wall_s,
            "worker": self.worker,
        }


def plan_runs(spec: SweepSpec) -> list[RunState]:
    """Each run's state from its directory (:func:`stqe.rundir.decide`, reading only); raises
    (touching nothing) if an existing run directory holds another config."""
    states = []
    for run in spec.runs:
        path = Path(spec.out) / run.run_dir
        cfg = run.config()
        check_existing(path, cfg, run.run_dir)
        reused = None if path.exists() else _reused(spec, run, cfg.to_dict())
        s = RunState(run, reused or path, cfg.to_dict())
        if reused is not None:
            st = read_status(reused) or {}
            s.status, s.env_step, s.action = "finished", int(st["env_step"]), "skipped"
            s.reason = f"finished in {reused.parent.parent.parent} (reused)"
            states.append(s)
            continue
        d = decide(gather(path, cfg.run.steps, cfg.to_dict(), name=run.run_dir))
        f = d.facts
        s.env_step = f.env_step
        s.status = f.status or "pending"
        if f.status is not None:
            st = read_status(path) or {}
            s.reason = str(st.get("reason") or "")
        if d.action == "skip":
            s.action = "skipped"
        elif d.action == "busy":
            st = read_status(path) or {}
            s.status = "running"
            s.reason = f"running in another process (pid {st.get('pid')} on {st.get('host')})"
        elif d.action == "refuse":  # failed here, with the reason; its directory untouched
            s.status, s.reason, s.refused = "failed", d.reason, True
        elif s.status == "finished":
            s.status = "pending"  # steps grew: it continues from its checkpoint
        elif s.status == "failed":  # retried
            s.status, s.reason = "pending", f"failed before: {s.reason}"
        if d.action == "restart" and f.env_step > 0:
            s.lost_checkpoint, s.reason = True, d.reason
        states.append(s)
    return states


def _reused(spec: SweepSpec, run: RunSpec, cfg: dict[str, Any]) -> Path | None:
    """The run directory of ``run`` in a ``reuse`` sweep directory, if one holds it finished
    with the same config (docs/sweep.md, Reusing finished runs); else None."""
    for base in spec.reuse:
        path = base / run.run_dir
        try:
            st = read_status(path)
            old = json.loads((path / "config.json").read_text())
            same = not config_conflicts(old, cfg)
        except (OSError, ValueError, StqeError):
            continue
        if same and st is not None and sweep_status(st, int(cfg["run"]["steps"])) == "finished":
            return path
    return None


def sweep_status(st: dict[str, Any], steps: int) -> str:
    """A status.json's status as a sweep that asks for ``steps`` counts it: ``finished`` at
    fewer env steps is ``pending``, since it continues from its checkpoint
    (:func:`stqe.rundir.decide`: resume)."""
    status = str(st.get("status"))
    if status == "finished" and int(st.get("env_step") or 0) < steps:
        return "pending"
    return status


def todo_order(spec: SweepSpec, states: Sequence[RunState]) -> list[int]:
    """Indices of the planned runs a sweep would hand out, in :func:`run_order` (not the
    finished ones, nor those running in another process, nor those refused)."""
    todo = {
        i
        for i, s in enumerate(states)
        if s.action != "skipped" and s.status != "running" and not s.refused
    }
    # Ranked over the whole grid, then filtered: the seeds keep the grid's order even when
    # the first run to do is of a later seed.
    order = run_order(
        [s.spec for s in states],
        [(s.path / "checkpoint.pt").is_file() for s in states],
        [spec.phase_of(s.spec) for s in states],
    )
    return [i for i in order if i in todo]


def run_order(
    specs: Sequence[RunSpec], resumable: Sequence[bool], phases: Sequence[int] | None = None
) -> list[int]:
    """The order in which a sweep hands its runs to the backend (indices into ``specs``): the
    runs with a checkpoint first (finish what was started), then phase by phase (``phases[i]``,
    the index of run i's ``[[phases]]`` table; all 0 without phases), and within a phase seed by
    seed (seed-major), each seed on every env and algorithm before the next seed. So a sweep
    stopped part-way leaves whole seeds, which ``stqe report --pair`` compares on the same seeds,
    rather than whole algorithms."""
    seeds = list(dict.fromkeys(s.seed for s in specs))
    envs = list(dict.fromkeys(s.env for s in specs))
    phase = list(phases) if phases is not None else [0] * len(specs)
    return sorted(
        range(len(specs)),
        key=lambda i: (
            not resumable[i],
            phase[i],
            seeds.index(specs[i].seed),
            envs.index(specs[i].env),
            i,
        ),
    )
