"""Two training runs at once on one machine: aggregate throughput against one run alone.

Each case starts one or two ``stqe train`` processes at the same moment (STQE, Pendulum-v1, the
preset's default network, torch's default thread count, no evaluation). It lets them train
until each has logged ``--windows`` windows of ``--log-every`` env steps after the warm-up, or
until ``--max-s`` seconds have passed, and then stops them with SIGTERM. The figure for a run
is its median env steps/s over those windows: train.csv's ``env_steps_per_s``, over the windows
that lie wholly after the warm-up, as ``stqe report`` reads it (``runs.median_rate``).

The cases:

- ``alone, old default``: one run with ``STQE_OMP_PASSIVE=0``. stqe then leaves
  ``OMP_WAIT_POLICY`` unset, which was the behaviour before stqe/omp.py.
- ``two, old default``: the same, two runs side by side.
- ``two, fix``: two runs side by side with stqe's defaults (``OMP_WAIT_POLICY=PASSIVE``).
- ``alone, fix``: one run with stqe's defaults.
- ``two, --threads 1``: for reference.
- ``alone/two, GOMP_SPINCOUNT=10000``: libgomp's default policy with a short spin (a
  candidate between the default spin and PASSIVE's none).

The targets (the issue "A run directory never loses what it finished ... two runs on one
machine must not crawl"):

- two runs at once keep their aggregate throughput within 20 % of one run alone (ratio ≥ 0.8);
- the fix costs a run alone at most 5 % (ratio ≥ 0.95).

Every case repeats ``--reps`` times, the cases interleaved. The results go to
``benchmarks/results/concurrency.json`` and ``.md``. Nothing else may run on the machine
meanwhile.

    python benchmarks/concurrency.py --reps 2
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shlex
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from stqe.experiments.runs import median_rate, read_csv_columns

HERE = Path(__file__).resolve().parent
OUT = HERE / "results"
CASES = {
    "alone, old default": (1, {"STQE_OMP_PASSIVE": "0"}, []),
    "two, old default": (2, {"STQE_OMP_PASSIVE": "0"}, []),
    "two, fix": (2, {}, []),
    "alone, fix": (1, {}, []),
    "two, --threads 1": (2, {}, ["--threads", "1"]),
    # libgomp's spin before a worker sleeps, shortened instead of PASSIVE's none (a candidate)
    "alone, GOMP_SPINCOUNT=10000": (1, {"STQE_OMP_PASSIVE": "0", "GOMP_SPINCOUNT": "10000"}, []),
    "two, GOMP_SPINCOUNT=10000": (2, {"STQE_OMP_PASSIVE": "0", "GOMP_SPINCOUNT": "10000"}, []),
}


def _cmd(out: Path, name: str, a: argparse.Namespace, extra: list[str]) -> list[str]:
    return [
        *(sys.executable, "-m", "stqe", "train", "--algo", "stqe", "--env", "Pendulum-v1"),
        *("--steps", "1000000", "--warmup", str(a.warmup), "--log-every", str(a.log_every)),
        *("--eval-every", "1000000", "--probe-episodes", "0", "--checkpoint-every", "1000000"),
        *("--no-plots", "--no-progress", "--device", "cpu", "--precision", "fp32"),
        *("--out", str(out), "--name", name, *extra),
    ]


def _windows(run: Path) -> tuple[int, float]:
    """(post-warm-up windows logged so far, their median env steps/s)."""
    try:
        cols = read_csv_columns(run / "train.csv")
    except Exception:
        return 0, float("nan")
    if "grad_step" not in cols or not cols["grad_step"].size:
        return 0, float("nan")
    g = cols["grad_step"]
    n = int(((g[1:] > 0) & (g[:-1] > 0)).sum())
    return n, median_rate(g, cols["env_steps_per_s"])


def run_case(name: str, a: argparse.Namespace) -> list[float]:
    """Start the case's processes together; their median env steps/s each."""
    n, env_extra, flags = CASES[name]
    env = {k: v for k, v in os.environ.items() if k not in ("OMP_WAIT_POLICY", "OMP_NUM_THREADS")}
    env.update(env_extra)
    with tempfile.TemporaryDirectory(prefix="stqe-concurrency-") as tmp:
        out = Path(tmp)
        procs = [
            subprocess.Popen(
                _cmd(out, f"r{i}", a, flags),
                env=env,
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL,
            )
            for i in range(n)
        ]
        t0 = time.monotonic()
        try:
            while time.monotonic() - t0 < a.max_s:
                counts = [_windows(out / f"r{i}")[0] for i in range(n)]
                if min(counts) >= a.windows or any(p.poll() is not None for p in procs):
                    break
                time.sleep(2)
        finally:
            for p in procs:
                if p.poll() is None:
                    p.send_signal(signal.SIGTERM)
            for p in procs:
                try:
                    p.wait(timeout=120)
                except subprocess.TimeoutExpired:
                    p.kill()
        return [_windows(out / f"r{i}")[1] for i in range(n)]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--reps", type=int, default=2)
    p.add_argument("--warmup", type=int, default=300)
    p.add_argument("--log-every", type=int, default=50)
    p.add_argument("--windows", type=int, default=6)
    p.add_argument("--max-s", type=float, default=420.0)
    p.add_argument("--cases", nargs="+", default=list(CASES), choices=list(CASES))
    p.add_argument("--name", default="concurrency", help="results file name in benchmarks/results/")
    a = p.parse_args()
    rates: dict[str, list[list[float]]] = {c: [] for c in a.cases}
    for rep in range(a.reps):
        for case in a.cases:
            r = run_case(case, a)
            rates[case].append(r)
            print(f"rep {rep} {case}: {', '.join(f'{x:.2f}' for x in r)} env steps/s", flush=True)
    summary = {}
    for case, reps in rates.items():
        each = [x for r in reps for x in r]
        total = [sum(r) for r in reps]
        summary[case] = {
            "per_run_median": statistics.median(each),
            "aggregate_median": statistics.median(total),
            "reps": reps,
        }
    alone_old = summary.get("alone, old default", {}).get("aggregate_median")
    alone_fix = summary.get("alone, fix", {}).get("aggregate_median")
    for s in summary.values():
        s["aggregate_vs_alone_old_default"] = (
            s["aggregate_median"] / alone_old if alone_old else None
        )
    data = {
        "command": shlex.join(["python", "benchmarks/concurrency.py", *sys.argv[1:]]),
        "machine": {
            "cpu": _cpu_model(),
            "cores": os.cpu_count(),
            "python": platform.python_version(),
            "torch": _torch_version(),
        },
        "settings": {
            "algo": "stqe",
            "env": "Pendulum-v1",
            "warmup": a.warmup,
            "log_every": a.log_every,
            "windows": a.windows,
            "max_s": a.max_s,
        },
        "cases": summary,
        "targets": {
            "two_runs_aggregate_vs_alone": (
                summary["two, fix"]["aggregate_median"] / alone_old
                if alone_old and "two, fix" in summary
                else None
            ),
            "two_runs_fix_vs_two_runs_old": (
                summary["two, fix"]["aggregate_median"]
                / summary["two, old default"]["aggregate_median"]
                if "two, fix" in summary and "two, old default" in summary
                else None
            ),
            "alone_fix_vs_alone_old": alone_fix / alone_old if alone_old and alone_fix else None,
        },
    }
    OUT.mkdir(exist_ok=True)
    (OUT / f"{a.name}.json").write_text(json.dumps(data, indent=2) + "\n")
    (OUT / f"{a.name}.md").write_text(_markdown(data))
    print(_markdown(data))


def _markdown(d: dict) -> str:
    lines = [
        "# Two runs at once on one machine",
        "",
        f"Command: `{d['command']}` on {d['machine']['cpu']} ({d['machine']['cores']} cores). "
        "STQE, Pendulum-v1, default network and threads. The figure for a run is its median env "
        "steps/s over the logged windows after the warm-up; the table gives medians over "
        "repetitions.",
        "",
        "| case | each run (median) | aggregate | aggregate vs one alone (old default) |",
        "|---|---|---|---|",
    ]
    for case, s in d["cases"].items():
        ratio = s["aggregate_vs_alone_old_default"]
        lines.append(
            f"| {case} | {s['per_run_median']:.2f} | {s['aggregate_median']:.2f} | "
            f"{'—' if ratio is None else f'{ratio:.2f}×'} |"
        )
    t = d["targets"]
    lines += [
        "",
        f"- Two runs at once with the fix vs one alone: "
        f"{_fmt(t['two_runs_aggregate_vs_alone'])} (target ≥ 0.80×).",
        f"- One run alone with the fix vs without: {_fmt(t['alone_fix_vs_alone_old'])} "
        "(target ≥ 0.95×).",
        "",
    ]
    return "\n".join(lines)


def _fmt(x: float | None) -> str:
    return "—" if x is None else f"{x:.2f}×"


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def _torch_version() -> str:
    from importlib import metadata

    try:
        return metadata.version("torch")
    except metadata.PackageNotFoundError:
        return "unknown"


if __name__ == "__main__":
    main()
