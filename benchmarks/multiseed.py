"""Several seeds in one process (``stqe train --seeds``): throughput and learning parity.

Throughput: real Pendulum-v1 training after the warm-up (evaluation off), one process, the
preset's sizes. For each group size S in ``--sizes`` a seed group of S trainers takes
``--iters`` env steps per repetition, interleaved with the other sizes and with a plain single
``Trainer`` (the S = 1 reference), over ``--reps`` repetitions. Reports the median wall time
per group env step, its ratio to one single run's env step, and the throughput against S
sequential single runs.

Learning (``--learning``): the same seeds trained both ways, as single runs and as one group,
``--steps`` env steps each; final return and mean over evaluations per seed, with 95 %
bootstrap intervals. Runs go to ``benchmarks/runs/multiseed/{single,group}`` and a finished
run is not trained again (re-run the command to continue an interrupted study).

    python benchmarks/multiseed.py --algo stqe --sizes 1 5 --threads 2
    python benchmarks/multiseed.py --algo sac --learning --seeds 0-2 --steps 20000 --threads 2
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import shutil
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

from stqe.experiments.spec import parse_seeds
from stqe.experiments.stats import summarize
from stqe.multiseed import SeedGroupTrainer
from stqe.presets import make_config
from stqe.runtime import flush_denormals
from stqe.status import read_status
from stqe.trainer import Trainer

HERE = Path(__file__).resolve().parent


def _trainer(algo: str, seed: int, threads: int, run_dir: Path | None = None, **kw) -> Trainer:
    cfg = make_config(algo, "Pendulum-v1", device="cpu", threads=threads, seed=seed, **kw)
    cfg.run.plots = False
    return Trainer(cfg, run_dir=run_dir, tensorboard=False)


def throughput(a: argparse.Namespace) -> dict[str, object]:
    off = dict(eval_every=10**9, checkpoint_every=10**9)
    runners: dict[str, object] = {}
    single = _trainer(a.algo, 0, a.threads, **off)
    runners["single Trainer"] = single
    for s in a.sizes:
        runners[f"group S={s}"] = SeedGroupTrainer(
            [_trainer(a.algo, i, a.threads, **off) for i in range(s)]
        )
    for r in runners.values():
        while r.env_step < single.cfg.run.warmup + 5:  # type: ignore[attr-defined]
            r.step()  # type: ignore[attr-defined]
    times: dict[str, list[float]] = {k: [] for k in runners}
    for _ in range(a.reps):
        for name, r in runners.items():
            t0 = time.perf_counter()
            for _ in range(a.iters):
                r.step()  # type: ignore[attr-defined]
            times[name].append((time.perf_counter() - t0) / a.iters * 1e3)
    for r in runners.values():
        r.close()  # type: ignore[attr-defined]
    med = {k: statistics.median(v) for k, v in times.items()}
    one = med["single Trainer"]
    rows = {}
    for k, m in med.items():
        s = 1 if k == "single Trainer" else int(k.split("=")[1])
        rows[k] = {
            "seeds": s,
            "ms_per_env_step_median": round(m, 2),
            "wall_vs_one_seed": round(m / one, 2),
            "speedup_vs_sequential": round(s * one / m, 2),
            "ms_all": [round(x, 2) for x in times[k]],
        }
    return {"algo": a.algo, "reps": a.reps, "iters": a.iters, "rows": rows}


def _finished(run_dir: Path, steps: int) -> bool:
    st = read_status(run_dir)
    return bool(st and st.get("status") == "finished" and st.get("env_step", 0) >= steps)


def _eval_rows(run_dir: Path) -> list[dict[str, float]]:
    with (run_dir / "eval.csv").open() as f:
        return [{k: float(v) for k, v in row.items() if v != ""} for row in csv.DictReader(f)]


def learning(a: argparse.Namespace, seeds: list[int]) -> dict[str, object]:
    root = HERE / "runs" / "multiseed" / a.algo
    kw = dict(steps=a.steps)
    for seed in seeds:
        d = root / "single" / f"s{seed}"
        if not _finished(d, a.steps):
            shutil.rmtree(d, ignore_errors=True)  # unfinished: train again (short runs)
            t = _trainer(a.algo, seed, a.threads, d, **kw)
            t.run_until(a.steps)
            t.close()
            print(f"single seed {seed} done", file=sys.stderr)
    gdirs = [root / "group" / f"s{seed}" for seed in seeds]
    if not all(_finished(d, a.steps) for d in gdirs):
        for d in gdirs:
            shutil.rmtree(d, ignore_errors=True)
        group = SeedGroupTrainer(
            [_trainer(a.algo, s, a.threads, d, **kw) for s, d in zip(seeds, gdirs, strict=True)]
        )
        group.run_until(a.steps)
        group.close()
        print("group done", file=sys.stderr)
    out: dict[str, object] = {"algo": a.algo, "steps": a.steps, "seeds": seeds}
    for way in ("single", "group"):
        finals, means, per_seed = [], [], {}
        for seed in seeds:
            rows = _eval_rows(root / way / f"s{seed}")
            finals.append(rows[-1]["return_mean"])
            means.append(float(np.mean([r["return_mean"] for r in rows])))
            per_seed[seed] = {"final": finals[-1], "mean_over_evals": means[-1]}
        out[way] = {
            "final": summarize(finals).to_dict(),
            "mean_over_evals": summarize(means).to_dict(),
            "per_seed": per_seed,
        }
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--algo", default="stqe")
    p.add_argument("--sizes", type=int, nargs="+", default=[1, 5], help="group sizes S")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--reps", type=int, default=5)
    p.add_argument("--iters", type=int, default=10)
    p.add_argument("--learning", action="store_true", help="also the learning comparison")
    p.add_argument("--seeds", default="0-2")
    p.add_argument("--steps", type=int, default=20_000)
    a = p.parse_args()
    flush_denormals()
    torch.set_num_threads(a.threads)
    doc: dict[str, object] = {
        "command": "python benchmarks/multiseed.py " + " ".join(sys.argv[1:]),
        "machine": f"{os.cpu_count()} CPUs, torch {torch.__version__}, threads {a.threads}",
    }
    doc["throughput"] = throughput(a)
    if a.learning:
        doc["learning"] = learning(a, parse_seeds(a.seeds))
    doc["load_average_at_end"] = os.getloadavg()
    out = HERE / "results"
    out.mkdir(exist_ok=True)
    stem = f"multiseed_{a.algo}"
    (out / f"{stem}.json").write_text(json.dumps(doc, indent=2) + "\n")
    tp = doc["throughput"]
    lines = [
        f"# Several seeds in one process: {a.algo} on Pendulum-v1",
        "",
        f"Command: `{doc['command']}`. Machine: {doc['machine']}; load average at the end "
        f"{os.getloadavg()[0]:.2f}.",
        "",
        f"Throughput: medians of {a.reps} interleaved repetitions of {a.iters} env steps after "
        "the warm-up (evaluation off).",
        "",
        "| runner | seeds | ms per env step (all seeds) | wall vs one seed | "
        "speed-up vs sequential runs |",
        "|---|---|---|---|---|",
    ]
    for k, r in tp["rows"].items():  # type: ignore[index]
        lines.append(
            f"| {k} | {r['seeds']} | {r['ms_per_env_step_median']:.1f} | "
            f"{r['wall_vs_one_seed']:.2f}× | {r['speedup_vs_sequential']:.2f}× |"
        )
    if a.learning:
        ln = doc["learning"]
        lines += [
            "",
            f"Learning: seeds {a.seeds}, {a.steps} env steps, trained as single runs and as one "
            "group (mean [95 % bootstrap CI] over seeds).",
            "",
            "| way | final return | mean over evaluations | per seed (final) |",
            "|---|---|---|---|",
        ]
        for way in ("single", "group"):
            w = ln[way]  # type: ignore[index]
            f, m = w["final"], w["mean_over_evals"]
            per = ", ".join(f"{v['final']:.1f}" for v in w["per_seed"].values())
            lines.append(
                f"| {way} | {f['mean']:.1f} [{f['ci_low']:.1f}, {f['ci_high']:.1f}] | "
                f"{m['mean']:.1f} [{m['ci_low']:.1f}, {m['ci_high']:.1f}] | {per} |"
            )
    (out / f"{stem}.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
