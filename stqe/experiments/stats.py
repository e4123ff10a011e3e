"""Statistics for reports: bootstrap confidence intervals, IQM, paired tests, stage binning,
profiles.

Pure functions on numpy arrays; the resampling is :func:`scipy.stats.bootstrap` (percentile
method, seeded), the IQM is :func:`scipy.stats.trim_mean` with 25 % cut from each end.

Stratification: rliable's "stratified bootstrap" resamples runs *within* each task and
aggregates over tasks. With one environment there is one stratum, so the plain bootstrap over
seeds used for every per-(algorithm, env) number here *is* the stratified bootstrap. Only
aggregates over several environments (:func:`performance_profile_ci`,
:func:`stratified_bootstrap_ci`) need several strata; they pass one sample per environment to
``scipy.stats.bootstrap``, which resamples each sample independently — exactly stratified.
"""

from __future__ import annotations

import inspect
import math
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from types import ModuleType
from typing import Any

import numpy as np


def _st() -> ModuleType:
    """``scipy.stats``, imported on first use: every ``stqe`` command builds the report's
    parser, and ``stqe train`` should not pay scipy's two-second import for it."""
    import scipy.stats

    return scipy.stats


CONFIDENCE = 0.95
N_RESAMPLES = 9999
CI_METHOD = "percentile"
SEED = 0
IQM_CUT = 0.25
CI_DESCRIPTION = (
    f"{CONFIDENCE:.0%} percentile bootstrap over seeds (scipy.stats.bootstrap, "
    f"{N_RESAMPLES} resamples, seed {SEED}); no interval (n<2) with fewer than 2 seeds"
)


def _rng_kwargs(seed: int) -> dict[str, Any]:
    """scipy >= 1.15 takes ``rng``; older versions ``random_state`` (both accept a Generator)."""
    key = "rng" if "rng" in inspect.signature(_st().bootstrap).parameters else "random_state"
    return {key: np.random.default_rng(seed)}


def _finite(values: Any) -> np.ndarray:
    x = np.asarray(values, dtype=float).ravel()
    return x[np.isfinite(x)]


def bootstrap_ci(
    values: Any,
    *,
    confidence: float = CONFIDENCE,
    n_resamples: int = N_RESAMPLES,
    seed: int = SEED,
) -> tuple[float, float]:
    """Percentile-bootstrap CI of the mean of ``values`` (NaNs dropped); (nan, nan) if n < 2."""
    x = _finite(values)
    if x.size < 2:
        return math.nan, math.nan
    if np.all(x == x[0]):  # degenerate: every resample has the same mean
        return float(x[0]), float(x[0])
    res = _st().bootstrap(
        (x,),
        np.mean,
        confidence_level=confidence,
        n_resamples=n_resamples,
        method=CI_METHOD,
        **_rng_kwargs(seed),
    )
    return float(res.confidence_interval.low), float(res.confidence_interval.high)


def iqm(values: Any) -> float:
    """Interquartile mean: ``scipy.stats.trim_mean(x, 0.25)`` (NaNs dropped; nan if empty)."""
    x = _finite(values)
    return float(_st().trim_mean(x, IQM_CUT)) if x.size else math.nan


@dataclass
class Summary:
    """Mean, CI, IQM and count of one sample (one value per seed)."""

    n: int
    mean: float
    ci_low: float
    ci_high: float
    iqm: float
    values: list[float] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        """Plain-dict form (for report.json)."""
        return {
            "n": self.n,
            "mean": self.mean,
            "ci_low": self.ci_low,
            "ci_high": self.ci_high,
            "iqm": self.iqm,
            "values": list(self.values),
        }


def summarize(values: Any, *, seed: int = SEED) -> Summary:
    """:class:`Summary` of the finite entries of ``values``."""
    x = _finite(values)
    lo, hi = bootstrap_ci(x, seed=seed)
    mean = float(x.mean()) if x.size else math.nan
    return Summary(int(x.size), mean, lo, hi, iqm(x), [float(v) for v in x])


# ------------------------------------------------------------------- paired differences
def sign_test_p(diffs: Sequence[float]) -> float:
    """Two-sided exact sign test of "A ahead as often as B": ``scipy.stats.binomtest`` on the
    non-zero differences (ties dropped, the usual convention); nan with none."""
    x = _finite(diffs)
    x = x[x != 0]
    if x.size == 0:
        return math.nan
    return float(_st().binomtest(int((x > 0).sum()), int(x.size), 0.5).pvalue)


def t_test_p(diffs: Sequence[float]) -> float:
    """Two-sided paired t-test p of mean(A − B) = 0 (``scipy.stats.ttest_1samp``); nan with
    fewer than 2 pairs. Identical differences: 0 if non-zero (no spread, no doubt), 1 if all 0."""
    x = _finite(diffs)
    if x.size < 2:
        return math.nan
    if np.all(x == x[0]):
        return 0.0 if x[0] != 0 else 1.0
    with warnings.catch_warnings():  # nearly identical values: scipy warns, the p is still right
        warnings.simplefilter("ignore", RuntimeWarning)
        return float(_st().ttest_1samp(x, 0.0).pvalue)


def t_interval(diffs: Sequence[float], confidence: float = CONFIDENCE) -> tuple[float, float]:
    """Student-t interval of mean(A − B): mean ± t_{n−1} · sd / √n (sd with ddof 1); (nan, nan)
    with fewer than 2 pairs. The interval of the paired t-test, which is honest at n = 3 where
    a percentile bootstrap cannot reach past the smallest and largest difference."""
    x = _finite(diffs)
    if x.size < 2:
        return math.nan, math.nan
    half = _t_half_width(float(x.std(ddof=1)), x.size, confidence)
    return float(x.mean()) - half, float(x.mean()) + half


def _t_half_width(sd: float, n: int, confidence: float) -> float:
    """t_{n−1} · sd / √n: the half-width of :func:`t_interval` for n pairs of SD ``sd``."""
    return float(_st().t.ppf(0.5 + confidence / 2, n - 1)) * sd / math.sqrt(n)


def seeds_for_width(sd: float, width: float, confidence: float = CONFIDENCE) -> int | None:
    """The fewest pairs n >= 2 whose :func:`t_interval`, at a differences' SD ``sd``, is
    narrower than ``width`` in all: 2 · t_{n−1} · sd / √n < width. A projection (the SD
    measured on few seeds is itself uncertain); None where ``sd`` or ``width`` is not finite
    and positive (2 where ``sd`` is 0). The search starts at the normal approximation
    (2 · z · sd / width)², which no answer is below since t_{n−1} > z."""
    if not (math.isfinite(sd) and math.isfinite(width)) or sd < 0 or width <= 0:
        return None
    z = float(_st().norm.ppf(0.5 + confidence / 2))
    n = max(2, math.floor((2 * z * sd / width) ** 2))
    while 2 * _t_half_width(sd, n, confidence) >= width:
        n += 1
    return n


# ------------------------------------------------------------------------------ stage binning
def stage_index(step: float, width: int) -> int:
    """Stage of an evaluation at env step ``step``: i with i·W < step <= (i+1)·W (-1 if <= 0).

    So an evaluation at exactly 10 000 belongs to stage 0 (0–10k), one at 10 002 to stage 1.
    """
    if width <= 0:
        raise ValueError(f"stage width must be positive, got {width}")
    if step <= 0:
        return -1
    if float(step).is_integer():
        return int(-(-int(step) // width)) - 1
    return math.ceil(step / width) - 1


def stage_label(i: int, width: int) -> str:
    """Label of stage ``i``, the interval (i·W, (i+1)·W]: ``0–10k``, ``10–20k`` (W = 10 000)."""

    lo, hi = i * width, (i + 1) * width
    if width % 1000 == 0:
        return f"{lo // 1000}–{hi // 1000}k"
    return f"{lo}–{hi}"


def stage_means(
    steps: Any, values: Any, width: int, covered_until: float | None = None
) -> dict[int, float]:
    """Per-stage mean of one seed's evaluations, for the stages its evaluations cover.

    ``covered_until`` is the env step up to which the seed's evaluations are complete (default:
    its last evaluation); a stage (a, a + W] counts only if ``covered_until >= a + W``, so an
    unfinished run does not contribute a partial stage. NaN values are ignored.
    """
    s = np.asarray(steps, dtype=float).ravel()
    v = np.asarray(values, dtype=float).ravel()
    if s.shape != v.shape:
        raise ValueError("steps and values must have the same length")
    if s.size == 0:
        return {}
    until = float(np.nanmax(s)) if covered_until is None else float(covered_until)
    bins: dict[int, list[float]] = {}
    for step, val in zip(s, v, strict=True):
        i = stage_index(step, width)
        if i < 0 or not math.isfinite(val) or until < (i + 1) * width:
            continue
        bins.setdefault(i, []).append(float(val))
    return {i: float(np.mean(b)) for i, b in sorted(bins.items())}


#: Fewest seeds the top and the runner-up must each have before one is called best: with two
#: seeds a percentile-bootstrap interval is just their range, too little to rank on.
MIN_SEEDS_FOR_BEST = 3


def compare_best(
    summaries: dict[str, Summary], min_n: int = MIN_SEEDS_FOR_BEST
) -> tuple[str | None, str]:
    """(winner, verdict) among ``summaries`` (higher mean is better).

    verdict ``"best"``: the top mean's CI lower bound lies above the runner-up's CI upper bound,
    and both have at least ``min_n`` seeds; ``"tied"``: the intervals overlap; ``"tied (n<3)"``
    (with ``min_n`` = 3): the top or the runner-up has fewer seeds; ``"n/a"``: fewer than two
    entries. The winner is None unless the verdict is ``"best"``.
    """
    ranked = sorted(
        ((k, s) for k, s in summaries.items() if s.n > 0 and math.isfinite(s.mean)),
        key=lambda kv: kv[1].mean,
        reverse=True,
    )
    if len(ranked) < 2:
        return None, "n/a"
    (name, top), (_, second) = ranked[0], ranked[1]
    if min(top.n, second.n) < min_n:
        return None, f"tied (n<{min_n})"
    if math.isfinite(top.ci_low) and math.isfinite(second.ci_high) and top.ci_low > second.ci_high:
        return name, "best"
    return None, "tied"


# --------------------------------------------------------------------- several environments
def min_max_normalize(values: Any, low: float, high: float) -> np.ndarray:
    """(x − low) / (high − low); all ones when high == low (every run ties for best)."""
    x = np.asarray(values, dtype=float)
    if not high > low:
        return np.ones_like(x)
    return (x - low) / (high - low)


def _profile(samples: Sequence[np.ndarray], taus: np.ndarray, axis: int = -1) -> np.ndarray:
    """Mean over strata of the fraction of runs with score >= τ; τ on the first output axis."""
    fracs = [(np.expand_dims(np.moveaxis(a, axis, -1), -1) >= taus).mean(axis=-2) for a in samples]
    return np.moveaxis(np.mean(fracs, axis=0), -1, 0)


def performance_profile(scores_by_env: Sequence[Any], taus: Any) -> np.ndarray:
    """Performance profile: for each τ, the fraction of runs with normalised score >= τ
    (an empirical tail CDF), averaged over environments so each counts equally."""
    samples = [_finite(s) for s in scores_by_env]
    samples = [s for s in samples if s.size]
    t = np.asarray(taus, dtype=float)
    if not samples:
        return np.full(t.shape, np.nan)
    return _profile(samples, t)


def performance_profile_ci(
    scores_by_env: Sequence[Any], taus: Any, *, seed: int = SEED, n_resamples: int = 2000
) -> tuple[np.ndarray, np.ndarray]:
    """Stratified percentile-bootstrap band (runs resampled within each env) of the profile;
    NaN where some env has fewer than 2 runs."""
    samples = [_finite(s) for s in scores_by_env]
    t = np.asarray(taus, dtype=float)
    if not samples or any(s.size < 2 for s in samples):
        return np.full(t.shape, np.nan), np.full(t.shape, np.nan)

    def stat(*xs: np.ndarray, axis: int = -1) -> np.ndarray:
        return _profile(xs, t, axis=axis)

    res = _st().bootstrap(
        tuple(samples),
        stat,
        n_resamples=n_resamples,
        method=CI_METHOD,
        confidence_level=CONFIDENCE,
        paired=False,
        **_rng_kwargs(seed),
    )
    lo = np.asarray(res.confidence_interval.low, dtype=float).reshape(t.shape)
    hi = np.asarray(res.confidence_interval.high, dtype=float).reshape(t.shape)
    return lo, hi


def stratified_bootstrap_ci(
    samples: Sequence[Any],
    statistic: Callable[..., Any] | None = None,
    *,
    seed: int = SEED,
    n_resamples: int = N_RESAMPLES,
) -> tuple[float, float]:
    """Stratified percentile-bootstrap CI of ``statistic(*samples, axis=-1)`` (default: the
    mean over strata of each stratum's mean); (nan, nan) if a stratum has fewer than 2 runs."""
    xs = tuple(_finite(s) for s in samples)
    if not xs or any(x.size < 2 for x in xs):
        return math.nan, math.nan

    def mean_of_means(*a: np.ndarray, axis: int = -1) -> np.ndarray:
        return np.mean([np.mean(s, axis=axis) for s in a], axis=0)

    res = _st().bootstrap(
        xs,
        statistic or mean_of_means,
        n_resamples=n_resamples,
        method=CI_METHOD,
        confidence_level=CONFIDENCE,
        paired=False,
        **_rng_kwargs(seed),
    )
    return float(res.confidence_interval.low), float(res.confidence_interval.high)


# ------------------------------------------------- across environments: rliable's estimators
# rliable (Agarwal et al., "Deep RL at the Edge of the Statistical Precipice", NeurIPS 2021) is
# the reference implementation. It is not a dependency: rliable 1.2.0 installs with the pinned
# stack but fails on import (arch 7.2.0 with pandas 3.1: `deprecate_kwarg() missing ...
# 'new_arg_name'`), so the two estimators below follow its definitions with scipy.
def pooled_iqm(*samples: np.ndarray, axis: int = -1) -> np.ndarray:
    """IQM over every run of every stratum pooled (rliable ``aggregate_iqm`` on the (runs ×
    tasks) score matrix: 25 % trimmed from each end of all scores together)."""
    return np.asarray(_st().trim_mean(np.concatenate(samples, axis=axis), IQM_CUT, axis=axis))


def probability_of_improvement(*pairs: np.ndarray, axis: int = -1) -> np.ndarray:
    """P(X > Y) averaged over tasks: ``pairs`` = (x_1, y_1, x_2, y_2, ...), one (x, y) per task;
    per task the Mann–Whitney statistic over all (x_i, y_j) pairs, ties counting ½ (rliable
    ``probability_of_improvement``)."""
    if len(pairs) % 2:
        raise ValueError("probability_of_improvement takes (x, y) samples in pairs")
    per_task = []
    for x, y in zip(pairs[::2], pairs[1::2], strict=True):
        xa = np.expand_dims(np.moveaxis(np.asarray(x, float), axis, -1), -1)
        ya = np.expand_dims(np.moveaxis(np.asarray(y, float), axis, -1), -2)
        per_task.append(((xa > ya) + 0.5 * (xa == ya)).mean(axis=(-2, -1)))
    return np.mean(per_task, axis=0)


def stratified_interval(
    samples: Sequence[Any],
    statistic: Callable[..., Any],
    *,
    seed: int = SEED,
    n_resamples: int = N_RESAMPLES,
) -> tuple[float, float, float]:
    """(point, low, high) of ``statistic(*samples, axis=-1)`` with a stratified percentile
    bootstrap (each sample — a task's runs — resampled on its own, as rliable's
    ``StratifiedBootstrap``); no interval when a sample has fewer than 2 runs or all values
    agree."""
    xs = tuple(_finite(s) for s in samples)
    if not xs or any(x.size == 0 for x in xs):
        return math.nan, math.nan, math.nan
    point = float(statistic(*xs, axis=-1))
    if any(x.size < 2 for x in xs):
        return point, math.nan, math.nan
    if all(np.all(x == xs[0][0]) for x in xs):
        return point, point, point
    res = _st().bootstrap(
        xs,
        statistic,
        n_resamples=n_resamples,
        method=CI_METHOD,
        confidence_level=CONFIDENCE,
        paired=False,
        **_rng_kwargs(seed),
    )
    return point, float(res.confidence_interval.low), float(res.confidence_interval.high)
