"""What a checkpoint costs: file size and write/load time of ``checkpoint.pt`` (not a CI test).

For each case a real trainer takes 1000 real env steps, then its replay buffer is filled to the
stated size by repeating those transitions (the file size depends only on how many rows are
stored, not on their values), and ``checkpoint.pt`` is written and read back 3 times. Cases too
large to write here are computed from the measured network part plus the buffer's row size.

    python benchmarks/checkpoint_size.py

Writes ``benchmarks/results/checkpoint_size.{json,md}``.
"""

from __future__ import annotations

import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch

from stqe.checkpoint import CHECKPOINT_FILE, load_file
from stqe.config import replay_bytes
from stqe.presets import make_config
from stqe.snapshot import capture
from stqe.trainer import Trainer

HERE = Path(__file__).resolve().parent
MB = 1e6

#: (label, algo, env, filled transitions, write it for real)
CASES = [
    ("STQE, Pendulum-v1, 20k-step run", "stqe", "Pendulum-v1", 20_000, True),
    ("STQE, Pendulum-v1, 70k-step run (the seed study)", "stqe", "Pendulum-v1", 70_000, True),
    ("SAC, HalfCheetah-v5, 1M transitions", "sac", "HalfCheetah-v5", 1_000_000, True),
    ("TQC (5 x 3x512), HalfCheetah-v5, 1M transitions", "tqc", "HalfCheetah-v5", 1_000_000, True),
    ("SAC, Humanoid-v5, 1M transitions", "sac", "Humanoid-v5", 1_000_000, False),
]


def measure(algo: str, env: str, filled: int, write: bool) -> dict[str, object]:
    cfg = make_config(algo, env, warmup=10**9, eval_every=10**9, device="cpu", threads=2)
    cfg.optim.buffer_size = max(filled, 1000)
    with tempfile.TemporaryDirectory() as tmp:
        t = Trainer(cfg, run_dir=Path(tmp) / "run", tensorboard=False)
        for _ in range(1000):
            t.step()
        t.run.obs = None  # pretend the episode ended here (a checkpoint is taken at one)
        real = t.replay.total
        row_bytes = replay_bytes(1, t.obs_dim, t.act_dim)
        if write:
            r = t.replay
            for name in ("obs", "act", "rew", "next_obs", "terminated", "truncated"):
                field = getattr(r, name)
                reps = -(-filled // real)
                field[:filled] = field[:real].repeat(reps, 1)[:filled]
            r.total = filled
        t.run.boundary = capture(t.run)
        path = Path(tmp) / "run" / CHECKPOINT_FILE
        writes, loads = [], []
        for _ in range(3 if write else 1):
            t.checkpoint_step = None
            t0 = time.perf_counter()
            t.write_checkpoint()
            writes.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            load_file(path)
            loads.append(time.perf_counter() - t0)
        size = path.stat().st_size
        net = size - t.replay.total * row_bytes if not write else None
        t.close()
    if not write:  # computed: the measured file minus its 1000 rows, plus the full buffer
        assert net is not None
        size = net + filled * row_bytes
    return {
        "algo": algo,
        "env": env,
        "filled": filled,
        "bytes_per_transition": row_bytes,
        "file_mb": round(size / MB, 1),
        "measured": write,
        "write_s_median": round(statistics.median(writes), 2) if write else None,
        "load_s_median": round(statistics.median(loads), 2) if write else None,
    }


def main() -> None:
    torch.set_num_threads(2)
    rows = []
    for label, algo, env, filled, write in CASES:
        res = {"case": label, **measure(algo, env, filled, write)}
        print(res, file=sys.stderr)
        rows.append(res)
    out = HERE / "results"
    out.mkdir(exist_ok=True)
    doc = {"command": "python benchmarks/checkpoint_size.py", "cases": rows}
    (out / "checkpoint_size.json").write_text(json.dumps(doc, indent=2) + "\n")
    lines = [
        "# Checkpoint size and write time",
        "",
        "Command: `python benchmarks/checkpoint_size.py` (2-core CPU machine, local disk; "
        "medians of 3 writes/reads; the buffer holds the filled part only, float32 rows of "
        "obs, action, reward, next obs, terminated, truncated).",
        "",
        "| case | bytes per transition | checkpoint.pt | write | load |",
        "|---|---|---|---|---|",
    ]
    for r in rows:
        how = "" if r["measured"] else " (computed)"
        w = f"{r['write_s_median']} s" if r["measured"] else "–"
        ld = f"{r['load_s_median']} s" if r["measured"] else "–"
        lines.append(
            f"| {r['case']} | {r['bytes_per_transition']} | {r['file_mb']} MB{how} | {w} | {ld} |"
        )
    (out / "checkpoint_size.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
