"""Where one env step's time goes: cProfile over real training steps (not a CI test).

For each preset a real Pendulum-v1 run takes its uniform-random warm-up (not profiled), then
``--steps`` training env steps run under cProfile, with one evaluation and bias probe in the
profiled window (as every ``eval_every`` steps in a real run). The table attributes cumulative
time to the parts of the loop by the functions that implement them (nested parts are listed
inside their parent), per env step:

    python benchmarks/profile_step.py --threads 2 --steps 200

Writes ``benchmarks/results/profile.{json,md}`` (and the top functions per preset). Not named
``profile.py``: a script of that name in ``benchmarks/`` would shadow the standard library's
``profile`` module (which ``cProfile`` and ``torch._dynamo`` import) for every script here.
"""

from __future__ import annotations

import argparse
import cProfile
import json
import os
import pstats
import tempfile
import time
from pathlib import Path

import torch

from stqe.presets import make_config
from stqe.runtime import flush_denormals
from stqe.trainer import Trainer

HERE = Path(__file__).resolve().parent

#: Part of the loop -> (callee file suffix, callee name, caller file suffix, caller name): the
#: time spent in the callee when called from that caller (cProfile's per-caller cumulative time),
#: so e.g. act() of the training step is not mixed with act() inside evaluation.
PARTS: list[tuple[str, tuple[str, str, str, str]]] = [
    ("env step (training), all of it", ("trainer.py", "step", "profile_step.py", "_steps")),
    # act() and the Polyak update are @torch.no_grad() functions: cProfile sees the decorator
    (
        "  act(): policy sample + host copy",
        ("_contextlib.py", "decorate_context", "loop.py", "collect"),
    ),
    ("  env.step (Gymnasium, RescaleAction)", ("core.py", "step", "loop.py", "collect")),
    ("  replay add", ("replay.py", "add", "loop.py", "collect")),
    ("  update: G critic steps + actor/α", ("agent.py", "update", "loop.py", "single_update")),
    ("    replay sample indices", ("replay.py", "sample_indices", "agent.py", "update")),
    ("    replay gather", ("replay.py", "gather", "agent.py", "update")),
    ("    critic steps", ("agent.py", "critic_step", "agent.py", "update")),
    (
        "      target: next action, target critics, rule",
        ("agent.py", "critic_target", "agent.py", "critic_step"),
    ),
    ("      critic loss", ("losses.py", "ensemble_mse", "agent.py", "critic_step")),
    (
        "      critic loss (quantile Huber)",
        ("losses.py", "quantile_huber_loss", "agent.py", "critic_step"),
    ),
    ("      backward", ("_tensor.py", "backward", "agent.py", "critic_step")),
    ("      Adam step", ("optimizer.py", "wrapper", "agent.py", "critic_step")),
    ("      Polyak update", ("_contextlib.py", "decorate_context", "agent.py", "critic_step")),
    ("    actor + α step", ("agent.py", "actor_step", "agent.py", "update")),
    # once per log_every / eval_every / episode / checkpoint_every steps: see "per call"
    ("  train.csv row", ("loop.py", "log_train", "loop.py", "after_step")),
    ("  status.json heartbeat", ("lifecycle.py", "on_log", "loop.py", "after_step")),
    ("  evaluation + bias probe", ("loop.py", "evaluate_now", "loop.py", "after_step")),
    ("  episode-end snapshot", ("snapshot.py", "capture", "loop.py", "after_step")),
    ("  calibration (STQE)", ("agent.py", "maybe_calibrate", "loop.py", "collect")),
]


def _from(stats: pstats.Stats, key: tuple[str, str, str, str]) -> tuple[float, int]:
    """Cumulative seconds and calls of a callee when called from a caller."""
    cfile, cname, kfile, kname = key
    total, calls = 0.0, 0
    for (file, _line, func), entry in stats.stats.items():  # type: ignore[attr-defined]
        if func != cname or not file.endswith(cfile):
            continue
        for (pfile, _pline, pfunc), value in entry[4].items():
            if pfunc == kname and pfile.endswith(kfile):
                total, calls = total + value[3], calls + value[1]
    return total, calls


def _steps(t: Trainer, n: int) -> None:
    for _ in range(n):
        t.step()


def profile(algo: str, steps: int, threads: int) -> dict[str, object]:
    torch.set_num_threads(threads)
    # One evaluation and one train.csv row fall inside the window (their per-call cost is what
    # to read: a real run has one per eval_every = 2000 and log_every = 500 env steps).
    cfg = make_config(
        algo, "Pendulum-v1", device="cpu", threads=threads, eval_every=steps, log_every=steps
    )
    cfg.run.plots = False
    with tempfile.TemporaryDirectory() as tmp:
        t = Trainer(cfg, run_dir=Path(tmp) / "run", tensorboard=False)
        t.logger.open()
        while t.env_step < cfg.run.warmup + 20:  # warm-up plus a few steps of warm caches
            t.step()
        prof = cProfile.Profile()
        t0 = time.perf_counter()
        prof.runcall(_steps, t, steps)
        wall = time.perf_counter() - t0
        t.close()
    stats = pstats.Stats(prof)
    rows = []
    for label, key in PARTS:
        ct, calls = _from(stats, key)
        rows.append(
            {
                "part": label,
                "ms_per_env_step": 1e3 * ct / steps,
                "calls": calls,
                "ms_per_call": 1e3 * ct / calls if calls else 0.0,
            }
        )
    top = sorted(
        ((v[3], f"{Path(k[0]).name}:{k[2]}") for k, v in stats.stats.items()),  # type: ignore[attr-defined]
        reverse=True,
    )[:25]
    return {
        "algo": algo,
        "steps": steps,
        "wall_ms_per_env_step": 1e3 * wall / steps,
        "parts": rows,
        "top_cumulative": [{"function": f, "ms_per_env_step": 1e3 * c / steps} for c, f in top],
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--algos", nargs="+", default=["stqe", "redq"])
    p.add_argument("--steps", type=int, default=200, help="profiled training env steps")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--note", default="", help="free text for the results file (e.g. the load)")
    a = p.parse_args()
    flush_denormals()  # as the CLI does, before torch's thread pool starts (stqe/runtime.py)
    results = [profile(algo, a.steps, a.threads) for algo in a.algos]
    doc = {
        "command": f"python benchmarks/profile_step.py --algos {' '.join(a.algos)} --steps "
        f"{a.steps} --threads {a.threads}",
        "machine": f"{os.cpu_count()} CPUs, torch {torch.__version__}, threads {a.threads}",
        "load_average_at_end": os.getloadavg(),
        "note": a.note,
        "results": results,
    }
    out = HERE / "results"
    out.mkdir(exist_ok=True)
    (out / "profile.json").write_text(json.dumps(doc, indent=2) + "\n")
    lines = [
        "# Where one env step's time goes (cProfile, Pendulum-v1)",
        "",
        f"Command: `{doc['command']}`. Machine: {doc['machine']}; load average at the end "
        f"{doc['load_average_at_end'][0]:.1f}. cProfile adds a per-Python-call overhead, so "
        "the parts sum to a little more than an unprofiled step; nested parts are indented "
        "inside their parent.",
        "",
    ]
    if a.note:
        lines += [a.note, ""]
    for r in results:
        lines += [
            f"## {r['algo']}: {r['wall_ms_per_env_step']:.1f} ms per env step (profiled)",
            "",
            "| part | ms per env step | calls | ms per call |",
            "|---|---|---|---|",
        ]
        for row in r["parts"]:  # type: ignore[union-attr]
            lines.append(
                f"| {row['part']} | {row['ms_per_env_step']:.2f} | {row['calls']} | "
                f"{row['ms_per_call']:.2f} |"
            )
        lines.append("")
    (out / "profile.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
