"""Checks of config values: one value against its field's type, and the rules of ``resolve``
that read several fields (finite floats, drop counts, discrete actions, the run's length).

Every failure is a :class:`~stqe.errors.StqeError` naming the field. Torch-free; the config
classes are needed for type checking only, so ``stqe.config`` builds on this module.
"""

from __future__ import annotations

import dataclasses
import math
from typing import TYPE_CHECKING, Any

import numpy as np

from stqe.errors import StqeError

if TYPE_CHECKING:
    from stqe.config import Config


def _got(value: Any) -> str:
    return f"got {value!r} ({type(value).__name__})"


def as_int(value: Any, name: str) -> int:
    """``value`` as a plain int: ints and numpy integers pass; bools, floats and strings raise."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        raise StqeError(f"{name} must be an integer, {_got(value)}")
    return int(value)


def as_float(value: Any, name: str) -> float:
    """``value`` as a plain float: ints, floats and numpy numbers pass; bools and strings raise."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(
        value, (int, float, np.integer, np.floating)
    ):
        raise StqeError(f"{name} must be a number, {_got(value)}")
    try:
        return float(value)
    except OverflowError:
        raise StqeError(f"{name} must be a finite number, got {value!r}") from None


def positive(value: Any, name: str, what: str = "") -> None:
    """``value`` must be a number >= 1 (a count of steps, members, ...)."""
    if not isinstance(value, (int, float)) or value < 1:
        extra = f" ({what})" if what else ""
        raise StqeError(f"{name} must be a positive integer{extra}, got {value!r}")


def check_value(f: dataclasses.Field[Any], value: Any) -> Any:
    """``value`` checked against field ``f``'s annotation and choices, as a plain Python value.

    int: int or numpy integer (not bool); float: any real number (not bool); str: str; bool:
    bool or numpy bool; list[int]: a list or tuple of integers; None only where annotated.
    """
    name, parts = f.name, [p.strip() for p in str(f.type).split("|")]
    base = next(p for p in parts if p != "None")
    if value is None:
        if "None" in parts:
            return None
        raise StqeError(f"{name} must not be None; give a {base} value")
    if base == "int":
        out: Any = as_int(value, name)
    elif base == "float":
        out = as_float(value, name)
    elif base == "bool":
        if not isinstance(value, (bool, np.bool_)):
            raise StqeError(f"{name} must be true or false (a bool), {_got(value)}")
        out = bool(value)
    elif base == "str":
        if not isinstance(value, str):
            raise StqeError(f"{name} must be a string, {_got(value)}")
        out = str(value)
    elif base == "list[int]":
        if not isinstance(value, (list, tuple)) or any(
            isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, np.integer)) for v in value
        ):
            raise StqeError(f"{name} must be a list of integers, {_got(value)}")
        out = [int(v) for v in value]
    else:  # a new annotation kind: keep the value as given
        out = value
    choices = f.metadata.get("choices")
    if choices is not None and out not in choices:
        raise StqeError(f"{name} must be one of {', '.join(map(str, choices))}, got {out!r}")
    return out


def check_finite(cfg: Config) -> None:
    """Every float field (generically, by annotation) must be finite where it is set."""
    for sec in dataclasses.fields(cfg):
        section = getattr(cfg, sec.name)
        if not dataclasses.is_dataclass(section):
            continue  # algo
        for f in dataclasses.fields(section):
            if not str(f.type).startswith("float"):
                continue
            value = getattr(section, f.name)
            if value is not None and not math.isfinite(as_float(value, f.name)):
                raise StqeError(f"{f.name} must be a finite number, got {value!r}")


def check_discrete(cfg: Config, n: int) -> None:
    """Discrete actions (ALGORITHMS.md §1–3 per action): scalar rules only."""
    o = cfg.optim
    if cfg.target.rule == "truncated_quantiles":
        raise StqeError(
            f"{cfg.algo} (truncated_quantiles) does not support discrete action spaces: the "
            "soft value of a categorical policy mixes the per-action quantile targets, which "
            "TQC's sorted atom target does not define; use sac, redq, aqe or stqe for a "
            "Discrete env"
        )
    if not 0.0 < o.target_entropy_scale <= 1.0:
        raise StqeError(
            f"target_entropy_scale must lie in (0, 1] (a fraction of log(n), the entropy of the "
            f"uniform policy), got {o.target_entropy_scale}"
        )
    if o.target_entropy is not None and o.target_entropy >= math.log(n) and n > 1:
        raise StqeError(
            f"target_entropy {o.target_entropy} is not below log({n}) = {math.log(n):.4f}, the "
            "highest entropy a policy over these actions can have, so alpha would grow without "
            "bound; leave it unset (target_entropy_scale*log(n)) or lower it"
        )


_CALIBRATED = {
    "mean_of_lowest": "STQE/mean_of_lowest",
    "truncated_quantiles": "ACC-TQC/truncated_quantiles",
}


def check_drop(cfg: Config, pooled: int) -> None:
    """Drop rules: STQE takes no ``drop``, AQE a whole one; the calibrator needs E·outputs ≥ 2."""
    t, k, c = cfg.target, cfg.calibrator, cfg.critic
    if t.rule == "mean_of_lowest" and k.calibrate and t.drop != 0:
        raise StqeError(
            f"drop={t.drop:g} is not used by STQE (mean_of_lowest with calibrate=True tunes the "
            "drop count online); remove --drop and set its start value with --calib-init "
            "(default ceil(ensemble_size*outputs/2))"
        )
    if t.rule == "mean_of_lowest" and not k.calibrate and t.drop != int(t.drop):
        raise StqeError(
            f"drop={t.drop:g} must be a whole number for mean_of_lowest without the calibrator "
            f"(AQE drops that many of the pooled target values); use --drop {math.floor(t.drop)} "
            f"or {math.ceil(t.drop)}"
        )
    if k.calibrate and t.rule in _CALIBRATED and pooled < 2:
        raise StqeError(
            f"{_CALIBRATED[t.rule]} with the calibrator needs ensemble_size*outputs >= 2 target "
            f"values (it tunes how many to drop and keeps at least one), got ensemble_size="
            f"{c.ensemble_size} x outputs={c.outputs} = {pooled}; raise --ensemble-size or "
            "--outputs"
        )


def check_run_length(cfg: Config) -> None:
    """A fixed-length run (the CLI's ``--steps``) must reach its first gradient step.

    Not part of ``resolve``: the API's ``learn(n)`` has no fixed total. A non-positive
    ``steps`` is reported as such (resolve's message), not as a warm-up problem.
    """
    w, n = cfg.run.warmup, cfg.run.steps
    positive(n, "steps", "the number of environment steps to train")
    if w >= n:
        raise StqeError(
            f"warmup ({w}) >= steps ({n}): this run would end before its first gradient step; "
            "lower --warmup or raise --steps"
        )
