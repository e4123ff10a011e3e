"""Update speed: one critic step and one whole env step, vectorized vs a per-member loop.

E = 10 members, 2×256 ReLU MLPs, batch 256, Pendulum dimensions (obs 3, act 1). The loop variant
has the structure of REDQ's original code: a list of 10 ``nn.Module`` critics with 10 Adam
optimisers and 10 target copies, a target computed from the sampled subset only, one backward of
the summed losses, 10 optimiser steps and a Polyak loop. Both variants run the same update
(the REDQ target: min over a random subset of 2; and the AQE target: mean of the lowest 7 of 10)
interleaved in one process, so machine noise hits both alike. A third variant runs the vectorized
update with ``precision="bf16"`` (bf16 autocast, fp32 master weights; same weights). Also measures
this machine's fp32 and bf16 GEMM throughput (2048² matmul) and reports the fraction of each that
the vectorized update reaches.

Then the **env step** of real Pendulum-v1 training (env step, act, replay, G critic steps, the
actor and α step, logging), after the 5000-step warm-up, for the REDQ preset (N = 10, G = 20)
and the STQE preset (N = 10, G = 5): fp32, bf16 and each with ``compile``, against the same
trainer whose update is the per-member loop (REDQ's structure: G loop critic updates, then an
actor step over 10 module critics). Variants run interleaved in one process, ``--env-iters``
env steps per variant per repetition. Optional ``--whole-run``: a real 10 000-step STQE run
after warm-up (evaluation every 2000 steps as in the study), its wall time extrapolated to a
70 000-step run.

    python benchmarks/speed.py --threads 2 --reps 15 --env-reps 7 --whole-run
"""

from __future__ import annotations

import argparse
import copy
import functools
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from collections.abc import Callable, Mapping
from pathlib import Path

import torch

from stqe.agent import Agent
from stqe.nn.actor import mlp
from stqe.presets import make_config
from stqe.replay import Batch, ReplayBuffer
from stqe.runtime import flush_denormals, tune_malloc
from stqe.trainer import Trainer

HERE = Path(__file__).resolve().parent
OBS, ACT, B, E, HID = 3, 1, 256, 10, 256


class LoopEnsemble:
    """Ten independent critics, each with its own optimiser and target copy."""

    def __init__(self, agent: Agent) -> None:
        self.agent = agent
        self.q = [mlp([OBS + ACT, HID, HID, 1]) for _ in range(E)]
        self.q_targ = [copy.deepcopy(q).requires_grad_(False) for q in self.q]
        self.opts = [torch.optim.Adam(q.parameters(), lr=3e-4) for q in self.q]

    def update(self, batch: Batch, alpha: torch.Tensor, rule: str, drop: int = 3) -> None:
        """One critic step; ``rule`` "min2" (REDQ) or "lowest" (mean of the lowest E − drop)."""
        ag = self.agent
        with torch.no_grad():
            na, nlogp = ag.actor.sample(batch.next_obs)
            x2 = torch.cat([batch.next_obs, na], dim=-1)
            if rule == "min2":
                idx = torch.randperm(E, generator=ag.generator)[:2].tolist()
                v = torch.cat([self.q_targ[i](x2) for i in idx], dim=1).min(1, True).values
            else:
                all_v = torch.cat([q(x2) for q in self.q_targ], dim=1).sort(dim=1).values
                v = all_v[:, : E - drop].mean(1, keepdim=True)
            y = batch.rew + 0.99 * (1 - batch.terminated) * (v - alpha * nlogp)
        x = torch.cat([batch.obs, batch.act], dim=-1)
        loss = sum(((q(x) - y) ** 2).mean() for q in self.q)
        for o in self.opts:
            o.zero_grad()
        loss.backward()
        for o in self.opts:
            o.step()
        with torch.no_grad():
            for q, qt in zip(self.q, self.q_targ, strict=True):
                for p, pt in zip(q.parameters(), qt.parameters(), strict=True):
                    pt.mul_(0.995).add_(p, alpha=0.005)

    def actor_step(self, obs: torch.Tensor) -> None:
        """The actor and α step of REDQ's code: the mean of the 10 module critics' values."""
        ag = self.agent
        act, logp = ag.actor.sample(obs, ag.generator)
        for q in self.q:
            q.requires_grad_(False)
        x = torch.cat([obs, act], dim=-1)
        value = torch.stack([q(x) for q in self.q]).mean(0)
        for q in self.q:
            q.requires_grad_(True)
        actor_loss = (ag.alpha * logp - value).mean()
        ag.actor_opt.zero_grad()
        actor_loss.backward()
        ag.actor_opt.step()
        alpha_loss = -(ag.log_alpha * (logp.detach() + ag.target_entropy)).mean()
        ag.alpha_opt.zero_grad()
        alpha_loss.backward()
        ag.alpha_opt.step()

    def env_update(self, replay: ReplayBuffer, utd: int, rule: str, drop: int) -> dict:
        """Drop-in for ``Agent.update``: G loop critic steps on G minibatches, then the actor."""
        ag = self.agent
        idx = replay.sample_indices((utd, B), ag.generator)
        batches = replay.gather(idx)
        alpha = ag.alpha
        for g in range(utd):
            self.update(Batch(*(f[g] for f in batches)), alpha, rule, drop)
        self.actor_step(batches.obs[-1])
        zero = torch.zeros(())
        return {k: zero for k in ("critic_loss", "actor_loss", "entropy", "mean_q")} | {
            "alpha": alpha
        }


def gemm_gflops(n: int = 2048, reps: int = 20, dtype: torch.dtype = torch.float32) -> float:
    """Median throughput of an n×n matmul after 10 warm-up calls (bf16 on AMX needs several
    calls before it runs at speed: with 3 warm-ups this measured a third of the rate)."""
    a, b = torch.randn(n, n, dtype=dtype), torch.randn(n, n, dtype=dtype)
    for _ in range(10):
        a @ b
    ts = []
    for _ in range(reps):
        t = time.perf_counter()
        a @ b
        ts.append(time.perf_counter() - t)
    return 2 * n**3 / statistics.median(ts) / 1e9


def interleaved_ms(
    fns: Mapping[str, Callable[[], object]], reps: int, iters: int
) -> dict[str, list[float]]:
    """Milliseconds per call of each function: ``reps`` rounds, each calling every function
    ``iters`` times in turn, so the machine's drifts hit all of them alike."""
    times: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(reps):
        for name, f in fns.items():
            t0 = time.perf_counter()
            for _ in range(iters):
                f()
            times[name].append((time.perf_counter() - t0) / iters * 1e3)
    return times


def update_flops(target_members: int) -> float:
    """GEMM FLOPs of one critic update: target pass (+ next-action actor pass), online pass,
    backward (weight grads everywhere, input grads except the first layer)."""
    layers = [(OBS + ACT, HID), (HID, HID), (HID, 1)]
    fwd = sum(2 * B * i * o for i, o in layers)
    bwd = sum(2 * B * i * o for i, o in layers) + sum(2 * B * i * o for i, o in layers[1:])
    actor = sum(2 * B * i * o for i, o in [(OBS, HID), (HID, HID), (HID, 2 * ACT)])
    return target_members * fwd + E * (fwd + bwd) + actor


def env_step_flops(utd: int, target_members: int) -> float:
    """GEMM FLOPs of one env step: G critic updates, then the actor and α step (actor forward
    and backward, the E critics' forward and their input gradients)."""
    layers = [(OBS + ACT, HID), (HID, HID), (HID, 1)]
    fwd = sum(2 * B * i * o for i, o in layers)
    actor = sum(2 * B * i * o for i, o in [(OBS, HID), (HID, HID), (HID, 2 * ACT)])
    return utd * update_flops(target_members) + 3 * actor + E * 2 * fwd


def timing_trainer(algo: str, threads: int, **overrides: object) -> Trainer:
    """A Pendulum-v1 trainer on CPU for timing env steps: no evaluation, checkpoint, plots or
    TensorBoard inside the timed window."""
    cfg = make_config(
        algo,
        "Pendulum-v1",
        device="cpu",
        threads=threads,
        eval_every=10**9,
        checkpoint_every=10**9,
        plots=False,
        **overrides,
    )
    return Trainer(cfg, tensorboard=False)


#: env-step variants: name -> config overrides (None: the per-member loop baseline)
ENV_VARIANTS: dict[str, dict | None] = {
    "loop (REDQ structure)": None,
    "fp32": {},
    "fp32 + compile": {"compile": True},
    "bf16": {"precision": "bf16"},
    "bf16 + compile": {"precision": "bf16", "compile": True},
}


def env_steps(a: argparse.Namespace, peak: float, peak16: float) -> dict[str, dict]:
    """Interleaved env-step timing of real Pendulum-v1 training after warm-up, per preset."""
    out: dict[str, dict] = {}
    for algo, utd, rule, tm in (("redq", 20, "min2", 2), ("stqe", 5, "lowest", E)):
        trainers: dict[str, Trainer] = {}
        compile_s: dict[str, float] = {}
        for name, extra in ENV_VARIANTS.items():
            t = timing_trainer(algo, a.threads, utd=utd, **(extra or {}))
            cfg = t.cfg
            if extra is None:  # same trainer, the update of a list of modules
                loop = LoopEnsemble(t.agent)
                drop = t.agent.drop
                t.agent.update = functools.partial(  # type: ignore[method-assign]
                    loop.env_update, utd=utd, rule=rule, drop=drop
                )
            while t.env_step < cfg.run.warmup - 1:
                t.step()
            assert len(t.replay) == cfg.run.warmup - 1  # no update yet
            t0 = time.perf_counter()
            t.step()  # stores the warmup-th transition: the first update (and the compile)
            compile_s[name] = time.perf_counter() - t0
            for _ in range(5):
                t.step()
            trainers[name] = t
        times = interleaved_ms({k: t.step for k, t in trainers.items()}, a.env_reps, a.env_iters)
        for t in trainers.values():
            t.close()
        med = {k: statistics.median(v) for k, v in times.items()}
        base = med["loop (REDQ structure)"]
        flops = env_step_flops(utd, tm)
        out[algo] = {
            "utd": utd,
            "gemm_gflop_per_env_step": round(flops / 1e9, 3),
            "first_update_s": {k: round(v, 2) for k, v in compile_s.items()},
            "variants": {
                k: {
                    "ms_median": round(m, 2),
                    "env_steps_per_s": round(1e3 / m, 1),
                    "speedup_over_loop": round(base / m, 2),
                    "fraction_of_peak": round(
                        flops / m / 1e6 / (peak16 if "bf16" in k else peak), 3
                    ),
                    "ms_all": [round(x, 2) for x in times[k]],
                }
                for k, m in med.items()
            },
        }
    return out


def whole_run(precision: str, threads: int, steps: int = 10_000) -> dict[str, float]:
    """A real STQE run (evaluation every 2000 steps): seconds for the ``steps`` env steps after
    the warm-up, and that rate extrapolated to a 70 000-step run."""
    cfg = make_config("stqe", "Pendulum-v1", device="cpu", threads=threads, precision=precision)
    cfg.run.plots = False
    with tempfile.TemporaryDirectory() as tmp:
        t = Trainer(cfg, run_dir=Path(tmp) / "run", tensorboard=False)
        t0 = time.perf_counter()
        t.run_until(cfg.run.warmup)
        warm = time.perf_counter() - t0
        t0 = time.perf_counter()
        t.run_until(cfg.run.warmup + steps)
        train = time.perf_counter() - t0
        t.close()
    per_step = train / steps
    return {
        "precision": precision,
        "warmup_s": round(warm, 1),
        "train_s": round(train, 1),
        "env_steps_per_s": round(steps / train, 1),
        "extrapolated_70k_min": round((warm + (70_000 - cfg.run.warmup) * per_step) / 60, 1),
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--reps", type=int, default=15, help="timed repetitions per variant")
    p.add_argument("--iters", type=int, default=20, help="updates per repetition")
    p.add_argument("--env-reps", type=int, default=7, help="timed repetitions per env variant")
    p.add_argument("--env-iters", type=int, default=10, help="env steps per repetition")
    p.add_argument("--whole-run", action="store_true", help="also time 10 000-step STQE runs")
    p.add_argument("--no-malloc-tuning", action="store_true")
    a = p.parse_args()
    # a cold compiler cache, so "first update s" of the compile variants is the one-time cost
    os.environ.setdefault("TORCHINDUCTOR_CACHE_DIR", tempfile.mkdtemp(prefix="stqe-inductor-"))
    flush_denormals()
    torch.set_num_threads(a.threads)
    malloc = False if a.no_malloc_tuning else tune_malloc()
    torch.manual_seed(0)
    results = {}
    peak = gemm_gflops()
    peak16 = gemm_gflops(dtype=torch.bfloat16)
    for rule, algo, tm in (("min2", "redq", 2), ("lowest7", "aqe", E)):
        cfg = make_config(algo, "Pendulum-v1", ensemble_size=E, utd=1)
        agent = Agent(cfg, OBS, ACT, torch.device("cpu"))
        agent16 = Agent(
            make_config(algo, "Pendulum-v1", ensemble_size=E, utd=1, precision="bf16"),
            OBS,
            ACT,
            torch.device("cpu"),
        )
        agent16.actor.load_state_dict(agent.actor.state_dict())
        agent16.critic.load_state_dict(agent.critic.state_dict())
        loop = LoopEnsemble(agent)
        g = torch.Generator().manual_seed(1)
        batch = Batch(
            torch.randn(B, OBS, generator=g),
            torch.rand(B, ACT, generator=g) * 2 - 1,
            -torch.rand(B, 1, generator=g) * 10,
            torch.randn(B, OBS, generator=g),
            torch.zeros(B, 1),
            torch.zeros(B, 1),
        )
        alpha = agent.alpha
        variants = {
            "vectorized": lambda ag=agent, b=batch, al=alpha: ag.critic_step(b, al),
            "vectorized_bf16": lambda ag=agent16, b=batch, al=alpha: ag.critic_step(b, al),
            "loop": lambda lp=loop, b=batch, al=alpha, r=rule: lp.update(b, al, r),
        }
        for f in variants.values():  # warm-up
            for _ in range(5):
                f()
        times = interleaved_ms(variants, a.reps, a.iters)  # interleaved A/B repetitions
        med = {k: statistics.median(v) for k, v in times.items()}
        flops = update_flops(tm)
        results[algo] = {
            "target": "min over a random 2 of 10" if rule == "min2" else "mean of lowest 7 of 10",
            "ms_vectorized_median": round(med["vectorized"], 3),
            "ms_loop_median": round(med["loop"], 3),
            "ms_vectorized_bf16_median": round(med["vectorized_bf16"], 3),
            "speedup_loop_over_bf16": round(med["loop"] / med["vectorized_bf16"], 2),
            "fraction_of_bf16_gemm_peak": round(flops / med["vectorized_bf16"] / 1e6 / peak16, 3),
            "speedup_loop_over_vectorized": round(med["loop"] / med["vectorized"], 2),
            "ms_vectorized_all": [round(x, 3) for x in times["vectorized"]],
            "ms_loop_all": [round(x, 3) for x in times["loop"]],
            "gemm_gflop_per_update": round(flops / 1e9, 4),
            "vectorized_gflops": round(flops / med["vectorized"] / 1e6, 1),
            "fraction_of_gemm_peak": round(flops / med["vectorized"] / 1e6 / peak, 3),
        }
    env = env_steps(a, peak, peak16)
    runs = [whole_run(pr, a.threads) for pr in ("fp32", "bf16")] if a.whole_run else []
    doc = {
        "command": "python benchmarks/speed.py " + " ".join(sys.argv[1:]),
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs",
        "torch": torch.__version__,
        "threads": a.threads,
        "malloc_tuning": malloc,
        "shape": {"E": E, "hidden": [HID, HID], "batch": B, "obs": OBS, "act": ACT},
        "fp32_gemm_gflops_2048": round(peak, 1),
        "bf16_gemm_gflops_2048": round(peak16, 1),
        "load_average_at_end": os.getloadavg(),
        "results": results,
        "env_step": env,
        "whole_run": runs,
    }
    out = HERE / "results"
    out.mkdir(exist_ok=True)
    (out / "speed.json").write_text(json.dumps(doc, indent=2))
    lines = [
        "# Critic-update speed (E = 10, 2×256, batch 256, Pendulum dims)",
        "",
        f"Command: `{doc['command']}`; torch {torch.__version__}, {a.threads} threads, "
        f"malloc tuning {'on' if malloc else 'off'}; medians of {a.reps} interleaved "
        f"repetitions of {a.iters} updates.",
        "",
        f"GEMM throughput (2048² matmul, same run): fp32 {peak:.0f} GFLOP/s, bf16 "
        f"{peak16:.0f} GFLOP/s",
        "",
        "| target | vectorized ms | vectorized bf16 ms | loop of 10 modules ms | "
        "loop / vectorized | loop / bf16 | fraction of fp32 peak | bf16: of bf16 peak |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in results.values():
        lines.append(
            f"| {r['target']} | {r['ms_vectorized_median']:.2f} | "
            f"{r['ms_vectorized_bf16_median']:.2f} | "
            f"{r['ms_loop_median']:.2f} | {r['speedup_loop_over_vectorized']:.2f}× | "
            f"{r['speedup_loop_over_bf16']:.2f}× | {r['fraction_of_gemm_peak']:.0%} | "
            f"{r['fraction_of_bf16_gemm_peak']:.0%} |"
        )
    for algo, r in env.items():
        lines += [
            "",
            f"## Env step, {algo} preset (N = 10, G = {r['utd']}; "
            f"{r['gemm_gflop_per_env_step']} GFLOP of GEMMs per env step)",
            "",
            f"Medians of {a.env_reps} interleaved repetitions of {a.env_iters} env steps of "
            "Pendulum-v1 training after the warm-up (env, act, replay, updates, logging).",
            "",
            "| variant | ms per env step | env steps/s | × loop | fraction of peak | "
            "first update s |",
            "|---|---|---|---|---|---|",
        ]
        for k, v in r["variants"].items():
            lines.append(
                f"| {k} | {v['ms_median']:.1f} | {v['env_steps_per_s']:.1f} | "
                f"{v['speedup_over_loop']:.2f}× | {v['fraction_of_peak']:.0%} | "
                f"{r['first_update_s'][k]:.1f} |"
            )
    if runs:
        lines += [
            "",
            "## Whole STQE run (Pendulum-v1, evaluation every 2000 steps)",
            "",
            "| precision | warm-up s | 10 000 env steps s | env steps/s | 70 000-step run, "
            "extrapolated |",
            "|---|---|---|---|---|",
        ]
        for w in runs:
            lines.append(
                f"| {w['precision']} | {w['warmup_s']} | {w['train_s']} | "
                f"{w['env_steps_per_s']} | {w['extrapolated_70k_min']} min |"
            )
    lines += ["", f"Load average at the end: {os.getloadavg()[0]:.2f}."]
    (out / "speed.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
