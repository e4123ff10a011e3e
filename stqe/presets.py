"""The six algorithms as named presets of one agent (sources: ALGORITHMS.md sections cited),
plus ``stqe-honest``, STQE with the calibrator's two MC-return corrections (issue 28).

A preset is a set of config overrides; per-environment overrides follow and user overrides last.
Shared by all: 2×256 ReLU MLPs, Adam 3e-4, batch 256, γ 0.99, τ 0.005, replay 1e6, learned α
from 1.0 with target entropy −dim(A), 5000 uniform-random warm-up steps (the seed's protocol;
official TQC/ACC act with the untrained policy instead, §4 and §9.6 — a stated deviation),
updates from the step that stores the ``warmup``-th transition (REDQ waits one step more; this
puts STQE's first calibration at env step 5200, the seed log's 0-based 5199), and every layer
initialised like ``torch.nn.Linear`` (REDQ and pranz24 use Xavier-uniform weights with zero
biases; a stated deviation).
"""

from __future__ import annotations

import copy
import functools
import sys
from importlib import resources
from typing import Any

from stqe.config import Config, apply_overrides
from stqe.errors import StqeError

_STQE: dict[str, Any] = dict(
    ensemble_size=10,
    outputs=1,
    rule="mean_of_lowest",
    actor_reads="mean",
    utd=5,
    calibrate=True,
    calib_interval=1000,
    calib_interval_unit="grad_steps",
    calib_start=0,
    calib_window=5000,
)

PRESETS: dict[str, dict[str, Any]] = {
    # §1: SAC, two critics, clipped double-Q (min) in the target and in the actor.
    "sac": dict(ensemble_size=2, rule="min_of_subset", subset_size=2, actor_reads="min", utd=1),
    # §2, REDQ train_redq_sac.py defaults: N=10, M=2, G=20, actor on the ensemble mean.
    "redq": dict(ensemble_size=10, rule="min_of_subset", subset_size=2, actor_reads="mean", utd=20),
    # §3: AQE as the seed's baseline: 10 single-head nets, drop the 3 highest, G=5 (RL-X).
    "aqe": dict(
        ensemble_size=10, outputs=1, rule="mean_of_lowest", drop=3, actor_reads="mean", utd=5
    ),
    # §6.2-6.3: STQE = AQE + ACC calibrator; κ₀ = ⌈N/2⌉ = 5, κ ∈ [0, N−1], λ 0.1, EMA 0.05,
    # every ≥1000 gradient steps at an episode end from the end of warm-up, window 5000 pairs.
    "stqe": _STQE,
    # STQE with an honest bias signal (docs/algorithms/stqe.md §5; ACC pitfalls 1, 2): its MC
    # returns add the entropy bonuses the soft critics learn and bootstrap time-limit cuts.
    "stqe-honest": {**_STQE, "calib_tail": "bootstrap", "calib_soft_return": True},
    # §4, official TQC main.py: 5 nets × 25 atoms, 2 dropped per net, 3×512 critics, G=1.
    "tqc": dict(
        ensemble_size=5,
        outputs=25,
        rule="truncated_quantiles",
        drop=2,
        critic_hidden=[512, 512, 512],
        actor_reads="mean",
        utd=1,
    ),
    # §5, ACC main.py: d continuous in [0, 5] per net from 2.5 (12 of 125 atoms dropped), β
    # updates from 25 000 env steps every ≥1000 env steps, window 5000 pairs.
    "acc-tqc": dict(
        ensemble_size=5,
        outputs=25,
        rule="truncated_quantiles",
        drop=2.5,
        critic_hidden=[512, 512, 512],
        actor_reads="mean",
        utd=1,
        calibrate=True,
        calib_max=5.0,
        calib_interval=1000,
        calib_interval_unit="env_steps",
        calib_start=25_000,
        calib_window=5000,
    ),
}

ALIASES = {
    "acc_tqc": "acc-tqc",
    "acctqc": "acc-tqc",
    "stqe_honest": "stqe-honest",
    "stqehonest": "stqe-honest",
}


def env_overrides(algo: str, env: str) -> dict[str, Any]:
    """The per-environment hyperparameters of preset ``algo`` for ``env`` (a copy), from the
    package data file ``stqe/hyperparams/ALGO.toml`` (one table per env id, RL Zoo style, each
    value with its source); ``{}`` for an env the file does not list."""
    return copy.deepcopy(_env_tables(algo).get(env, {}))


@functools.cache
def _env_tables(algo: str) -> dict[str, dict[str, Any]]:
    if sys.version_info >= (3, 11):
        import tomllib
    else:  # pragma: no cover
        import tomli as tomllib
    try:
        text = (resources.files("stqe") / "hyperparams" / f"{algo}.toml").read_text()
    except FileNotFoundError:  # a preset without a table file: no per-env values
        return {}
    return tomllib.loads(text)


def canonical(algo: str) -> str:
    name = ALIASES.get(algo.lower(), algo.lower())
    if name not in PRESETS:
        raise StqeError(f"unknown algorithm '{algo}'; choose one of {', '.join(PRESETS)}")
    return name


def make_config(algo: str, env: str | None = None, **overrides: Any) -> Config:
    """Config for ``algo`` on ``env`` (id) with user overrides by field name."""
    name = canonical(algo)
    env = overrides.pop("env", env)
    cfg = Config(algo=name)
    apply_overrides(cfg, PRESETS[name])
    if env is not None:
        cfg.run.env = env
    apply_overrides(cfg, env_overrides(name, cfg.run.env))
    apply_overrides(cfg, overrides)
    return cfg
