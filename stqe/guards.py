"""Guards at the env boundary: what the training loop refuses to train on (SB3's
``VecCheckNan`` idea, as functions). An observation of the wrong shape or with NaN/inf, or a
reward that is not a finite real scalar, stops the run (:class:`stqe.errors.RunFailed`) with one
line naming the environment, the reset or env step, and the fault (docs/checkpoints.md)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from stqe.errors import RunFailed


def checked_obs(
    obs: Any, shape: tuple[int, ...], env: str, what: str, step: int | None = None
) -> np.ndarray:
    """``obs`` as an array of the observation space's ``shape``, finite."""
    arr = np.asarray(obs)
    at = f" at env step {step}" if step is not None else " at reset"
    if arr.shape != shape:
        article = "an" if what[0] in "aeiou" else "a"
        raise RunFailed(
            f"environment {env} returned {article} {what} of shape "
            f"{arr.shape}{at}, expected {shape} (its observation_space); "
            "fix the environment"
        )
    if arr.dtype.kind in "fc" and not np.isfinite(arr).all():
        raise RunFailed(
            f"environment {env} returned a non-finite {what}{at} "
            f"({arr.ravel()[:6].tolist()}); fix the environment (stqe does not train on it)"
        )
    return arr


def checked_reward(reward: Any, env: str, step: int) -> float:
    """The reward as a float; one that is not a finite real scalar (None, an array of shape
    (1,), NaN) stops the run with one line naming "reward", the env and the step."""
    scalar = isinstance(reward, (bool, int, float, np.bool_, np.integer, np.floating))
    if scalar or (
        isinstance(reward, np.ndarray) and reward.shape == () and reward.dtype.kind in "biuf"
    ):
        value = float(reward)
    else:
        got = (
            f"an array of shape {reward.shape}"
            if isinstance(reward, np.ndarray)
            else f"{reward!r:.40} ({type(reward).__name__})"
        )
        raise RunFailed(
            f"environment {env} returned a reward that is not a real scalar at "
            f"env step {step}: {got}; return a float from step() (stqe does not train on it)"
        )
    if not math.isfinite(value):
        raise RunFailed(
            f"environment {env} returned a non-finite reward ({value}) at env "
            f"step {step}; fix the environment (stqe does not train on it)"
        )
    return value
