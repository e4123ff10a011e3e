"""Learning targets checked against a report: final evaluation return per algorithm and env.

Reads the ``report.json`` that ``stqe report`` wrote (final return per group: mean over seeds,
95 % bootstrap interval, per seed) and compares each group with its env's target. Writes
``OUT.json`` and ``OUT.md`` (atomically). A target is met when the mean over the finished seeds
reaches it; the table also says whether the interval's lower bound does, and how many seeds
finished. Groups with unfinished seeds are marked "incomplete", never "met"; so are groups with
fewer runs than ``--seeds`` (the benchmark's planned seeds per group: a sweep in progress has
not created the run directories of the seeds it has not started, which the report cannot see).

    stqe report benchmarks/runs/discrete --out benchmarks/results/discrete
    python benchmarks/targets.py benchmarks/results/discrete/report.json --seeds 3 \\
        --target CartPole-v1=475 --target Acrobot-v1=-100 --out benchmarks/results/discrete_targets

Without ``--target`` an env's target is its Gymnasium ``reward_threshold`` (as in the report's
steps-to-threshold table; Pendulum-v1 −200); an env with neither needs ``--target``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import tempfile
from pathlib import Path
from typing import Any

from stqe.experiments.report import env_thresholds, parse_thresholds


def check(
    report: dict[str, Any], targets: dict[str, dict[str, Any]], seeds: int = 0
) -> list[dict[str, Any]]:
    """One row per (algo, env) of the report's final-return table; ``seeds``: planned runs per
    group (0: the runs the report has)."""
    rows = []
    for g in report["final_return"]:
        t = targets[g["env"]]
        finished = g["n"]
        runs = max(g["n_runs"], seeds)
        complete = finished == runs and finished > 0
        mean = g["mean"] if finished else math.nan
        rows.append(
            {
                "algo": g["algo"],
                "env": g["env"],
                "target": t["value"],
                "target_source": t["source"],
                "finished": finished,
                "runs": runs,
                "mean": mean,
                "ci_low": g["ci_low"],
                "ci_high": g["ci_high"],
                "per_seed": [s["value"] for s in g["seeds"]],
                "met": bool(complete and mean >= t["value"]),
                # no interval with one seed (report.json: null): its lower bound meets nothing
                "ci_low_met": bool(
                    complete and g["ci_low"] is not None and g["ci_low"] >= t["value"]
                ),
                "complete": complete,
            }
        )
    return rows


def markdown(rows: list[dict[str, Any]], command: str) -> str:
    lines = [
        "# Learning targets",
        "",
        "Final evaluation return (the last evaluation of each run), mean over the finished seeds "
        "with the report's 95 % bootstrap interval. Met: the mean reaches the target and every "
        "seed finished.",
        "",
        "| algo | env | target | seeds finished | final return [95 % CI] | per seed | met | "
        "CI low ≥ target |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        if not r["finished"]:
            ret = "—"
        elif r["ci_low"] is None:  # one finished seed: no interval
            ret = f"{r['mean']:.1f} (n<2)"
        else:
            ret = f"{r['mean']:.1f} [{r['ci_low']:.1f}, {r['ci_high']:.1f}]"
        met = "yes" if r["met"] else ("incomplete" if not r["complete"] else "no")
        lines.append(
            f"| {r['algo']} | {r['env']} | {r['target']:g} ({r['target_source']}) | "
            f"{r['finished']}/{r['runs']} | {ret} | "
            f"{', '.join(f'{v:.1f}' for v in r['per_seed'])} | {met} | "
            f"{'yes' if r['ci_low_met'] else 'no'} |"
        )
    return "\n".join([*lines, "", f"Command: `{command}`", ""])


def _write(path: Path, text: str) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    with os.fdopen(fd, "w") as fh:
        fh.write(text)
    os.replace(tmp, path)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("report", type=Path, help="a report.json written by `stqe report`")
    p.add_argument("--target", action="append", metavar="ENV=RETURN", help="repeatable")
    p.add_argument(
        "--seeds",
        type=int,
        default=0,
        help="planned seeds per (algo, env): fewer runs in the report read as incomplete "
        "(default 0: the runs the report has)",
    )
    p.add_argument("--out", type=Path, required=True, help="OUT.json and OUT.md are written")
    args = p.parse_args()
    report = json.loads(args.report.read_text())
    envs = sorted({g["env"] for g in report["final_return"]})
    targets = env_thresholds(envs, parse_thresholds(args.target))
    if missing := [e for e, t in targets.items() if t["value"] is None]:
        p.error(
            f"no target for {', '.join(missing)}: no Gymnasium reward_threshold; pass "
            + " ".join(f"--target {e}=RETURN" for e in missing)
        )
    if args.seeds < 0:
        p.error(f"--seeds must be 0 or more, got {args.seeds}")
    rows = check(report, targets, args.seeds)
    command = " ".join(
        ["python benchmarks/targets.py", str(args.report)]
        + ([f"--seeds {args.seeds}"] if args.seeds else [])
        + [f"--target {t}" for t in args.target or []]
        + ["--out", str(args.out)]
    )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    _write(args.out.with_suffix(".json"), json.dumps({"command": command, "rows": rows}, indent=1))
    md = markdown(rows, command)
    _write(args.out.with_suffix(".md"), md)
    print(md)


if __name__ == "__main__":
    main()
