"""TQC update speed: stqe's TQC preset vs sb3-contrib's TQC, measured in the same run.

One "update" is one gradient step of critic, actor and temperature (what sb3-contrib's
``train(gradient_steps=1)`` does), E = 5 critics × 25 quantiles, 2 atoms dropped per net,
batch 256, Pendulum dimensions. sb3-contrib runs in a separate, benchmark-only Python given by
``--sb3-python`` (e.g. a venv with ``pip install torch==2.13.0 sb3-contrib``); blocks of the two
alternate so machine noise hits both.

    python benchmarks/tqc_speed.py --sb3-python /path/to/venv/bin/python --threads 2
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch

from stqe.agent import Agent
from stqe.presets import make_config
from stqe.replay import ReplayBuffer
from stqe.runtime import tune_malloc

HERE = Path(__file__).resolve().parent


def stqe_times(hidden: list[int], reps: int, iters: int) -> list[float]:
    cfg = make_config("tqc", "Pendulum-v1", critic_hidden=hidden, utd=1)
    agent = Agent(cfg, 3, 1, torch.device("cpu"))
    rb = ReplayBuffer(10_000, 3, 1, torch.device("cpu"))
    rng = np.random.default_rng(0)
    for _ in range(1000):
        rb.add(
            rng.normal(size=3),
            rng.uniform(-1, 1, 1),
            -rng.uniform(0, 10),
            rng.normal(size=3),
            False,
            False,
        )
    for _ in range(5):
        agent.update(rb)
    out = []
    for _ in range(reps):
        t = time.perf_counter()
        for _ in range(iters):
            agent.update(rb)
        out.append((time.perf_counter() - t) / iters * 1e3)
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sb3-python", default=None, help="python with sb3-contrib installed")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--blocks", type=int, default=3, help="alternating blocks per variant")
    p.add_argument("--reps", type=int, default=5)
    p.add_argument("--iters", type=int, default=10)
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    tune_malloc()
    variants = {"stqe tqc, critics 2×256": [], "stqe tqc, critics 3×512": []}
    if a.sb3_python:
        variants["sb3-contrib TQC, critics 2×256"] = []
    for _ in range(a.blocks):
        variants["stqe tqc, critics 2×256"] += stqe_times([256, 256], a.reps, a.iters)
        variants["stqe tqc, critics 3×512"] += stqe_times([512, 512, 512], a.reps, a.iters)
        if a.sb3_python:
            cmd = [
                a.sb3_python,
                str(HERE / "sb3_tqc_timer.py"),
                str(a.threads),
                str(a.reps),
                str(a.iters),
                "5",
                "256,256",
            ]
            res = subprocess.run(cmd, capture_output=True, text=True, check=True)
            variants["sb3-contrib TQC, critics 2×256"] += json.loads(res.stdout.splitlines()[-1])
    med = {k: statistics.median(v) for k, v in variants.items()}
    doc = {
        "command": "python benchmarks/tqc_speed.py " + " ".join(sys.argv[1:]),
        "threads": a.threads,
        "torch": torch.__version__,
        "ms_per_update_median": {k: round(v, 2) for k, v in med.items()},
        "ms_all": {k: [round(x, 2) for x in v] for k, v in variants.items()},
    }
    lines = [
        "# TQC update speed (E = 5 × 25 quantiles, batch 256, Pendulum dims)",
        "",
        f"Command: `{doc['command']}`; {a.threads} threads; one update = critic + actor + "
        f"α step; medians over {a.blocks} alternating blocks × {a.reps} reps × {a.iters} "
        "updates.",
        "",
        "| implementation | ms per update |",
        "|---|---|",
    ]
    lines += [f"| {k} | {v:.1f} |" for k, v in med.items()]
    sb3 = "sb3-contrib TQC, critics 2×256"
    if sb3 in med:
        lines += [
            "",
            f"sb3-contrib / stqe (same 2×256 critics): "
            f"{med[sb3] / med['stqe tqc, critics 2×256']:.2f}×",
        ]
    (HERE / "results").mkdir(exist_ok=True)
    (HERE / "results" / "tqc_speed.json").write_text(json.dumps(doc, indent=2))
    (HERE / "results" / "tqc_speed.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
