"""Monte-Carlo return tracking and the ACC drop-count calibrator (ALGORITHMS.md §5, §6.2).

Sign convention (the whole library): the bias is ``b = Q̄ − R̄``; ``b > 0`` means the critics
overestimate and must *raise* the drop count. The original study logged ``(R̄ − Q̄)/ν = −b̃``.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np


def discounted_returns(rewards: np.ndarray, gamma: float) -> np.ndarray:
    """G_t = Σ_{k≥t} γ^{k−t} r_k within one episode; no bootstrap at a time-limit cut (§5)."""
    out = np.empty(len(rewards), dtype=np.float64)
    acc = 0.0
    for t in range(len(rewards) - 1, -1, -1):
        acc = float(rewards[t]) + gamma * acc
        out[t] = acc
    return out


@dataclass
class Episode:
    """A finished training episode: its first global transition number, the MC returns of the
    steps it contributes (all, or the first ``cutoff``) and how many steps it took."""

    start: int  # global transition count of its first step (buffer index = start % capacity)
    returns: np.ndarray
    length: int  # env steps the episode took (≥ len(returns))


class ReturnTracker:
    """Collects the MC returns of finished training episodes with references to their (s, a).

    References are global transition numbers; ``indices`` maps them into the replay ring, so
    buffer wrap-around is handled. Episodes that began in the uniform-random warm-up are skipped
    unless ``include_warmup``. ``cutoff`` > 0 keeps only the first ``cutoff`` pairs of each
    episode (REDQ's ``n_mc_cutoff``, §5/§6: late pairs of a time-limited episode have truncated
    returns); their returns are still summed over the whole episode. 0 keeps every pair (ACC).
    """

    def __init__(self, gamma: float, include_warmup: bool = False, cutoff: int = 0) -> None:
        self.gamma, self.include_warmup, self.cutoff = gamma, include_warmup, cutoff
        self.episodes: deque[Episode] = deque()
        self._rewards: list[float] = []
        self._start: int | None = None
        self._start_in_warmup = False
        self._newest = 0  # global count of transitions observed (= the buffer's total)

    def observe(self, transition: int, reward: float, in_warmup: bool) -> None:
        """Record one step; ``transition`` is the buffer's global count of this transition."""
        if self._start is None:
            self._start, self._start_in_warmup = transition, in_warmup
        self._rewards.append(float(reward))
        self._newest = max(self._newest, transition + 1)

    def end_episode(self) -> None:
        """Close the running episode (terminal or time-limit cut) and store its returns."""
        if self._start is not None and (self.include_warmup or not self._start_in_warmup):
            rets = discounted_returns(np.asarray(self._rewards), self.gamma)
            used = rets[: self.cutoff] if self.cutoff > 0 else rets
            self.episodes.append(Episode(self._start, used, len(rets)))
        self._rewards, self._start = [], None

    @property
    def num_pairs(self) -> int:
        """Pairs a calibration would use now (before the ring check)."""
        return sum(len(e.returns) for e in self.episodes)

    @property
    def num_steps(self) -> int:
        """Env steps the tracked episodes took (= ``num_pairs`` without a cutoff)."""
        return sum(e.length for e in self.episodes)

    def pairs(self, capacity: int) -> tuple[np.ndarray, np.ndarray]:
        """Ring-buffer indices of the tracked pairs and their MC returns (oldest first).

        Pairs the ring has overwritten since they were stored (more than ``capacity``
        transitions observed after them) are left out: their indices would point at newer
        transitions. ``prune`` then drops such episodes for good."""
        if not self.episodes:
            return np.zeros(0, np.int64), np.zeros(0)
        glob = np.concatenate([e.start + np.arange(len(e.returns)) for e in self.episodes])
        returns = np.concatenate([e.returns for e in self.episodes])
        keep = glob >= self._newest - capacity
        return glob[keep] % capacity, returns[keep]

    def prune(self, window: int, newest: int, capacity: int) -> None:
        """Drop whole episodes, oldest first, until they span at most ``window`` env steps (=
        pairs without a cutoff); also drop any episode whose transitions the ring has
        overwritten (``newest`` = buffer total)."""
        n = self.num_steps
        while self.episodes and (n > window or newest - self.episodes[0].start > capacity):
            n -= self.episodes.popleft().length

    def state_dict(self) -> dict[str, Any]:
        return {
            "episodes": [(e.start, e.returns.copy(), e.length) for e in self.episodes],
            "rewards": list(self._rewards),
            "start": self._start,
            "start_in_warmup": self._start_in_warmup,
            "newest": self._newest,
        }

    def load_state_dict(self, s: dict[str, Any]) -> None:
        # checkpoints before the cutoff option stored (start, returns): length = len(returns)
        self.episodes = deque(
            Episode(e[0], np.asarray(e[1]), int(e[2]) if len(e) > 2 else len(e[1]))
            for e in s["episodes"]
        )
        self._rewards, self._start = list(s["rewards"]), s["start"]
        self._start_in_warmup = s["start_in_warmup"]
        ends = [e.start + e.length for e in self.episodes]
        if self._start is not None:
            ends.append(self._start + len(self._rewards))
        self._newest = int(s.get("newest", max(ends, default=0)))


@dataclass
class CalibrationRecord:
    """One row of calibration.csv."""

    env_step: int
    grad_step: int
    knob_before: float
    knob_after: float
    drop: int
    q_mean: float
    return_mean: float
    bias: float
    nu: float
    bias_normalized: float
    pairs: int


class DropCalibrator:
    """ACC rule on a continuous drop knob κ (§5 steps 5–7, §6.2).

    ν₁ = |b₁|, then ν ← (1 − c)·ν + c·|b|;  b̃ = b / (ν + 1e-8);  κ ← clip(κ + λ·b̃, 0, κ_max).
    The rule's integer drop is ``round_half_even(scale · κ)`` (scale 1 for STQE's K, E for
    ACC-TQC's d per member). ``apply`` pushes that integer into the rule.
    """

    EPS = 1e-8

    def __init__(
        self,
        init: float,
        maximum: float,
        scale: float,
        lr: float,
        ema: float,
        apply: Callable[[int], None],
    ) -> None:
        self.kappa, self.maximum, self.scale = float(init), float(maximum), float(scale)
        self.lr, self.ema, self.apply = lr, ema, apply
        self.nu: float | None = None
        self.count = 0
        self.apply(self.drop)

    @property
    def drop(self) -> int:
        """Integer drop used by the rule: round half to even (Python's ``round``)."""
        return round(self.scale * self.kappa)

    def step_normalized(self, b_tilde: float) -> float:
        """κ ← clip(κ + λ·b̃, 0, κ_max) and push the new drop into the rule; returns κ."""
        self.kappa = min(max(self.kappa + self.lr * b_tilde, 0.0), self.maximum)
        self.count += 1
        self.apply(self.drop)
        return self.kappa

    def update(self, bias: float) -> tuple[float, float]:
        """One calibration from b = Q̄ − R̄; returns (ν, b̃). The new ν is used (§5 step 5)."""
        if not math.isfinite(bias):
            raise FloatingPointError(f"non-finite critic bias {bias}: the critics diverged")
        self.nu = abs(bias) if self.nu is None else (1 - self.ema) * self.nu + self.ema * abs(bias)
        b_tilde = bias / (self.nu + self.EPS)
        self.step_normalized(b_tilde)
        return self.nu, b_tilde

    def state_dict(self) -> dict[str, Any]:
        return {"kappa": self.kappa, "nu": self.nu, "count": self.count}

    def load_state_dict(self, s: dict[str, Any]) -> None:
        self.kappa, self.nu, self.count = s["kappa"], s["nu"], s["count"]
        self.apply(self.drop)


class Schedule:
    """When a calibration is due: at an episode end, after ``start``, once ``interval`` units
    (gradient or env steps) have passed since the previous one (for the first: since training
    began, i.e. from 0)."""

    def __init__(self, interval: int, unit: str, start: int) -> None:
        if unit not in ("grad_steps", "env_steps"):
            raise ValueError(f"calib_interval_unit must be grad_steps or env_steps, got {unit!r}")
        self.interval, self.unit, self.start = interval, unit, start
        self.last = 0

    def due(self, env_step: int, grad_step: int) -> bool:
        now = grad_step if self.unit == "grad_steps" else env_step
        return env_step >= self.start and now - self.last >= self.interval and grad_step > 0

    def mark(self, env_step: int, grad_step: int) -> None:
        self.last = grad_step if self.unit == "grad_steps" else env_step
