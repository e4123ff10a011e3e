"""Run directories as ``stqe report`` reads them: finding, loading and grouping runs.

Reads ``config.json``, ``eval.csv``, ``calibration.csv`` and ``status.json`` only, never a
checkpoint or model file (docs/report.md, "Inputs"). Runs are grouped by (``run.label`` or
algorithm, environment); the runs of a group are its seeds.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from stqe.config import Config
from stqe.csvlog import read_csv_columns as read_csv_columns
from stqe.errors import StqeError
from stqe.experiments import stats
from stqe.status import read_status

#: The known algorithms, in the order of tables, legends and colours (figures.PALETTE).
ALGO_ORDER = ("sac", "redq", "aqe", "stqe", "tqc", "acc-tqc")

EVAL_REQUIRED = ("env_step", "return_mean")
CALIB_REQUIRED = ("env_step", "knob_after", "drop", "bias_normalized")
#: What to do about a CSV log the report refuses.
CSV_FIX = "regenerate it with `stqe train` or leave its run directory out of the report"
#: A sweep's state file in its output directory (= experiments.sweeper.SWEEP_FILE; not imported
#: from there, which would load gymnasium into the report).
SWEEP_FILE = "sweep.json"


# ================================================================================ reading runs
@dataclass
class Run:
    """One run directory as the report sees it."""

    path: Path
    algo: str
    env: str
    seed: Any
    steps: int
    eval_every: int
    eval_episodes: Any
    eval: dict[str, np.ndarray]
    calib: dict[str, np.ndarray]
    status: str  # running | finished | interrupted | failed (status.json) or finished | unfinished
    status_source: str  # "status.json" or "no status.json"
    reason: str
    reached: int  # env steps reached (status.json, else the last evaluation)
    wall_s: float = math.nan  # compute time over every process that ran it (train.csv)
    steps_per_s: float = math.nan  # median training speed after the warm-up (train.csv)
    config: dict[str, Any] = field(default_factory=dict)  # config.json, gaps at defaults

    @property
    def last_eval_step(self) -> int:
        """Env step of the last evaluation (0 without evaluations)."""
        s = self.eval.get("env_step", np.zeros(0))
        return int(np.max(s)) if s.size else 0

    @property
    def finished(self) -> bool:
        """Whether the run's status is ``finished``."""
        return self.status == "finished"

    @property
    def covered_until(self) -> float:
        """Env step up to which this run's evaluations are complete."""
        if self.finished:
            return float(max(self.reached, self.last_eval_step))
        if self.status_source == "status.json" and self.eval_every > 0:
            return float(
                max(
                    self.last_eval_step,
                    min(self.reached, self.last_eval_step + self.eval_every - 1),
                )
            )
        return float(self.last_eval_step)


@functools.cache
def _defaults() -> dict[str, Any]:
    """Every config field at its dataclass default (stqe.config.Config)."""
    return Config(algo="custom").to_dict()


def with_defaults(cfg: dict[str, Any]) -> dict[str, Any]:
    """``cfg`` with each field it lacks at its default. A config.json written before a field
    existed lacks it, and the run ran as the default (a new field keeps the old behaviour), so
    an older run and a newer one of the same settings read alike (e.g. in one drop family)."""
    out = dict(cfg)
    for sec, body in _defaults().items():
        if isinstance(body, dict) and isinstance(cfg.get(sec, {}), dict):
            out[sec] = {**body, **cfg.get(sec, {})}
    return out


def is_run_dir(path: Path) -> bool:
    """A run directory holds config.json and eval.csv (as ``stqe train`` writes it)."""
    return (path / "config.json").is_file() and (path / "eval.csv").is_file()


def find_runs(paths: Iterable[str | os.PathLike[str]]) -> list[Path]:
    """Run directories: each path that is one, else every run directory found below it."""
    found: list[Path] = []
    seen: set[Path] = set()
    for raw in paths:
        p = Path(raw)
        if not p.exists():
            raise StqeError(
                f"'{p}' does not exist; pass sweep directories or run directories written by "
                "`stqe train`"
            )
        if is_run_dir(p):
            hits = [p]
        elif p.is_dir():
            hits = sorted(c.parent for c in p.rglob("config.json") if is_run_dir(c.parent))
        else:
            hits = []
        if not hits:
            raise StqeError(
                f"no run directories in '{p}' (a run directory holds config.json and eval.csv, "
                "as written by `stqe train`); pass a sweep directory or run directories"
            )
        for h in hits:
            key = h.resolve()
            if key not in seen:
                seen.add(key)
                found.append(h)
    return found


def _sweep_entries(
    paths: Iterable[str | os.PathLike[str]],
) -> Iterator[tuple[Path, dict[str, Any]]]:
    """(sweep directory, entry) for every dict entry of each path's ``sweep.json``; a missing
    or unreadable sweep.json adds nothing: the run directories stay the record."""
    for raw in paths:
        base = Path(raw)
        try:
            entries = json.loads((base / SWEEP_FILE).read_text(encoding="utf-8")).get("runs")
        except (OSError, ValueError, AttributeError):
            continue
        for e in entries if isinstance(entries, list) else []:
            if isinstance(e, dict):
                yield base, e


def planned_runs(paths: Iterable[str | os.PathLike[str]]) -> list[dict[str, Any]]:
    """Runs a sweep plans but has not started: the entries of each path's ``sweep.json`` that
    are not finished and have no run directory yet, as ``{"sweep", "label", "env", "seed"}``.
    Without them a report over a sweep in progress cannot tell a variant nobody ran yet from one
    the sweep never had."""
    out: list[dict[str, Any]] = []
    for base, e in _sweep_entries(paths):
        rd = e.get("run_dir")
        if e.get("status") == "finished" or not isinstance(rd, str) or is_run_dir(base / rd):
            continue
        label = e.get("label") or e.get("algo")
        out.append({"sweep": str(base), "label": str(label), "env": str(e.get("env")),
                    "seed": e.get("seed")})  # fmt: skip
    return out


def planned_steps(paths: Iterable[str | os.PathLike[str]]) -> dict[Path, int]:
    """Run directory (resolved) -> the env steps its sweep plans, from each path's
    ``sweep.json``. A sweep may grow a study's steps (``steps`` in its TOML); its runs that
    finished at the old length then say ``finished`` in status.json until it continues them."""
    out: dict[Path, int] = {}
    for base, e in _sweep_entries(paths):
        rd, steps = e.get("run_dir"), e.get("steps")
        if isinstance(rd, str) and isinstance(steps, int) and is_run_dir(base / rd):
            out[(base / rd).resolve()] = steps
    return out


def held_to_plan(run: Run, planned: dict[Path, int]) -> Run:
    """``run`` as unfinished when its sweep plans more env steps than it reached (see
    :func:`planned_steps`): a run stopped at 20 000 of a sweep that now asks for 70 000 is not
    a finished 70 000-step run, and its last evaluation is not a final return."""
    target = planned.get(run.path.resolve(), 0)
    if not run.finished or target <= run.reached:
        return run
    return dataclasses.replace(
        run,
        status="unfinished",
        steps=target,
        reason=(
            f"finished at {run.reached:,} steps, but its sweep (sweep.json) plans {target:,}: "
            "re-run the sweep's command to continue it"
        ),
    )


def planned_by_group(planned: Iterable[dict[str, Any]]) -> dict[tuple[str, str, str], list[Any]]:
    """(sweep, label, env) -> the seeds :func:`planned_runs` found planned there, ordered by
    sweep, env, label (the order every listing of them uses)."""
    out: dict[tuple[str, str, str], list[Any]] = {}
    for p in sorted(planned, key=lambda p: (p["sweep"], p["env"], p["label"])):
        out.setdefault((p["sweep"], p["label"], p["env"]), []).append(p["seed"])
    return out


#: eval.csv columns a report reads as returns: an inf or NaN there is refused, never averaged
RETURN_COLUMNS = ("return_mean", "return_std", "return_min", "return_max")


def check_finite_returns(path: Path, ev: dict[str, np.ndarray]) -> None:
    """Refuse an eval.csv whose return columns hold inf or NaN (an empty cell included), with
    one line naming the file, its line and env_step; a report never takes them at face value."""
    for col in RETURN_COLUMNS:
        values = ev.get(col)
        if values is None or np.all(np.isfinite(values)):
            continue
        i = int(np.flatnonzero(~np.isfinite(values))[0])
        raise StqeError(
            f"'{path}' line {i + 2} (env_step {int(ev['env_step'][i])}): {col} is "
            f"{values[i]}, not a finite return; a report takes no inf or NaN returns: fix or "
            f"delete that row, or leave '{path.parent}' out of the report"
        )


def load_run(path: str | os.PathLike[str]) -> Run:
    """Read one run directory (config.json, eval.csv, calibration.csv, status.json)."""
    run_dir = Path(path)
    cfg_path = run_dir / "config.json"
    try:
        cfg = json.loads(cfg_path.read_text())
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise StqeError(
            f"'{cfg_path}' is not valid JSON ({exc}); restore it from the run's log or leave "
            f"'{run_dir}' out of the report"
        ) from None
    run_cfg = cfg.get("run") if isinstance(cfg, dict) else None
    if not isinstance(run_cfg, dict) or "algo" not in cfg or "env" not in run_cfg:
        raise StqeError(
            f"'{cfg_path}' is not an stqe config (needs 'algo' and 'run.env'); leave "
            f"'{run_dir}' out of the report"
        )
    ev = read_csv_columns(run_dir / "eval.csv", EVAL_REQUIRED, CSV_FIX)
    check_finite_returns(run_dir / "eval.csv", ev)
    order = np.argsort(ev["env_step"], kind="stable")
    ev = {k: v[order] for k, v in ev.items()}
    calib = read_csv_columns(run_dir / "calibration.csv", hint=CSV_FIX)
    if calib and not all(k in calib for k in CALIB_REQUIRED):
        calib = {}
    steps = int(run_cfg.get("steps") or 0)
    last = int(np.max(ev["env_step"])) if ev["env_step"].size else 0
    st = read_status(run_dir)
    if st is None:
        status, source, reason, reached = (
            "finished" if steps and last >= steps else "unfinished",
            "no status.json",
            "",
            last,
        )
    else:
        status = str(st.get("status", "unknown"))
        source, reason = "status.json", str(st.get("reason") or "")
        reached = max(int(st.get("env_step") or 0), last)
        steps = int(st.get("steps") or steps)
    wall_s, steps_per_s = run_timing(run_dir / "train.csv")
    return Run(
        config=with_defaults(cfg),
        wall_s=wall_s,
        steps_per_s=steps_per_s,
        path=run_dir,
        algo=str(run_cfg.get("label") or cfg["algo"]),  # a sweep variant keeps its own column
        env=str(run_cfg["env"]),
        seed=run_cfg.get("seed", run_dir.name),
        steps=steps,
        eval_every=int(run_cfg.get("eval_every") or 0),
        eval_episodes=run_cfg.get("eval_episodes", "?"),
        eval=ev,
        calib=calib,
        status=status,
        status_source=source,
        reason=reason,
        reached=reached,
    )


def _up_to(cols: dict[str, np.ndarray], until: int) -> dict[str, np.ndarray]:
    """A CSV log's columns, its rows up to env step ``until`` only (as it is without env_step)."""
    if "env_step" not in cols:
        return cols
    keep = cols["env_step"] <= until
    return {k: v[keep] for k, v in cols.items()}


def cut_at(run: Run, until: int) -> Run:
    """The run as it stood at env step ``until`` (``stqe report --until``, docs/report.md), so
    runs of different lengths compare over their common first ``until`` steps.

    Evaluations, calibrations and train.csv rows after ``until`` are left out. A run configured
    for more steps that got to ``until`` counts as finished there (its config then reads
    ``run.steps = until``, so config families still match); one that did not keeps its status.
    A run configured for at most ``until`` steps is returned as it is."""
    if run.steps and run.steps <= until:
        return run
    ev, calib = _up_to(run.eval, until), _up_to(run.calib, until)
    wall_s, steps_per_s = run_timing(run.path / "train.csv", until)
    config = {**run.config, "run": {**run.config.get("run", {}), "steps": until}}
    cut = dataclasses.replace(
        run, steps=until, eval=ev, calib=calib, wall_s=wall_s, steps_per_s=steps_per_s,
        config=config,
    )  # fmt: skip
    if run.reached < until:
        return cut
    reason = f"read up to env step {until:,} of its {run.steps:,} (--until)"
    return dataclasses.replace(cut, status="finished", reason=reason, reached=until)


def segment_seconds(wall: np.ndarray) -> float:
    """Total seconds of a ``wall_time`` column that restarts from 0 in each process that ran
    the run (a resume starts a new segment): the sum of each segment's last value. Steps that
    a resume repeats after its checkpoint count twice: they were computed twice."""
    w = wall[np.isfinite(wall)]
    if not w.size:
        return math.nan
    starts = np.flatnonzero(np.diff(w) < 0) + 1  # where the clock went back: a new process
    ends = np.append(starts - 1, w.size - 1)
    return float(w[ends].sum())


def median_rate(grad_step: np.ndarray, rate: np.ndarray) -> float:
    """Median of train.csv's env_steps_per_s over the logging windows that lie wholly after the
    warm-up (this row and the one before it have gradient steps): the run's typical speed,
    which a stretch of a busier machine shifts less than it shifts the total wall time."""
    trained = (grad_step > 0) & np.concatenate([[False], grad_step[:-1] > 0])
    vals = rate[trained & np.isfinite(rate)]
    return float(np.median(vals)) if vals.size else math.nan


def run_timing(train_csv: Path, until: int | None = None) -> tuple[float, float]:
    """(compute seconds, median env steps/s after the warm-up) of a run from its train.csv,
    over its rows up to env step ``until`` when given; NaN for what it lacks."""
    try:
        cols = read_csv_columns(train_csv)
    except StqeError:
        return math.nan, math.nan
    if until is not None:
        cols = _up_to(cols, until)
    seconds = segment_seconds(cols["wall_time"]) if "wall_time" in cols else math.nan
    if "grad_step" in cols and "env_steps_per_s" in cols:
        return seconds, median_rate(cols["grad_step"], cols["env_steps_per_s"])
    return seconds, math.nan


def _algo_key(algo: str) -> tuple[int, str]:
    """Sort key: the known algorithms in their fixed order, then the others by name."""
    return (ALGO_ORDER.index(algo) if algo in ALGO_ORDER else len(ALGO_ORDER), algo)


def group_runs(runs: Sequence[Run]) -> dict[tuple[str, str], list[Run]]:
    """Runs grouped by (algo, env), groups in the fixed algorithm order, seeds sorted."""
    groups: dict[tuple[str, str], list[Run]] = {}
    for r in runs:
        groups.setdefault((r.algo, r.env), []).append(r)
    ordered = sorted(groups, key=lambda k: (k[1], *_algo_key(k[0])))
    return {k: sorted(groups[k], key=lambda r: str(r.seed)) for k in ordered}


# ===================================================================================== tables
def _envs(groups: dict[tuple[str, str], list[Run]]) -> list[str]:
    return sorted({env for _, env in groups})


def curve(runs: Sequence[Run], col: str) -> dict[str, np.ndarray]:
    """Mean over the seeds that have each eval step, with the bootstrap CI and the count."""
    series = [(r.eval["env_step"], r.eval[col]) for r in runs if col in r.eval]
    steps = np.array(sorted({float(s) for st, _ in series for s in st}))
    mean, lo, hi, n = (np.full(steps.shape, np.nan) for _ in range(4))
    for j, s in enumerate(steps):
        vals = np.array([v[st == s][0] for st, v in series if np.any(st == s)])
        vals = vals[np.isfinite(vals)]
        n[j] = vals.size
        if vals.size:
            mean[j] = vals.mean()
            lo[j], hi[j] = stats.bootstrap_ci(vals, n_resamples=2000)
    return {"steps": steps, "mean": mean, "lo": lo, "hi": hi, "n": n}
