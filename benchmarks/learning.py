"""Learning-quality benchmark: presets on Pendulum-v1 over several seeds (not a CI test).

Each (algorithm, seed) is one ``stqe train`` run in its own process, so this measures exactly
what a user gets from the CLI. Results go to ``benchmarks/results/learning_<tag>.{json,md}``
and the run directories (CSV logs, plots) to ``benchmarks/runs/<tag>/``.

    python benchmarks/learning.py --algos sac redq aqe --steps 10000 --target -250 --tag core
    python benchmarks/learning.py --algos stqe --steps 20000 --target -200 --tag stqe
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from stqe.experiments.stats import bootstrap_ci
from stqe.status import read_status

HERE = Path(__file__).resolve().parent


def run_one(
    algo: str, seed: int, steps: int, out: Path, threads: int, extra: list[str]
) -> dict[str, object]:
    name = f"{algo}_s{seed}"
    run_dir = out / name
    done = read_run(algo, seed, steps, out)
    if done is not None:  # finished in an earlier invocation: keep it
        return done
    resume = [sys.executable, "-m", "stqe", "train", "--resume", str(run_dir), "--no-progress"]
    cmd = [
        sys.executable,
        "-m",
        "stqe",
        "train",
        "--algo",
        algo,
        "--env",
        "Pendulum-v1",
        "--steps",
        str(steps),
        "--seed",
        str(seed),
        "--out",
        str(out),
        "--name",
        name,
        "--threads",
        str(threads),
        "--device",
        "cpu",
        "--no-progress",
        *extra,
    ]
    t0 = time.perf_counter()
    log = out / f"{name}.log"
    interrupted = (run_dir / "config.json").exists()  # an earlier invocation was stopped
    with open(log, "a" if interrupted else "w") as fh:
        proc = subprocess.run(
            resume if interrupted else cmd, stdout=fh, stderr=subprocess.STDOUT, check=False
        )
    wall = time.perf_counter() - t0
    rows: list[dict[str, str]] = []
    if proc.returncode == 0:
        with open(run_dir / "eval.csv", newline="") as fh:
            rows = list(csv.DictReader(fh))
    final = float(rows[-1]["return_mean"]) if rows else float("nan")
    return {
        "algo": algo,
        "seed": seed,
        "returncode": proc.returncode,
        "wall_s": round(wall, 1),
        "final_step": int(rows[-1]["env_step"]) if rows else 0,
        "final_return": final,
        "curve": [(int(r["env_step"]), float(r["return_mean"])) for r in rows],
        "command": " ".join(cmd[1:]),
    }


def read_run(algo: str, seed: int, steps: int, out: Path) -> dict[str, object] | None:
    """Result of a finished run directory (None if it did not reach ``steps``)."""
    run_dir = out / f"{algo}_s{seed}"
    if not (run_dir / "eval.csv").exists():
        return None
    status = read_status(run_dir)
    if status is not None and status.get("status") != "finished":
        return None
    with open(run_dir / "eval.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    if not rows or int(rows[-1]["env_step"]) < steps:
        return None
    return {
        "algo": algo,
        "seed": seed,
        "returncode": 0,
        "wall_s": round(float(rows[-1]["wall_time"]), 1),
        "final_step": steps,
        "final_return": float(rows[-1]["return_mean"]),
        "curve": [(int(r["env_step"]), float(r["return_mean"])) for r in rows],
        "command": f"stqe train --algo {algo} --env Pendulum-v1 --steps {steps} --seed "
        f"{seed} --threads 1 --device cpu --no-progress",
    }


def _args_without(args: list[str], flag: str, valued: str) -> list[str]:
    """The command line minus ``flag`` and ``valued VALUE`` (bookkeeping-only options)."""
    out, skip = [], False
    for x in args:
        if skip:
            skip = False
        elif x == valued:
            skip = True
        elif x != flag:
            out.append(x)
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--algos", nargs="+", required=True)
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    p.add_argument("--steps", type=int, required=True)
    p.add_argument("--target", type=float, required=True, help="mean final return to reach")
    p.add_argument("--tag", required=True)
    p.add_argument("--jobs", type=int, default=2, help="runs in parallel")
    p.add_argument("--threads", type=int, default=1, help="torch threads per run")
    p.add_argument(
        "--summarize",
        action="store_true",
        help="only rebuild the results files from the existing run directories",
    )
    p.add_argument(
        "--precision",
        default="fp32",
        choices=("auto", "fp32", "bf16"),
        help="precision of every run (default fp32: the committed learning results are fp32)",
    )
    p.add_argument("--note", default="", help="free text added to the results files")
    p.add_argument("extra", nargs=argparse.REMAINDER, help="-- then extra stqe train flags")
    a = p.parse_args()
    extra = ["--precision", a.precision] + (a.extra[1:] if a.extra[:1] == ["--"] else a.extra)
    out = HERE / "runs" / a.tag
    out.mkdir(parents=True, exist_ok=True)
    jobs = [(algo, s) for algo in a.algos for s in a.seeds]
    if a.summarize:
        results = [r for algo, s in jobs if (r := read_run(algo, s, a.steps, out)) is not None]
    else:
        with ThreadPoolExecutor(a.jobs) as pool:
            results = list(
                pool.map(lambda j: run_one(j[0], j[1], a.steps, out, a.threads, extra), jobs)
            )
    summary = {}
    for algo in a.algos:
        finals = np.array([r["final_return"] for r in results if r["algo"] == algo])
        if finals.size == 0:
            continue
        lo, hi = bootstrap_ci(finals)
        summary[algo] = {
            "mean": float(np.mean(finals)),
            "ci95": [lo, hi],
            "std": float(np.std(finals, ddof=1)) if finals.size > 1 else float("nan"),
            "per_seed": finals.tolist(),
            "meets_target": bool(np.mean(finals) >= a.target),
        }
    doc = {
        "env": "Pendulum-v1",
        "steps": a.steps,
        "seeds": a.seeds,
        "target": a.target,
        "protocol": "eval every 2000 env steps, 10 deterministic episodes on a separate env, "
        "start states from the run's own evaluation stream (stqe/seeding.py)",
        "machine": f"{os.cpu_count()} CPUs, torch threads per run {a.threads}",
        "note": a.note,
        "command": "python benchmarks/learning.py "
        + " ".join(x for x in _args_without(sys.argv[1:], "--summarize", "--note")),
        "summary": summary,
        "runs": results,
    }
    res = HERE / "results"
    res.mkdir(exist_ok=True)
    (res / f"learning_{a.tag}.json").write_text(json.dumps(doc, indent=2))
    lines = [
        f"# Learning benchmark `{a.tag}`: Pendulum-v1, {a.steps} env steps",
        "",
        f"Command: `{doc['command']}` (each run is the `stqe train` command listed in the "
        f"JSON file beside this one).",
        "",
        f"Protocol: {doc['protocol']}; final = evaluation at step {a.steps}. "
        f"Target: mean final return >= {a.target}. Machine: {doc['machine']}. "
        "CI: 95 % percentile bootstrap over seeds (scipy.stats.bootstrap, as in `stqe report`); "
        "std: sample std (ddof 1).",
        "",
    ]
    if a.note:
        lines += [a.note, ""]
    lines += [
        "| algo | seeds done | final: mean [95 % CI] | sample std | per seed | target met |",
        "|---|---|---|---|---|---|",
    ]
    for algo, sm in summary.items():
        per = ", ".join(f"{v:.1f}" for v in sm["per_seed"])
        done = sum(r["algo"] == algo for r in results)
        lo, hi = sm["ci95"]
        ci = f"[{lo:.1f}, {hi:.1f}]" if np.isfinite(lo) else "(n<2)"
        lines.append(
            f"| {algo} | {done} of {len(a.seeds)} | {sm['mean']:.1f} {ci} | {sm['std']:.1f} | "
            f"{per} | {'yes' if sm['meets_target'] else 'NO'} |"
        )
    steps = sorted({st for r in results for st, _ in r["curve"]})
    lines += ["", "Mean evaluation return across finished seeds at each evaluation:", ""]
    lines += ["| algo | " + " | ".join(str(x) for x in steps) + " |", "|---|" + "---|" * len(steps)]
    for algo in summary:
        row = []
        for st in steps:
            vals = [v for r in results if r["algo"] == algo for x, v in r["curve"] if x == st]
            row.append(f"{np.mean(vals):.0f}" if vals else "")
        lines.append(f"| {algo} | " + " | ".join(row) + " |")
    (res / f"learning_{a.tag}.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
