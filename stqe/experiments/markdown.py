"""report.md: the markdown of ``stqe report`` from the data of report.json (docs/report.md)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from stqe.experiments import stats
from stqe.experiments.calibstages import markdown as calibstages_markdown
from stqe.experiments.dropsweep import markdown as dropsweep_markdown
from stqe.experiments.figures import zoom_bottom
from stqe.experiments.formatting import _ci, _md_table, _mean_ci, _num, _verdict_text
from stqe.experiments.pairs import markdown as pairs_markdown
from stqe.experiments.runs import planned_by_group

# ================================================================================== formatting


def planned_markdown(planned: Sequence[dict[str, Any]]) -> list[str]:
    """The runs a sweep (its sweep.json) plans that have no run directory with results yet."""
    if not planned:
        return []
    rows = [
        [sweep, label, env, ", ".join(str(x) for x in seeds)]
        for (sweep, label, env), seeds in planned_by_group(planned).items()
    ]
    return [
        f"Planned by a sweep (its sweep.json), no results yet: {len(planned)} run(s). No table "
        "above counts them.",
        "",
        *_md_table(["sweep", "group", "env", "seeds"], rows),
        "",
    ]


def _probe_cell(s: dict[str, Any] | None) -> str:
    if not s or s["n"] == 0:
        return "—"
    return _mean_ci(s, "+.3f")


def _compute_line(c: dict[str, Any]) -> str:
    """The compute the finished runs took, in run-hours (tables.compute_total)."""
    line = (
        f"Compute: the {c['runs']} finished run(s) with a wall time took {c['hours']:.1f}"
        " run-hours in all (the wall-time column summed over runs; runs that shared the"
        " machine each count their own hours)"
    )
    if c["runs_without_time"]:
        line += f"; {c['runs_without_time']} finished run(s) have no train.csv wall time"
    return line + "."


def _hours_cell(s: dict[str, Any] | None, digits: int = 2) -> str:
    """``mean (min–max)`` of a per-run quantity (wall hours, steps/s); — without values."""
    if not s or s["n"] == 0:
        return "—"
    v = s["values"]
    return f"{_num(s['mean'], digits)} ({_num(min(v), digits)}–{_num(max(v), digits)})"


def _cell_md(s: dict[str, Any], bold: bool) -> str:
    if s["n"] == 0:
        return f"— (0/{s['n_seeds']} seeds cover it)"
    mean = f"**{_num(s['mean'])}**" if bold else _num(s["mean"])
    n = f"n={s['n']}" if s["n"] == s["n_seeds"] else f"n={s['n']}/{s['n_seeds']}"
    return f"{mean} {_ci(s)}, IQM {_num(s['iqm'])}, {n}"


def _zoom_text(data: dict[str, Any]) -> str:
    zoom = data.get("fig9_zoom") or {
        e: zoom_bottom(t["value"])
        for e, t in data["steps_to_threshold"]["threshold"].items()
        if t["value"] is not None
    }
    bare = [e for e, t in data["steps_to_threshold"]["threshold"].items() if t["value"] is None]
    text = ", ".join(f"{e}: {v:g}" for e, v in zoom.items())
    return text + (f"; {', '.join(bare)}: no threshold, the curves alone" if bare else "")


def _thresholds_text(per_env: dict[str, dict[str, Any]]) -> str:
    """Per env "ENV: value (source)", joined by "; " (the protocol line and the heading); an
    env with no threshold reads "ENV: none (how to give one)"."""
    return "; ".join(
        f"{env}: none ({t['source']})"
        if t["value"] is None
        else f"{env}: {t['value']:g} ({t['source']})"
        for env, t in per_env.items()
    )


def _seeds_text(p: dict[str, Any]) -> str:
    """Per group "ALGO / ENV: n (seeds; unfinished: seeds)": the seeds found, the unfinished
    ones named (they are listed under "Unfinished and failed runs" and never counted final)."""
    unfinished = p.get("seeds_unfinished", {})
    parts = []
    for k, v in p["seeds"].items():
        text = ", ".join(map(str, v))
        if unfinished.get(k):
            text += "; unfinished: " + ", ".join(map(str, unfinished[k]))
        parts.append(f"{k}: {len(v)} ({text})")
    return "; ".join(parts)


def _markdown(data: dict[str, Any], figures: dict[str, str]) -> str:
    p, t1 = data["protocol"], data["table1"]
    width = t1["stage_width"]
    lines = ["# stqe report", "", "## Protocol", ""]
    lines += [
        f"- Evaluation policy: {p['eval_policy']}",
        f"- Episodes per evaluation: {', '.join(p['episodes_per_eval'])} (run.eval_episodes)",
        f"- Evaluation every: {', '.join(f'{e:,}' for e in p['eval_every'])} env steps",
        "- Seeds: " + _seeds_text(p),
        f"- Binning: {p['binning']}",
        f"- Confidence intervals: {p['ci']}",
        f"- IQM: {p['iqm']}",
        "- Threshold for steps-to-threshold: first evaluation with return ≥ "
        + _thresholds_text(p["threshold"]),
        f"- Commit: {p['commit']}",
        "- Versions: " + ", ".join(f"{k} {v}" for k, v in p["versions"].items()),
        f"- Command: `{p['command']}`",
        "- Bias sign: b = Q̄ − R̄; b > 0 is overestimation",
    ]
    if p.get("until") is not None:
        lines.append(
            f"- Read up to env step {p['until']:,} (--until): later evaluations, calibrations and "
            "train.csv rows are left out, and a longer run that got there counts as finished "
            "there (its final return is its last evaluation at or before that step)"
        )
    lines += [
        "",
        "## Table 1: evaluation return by stage",
        "",
    ]
    lines += [
        f"*Stage rule: {t1['rule']}. Cell: mean over seeds of the per-seed stage mean [95 % CI], "
        "the IQM and n = seeds that cover the stage (of the group's seeds); CI: "
        f"{p['ci']}. **Bold**: best, its CI lower bound above the runner-up's CI upper bound; "
        'otherwise "tied"; "tied (n<3)" where the top or the runner-up has fewer than '
        f"{stats.MIN_SEEDS_FOR_BEST} seeds in the stage (too few to rank on).*",
        "",
    ]
    for env, t in t1["envs"].items():
        lines += [f"**{env}**", ""]
        if not t["stages"]:
            lines += [f"No run covers a whole stage of {width:,} env steps yet.", ""]
            continue
        rows = []
        for row in t["stages"]:
            cells = [_cell_md(row["cells"][a], row["best"] == a) for a in t["algos"]]
            best = f"**{row['best']}**" if row["best"] else _verdict_text(row["verdict"])
            rows.append([row["label"], *cells, best])
        lines += [*_md_table(["stage", *t["algos"], "best"], rows), ""]
    if "fig10" in figures:
        lines += [f"![Fig. 10: Table 1 as an image]({figures['fig10']})", ""]

    pub = data.get("published_table1")
    if pub:
        lines += [
            f"### Seed report Table 1 — {pub['label']}",
            "",
            f"Theirs ({pub['provenance']}); their STQE column is shifted by 5 000 steps and "
            'averages per-episode training returns; "STQE re-binned" is their STQE on true 10k '
            "stages. The last column is this report's STQE (Pendulum-v1) for orientation only.",
            "",
        ]
        rows = [
            [
                r["stage"],
                *(_num(r[k], 2) for k in ("sac", "redq", "aqe", "stqe", "stqe_rebinned")),
                "—"
                if r["this_report_stqe"] is None
                else f"{_num(r['this_report_stqe'])} (n={r['this_report_stqe_n']})",
            ]
            for r in pub["rows"]
        ]
        header = [
            "stage",
            "SAC (theirs)",
            "REDQ (theirs)",
            "AQE (theirs)",
            "STQE (theirs)",
            "STQE re-binned (theirs)",
            "STQE (this report)",
        ]
        lines += [*_md_table(header, rows), ""]

    lines += pairs_markdown(data.get("paired_differences") or [], p["ci"])
    lines += dropsweep_markdown(data.get("drop_sweep") or [], data.get("planned") or [])
    lines += [
        "## Final return (finished runs only)",
        "",
        f"Last evaluation of each finished run; mean, {p['ci']}, IQM. Mean over evaluations:"
        " per run the mean of all its evaluations (the area under its learning curve), then the"
        " same statistics over seeds. Probe bias: the critic-bias probe's (Q̄ − R̄)/max(|R̄|, 10)"
        " at that last evaluation (eval.csv bias_mean; > 0: overestimation; — where the probe"
        " is off); median: per run its median over the evaluations after the warm-up, which"
        " one collapsed evaluation moves little. Wall time: hours per run, summed over the"
        " processes that ran it (train.csv wall_time; repeated steps after a resume count"
        " twice), mean (min–max); runs shared the machine with others, so it is not a speed"
        " benchmark. Steps/s: per run the median of train.csv's env_steps_per_s over its"
        " logging windows after the warm-up (a busier stretch moves it less than the total),"
        " mean (min–max).",
        "",
    ]
    rows = []
    for r in data["final_return"]:
        per_seed = ", ".join(f"s{s['seed']}: {_num(s['value'])}" for s in r["seeds"]) or "—"
        rows.append(
            [
                r["algo"],
                r["env"],
                f"{r['n']}/{r['n_runs']}",
                _num(r["mean"]),
                _ci(r),
                _num(r["iqm"]),
                f"{_num(r['mean_over_evals']['mean'])} {_ci(r['mean_over_evals'])}",
                _probe_cell(r.get("probe_bias")),
                _probe_cell(r.get("probe_bias_median")),
                _hours_cell(r.get("wall_hours")),
                _hours_cell(r.get("steps_per_s"), digits=1),
                per_seed,
            ]
        )
    header = [
        "algo",
        "env",
        "finished",
        "mean",
        "95 % CI",
        "IQM",
        "mean over evaluations",
        "probe bias",
        "probe bias, median",
        "wall time (h)",
        "steps/s",
    ]
    lines += [
        *_md_table([*header, "per seed"], rows),
        "",
    ]
    if data.get("compute"):
        lines += [_compute_line(data["compute"]), ""]
    if data.get("calibration"):
        lines += [
            "## Calibration at the end (finished runs)",
            "",
            f"The last calibration of each finished run: κ after its update, K = the integer drop"
            f" count, b̃ = (Q̄ − R̄)/ν (> 0: overestimation); mean [{p['ci']}].",
            "",
        ]
        rows = []
        for r in data["calibration"]:
            k, b = r["kappa"], r["bias_normalized"]
            per_seed = ", ".join(
                f"s{s['seed']}: κ {s['kappa']:.2f}, K {s['drop']}, b̃ {s['bias_normalized']:+.3f}"
                for s in r["seeds"]
            )
            rows.append(
                [
                    r["algo"],
                    r["env"],
                    str(r["n"]),
                    _mean_ci(k, ".2f"),
                    _mean_ci(b, "+.3f"),
                    per_seed,
                ]
            )
        lines += [*_md_table(["algo", "env", "runs", "κ", "b̃", "per seed"], rows), ""]
    lines += calibstages_markdown(data.get("calibration_stages") or [])

    st = data["steps_to_threshold"]
    lines += [
        "## Steps to threshold",
        "",
        f"First evaluation with return ≥ {_thresholds_text(st['threshold'])}; median over the "
        "seeds that reached it.",
        "",
    ]
    rows = []
    for g in st["groups"]:
        seed_cells: list[str] = []
        for s in g["seeds"]:
            if s["step"] is not None:
                seed_cells.append(f"s{s['seed']}: {s['step']:,}")
            elif s["finished"]:
                seed_cells.append(f"s{s['seed']}: not reached")
            else:
                seed_cells.append(
                    f"s{s['seed']}: not reached by {s['last_eval_step']:,} ({s['status']})"
                )
        med = "—" if not g["reached"] else f"{g['median']:,.0f}"
        rows.append(
            [
                g["algo"],
                g["env"],
                f"{g['threshold']:g}",
                f"{g['reached']}/{g['n']}",
                med,
                ", ".join(seed_cells),
            ]
        )
    head = ["algo", "env", "threshold", "reached", "median step", "per seed"]
    lines += [*_md_table(head, rows), ""]

    lines += ["## Unfinished and failed runs", ""]
    if data["unfinished"]:
        lines += [
            "Shown with their last step; never counted as final.",
            "",
            *_md_table(
                [
                    "run",
                    "algo",
                    "env",
                    "seed",
                    "status",
                    "last eval step",
                    "reached",
                    "of steps",
                    "last return (not final)",
                    "reason",
                ],
                [
                    [
                        u["path"],
                        u["algo"],
                        u["env"],
                        u["seed"],
                        u["status"]
                        if u["status_source"] == "status.json"
                        else f"{u['status']} (no status.json)",
                        f"{u['last_eval_step']:,}",
                        f"{u['reached']:,}",
                        f"{u['steps']:,}",
                        _num(u["last_return_not_final"]),
                        u["reason"] or "—",
                    ]
                    for u in data["unfinished"]
                ],
            ),
            "",
        ]
    else:
        lines += ["None: every run is finished.", ""]
    lines += planned_markdown(data.get("planned") or [])
    no_status = [r["path"] for r in data["runs"] if r["status_source"] != "status.json"]
    if no_status:
        lines += [
            f"{len(no_status)} run(s) have no status.json (older runs): finished iff the last "
            "evaluation reached config run.steps.",
            "",
        ]

    lines += ["## Figures", ""]
    captions = {
        "fig8": "Fig. 8: mean evaluation return vs env steps, band = 95 % bootstrap CI over seeds",
        "fig9": "Fig. 9: as Fig. 8 zoomed on the later part of training: the y-axis from the "
        "lower of each env's threshold − max(|threshold|/2, 50) and the lowest mean curve after "
        f"the first third of the steps, less 10 % of the range ({_zoom_text(data)})",
        "fig12": "Fig. 12: the drop count of each tuned variant per env (κ and its integer K), "
        "mean over seeds, band = range over the seeds that reached each step",
        "fig11": "Fig. 11: κ, K and the normalised bias b̃ = (Q̄ − R̄)/ν (> 0: overestimation) "
        "of calibrated runs; thin: each seed, bold: mean",
        "bias": "Critic-bias probe: (Q̄ − R̄)/max(|R̄|, 10) on stochastic rollouts "
        "(> 0: overestimation), band = 95 % bootstrap CI",
        "profile": "Performance profile over environments (final return, min–max normalised "
        "per env), one panel per group against the others in grey, 95 % stratified bootstrap "
        "band",
    }
    for key, cap in captions.items():
        if key in figures:
            lines += [f"![{cap}]({figures[key]})", "", f"*{cap}.*", ""]
    if "fig11" not in figures:
        lines += ["Fig. 11 not drawn: no run has calibration rows.", ""]
    return "\n".join(lines)
