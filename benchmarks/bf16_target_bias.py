"""Why bf16 shifts the calibration: the TD target of a trained ensemble, fp32 vs bf16 passes.

The bf16 parity benchmark (benchmarks/results/precision_parity) found the same returns in bf16
and fp32 but, in every STQE seed, a lower κ and a more negative normalised bias. This script
takes finished runs' checkpoints (fp32-trained weights and replay buffer) and evaluates the
target critics on replay minibatches twice from the same weights and the same next actions:
in fp32 and under the bf16 autocast that ``precision = "bf16"`` uses. It reports, per run, the
mean difference (bf16 − fp32) of

- the members' values averaged over all members (no order statistic),
- the run's own target rule (AQE/STQE: the mean of the lowest N − K at the checkpoint's K),
- and the mean absolute difference per member value (the size of bf16's rounding noise).

Zero-mean rounding noise leaves the plain mean unbiased, but the mean of the *lowest* values
picks the members whose noise is negative, so the rule's target comes out lower.

    python benchmarks/bf16_target_bias.py benchmarks/runs/precision/stqe-fp32/Pendulum-v1/s* \
        benchmarks/runs/precision/aqe-fp32/Pendulum-v1/s* --batches 50
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
from pathlib import Path

import torch
from results_files import header, write_results  # benchmarks/, next to this file

from stqe.runtime import configure_cpu
from stqe.trainer import Trainer

HERE = Path(__file__).resolve().parent


def commit() -> str:
    """The checked-out commit (the bf16 code path measured), or "unknown"."""
    try:
        out = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], cwd=HERE, capture_output=True, text=True
        )
    except OSError:
        return "unknown"
    return out.stdout.strip() or "unknown"


def measure(run: Path, batches: int, batch_size: int) -> dict[str, object]:
    """Mean bf16 − fp32 differences over ``batches`` replay minibatches of one checkpoint."""
    t = Trainer.resume(run, tensorboard=False)  # reads the checkpoint; never steps or writes
    ag = t.agent
    g = torch.Generator().manual_seed(0)
    plain, rule, noise, level = [], [], [], []
    with torch.no_grad():
        for _ in range(batches):
            b = t.replay.gather(t.replay.sample_indices((batch_size,), g))
            a, _ = ag.actor.sample(b.next_obs, g)
            x = torch.cat([b.next_obs, a], dim=-1)
            q32 = ag.critic.target(x)  # (E, B, K)
            with torch.autocast("cpu", dtype=torch.bfloat16):
                q16 = ag.critic.target(x).float()
            plain.append(float((q16 - q32).mean()))
            rule.append(float((ag.rule.target(q16) - ag.rule.target(q32)).mean()))
            noise.append(float((q16 - q32).abs().mean()))
            level.append(float(ag.rule.target(q32).mean()))

    def mean_sem(v: list[float]) -> dict[str, float]:
        return {"mean": statistics.fmean(v), "sem": statistics.stdev(v) / len(v) ** 0.5}

    return {
        "run": str(run),
        "algo": t.cfg.algo,
        "env_step": t.env_step,
        "drop": ag.drop,
        "members": t.cfg.critic.ensemble_size,
        "target_level": statistics.fmean(level),
        "plain_mean_diff": mean_sem(plain),
        "rule_diff": mean_sem(rule),
        "abs_member_diff": statistics.fmean(noise),
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("runs", nargs="+", type=Path, help="run directories with a checkpoint.pt")
    p.add_argument("--batches", type=int, default=50)
    p.add_argument("--batch-size", type=int, default=256)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--name", default="bf16_target_bias", help="results file name (no suffix)")
    a = p.parse_args()
    configure_cpu(a.threads)
    rows = []
    for run in a.runs:
        r = measure(run, a.batches, a.batch_size)
        rows.append(r)
        print(
            f"{run}: {r['algo']} K={r['drop']} target {r['target_level']:.1f}; bf16 - fp32: "
            f"plain mean {r['plain_mean_diff']['mean']:+.4f}, rule {r['rule_diff']['mean']:+.4f}"
            f" (sem {r['rule_diff']['sem']:.4f}), |member| {r['abs_member_diff']:.3f}",
            flush=True,
        )
    doc = {**header("bf16_target_bias.py"), "commit": commit(), "rows": rows}
    lines = [
        "# TD target of trained ensembles: bf16 − fp32 from the same weights",
        "",
        f"`{doc['command']}` at commit {doc['commit']} — torch {doc['torch']}. Per run: "
        f"{a.batches} replay minibatches "
        f"of {a.batch_size}, the same next actions for both passes; mean (standard error over "
        "minibatches) of the bf16 − fp32 difference (benchmarks/bf16_target_bias.py).",
        "",
        "| run | algo | K | mean target | all-member mean: bf16 − fp32 | rule target: bf16 − fp32 "
        "| mean abs member difference |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        pm, rd = r["plain_mean_diff"], r["rule_diff"]
        lines.append(
            f"| {r['run']} | {r['algo']} | {r['drop']} | {r['target_level']:.1f} | "
            f"{pm['mean']:+.4f} ({pm['sem']:.4f}) | {rd['mean']:+.4f} ({rd['sem']:.4f}) | "
            f"{r['abs_member_diff']:.3f} |"
        )
    write_results(a.name, doc, lines)


if __name__ == "__main__":
    main()
