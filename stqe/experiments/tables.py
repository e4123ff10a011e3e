"""The tables of ``stqe report`` (docs/report.md), each computed from grouped runs: Table 1
by stage, final returns, calibration, unfinished runs, steps to threshold, the performance
profile's data. Pure functions of the runs; :mod:`stqe.experiments.report` puts them into
report.json and report.md.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import numpy as np

from stqe.experiments import stats
from stqe.experiments.runs import CALIB_REQUIRED, Run, _algo_key, _envs

#: Steps-to-threshold returns of envs with no Gymnasium reward_threshold that this project
#: knows a line for: Pendulum-v1 (the built-in default env), −200, "learned to swing up"
#: (spec §8.2). Any other env without one gets no threshold unless ``--threshold`` names it: a
#: made-up line (−200 on Walker2d-v5 is reached by every run at its first evaluation) would
#: read as a result.
DEFAULT_THRESHOLDS: dict[str, float] = {"Pendulum-v1": -200.0}

#: The ``source`` of an env that has no threshold (its ``value`` is None).
NO_THRESHOLD = "no Gymnasium reward_threshold; pass --threshold ENV=RETURN"

Thresholds = float | Mapping[str, float] | None


def stage_table(groups: dict[tuple[str, str], list[Run]], width: int) -> dict[str, Any]:
    """Table 1: per env, stage and algorithm the summary of per-seed stage means + verdict."""
    out: dict[str, Any] = {}
    for env in _envs(groups):
        algos = [a for a, e in groups if e == env]
        per_algo: dict[str, dict[int, list[tuple[Any, float]]]] = {}
        for a in algos:
            bins: dict[int, list[tuple[Any, float]]] = {}
            for r in groups[(a, env)]:
                sm = stats.stage_means(
                    r.eval["env_step"], r.eval["return_mean"], width, r.covered_until
                )
                for i, v in sm.items():
                    bins.setdefault(i, []).append((r.seed, v))
            per_algo[a] = bins
        stage_ids = sorted({i for b in per_algo.values() for i in b})
        rows = []
        for i in stage_ids:
            cells: dict[str, Any] = {}
            summaries: dict[str, stats.Summary] = {}
            for a in algos:
                pairs = per_algo[a].get(i, [])
                s = stats.summarize([v for _, v in pairs])
                summaries[a] = s
                cells[a] = {
                    **s.to_dict(),
                    "n_seeds": len(groups[(a, env)]),
                    "seeds": [{"seed": sd, "value": v} for sd, v in pairs],
                }
            winner, verdict = stats.compare_best(summaries)
            rows.append(
                {
                    "stage": i,
                    "label": stats.stage_label(i, width),
                    "from_step_exclusive": i * width,
                    "to_step_inclusive": (i + 1) * width,
                    "cells": cells,
                    "best": winner,
                    "verdict": verdict,
                }
            )
        out[env] = {"algos": algos, "stages": rows}
    return out


def final_table(groups: dict[tuple[str, str], list[Run]]) -> list[dict[str, Any]]:
    """Per group: the last evaluation of each finished run (mean, CI, IQM, per seed), the
    mean over all its evaluations (the area under its learning curve per evaluation), and the
    critic-bias probe's normalised bias at that last evaluation and its median over the
    evaluations after the warm-up (NaN where the probe is off)."""
    rows = []
    for (algo, env), runs in groups.items():
        done = [r for r in runs if r.finished and r.eval["env_step"].size]
        pairs = [(r.seed, float(r.eval["return_mean"][-1]), r.last_eval_step) for r in done]
        over = [float(np.mean(r.eval["return_mean"])) for r in done]
        probe = [_last(r.eval.get("bias_mean")) for r in done]
        probe_med = [_median_after_warmup(r) for r in done]
        hours = [r.wall_s / 3600 for r in done]
        rates = [r.steps_per_s for r in done]
        s = stats.summarize([v for _, v, _ in pairs])
        rows.append(
            {
                "algo": algo,
                "env": env,
                **s.to_dict(),
                "mean_over_evals": stats.summarize(over).to_dict(),
                "probe_bias": stats.summarize(probe).to_dict(),
                "probe_bias_median": stats.summarize(probe_med).to_dict(),
                "wall_hours": stats.summarize(hours).to_dict(),
                "steps_per_s": stats.summarize(rates).to_dict(),
                "n_runs": len(runs),
                "n_unfinished": len(runs) - len(done),
                "seeds": [
                    {
                        "seed": sd,
                        "value": v,
                        "env_step": st,
                        "mean_over_evals": m,
                        "probe_bias": b,
                        "probe_bias_median": bm,
                        "wall_hours": h,
                        "steps_per_s": sp,
                    }
                    for (sd, v, st), m, b, bm, h, sp in zip(
                        pairs, over, probe, probe_med, hours, rates, strict=True
                    )
                ],
            }
        )
    return rows


def compute_total(final_rows: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """The compute the finished runs of :func:`final_table` took: their wall hours summed
    (run-hours: runs that ran side by side each count their own), how many runs that sums, and
    how many finished runs have no wall time (no train.csv)."""
    hours = [s["wall_hours"] for r in final_rows for s in r["seeds"]]
    known = [h for h in hours if math.isfinite(h)]
    return {
        "hours": float(sum(known)),
        "runs": len(known),
        "runs_without_time": len(hours) - len(known),
    }


def _last(col: np.ndarray | None) -> float:
    """The last entry of an eval.csv column (NaN if the column is absent or empty)."""
    return float(col[-1]) if col is not None and col.size else math.nan


def _median_after_warmup(r: Run) -> float:
    """The median of a run's probe bias (eval.csv ``bias_mean``) over its evaluations after
    the warm-up (env step > ``warmup``: an evaluation at the warm-up's end probes critics that
    no gradient step has trained), NaN entries (probe off) left out; NaN when none is left.
    One collapsed evaluation moves it little where the last evaluation's probe is that one."""
    col = r.eval.get("bias_mean")
    if col is None or not col.size:
        return math.nan
    warmup = int(r.config.get("run", {}).get("warmup", 0))
    vals = col[(r.eval["env_step"] > warmup) & ~np.isnan(col)]
    return float(np.median(vals)) if vals.size else math.nan


def calibration_table(groups: dict[tuple[str, str], list[Run]]) -> list[dict[str, Any]]:
    """Per group with calibration rows: the last calibration of each finished run (κ after
    the update, its integer K and b̃), with mean, CI and IQM over seeds (Fig. 11's end)."""
    rows = []
    for (algo, env), runs in groups.items():
        done = [r for r in runs if r.finished and r.calib and r.calib["env_step"].size]
        if not done:
            continue
        last = {c: [float(r.calib[c][-1]) for r in done] for c in CALIB_REQUIRED}
        rows.append(
            {
                "algo": algo,
                "env": env,
                "n": len(done),
                "kappa": stats.summarize(last["knob_after"]).to_dict(),
                "bias_normalized": stats.summarize(last["bias_normalized"]).to_dict(),
                "seeds": [
                    {
                        "seed": r.seed,
                        "env_step": int(last["env_step"][i]),
                        "kappa": last["knob_after"][i],
                        "drop": int(last["drop"][i]),
                        "bias_normalized": last["bias_normalized"][i],
                    }
                    for i, r in enumerate(done)
                ],
            }
        )
    return rows


def run_row(r: Run, with_reason: bool = False) -> dict[str, Any]:
    """A run as report.json lists it: where it is, its status and how far it got."""
    row: dict[str, Any] = {
        "path": str(r.path),
        "algo": r.algo,
        "env": r.env,
        "seed": r.seed,
        "status": r.status,
        "status_source": r.status_source,
    }
    if with_reason:
        row["reason"] = r.reason
    row.update(last_eval_step=r.last_eval_step, reached=r.reached, steps=r.steps)
    return row


def unfinished_runs(runs: Sequence[Run]) -> list[dict[str, Any]]:
    """Runs that are not finished: their status and the last step they reached."""
    out = []
    for r in runs:
        if r.finished:
            continue
        last_ret = float(r.eval["return_mean"][-1]) if r.eval["env_step"].size else math.nan
        out.append({**run_row(r, with_reason=True), "last_return_not_final": last_ret})
    return out


def first_step_at(steps: np.ndarray, values: np.ndarray, threshold: float) -> int | None:
    """First env step whose value is finite and >= threshold (None if never): an inf is never
    a threshold reached."""
    values = np.asarray(values, dtype=float)
    hit = np.flatnonzero(np.isfinite(values) & (values >= threshold))
    return int(steps[hit[0]]) if hit.size else None


def env_thresholds(envs: Iterable[str], given: Thresholds = None) -> dict[str, dict[str, Any]]:
    """Per env the steps-to-threshold return and where it comes from: ``given`` (one number for
    every env, or a mapping env -> number), else the env's Gymnasium ``reward_threshold``
    (CartPole-v1 475, Acrobot-v1 −100, Hopper-v5 3800, ...), else ``DEFAULT_THRESHOLDS``
    (Pendulum-v1 −200), else none: ``{"value": None, "source": NO_THRESHOLD}``."""
    out: dict[str, dict[str, Any]] = {}
    for env in envs:
        if isinstance(given, (int, float)):
            out[env] = {"value": float(given), "source": "given"}
        elif given is not None and env in given:
            out[env] = {"value": float(given[env]), "source": "given"}
        elif (registered := _reward_threshold(env)) is not None:
            out[env] = {"value": registered, "source": "Gymnasium reward_threshold"}
        elif env in DEFAULT_THRESHOLDS:
            out[env] = {"value": DEFAULT_THRESHOLDS[env], "source": "default"}
        else:
            out[env] = {"value": None, "source": NO_THRESHOLD}
    return out


def _reward_threshold(env: str) -> float | None:
    """The registered ``reward_threshold`` of a Gymnasium id (a spec lookup, no env made)."""
    try:
        import gymnasium as gym

        value = gym.spec(env).reward_threshold
    except Exception:  # unregistered, or a namespace whose module is missing
        return None
    return None if value is None else float(value)


def threshold_table(
    groups: dict[tuple[str, str], list[Run]], threshold: Thresholds = None
) -> list[dict[str, Any]]:
    """Per group: first eval step with return_mean >= its env's threshold (env_thresholds) per
    seed, median, count; groups of an env with no threshold have no row."""
    return threshold_rows(groups, env_thresholds(_envs(groups), threshold))


def threshold_rows(
    groups: dict[tuple[str, str], list[Run]], per_env: dict[str, dict[str, Any]]
) -> list[dict[str, Any]]:
    """threshold_table's rows from thresholds already resolved per env (env_thresholds)."""
    rows = []
    for (algo, env), runs in groups.items():
        value = per_env[env]["value"]
        if value is None:
            continue
        seeds = []
        for r in runs:
            step = first_step_at(r.eval["env_step"], r.eval["return_mean"], value)
            seeds.append(
                {
                    "seed": r.seed,
                    "step": step,
                    "finished": r.finished,
                    "last_eval_step": r.last_eval_step,
                    "status": r.status,
                }
            )
        hits = [s["step"] for s in seeds if s["step"] is not None]
        rows.append(
            {
                "algo": algo,
                "env": env,
                "threshold": value,
                "n": len(runs),
                "reached": len(hits),
                "median": float(np.median(hits)) if hits else math.nan,
                "seeds": seeds,
            }
        )
    return rows


def profile_data(groups: dict[tuple[str, str], list[Run]]) -> dict[str, Any]:
    """Performance profile over envs of finished runs' final returns (min–max per env)."""
    taus = np.linspace(0.0, 1.0, 101)
    finals: dict[tuple[str, str], np.ndarray] = {
        k: np.array(
            [float(r.eval["return_mean"][-1]) for r in rs if r.finished and r.eval["env_step"].size]
        )
        for k, rs in groups.items()
    }
    bounds: dict[str, tuple[float, float]] = {}
    for env in _envs(groups):
        allv = np.concatenate([v for (_, e), v in finals.items() if e == env] or [np.zeros(0)])
        if allv.size:
            bounds[env] = (float(allv.min()), float(allv.max()))
    out: dict[str, Any] = {"taus": taus.tolist(), "normalisation": {}, "algos": {}}
    out["normalisation"] = {e: {"low": lo, "high": hi} for e, (lo, hi) in bounds.items()}
    for algo in sorted({a for a, _ in groups}, key=_algo_key):
        samples = [
            stats.min_max_normalize(v, *bounds[e])
            for (a, e), v in finals.items()
            if a == algo and v.size and e in bounds
        ]
        if not samples:
            continue
        prof = stats.performance_profile(samples, taus)
        lo, hi = stats.performance_profile_ci(samples, taus)
        out["algos"][algo] = {
            "envs": sorted(e for (a, e), v in finals.items() if a == algo and v.size),
            "profile": prof.tolist(),
            "ci_low": lo.tolist(),
            "ci_high": hi.tolist(),
        }
    return out
