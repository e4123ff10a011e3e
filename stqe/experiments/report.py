"""``stqe report SWEEP_DIR [RUN_DIR...] --out DIR``: tables and figures with confidence intervals.

Reads run directories only (``config.json``, ``eval.csv``, ``calibration.csv``, ``status.json``;
no checkpoint, model or training code) and writes into ``--out``:

* ``report.md``: protocol, Table 1 by stage, paired differences (``--pair``), final returns,
  calibration (at the end and by stage), steps to threshold, unfinished runs, the figures;
  ``report.json``: every number of those tables;
* ``fig8_learning_curves.png``, ``fig9_learning_curves_zoom.png`` (y from −300),
  ``fig10_stage_table.png``, ``fig11_stqe_calibration.png`` (κ, K, b̃ of calibrated runs),
  ``bias_probe.png`` and, with more than one environment, ``performance_profile.png``.

This module owns report.json and the CLI; ``tables`` computes the tables (its names are
importable from here too), ``runs`` reads run directories, ``figures`` draws, ``markdown``
writes report.md, ``pairs`` the paired differences and ``stats`` the statistics. Runs are
grouped by (``run.label`` or algorithm, environment); the runs of a group are its seeds. Bias
sign as in the library: b = Q̄ − R̄, b > 0 is overestimation.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shlex
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from stqe.errors import StqeError
from stqe.experiments import stats
from stqe.experiments.calibstages import calibration_stages
from stqe.experiments.dropsweep import drop_sweep
from stqe.experiments.figures import (
    FIGURES,
    colour_map,
    fig_bias_probe,
    fig_calibration,
    fig_drop_by_env,
    fig_learning_curves,
    fig_profile,
    fig_stage_table,
    zoom_from_data,
)
from stqe.experiments.figures import zoom_bottom as zoom_bottom
from stqe.experiments.markdown import _markdown
from stqe.experiments.pairs import paired_table, parse_pairs
from stqe.experiments.provenance import git_commit, package_version
from stqe.experiments.published import published_table1
from stqe.experiments.runs import (
    Run,
    _algo_key,
    _envs,
    cut_at,
    find_runs,
    group_runs,
    held_to_plan,
    load_run,
    planned_runs,
    planned_steps,
)
from stqe.experiments.tables import (
    DEFAULT_THRESHOLDS,
    Thresholds,
    calibration_table,
    compute_total,
    env_thresholds,
    final_table,
    profile_data,
    run_row,
    stage_table,
    threshold_rows,
    unfinished_runs,
)
from stqe.experiments.tables import first_step_at as first_step_at
from stqe.experiments.tables import threshold_table as threshold_table
from stqe.fsio import save_text


def _clean(obj: Any) -> Any:
    """JSON-safe copy: NaN/inf become null, numpy scalars plain numbers, paths strings."""
    if isinstance(obj, dict):
        return {str(k): _clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_clean(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _clean(obj.tolist())
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        return float(obj) if math.isfinite(obj) else None
    if isinstance(obj, Path):
        return str(obj)
    return obj


# =================================================================================== protocol
def _binning_rule(width: int) -> str:
    return (
        f"an evaluation at env step s belongs to stage (a, a + {width:,}] with a a multiple of "
        f"{width:,} (so s = {width:,} is in {stats.stage_label(0, width)}, s = {width + 2:,} in "
        f"{stats.stage_label(1, width)}); per seed the mean of its evaluations in the stage; a "
        "seed whose evaluations do not cover the whole stage (unfinished run) is left out of it"
    )


def protocol(
    groups: dict[tuple[str, str], list[Run]],
    width: int,
    thresholds: dict[str, dict[str, Any]],
    command: str,
    until: int | None = None,
) -> dict[str, Any]:
    """What the report's numbers rest on; ``thresholds``: per env, from env_thresholds."""
    episodes = sorted({str(r.eval_episodes) for rs in groups.values() for r in rs})
    every = sorted({r.eval_every for rs in groups.values() for r in rs})
    return {
        "eval_policy": "deterministic, no sampling (Box: tanh of the actor mean; Discrete: the "
        "most probable action)",
        "episodes_per_eval": episodes,
        "eval_every": every,
        "seeds": {f"{a} / {e}": [r.seed for r in rs] for (a, e), rs in groups.items()},
        "seeds_unfinished": {
            f"{a} / {e}": unf
            for (a, e), rs in groups.items()
            if (unf := [r.seed for r in rs if not r.finished])
        },
        "binning": _binning_rule(width),
        "stage_width": width,
        "ci": stats.CI_DESCRIPTION,
        "iqm": "interquartile mean over seeds: scipy.stats.trim_mean(x, 0.25)",
        "threshold": thresholds,
        "commit": git_commit(),
        "versions": {
            d: package_version(d) for d in ("stqe", "torch", "numpy", "scipy", "matplotlib")
        },
        "command": command,
        "until": until,
    }


# ===================================================================================== report
def build_report(
    paths: Sequence[str | os.PathLike[str]],
    threshold: Thresholds = None,
    stage: int = 10_000,
    command: str | None = None,
    pairs: Sequence[tuple[str, str]] = (),
    until: int | None = None,
) -> tuple[list[Run], dict[str, Any]]:
    """Read the runs and compute every table (no files written); ``pairs``: (A, B) groups for
    the paired-differences table (``--pair A:B``, stqe/experiments/pairs.py); ``until``: read
    every run up to that env step only (``--until``, runs.cut_at)."""
    if stage <= 0:
        raise StqeError(f"--stage must be a positive number of env steps, got {stage}")
    if until is not None and until <= 0:
        raise StqeError(f"--until must be a positive number of env steps, got {until}")
    plan = planned_steps(paths)
    runs = [held_to_plan(load_run(p), plan) for p in find_runs(paths)]
    if until is not None:
        runs = [cut_at(r, until) for r in runs]
    groups = group_runs(runs)
    if command is None:
        command = (
            f"write_report({[str(p) for p in paths]!r}, out=..., threshold={threshold!r}, "
            f"stage={stage!r}, pairs={list(pairs)!r}, until={until!r}) (Python)"
        )
    table = stage_table(groups, stage)
    paired = paired_table(table, pairs)
    thresholds = env_thresholds(_envs(groups), threshold)
    data: dict[str, Any] = {
        "protocol": protocol(groups, stage, thresholds, command, until),
        "runs": [run_row(r) for rs in groups.values() for r in rs],
        "table1": {"stage_width": stage, "rule": _binning_rule(stage), "envs": table},
        "paired_differences": paired,
        "final_return": final_table(groups),
        "calibration": calibration_table(groups),
        "calibration_stages": calibration_stages(groups, stage),
        "unfinished": unfinished_runs([r for rs in groups.values() for r in rs]),
        "planned": planned_runs(paths),
        "steps_to_threshold": {
            "threshold": thresholds,
            "groups": threshold_rows(groups, thresholds),
        },
        "published_table1": published_table1(table, stage),
        "drop_sweep": drop_sweep(groups),
    }
    data["compute"] = compute_total(data["final_return"])
    data["fig9_zoom"] = zoom_from_data(groups, thresholds)
    if len(_envs(groups)) > 1:
        data["performance_profile"] = profile_data(groups)
    return runs, data


def check_out_outside_runs(out_dir: Path) -> None:
    """A report never writes into a run directory (config.json beside eval.csv, train.csv or
    status.json), nor below one: its figures (bias_probe.png, ...) would overwrite the run's
    own plots/."""
    resolved = out_dir.resolve()
    for folder in (resolved, *resolved.parents):
        logs = ("eval.csv", "train.csv", "status.json")
        if (folder / "config.json").is_file() and any((folder / f).is_file() for f in logs):
            raise StqeError(
                f"--out '{out_dir}' lies inside the run directory '{folder}': a report would "
                "overwrite the run's own files (plots/); choose an --out outside every run"
            )


def write_report(
    paths: Sequence[str | os.PathLike[str]],
    out: str | os.PathLike[str],
    threshold: Thresholds = None,
    stage: int = 10_000,
    command: str | None = None,
    pairs: Sequence[tuple[str, str]] = (),
    until: int | None = None,
) -> Path:
    """Write report.md, report.json and the figures into ``out``; returns report.md's path."""
    out_dir = Path(out)
    if out_dir.exists() and not out_dir.is_dir():
        raise StqeError(
            f"--out '{out_dir}' is an existing file; pass a directory (created if missing)"
        )
    check_out_outside_runs(out_dir)
    runs, data = build_report(
        paths, threshold=threshold, stage=stage, command=command, pairs=pairs, until=until
    )
    out_dir.mkdir(parents=True, exist_ok=True)
    groups = group_runs(runs)
    cmap = colour_map(a for a, _ in groups)
    figures: dict[str, str] = {}
    fig_learning_curves(groups, cmap, out_dir / FIGURES["fig8"], width=stage)
    figures["fig8"] = FIGURES["fig8"]
    zoom = data["fig9_zoom"]
    fig_learning_curves(groups, cmap, out_dir / FIGURES["fig9"], bottom=zoom, width=stage)
    figures["fig9"] = FIGURES["fig9"]
    fig_stage_table(data["table1"]["envs"], stage, out_dir / FIGURES["fig10"])
    figures["fig10"] = FIGURES["fig10"]
    if fig_calibration(runs, cmap, out_dir / FIGURES["fig11"]) is not None:
        figures["fig11"] = FIGURES["fig11"]
    tuned = sorted({t for fam in data["drop_sweep"] for t in fam["tuned"]}, key=_algo_key)
    if tuned and fig_drop_by_env(groups, tuned, out_dir / FIGURES["fig12"]) is not None:
        figures["fig12"] = FIGURES["fig12"]
    fig_bias_probe(groups, cmap, out_dir / FIGURES["bias"])
    figures["bias"] = FIGURES["bias"]
    if "performance_profile" in data:
        fig_profile(data["performance_profile"], cmap, out_dir / FIGURES["profile"])
        figures["profile"] = FIGURES["profile"]
    data["figures"] = figures
    data["colours"] = {a: cmap[a] for a in sorted({a for a, _ in groups}, key=_algo_key)}
    save_text(json.dumps(_clean(data), indent=2) + "\n", out_dir / "report.json")
    md = out_dir / "report.md"
    save_text(_markdown(data, figures) + "\n", md)
    return md


# ======================================================================================== CLI
def add_parser(sub: argparse._SubParsersAction) -> None:
    """Add ``stqe report`` to the CLI's subparsers."""
    p = sub.add_parser(
        "report",
        help="tables and figures with confidence intervals from run directories",
        description="Read run directories (never training code) and write report.md, "
        "report.json and figures (docs/report.md).",
    )
    p.add_argument(
        "paths",
        nargs="+",
        metavar="PATH",
        help="sweep directories (searched recursively) or run directories",
    )
    p.add_argument("--out", required=True, help="output directory (created if missing)")
    p.add_argument(
        "--threshold",
        action="append",
        metavar="[ENV=]RETURN",
        help="return for the steps-to-threshold table: one number for every env, or ENV=RETURN "
        "(repeatable); default per env: its Gymnasium reward_threshold (CartPole-v1 475, "
        "Acrobot-v1 -100, ...), else "
        + ", ".join(f"{e} {v:g}" for e, v in DEFAULT_THRESHOLDS.items())
        + "; other envs: none (no steps-to-threshold rows)",
    )
    p.add_argument(
        "--stage", type=int, default=10_000, help="stage width in env steps (default: 10000)"
    )
    p.add_argument(
        "--pair",
        action="append",
        metavar="A:B",
        help="also tabulate A − B by stage over the seeds both groups share, with a 95 %% CI "
        "(repeatable; e.g. --pair stqe:aqe)",
    )
    p.add_argument(
        "--until",
        type=int,
        metavar="STEP",
        help="read every run up to env step STEP only: a longer run that got there counts as "
        "finished at STEP, so runs of different lengths compare over their first STEP steps",
    )
    p.set_defaults(func=run_cli)


def parse_thresholds(values: Sequence[str] | None) -> Thresholds:
    """``--threshold`` values: None, one number for every env, or ENV=RETURN pairs."""
    if not values:
        return None
    pairs: dict[str, float] = {}
    plain: list[float] = []
    for v in values:
        env, sep, num = v.rpartition("=")
        try:
            value = float(num)
        except ValueError:
            raise StqeError(
                f"--threshold {v!r}: give a return (e.g. -200) or ENV=RETURN (e.g. CartPole-v1=475)"
            ) from None
        if not math.isfinite(value):
            raise StqeError(f"--threshold {v!r}: the return must be finite")
        if sep:
            pairs[env] = value
        else:
            plain.append(value)
    if plain and (pairs or len(plain) > 1):
        raise StqeError(
            "--threshold: give either one return for every env or ENV=RETURN pairs, not both"
        )
    return plain[0] if plain else pairs


def run_cli(args: argparse.Namespace) -> int:
    """``stqe report``: write the report and print the path of report.md."""
    thresholds = parse_thresholds(args.threshold)
    pairs = parse_pairs(args.pair)
    given = [x for v in (args.threshold or []) for x in ("--threshold", v)]
    given += [x for a, b in pairs for x in ("--pair", f"{a}:{b}")]
    given += ["--until", str(args.until)] if args.until is not None else []
    command = shlex.join(
        [
            "stqe",
            "report",
            *map(str, args.paths),
            "--out",
            str(args.out),
            *given,
            "--stage",
            str(args.stage),
        ]
    )
    md = write_report(
        args.paths, args.out, thresholds, args.stage, command=command, pairs=pairs, until=args.until
    )
    print(md)
    return 0
