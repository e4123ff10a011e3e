"""Figures drawn from run directories only (CSV files and config.json; no training code).

(a) ``learning_curve.png``: evaluation return vs env steps, mean across the seeds of each
    algorithm with a ±1 std band, single runs as thin lines;
(b) ``drop_count.png``: κ, K and the calibrator's normalised bias b̃ vs env steps (the study's
    Figure 11: K rises when the critics overestimate, b̃ > 0);
(c) ``bias_probe.png``: REDQ's normalised critic bias (mean ± std over visited pairs) over time.
"""

from __future__ import annotations

import json
import warnings
from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from stqe.csvlog import read_csv_columns
from stqe.errors import StqeError, one_line
from stqe.fsio import save_figure


def read_csv(path: Path) -> dict[str, np.ndarray]:
    """Columns of an stqe CSV log as float arrays, read by the one reader of run logs
    (:func:`stqe.csvlog.read_csv_columns`; empty cells become NaN).

    {} if the file is missing, empty or header-only; StqeError naming the file if it is not a
    CSV log with an ``env_step`` column (binary junk, another file, mangled rows).
    """
    cols = read_csv_columns(path, ("env_step",))
    return cols if cols.get("env_step", np.zeros(0)).size else {}


def _read_config(run: Path) -> dict[str, Any] | None:
    """The run's config.json as a dict, None if absent; StqeError naming a bad file."""
    cfg = run / "config.json"
    if not cfg.exists():
        return None
    try:
        d = json.loads(cfg.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise StqeError(f"'{cfg}' is not valid JSON ({one_line(exc)}); fix or remove it") from None
    if not isinstance(d, dict):
        raise StqeError(
            f"'{cfg}' must hold a JSON object (the run's config), got {type(d).__name__}; "
            "fix or remove it"
        )
    return d


def run_label(run: Path) -> str:
    """Group label of a run: its algorithm (from config.json), else the directory name."""
    d = _read_config(Path(run))
    if d is None:
        return Path(run).name
    sec = d.get("run")
    env = sec.get("env", "?") if isinstance(sec, dict) else "?"
    return f"{d.get('algo', Path(run).name)} ({env})"


def _check_out(out: Path) -> None:
    """``out`` must be a directory or creatable as one (no file in the way)."""
    for p in (out, *out.parents):
        if p.exists():
            if p.is_dir():
                return
            if p == out:
                raise StqeError(f"--out '{out}' is a file; give a directory")
            raise StqeError(f"--out '{out}' lies under the file '{p}'; give a directory")


def _usable_runs(run_paths: list[Path]) -> list[Path]:
    """Check every input before anything is written; runs without evaluation rows are skipped
    with a warning, or raise when no run has any."""
    for r in run_paths:
        if not (r / "eval.csv").is_file():
            raise StqeError(f"'{r}' is not a run directory (no eval.csv)")
    with_rows = []
    for r in run_paths:
        run_label(r)
        read_csv(r / "calibration.csv")
        if read_csv(r / "eval.csv"):
            with_rows.append(r)
    empty = [r for r in run_paths if r not in with_rows]
    if empty and not with_rows:
        raise StqeError(
            f"'{empty[0]}' has no evaluation rows yet (eval.csv is empty); "
            "plot it after its first evaluation"
        )
    for r in empty:
        warnings.warn(f"skipping '{r}': no evaluation rows yet (eval.csv is empty)", stacklevel=3)
    return with_rows


def _group(runs: Sequence[Path]) -> dict[str, list[Path]]:
    groups: dict[str, list[Path]] = defaultdict(list)
    for r in runs:
        groups[run_label(r)].append(r)
    return dict(groups)


def _aligned(runs: list[Path], file: str, col: str) -> tuple[np.ndarray, np.ndarray]:
    """(steps, values (runs, steps)) on the env steps common to every run."""
    data = [read_csv(r / file) for r in runs]
    data = [d for d in data if col in d and "env_step" in d]
    if not data:
        return np.zeros(0), np.zeros((0, 0))
    common = set(data[0]["env_step"].tolist())
    for d in data[1:]:
        common &= set(d["env_step"].tolist())
    steps = np.array(sorted(common))
    vals = np.stack([np.array([d[col][d["env_step"] == s][0] for s in steps]) for d in data])
    return steps, vals


def plot_runs(runs: Sequence[str | Path], out_dir: str | Path) -> list[Path]:
    """Write the three figures for ``runs`` into ``out_dir``; returns the files written.

    Every input is checked first (StqeError, nothing created): each run needs eval.csv, its CSV
    logs and config.json must parse, ``out_dir`` must not be a file. Runs whose eval.csv has no
    rows yet are skipped with a warning, unless no run has any (then StqeError).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    run_paths = _usable_runs([Path(r) for r in runs])
    _check_out(out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise StqeError(
            f"cannot create --out '{out}' ({exc.strerror}); give a writable directory"
        ) from None
    written: list[Path] = []
    groups = _group(run_paths)

    # (a) learning curves
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for label, rs in groups.items():
        steps, vals = _aligned(rs, "eval.csv", "return_mean")
        if steps.size == 0:
            continue
        mean = vals.mean(axis=0)
        (line,) = ax.plot(steps, mean, lw=2, label=f"{label}, n={len(vals)}")
        if len(vals) > 1:
            std = vals.std(axis=0)
            ax.fill_between(steps, mean - std, mean + std, color=line.get_color(), alpha=0.2)
            for v in vals:
                ax.plot(steps, v, lw=0.6, alpha=0.5, color=line.get_color())
    ax.set_xlabel("environment steps")
    ax.set_ylabel("evaluation return (undiscounted, deterministic policy)")
    ax.set_title("Learning curves: mean over seeds, band = ±1 std")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    written.append(_save(fig, out / "learning_curve.png"))

    # (b) drop count κ, K and the calibrator's normalised bias
    calibrated = [(r, read_csv(r / "calibration.csv")) for r in run_paths]
    calibrated = [(r, c) for r, c in calibrated if c]
    if calibrated:
        fig, ax = plt.subplots(figsize=(8, 4.5))
        ax2 = ax.twinx()
        for i, (r, c) in enumerate(calibrated[:4]):
            tag = r.name if len(calibrated) > 1 else ""
            ax.plot(
                c["env_step"], c["knob_after"], color=f"C{i}", lw=1.5, label=f"κ (continuous) {tag}"
            )
            ax.step(
                c["env_step"],
                c["drop"],
                where="post",
                color=f"C{i}",
                ls="--",
                lw=1,
                label=f"K = dropped (integer) {tag}",
            )
            ax2.plot(
                c["env_step"],
                c["bias_normalized"],
                color="tab:green",
                lw=0.8,
                alpha=0.7,
                label=f"b̃ = (Q̄−R̄)/ν {tag}",
            )
        ax2.axhline(0.0, color="tab:green", lw=0.5)
        ax.set_xlabel("environment steps")
        ax.set_ylabel("drop count (number of target values dropped)")
        ax2.set_ylabel("normalised bias b̃ (>0: overestimation, unitless)")
        ax.set_title("Self-tuned drop count: K rises when the critics overestimate")
        h1, l1 = ax.get_legend_handles_labels()
        h2, l2 = ax2.get_legend_handles_labels()
        ax.legend(h1 + h2, l1 + l2, fontsize=7, loc="upper right")
        ax.grid(alpha=0.3)
        written.append(_save(fig, out / "drop_count.png"))

    # (c) bias probe
    fig, ax = plt.subplots(figsize=(7, 4.5))
    drew = False
    for label, rs in groups.items():
        steps, vals = _aligned(rs, "eval.csv", "bias_mean")
        if steps.size == 0 or np.all(np.isnan(vals)):
            continue
        _, stds = _aligned(rs, "eval.csv", "bias_std")
        mean = np.nanmean(vals, axis=0)
        (line,) = ax.plot(steps, mean, lw=2, label=f"{label}: average, n={len(vals)}")
        ax.plot(
            steps,
            np.nanmean(stds, axis=0),
            lw=1,
            ls="--",
            color=line.get_color(),
            label=f"{label}: std over pairs",
        )
        drew = True
    ax.axhline(0.0, color="k", lw=0.5)
    ax.set_xlabel("environment steps")
    ax.set_ylabel("normalised Q bias (Q − soft MC return) / max(|mean return|, 10)")
    ax.set_title("Critic bias probe (stochastic rollouts; > 0 = overestimation)")
    ax.grid(alpha=0.3)
    if drew:
        ax.legend(fontsize=8)
    written.append(_save(fig, out / "bias_probe.png"))
    return written


def _save(fig: object, path: Path) -> Path:
    """Write ``fig`` atomically (stqe/fsio.py) and close it."""
    import matplotlib.pyplot as plt

    try:
        return save_figure(fig, path)
    finally:
        plt.close(fig)  # type: ignore[arg-type]
