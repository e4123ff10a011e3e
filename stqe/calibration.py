"""Monte-Carlo return tracking and the ACC drop-count calibrator (ALGORITHMS.md §5, §6.2).

Sign convention (the whole library): the bias is ``b = Q̄ − R̄``; ``b > 0`` means the critics
overestimate and must *raise* the drop count. The original study logged ``(R̄ − Q̄)/ν = −b̃``.

Two optional corrections of the MC return (ACC pitfalls 1 and 2 of §5; off by default, the
published rule): ``calib_soft_return`` adds the entropy bonuses of the actions taken, as REDQ's
bias metric does (§2), and ``calib_tail = "bootstrap"`` closes a time-limit cut with the target
critics' value of the final state (:func:`soft_returns`).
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


def soft_returns(
    rewards: np.ndarray, bonuses: np.ndarray, gamma: float, tail: float = 0.0
) -> np.ndarray:
    """MC returns with entropy bonuses and a bootstrapped tail (§2 REDQ bias metric, §5 pitfalls).

    ``bonuses[t] = −α_t·log π(a_t|s_t)`` of the action taken at step t (α at collection time);
    ``tail`` = V̂(s_T), the value of the state the episode was cut in (0: no bootstrap). REDQ's
    recursion, closed by the tail: ``G_{T−1} = r_{T−1} + γ·V̂(s_T)`` and
    ``G_t = r_t + γ·(G_{t+1} + bonus_{t+1})``, so

        G_t = Σ_{k≥t} γ^{k−t} r_k + Σ_{k>t} γ^{k−t} bonus_k + γ^{T−t} V̂(s_T).

    The bonus of a_t itself is not in G_t: a soft Q(s_t, a_t) holds the entropy of the actions
    *after* a_t only (its target is r + γ(Q(s', a') − α log π(a'|s'))), so both sides of the
    calibrator's comparison measure the same quantity."""
    out = np.empty(len(rewards), dtype=np.float64)
    after = float(tail)  # G_{t+1} + bonus_{t+1}: the soft value of s_{t+1} along the episode
    for t in range(len(rewards) - 1, -1, -1):
        out[t] = float(rewards[t]) + gamma * after
        after = out[t] + float(bonuses[t])
    return out


def tail_weights(length: int, pairs: int, gamma: float) -> np.ndarray:
    """γ^(T−t) for the first ``pairs`` steps t of an episode of ``length`` T: the weight of the
    bootstrapped tail V̂(s_T) in each return (§5 pitfall 2)."""
    return np.float64(gamma) ** (length - np.arange(pairs, dtype=np.float64))


@dataclass
class Episode:
    """A finished training episode: its first global transition number, the MC returns of the
    steps it contributes (all, or the first ``cutoff``), how many steps it took and whether its
    returns hold a bootstrapped tail (a time-limit cut with ``calib_tail = "bootstrap"``)."""

    start: int  # global transition count of its first step (buffer index = start % capacity)
    returns: np.ndarray
    length: int  # env steps the episode took (≥ len(returns))
    bootstrapped: bool = False


class ReturnTracker:
    """Collects the MC returns of finished training episodes with references to their (s, a).

    References are global transition numbers; ``indices`` maps them into the replay ring, so
    buffer wrap-around is handled. Episodes that began in the uniform-random warm-up are skipped
    unless ``include_warmup``. ``cutoff`` > 0 keeps only the first ``cutoff`` pairs of each
    episode (REDQ's ``n_mc_cutoff``, §5/§6: late pairs of a time-limited episode have truncated
    returns); their returns are still summed over the whole episode. 0 keeps every pair (ACC).
    ``soft``: the returns add the steps' entropy bonuses (``calib_soft_return``,
    :func:`soft_returns`); without it and without a tail they are ACC's plain sums.
    """

    def __init__(
        self, gamma: float, include_warmup: bool = False, cutoff: int = 0, soft: bool = False
    ) -> None:
        self.gamma, self.include_warmup, self.cutoff = gamma, include_warmup, cutoff
        self.soft = soft
        self.episodes: deque[Episode] = deque()
        self._rewards: list[float] = []
        self._bonuses: list[float] = []  # −α·log π of each step's action (soft only)
        self._start: int | None = None
        self._start_in_warmup = False
        self._newest = 0  # global count of transitions observed (= the buffer's total)

    def observe(self, transition: int, reward: float, in_warmup: bool, bonus: float = 0.0) -> None:
        """Record one step; ``transition`` is the buffer's global count of this transition,
        ``bonus`` = −α·log π(a|s) of its action (used by ``soft`` trackers only)."""
        if self._start is None:
            self._start, self._start_in_warmup = transition, in_warmup
        self._rewards.append(float(reward))
        if self.soft:
            self._bonuses.append(float(bonus))
        self._newest = max(self._newest, transition + 1)

    @property
    def keeps_running_episode(self) -> bool:
        """Whether the running episode will be stored when it ends (not a skipped warm-up one)."""
        return self._start is not None and (self.include_warmup or not self._start_in_warmup)

    def end_episode(self, tail: float | None = None) -> None:
        """Close the running episode (terminal or time-limit cut) and store its returns.

        ``tail``: V̂(s_T) to bootstrap a time-limit cut with (None: no tail, ACC)."""
        if self.keeps_running_episode:
            assert self._start is not None
            rewards = np.asarray(self._rewards)
            if self.soft or tail is not None:
                bonuses = np.asarray(self._bonuses) if self.soft else np.zeros(len(rewards))
                rets = soft_returns(rewards, bonuses, self.gamma, 0.0 if tail is None else tail)
            else:  # ACC's plain sums, bit for bit
                rets = discounted_returns(rewards, self.gamma)
            used = rets[: self.cutoff] if self.cutoff > 0 else rets
            self.episodes.append(Episode(self._start, used, len(rets), tail is not None))
        self._rewards, self._bonuses, self._start = [], [], None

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

    def tail_weights(self, capacity: int) -> np.ndarray:
        """γ^(T−t) of each pair of :meth:`pairs` (same order, same ring check): the weight of
        its episode's bootstrapped tail, 0 for episodes without one (true terminals)."""
        if not self.episodes:
            return np.zeros(0)
        glob = np.concatenate([e.start + np.arange(len(e.returns)) for e in self.episodes])
        weights = np.concatenate(
            [
                tail_weights(e.length, len(e.returns), self.gamma)
                if e.bootstrapped
                else np.zeros(len(e.returns))
                for e in self.episodes
            ]
        )
        return weights[glob >= self._newest - capacity]

    def prune(self, window: int, newest: int, capacity: int) -> None:
        """Drop whole episodes, oldest first, until they span at most ``window`` env steps (=
        pairs without a cutoff); also drop any episode whose transitions the ring has
        overwritten (``newest`` = buffer total)."""
        n = self.num_steps
        while self.episodes and (n > window or newest - self.episodes[0].start > capacity):
            n -= self.episodes.popleft().length

    def state_dict(self) -> dict[str, Any]:
        return {
            "episodes": [
                (e.start, e.returns.copy(), e.length, e.bootstrapped) for e in self.episodes
            ],
            "rewards": list(self._rewards),
            "bonuses": list(self._bonuses),
            "start": self._start,
            "start_in_warmup": self._start_in_warmup,
            "newest": self._newest,
        }

    def load_state_dict(self, s: dict[str, Any]) -> None:
        # checkpoints before the cutoff option stored (start, returns): length = len(returns);
        # before calib_tail, (start, returns, length): no tail
        self.episodes = deque(
            Episode(
                e[0],
                np.asarray(e[1]),
                int(e[2]) if len(e) > 2 else len(e[1]),
                bool(e[3]) if len(e) > 3 else False,
            )
            for e in s["episodes"]
        )
        self._rewards, self._start = list(s["rewards"]), s["start"]
        # before calib_soft_return no bonuses were kept (checkpoints hold episode ends: none)
        self._bonuses = list(s.get("bonuses", [0.0] * len(self._rewards) if self.soft else []))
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
    tail_weight: float | None = None  # mean γ^(T−t) of the batch; only with calib_tail

    def row(self) -> dict[str, Any]:
        """The calibration.csv row: every field, ``tail_weight`` only when it was measured."""
        return {k: v for k, v in vars(self).items() if v is not None}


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
