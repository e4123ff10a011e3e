"""Does bf16 pay without AMX? fp32 vs bf16 env steps of the STQE preset under capped CPU ISAs.

``precision = "auto"`` (docs/speed.md) picks bf16 only where it measured faster. This machine
has AMX, AVX512-BF16 and AVX-512; oneDNN, which runs torch's bf16 matmuls on x86, can be held
below a level with ``ONEDNN_MAX_CPU_ISA``, so one machine stands in for older CPUs:

- ``ALL``: no cap (AMX tiles: Sapphire Rapids and later),
- ``AVX512_CORE_BF16``: AVX512-BF16 dot products, no AMX (Cooper Lake, Zen 4),
- ``AVX512_CORE``: AVX-512 without bf16 instructions (Skylake-SP to Ice Lake),
- ``AVX2``: no AVX-512 (most laptops; see the caveat below).

Each cap runs in a fresh process (oneDNN reads the variable once) that builds two STQE trainers
on Pendulum-v1 (fp32 and bf16, same seed), runs the 5000-step random warm-up and a few updates,
then times ``--iters`` env steps of each, interleaved, ``--reps`` times; it also times a 2048²
matmul in both dtypes and records which oneDNN kernel ran a bf16 (10, 256, 256) batched matmul
(``ONEDNN_VERBOSE``). Under the ``AVX2`` cap no oneDNN kernel runs at all: torch falls back to
its own bf16 matmul kernel, as on a CPU without AVX-512; that row is still a stand-in, measured
on this CPU's cores, not on such a machine.

    python benchmarks/precision_isa.py --threads 2 --reps 7 --iters 10
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
CAPS = ("ALL", "AVX512_CORE_BF16", "AVX512_CORE", "AVX2")
#: env steps are not timed where a bf16 batched matmul is this many times slower than fp32
SKIP_RATIO = 10.0


def kernel_of_bf16_bmm() -> str:
    """The oneDNN implementation that runs a bf16 (10, 256, 256) batched matmul, read from
    ONEDNN_VERBOSE in a subprocess (the variable is read when oneDNN starts)."""
    code = (
        "import torch\n"
        "a = torch.randn(10, 256, 256, dtype=torch.bfloat16)\n"
        "for _ in range(2): torch.bmm(a, a)\n"
    )
    env = dict(os.environ, ONEDNN_VERBOSE="1")
    out = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True
    ).stdout
    for line in out.splitlines():
        parts = line.split(",")  # onednn_verbose,v1,primitive,exec,cpu,matmul,IMPL,...
        if "exec" in parts and "matmul" in parts[:-1]:
            return parts[parts.index("matmul") + 1]  # e.g. brg_matmul:avx10_1_512_amx
    return "not oneDNN (torch's own kernel)"


def bmm_ms(dtype: object, reps: int = 10) -> float:
    """Median time of one (10, 256, 256) batched matmul: an ensemble layer's product."""
    import torch

    x = torch.randn(10, 256, 256, dtype=dtype)  # type: ignore[arg-type]
    for _ in range(3):
        torch.bmm(x, x)
    ts = []
    for _ in range(reps):
        t = time.perf_counter()
        torch.bmm(x, x)
        ts.append(time.perf_counter() - t)
    return statistics.median(ts) * 1e3


def child(a: argparse.Namespace) -> dict:
    """Timings under the cap this process was started with."""
    import torch
    from speed import gemm_gflops, interleaved_ms, timing_trainer  # benchmarks/speed.py

    from stqe.runtime import configure_cpu

    configure_cpu(a.threads)
    bmm = {"fp32": bmm_ms(torch.float32), "bf16": bmm_ms(torch.bfloat16)}
    base = {
        "bmm_ms": {k: round(v, 3) for k, v in bmm.items()},
        "bf16_bmm_kernel": kernel_of_bf16_bmm(),
    }
    if bmm["bf16"] > SKIP_RATIO * bmm["fp32"]:  # an env step would take many seconds
        return base | {"ms_median": None, "bf16_speedup": round(bmm["fp32"] / bmm["bf16"], 3)}
    trainers = {}
    for precision in ("fp32", "bf16"):
        t = timing_trainer("stqe", a.threads, precision=precision)
        t.run_until(t.cfg.run.warmup + 5)
        trainers[precision] = t
    times = interleaved_ms({k: t.step for k, t in trainers.items()}, a.reps, a.iters)
    for t in trainers.values():
        t.close()
    med = {k: statistics.median(v) for k, v in times.items()}
    return base | {
        "ms_median": {k: round(v, 2) for k, v in med.items()},
        "ms_all": {k: [round(x, 2) for x in v] for k, v in times.items()},
        "bf16_speedup": round(med["fp32"] / med["bf16"], 2),
        "gemm_gflops": {
            "fp32": round(gemm_gflops(reps=10, dtype=torch.float32), 1),
            "bf16": round(gemm_gflops(reps=10, dtype=torch.bfloat16), 1),
        },
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--reps", type=int, default=7, help="timed repetitions per precision")
    p.add_argument("--iters", type=int, default=10, help="env steps per repetition")
    p.add_argument("--caps", nargs="+", default=list(CAPS), choices=CAPS)
    p.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    a = p.parse_args()
    if a.child:
        print(json.dumps(child(a)))
        return
    rows = {}
    for cap in a.caps:
        env = dict(os.environ)
        env.pop("ONEDNN_MAX_CPU_ISA", None)
        if cap != "ALL":
            env["ONEDNN_MAX_CPU_ISA"] = cap
        args = [sys.executable, __file__, "--child", "--threads", str(a.threads)]
        args += ["--reps", str(a.reps), "--iters", str(a.iters)]
        out = subprocess.run(args, env=env, capture_output=True, text=True)
        if out.returncode != 0:
            raise SystemExit(f"cap {cap} failed:\n{out.stderr[-2000:]}")
        rows[cap] = json.loads(out.stdout.strip().splitlines()[-1])
        r = rows[cap]
        b = r["bmm_ms"]
        step = (
            f"env step fp32 {r['ms_median']['fp32']:.1f} ms, bf16 {r['ms_median']['bf16']:.1f} ms"
            if r["ms_median"]
            else "env step not timed"
        )
        print(
            f"{cap:>17}: bmm fp32 {b['fp32']:.2f} ms, bf16 {b['bf16']:.2f} ms; {step} "
            f"(bf16 {r['bf16_speedup']}x); kernel {r['bf16_bmm_kernel']}",
            flush=True,
        )
    from results_files import header, write_results  # benchmarks/, next to this file

    doc = {
        **header("precision_isa.py"),
        "what": "STQE preset (N=10, G=5) env steps on Pendulum-v1 after warm-up, median ms",
        "caps": rows,
    }
    lines = [
        "# bf16 vs fp32 under capped CPU ISAs (STQE preset env step)",
        "",
        f"`{doc['command']}` — {doc['machine']}, torch {doc['torch']}. The ISA is capped with",
        "`ONEDNN_MAX_CPU_ISA` (oneDNN runs torch's bf16 matmuls); medians of interleaved",
        "repetitions in one process per cap. Under the AVX2 cap no oneDNN kernel ran (torch's own",
        "bf16 fallback, as on a CPU without AVX-512); rows are stand-ins measured on this CPU.",
        "",
        f"Env steps are not timed where a bf16 (10, 256, 256) bmm is over {SKIP_RATIO:g}× slower",
        "than fp32 (the speed-up column is then the bmm's).",
        "",
        "| ISA cap | bmm fp32 ms | bmm bf16 ms | env step fp32 ms | env step bf16 ms "
        "| bf16 speed-up | oneDNN kernel of the bf16 bmm |",
        "|---|---|---|---|---|---|---|",
    ]
    for cap, r in rows.items():
        m = r["ms_median"] or {"fp32": "not timed", "bf16": "not timed"}
        lines.append(
            f"| {cap} | {r['bmm_ms']['fp32']} | {r['bmm_ms']['bf16']} | {m['fp32']} | "
            f"{m['bf16']} | {r['bf16_speedup']}× | `{r['bf16_bmm_kernel']}` |"
        )
    write_results("precision_isa", doc, lines)


if __name__ == "__main__":
    main()
