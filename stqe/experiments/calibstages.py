"""The calibrator over time: ``stqe report``'s "Calibration by stage" table.

For each calibrated group (label, env) and each stage of the report's width, this summarises the
per-seed mean over that stage's calibrations of:

- κ after the update (``knob_after``) and its integer drop K (``drop``);
- the normalised bias b̃ (``bias_normalized``);
- the bias in return units, Q̄ − R̄ (``bias``);
- with ``calib_tail``, the mean tail weight γ^(T−t) of the batch (``tail_weight``).

Each is given over seeds as a mean with a 95 % bootstrap CI (``stats.summarize``). Stages are
Table 1's: a calibration at env step s falls in stage i when i·W < s <= (i+1)·W. A seed counts
in a stage only when its run covers the whole stage, so an unfinished run adds no partial stage.

Sign convention (ALGORITHMS.md, ACC): b̃ > 0 reads as overestimation and raises κ; b̃ < 0
lowers it. So a b̃ that keeps one sign over the stages is a calibrator drifting one way. The
section compares runs with and without the MC-return corrections (docs/algorithms/stqe.md §5).
"""

from __future__ import annotations

from typing import Any

from stqe.experiments import stats
from stqe.experiments.formatting import _md_table, _mean_ci, fnum
from stqe.experiments.runs import Run

#: calibration.csv column -> key in the report, and its label in report.md.
COLUMNS = (
    ("knob_after", "kappa", "κ"),
    ("drop", "drop", "K"),
    ("bias_normalized", "bias_normalized", "b̃"),
    ("bias", "bias", "Q̄ − R̄"),
    ("tail_weight", "tail_weight", "tail weight"),
)


def calibration_stages(
    groups: dict[tuple[str, str], list[Run]], width: int
) -> list[dict[str, Any]]:
    """Per calibrated group, per stage: the summaries of :data:`COLUMNS` over seeds."""
    out = []
    for (algo, env), runs in groups.items():
        calibrated = [r for r in runs if r.calib and r.calib["env_step"].size]
        if not calibrated:
            continue
        stages: dict[int, dict[str, Any]] = {}
        for col, key, _ in COLUMNS:
            if not all(col in r.calib for r in calibrated):
                continue
            per_stage: dict[int, list[tuple[Any, float]]] = {}
            for r in calibrated:
                means = stats.stage_means(r.calib["env_step"], r.calib[col], width, r.covered_until)
                for i, v in means.items():
                    per_stage.setdefault(i, []).append((r.seed, v))
            for i, pairs in per_stage.items():
                stages.setdefault(i, {})[key] = {
                    **stats.summarize([v for _, v in pairs]).to_dict(),
                    "seeds": [{"seed": s, "value": v} for s, v in pairs],
                }
        out.append(
            {
                "algo": algo,
                "env": env,
                "n": len(calibrated),
                "stages": [
                    {"stage": i, "label": stats.stage_label(i, width), **stages[i]}
                    for i in sorted(stages)
                ],
            }
        )
    return out


def _cell(s: dict[str, Any] | None, fmt: str) -> str:
    """``mean [low, high]`` of a summary (one seed: the value alone)."""
    if s is None:
        return "—"
    return _mean_ci(s, fmt) if s["n"] >= 2 else fnum(s["mean"], fmt)


def markdown(rows: list[dict[str, Any]]) -> list[str]:
    """report.md's section: one table per env, a row per stage and group."""
    if not rows:
        return []
    lines = [
        "## Calibration by stage",
        "",
        "Per stage, the mean over seeds of each seed's mean over its calibrations in that "
        "stage, with a 95 % bootstrap CI: κ after each update, the integer drop K, the "
        "normalised bias b̃ (> 0 reads as overestimation and raises κ), the bias in return "
        "units Q̄ − R̄, and with `calib_tail` the mean tail weight γ^(T−t) by which the "
        "bootstrapped tail pulls b̃ towards zero (docs/algorithms/stqe.md §5). A seed counts "
        "in a stage only when its run covers the whole stage.",
        "",
    ]
    fmt = {
        "kappa": ".2f",
        "drop": ".1f",
        "bias_normalized": "+.3f",
        "bias": "+.1f",
        "tail_weight": ".3f",
    }
    by_env = {(r["algo"], r["env"]): r for r in rows}
    for env in sorted({e for _, e in by_env}):
        groups = [r for (a, e), r in by_env.items() if e == env]
        keys = [
            (k, label)
            for _, k, label in COLUMNS
            if any(k in s for r in groups for s in r["stages"])
        ]
        body = []
        for stage in sorted({s["stage"] for r in groups for s in r["stages"]}):
            for r in groups:
                s = next((x for x in r["stages"] if x["stage"] == stage), None)
                if s is None:
                    continue
                n = max(s[k]["n"] for k, _ in keys if k in s)
                body.append([s["label"], r["algo"], n] + [_cell(s.get(k), fmt[k]) for k, _ in keys])
        lines += [f"### {env}", ""]
        lines += _md_table(["stage", "algo", "seeds", *(label for _, label in keys)], body)
        lines.append("")
    return lines
