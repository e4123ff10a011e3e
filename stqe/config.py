"""Typed configuration: critic shape, target rule, calibrator, optimisation and the training run.

Every field has a help text (the CLI's ``--help`` is generated from it) and a unique name across
sections, so ``AQE("Pendulum-v1", utd=10)`` and ``stqe train --utd 10`` address the same field.
Derived defaults (``None``) are resolved against the environment in :func:`resolve`
(ALGORITHMS.md §1: target entropy −dim(A); §6.2: κ₀ = ⌈N/2⌉; §5: d_max = 5 of 25 atoms).
The value and rule checks live in :mod:`stqe.checks`, the replay buffer's memory check in
:mod:`stqe.memory`; ``as_int``, ``check_run_length``, ``check_buffer_memory`` and
``replay_bytes`` are importable from here too.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

from stqe.checks import as_int as as_int
from stqe.checks import check_discrete, check_drop, check_finite, check_value, positive
from stqe.checks import check_run_length as check_run_length
from stqe.errors import StqeError
from stqe.memory import check_buffer_memory as check_buffer_memory
from stqe.memory import replay_bytes as replay_bytes

#: numpy's seed range (``np.random.seed`` accepts [0, 2**32 - 1]).
SEED_MAX = 2**32 - 1

#: The values of ``calib_tail`` (ALGORITHMS.md §5 pitfall 2): no tail (ACC), or bootstrapped.
CALIB_TAILS = ("none", "bootstrap")


def _f(default: Any, help: str, choices: tuple[Any, ...] | None = None) -> Any:
    """A dataclass field with a help text (and optional choices) for the CLI."""
    meta: dict[str, Any] = {"help": help}
    if choices is not None:
        meta["choices"] = choices
    if isinstance(default, (list, tuple)):
        return field(default_factory=lambda: list(default), metadata=meta)
    return field(default=default, metadata=meta)


@dataclass
class CriticConfig:
    """Shape of the critic ensemble: one tensor (E, B, outputs) per forward pass."""

    ensemble_size: int = _f(2, "E: number of ensemble members (independent critic networks)")
    outputs: int = _f(1, "outputs per member: AQE heads H (Q-values), or TQC quantile atoms Q")
    critic_hidden: list[int] = _f([256, 256], "hidden layer widths of each critic MLP (ReLU)")


@dataclass
class RuleConfig:
    """The target rule (rules.py) and how the actor reads the critic."""

    rule: str = _f(
        "min_of_subset",
        "target rule: min_of_subset (SAC/REDQ), mean_of_lowest (AQE/STQE), "
        "truncated_quantiles (TQC/ACC-TQC)",
        ("min_of_subset", "mean_of_lowest", "truncated_quantiles"),
    )
    subset_size: int = _f(2, "m: size of the random member subset whose min is the target")
    drop: float = _f(
        0.0,
        "drop count: mean_of_lowest drops the K highest pooled values; truncated_quantiles drops d "
        "per member (total round_half_even(E*d)); with the calibrator on, truncated_quantiles "
        "starts from this d and mean_of_lowest from ceil(E*outputs/2) (calib_init overrides both)",
    )
    actor_reads: str = _f(
        "mean",
        "how the actor reads the critic: mean of all outputs, or min over members",
        ("mean", "min"),
    )


@dataclass
class CalibratorConfig:
    """The ACC drop-count calibrator (ALGORITHMS.md §5, §6.2)."""

    calibrate: bool = _f(False, "tune the drop count online from Monte-Carlo returns (ACC rule)")
    calib_init: float | None = _f(
        None,
        "start value of the continuous drop knob; None: ceil(E*outputs/2) for mean_of_lowest, "
        "the rule's drop for truncated_quantiles",
    )
    calib_max: float | None = _f(
        None,
        "upper clip of the knob; None: E*outputs-1 for mean_of_lowest, 0.2*outputs per member "
        "for truncated_quantiles (ACC: 5 of 25 atoms)",
    )
    calib_lr: float = _f(0.1, "lambda: SGD step size on the knob")
    calib_ema: float = _f(0.05, "EMA coefficient of the bias normaliser nu")
    calib_interval: int = _f(1000, "minimum spacing between calibrations (see calib_interval_unit)")
    calib_interval_unit: str = _f(
        "grad_steps", "unit of calib_interval", ("grad_steps", "env_steps")
    )
    calib_start: int = _f(0, "no calibration before this env step (the warm-up always excluded)")
    calib_window: int = _f(
        5000,
        "after each calibration keep the most recent episodes, at most this many env steps of "
        "them (whole episodes, oldest dropped first)",
    )
    calib_mc_cutoff: int = _f(
        0,
        "use only the first c state-action pairs of each episode for the bias (REDQ: 350 of "
        "1000 steps), so time-limit cuts barely bias the MC returns; 0: every pair (ACC)",
    )
    calib_tail: str = _f(
        "none",
        "MC returns at a time-limit cut (never at a true terminal): none sums the rewards up to "
        "the cut (ACC); bootstrap adds gamma^(T-t)*V(s_T) to every return of the episode, "
        "V(s_T) the mean of all target critics at the final observation and an action of the "
        "current policy (discrete: the expectation over the policy; soft with "
        "calib_soft_return); calibration.csv then logs the batch's "
        "mean tail weight gamma^(T-t) (docs/algorithms/stqe.md)",
        CALIB_TAILS,
    )
    calib_soft_return: bool = _f(
        False,
        "add the entropy bonuses -alpha*log pi(a_k|s_k) of the later actions taken (k > t; "
        "alpha at collection time) to the MC return of step t, as REDQ's bias metric does, so "
        "it measures the soft value the critics learn; off: plain returns (ACC)",
    )
    calib_q_estimator: str = _f(
        "all",
        "critic estimate for the bias: mean of all outputs, or mean of the kept (undropped) ones",
        ("all", "kept"),
    )
    calib_include_warmup: bool = _f(False, "also use episodes that began in the random warm-up")


@dataclass
class OptimConfig:
    """Optimisation (ALGORITHMS.md §1–3)."""

    actor_hidden: list[int] = _f([256, 256], "hidden layer widths of the actor MLP (ReLU)")
    lr: float = _f(3e-4, "Adam learning rate for critic, actor and temperature")
    batch_size: int = _f(256, "minibatch size")
    gamma: float = _f(0.99, "discount factor")
    tau: float = _f(0.005, "Polyak coefficient of the target critic (after every critic step)")
    utd: int = _f(1, "G: critic updates per environment step, each on a fresh minibatch")
    init_alpha: float = _f(1.0, "initial entropy temperature (log alpha = log of this)")
    target_entropy: float | None = _f(
        None,
        "target entropy; None: -dim(A) for Box actions, target_entropy_scale*log(n) for n "
        "discrete actions",
    )
    target_entropy_scale: float = _f(
        0.7,
        "discrete actions only: with target_entropy None the target is this fraction of the "
        "uniform policy's entropy log(n) (0.7 as in Ni et al. 2022's SAC-discrete; "
        "Christodoulou 2019's 0.98 and CleanRL's 0.89 let alpha grow without bound on "
        "CartPole, docs/discrete.md)",
    )
    buffer_size: int = _f(1_000_000, "replay capacity in transitions")
    precision: str = _f(
        "fp32",
        "matmuls of the updates: bf16 runs the hidden layers of the critic and actor passes "
        "under bfloat16 autocast (CPU AMX, CUDA) with fp32 master weights and Adam state; the "
        "first and last layers, targets, the sort-and-drop and the losses stay fp32; auto is "
        "bf16 on a CPU with AMX (the only CPUs where it measured faster), else fp32; a run "
        "records the precision it used (docs/speed.md)",
        ("auto", "fp32", "bf16"),
    )
    compile: bool = _f(
        False,
        "torch.compile the critic networks (online and target passes of the critic steps): a "
        "one-time compile of ~10 s at the first update; falls back to eager with a warning if "
        "compilation fails",
    )


@dataclass
class RunConfig:
    """The training run: environment, schedule, logging."""

    env: str = _f(
        "Pendulum-v1", "Gymnasium environment id (a bounded Box or a Discrete action space)"
    )
    steps: int = _f(20_000, "total environment steps")
    seed: int = _f(0, "random seed (torch, numpy, environments)")
    warmup: int = _f(5000, "uniform-random env steps before the policy acts; no updates before")
    eval_every: int = _f(2000, "evaluate every this many env steps")
    eval_episodes: int = _f(10, "deterministic evaluation episodes per evaluation")
    probe_episodes: int = _f(
        3, "stochastic rollouts per evaluation for the critic-bias probe (0 disables)"
    )
    probe_mc_cutoff: int = _f(
        0,
        "bias probe: use only the first c state-action pairs of each rollout, their returns "
        "still summed to the rollout's end (REDQ: 350 of 1000 steps, so time-limit cuts barely "
        "bias the MC returns); 0: every pair",
    )
    eval_max_steps: int = _f(
        10_000, "cut an evaluation episode after this many steps if the env has no time limit"
    )
    log_every: int = _f(500, "write a train.csv row every this many env steps")
    checkpoint_every: int = _f(
        10_000,
        "write checkpoint.pt (the whole training state) at the first episode end after every "
        "this many env steps; also on SIGINT/SIGTERM and at the end",
    )
    device: str = _f("auto", "torch device: auto (cuda if available), cpu, cuda, cuda:1, ...")
    threads: int = _f(0, "torch CPU threads; 0 keeps torch's default")
    plots: bool = _f(True, "write PNG plots into the run directory at the end")
    label: str = _f(
        "", "name under which reports group this run (a sweep variant); empty: the algorithm"
    )


SECTIONS: dict[str, type] = {
    "critic": CriticConfig,
    "target": RuleConfig,
    "calibrator": CalibratorConfig,
    "optim": OptimConfig,
    "run": RunConfig,
}


@dataclass
class Config:
    """The whole configuration of one run: a run is a pure function of this."""

    algo: str = "custom"
    critic: CriticConfig = field(default_factory=CriticConfig)
    target: RuleConfig = field(default_factory=RuleConfig)
    calibrator: CalibratorConfig = field(default_factory=CalibratorConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    run: RunConfig = field(default_factory=RunConfig)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Config:
        """Rebuild a config from :meth:`to_dict` output (config.json, model files)."""
        if not isinstance(d, dict):
            raise StqeError(f"a config must be a JSON object, got {type(d).__name__}")
        algo = d.get("algo", "custom")
        if not isinstance(algo, str):
            raise StqeError(f"algo must be a string, got {algo!r} ({type(algo).__name__})")
        cfg = cls(algo=algo)
        for name in SECTIONS:
            if name in d:
                if not isinstance(d[name], dict):
                    raise StqeError(
                        f"config section '{name}' must be an object of fields, "
                        f"got {type(d[name]).__name__}"
                    )
                apply_overrides(cfg, d[name])
        return cfg


def field_sections() -> dict[str, str]:
    """Flat field name -> section name (names are unique across sections)."""
    out: dict[str, str] = {}
    for sec, typ in SECTIONS.items():
        for f in dataclasses.fields(typ):
            out[f.name] = sec
    return out


def _fields() -> dict[str, dataclasses.Field[Any]]:
    """Flat field name -> its dataclass field (for the annotation and the choices)."""
    return {f.name: f for typ in SECTIONS.values() for f in dataclasses.fields(typ)}


def apply_overrides(cfg: Config, overrides: dict[str, Any]) -> Config:
    """Set fields by flat name (``utd``) or dotted name (``optim.utd``); unknown names raise.

    Each value is checked against its field's type (:func:`check_value`) and stored as a plain
    Python value (numpy scalars become int/float, tuples lists), so config.json can be written.
    """
    where = field_sections()
    fields = _fields()
    for key, value in overrides.items():
        name = key.split(".", 1)[1] if "." in key else key
        sec = where.get(name)
        if sec is None or ("." in key and key.split(".", 1)[0] != sec):
            close = [n for n in where if n.startswith(name[:3])]
            hint = f" (did you mean {', '.join(close)}?)" if close else ""
            raise StqeError(f"unknown config field '{key}'{hint}; `stqe train --help` lists all")
        setattr(getattr(cfg, sec), name, check_value(fields[name], value))
    return cfg


@dataclass(frozen=True)
class Resolved:
    """Values derived from the config and the environment."""

    target_entropy: float
    knob_init: float
    knob_max: float
    knob_scale: float


def total_drop(cfg: Config, knob: float) -> int:
    """The integer number of pooled target values dropped for a drop knob (round half to even).

    mean_of_lowest: K = round(κ) (§6.2); truncated_quantiles: D = round(E·d) (§5).
    """
    scale = cfg.critic.ensemble_size if cfg.target.rule == "truncated_quantiles" else 1
    return round(scale * knob)


def resolve(cfg: Config, act_dim: int, discrete: bool = False) -> Resolved:
    """Check the config and fill the derived defaults; raise StqeError naming the bad field.

    ``act_dim``: action dimensions, or the number of actions n when ``discrete``."""
    c, t, k, o, r = cfg.critic, cfg.target, cfg.calibrator, cfg.optim, cfg.run
    check_finite(cfg)
    if not 0 <= r.seed <= SEED_MAX:
        raise StqeError(f"seed must lie in [0, {SEED_MAX}] (numpy's seed range), got {r.seed}")
    positive(c.ensemble_size, "ensemble_size")
    positive(c.outputs, "outputs")
    for name, hidden in (("critic_hidden", c.critic_hidden), ("actor_hidden", o.actor_hidden)):
        if not hidden or any(int(h) < 1 for h in hidden):
            raise StqeError(f"{name} must be a non-empty list of positive widths, got {hidden}")
    for name in ("batch_size", "utd", "buffer_size"):
        positive(getattr(o, name), name)
    if o.buffer_size < o.batch_size:
        raise StqeError(
            f"buffer_size ({o.buffer_size}) is smaller than batch_size ({o.batch_size}): the "
            "buffer could never fill one minibatch, so no gradient step would run; raise "
            "--buffer-size or lower --batch-size"
        )
    positive(r.steps, "steps", "the number of environment steps to train")
    for name in ("eval_every", "eval_episodes", "log_every", "eval_max_steps", "checkpoint_every"):
        positive(getattr(r, name), name)
    if r.warmup < 0 or r.probe_episodes < 0:
        raise StqeError("warmup and probe_episodes must be >= 0")
    if r.probe_mc_cutoff < 0:
        raise StqeError(
            f"probe_mc_cutoff must be >= 0 (0 uses every pair), got {r.probe_mc_cutoff}"
        )
    if r.threads < 0:
        raise StqeError(f"threads must be >= 0 (0 keeps torch's default), got {r.threads}")
    if not 0.0 <= o.gamma <= 1.0:
        raise StqeError(f"gamma must lie in [0, 1], got {o.gamma}")
    if not 0.0 < o.tau <= 1.0:
        raise StqeError(f"tau must lie in (0, 1], got {o.tau}")
    if o.lr <= 0 or o.init_alpha <= 0:
        raise StqeError("lr and init_alpha must be > 0")
    if t.rule == "truncated_quantiles" and t.actor_reads != "mean":
        raise StqeError(
            "truncated_quantiles reads the actor value as the mean of all atoms; "
            "set actor_reads=mean"
        )
    e, kk = c.ensemble_size, c.outputs
    pooled = e * kk
    check_drop(cfg, pooled)
    if t.rule == "mean_of_lowest":
        knob_max, knob_scale = float(pooled - 1), 1.0
        knob_init = float(math.ceil(pooled / 2))
    elif t.rule == "truncated_quantiles":
        knob_max, knob_scale = 0.2 * kk, float(e)
        knob_init = float(t.drop)
    elif t.rule == "min_of_subset":
        knob_max, knob_scale, knob_init = 0.0, 1.0, 0.0
    else:
        raise StqeError(
            f"unknown rule '{t.rule}'; choose min_of_subset, mean_of_lowest or truncated_quantiles"
        )
    if k.calibrate:
        if t.rule == "min_of_subset":
            raise StqeError(
                "the calibrator needs a rule with a drop count (mean_of_lowest or "
                "truncated_quantiles), not min_of_subset"
            )
        if k.calib_max is not None:
            knob_max = float(k.calib_max)
        if k.calib_init is not None:
            knob_init = float(k.calib_init)
        if not 0.0 <= knob_init <= knob_max:
            raise StqeError(f"calib_init {knob_init} must lie in [0, calib_max={knob_max}]")
        if round(knob_scale * knob_max) > pooled - 1:
            raise StqeError(f"calib_max {knob_max} would drop all {pooled} target values")
        if k.calib_window < 1 or k.calib_interval < 0 or k.calib_lr < 0:
            raise StqeError("calib_window must be >= 1, calib_interval and calib_lr >= 0")
        if k.calib_mc_cutoff < 0:
            raise StqeError(
                f"calib_mc_cutoff must be >= 0 (0 uses every step), got {k.calib_mc_cutoff}"
            )
        if k.calib_tail not in CALIB_TAILS:
            raise StqeError(
                f"calib_tail must be one of {', '.join(CALIB_TAILS)}, got {k.calib_tail!r}"
            )
        if not 0.0 < k.calib_ema <= 1.0:
            raise StqeError(f"calib_ema must lie in (0, 1], got {k.calib_ema}")
        if k.calib_window >= o.buffer_size:
            raise StqeError(
                f"calib_window ({k.calib_window}) must be smaller than buffer_size "
                f"({o.buffer_size}) so the calibration pairs are still stored"
            )
    if discrete:
        check_discrete(cfg, act_dim)
    if o.target_entropy is not None:
        te = float(o.target_entropy)
    elif discrete:
        te = o.target_entropy_scale * math.log(act_dim)
    else:
        te = -float(act_dim)
    return Resolved(te, knob_init, knob_max, knob_scale)
