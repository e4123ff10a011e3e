"""Paired differences between two algorithms by stage: ``stqe report --pair A:B``.

Runs of two algorithms with the same seed share their env's initial states, their warm-up
actions and their evaluation start states (``stqe/seeding.py``): common random numbers. So the
per-seed difference of their stage means, A(s) − B(s), removes the between-seed spread that
widens the two separate intervals of Table 1, and answers "is A better than B at this stage?"
more sharply. Per stage: the mean of the per-seed differences with its 95 % percentile bootstrap
interval (the same estimator as Table 1, ``stats.summarize``), the number of paired seeds, in
how many of them A is ahead, and two small-sample tests of "no difference": the exact two-sided
sign test and the two-sided paired t-test (``stats.sign_test_p``, ``stats.t_test_p``).

A verdict needs at least ``stats.MIN_SEEDS_FOR_BEST`` pairs, a bootstrap interval that excludes 0
*and* a paired t-test p below ``ALPHA``. The second condition is there because the percentile
bootstrap is too narrow with few seeds: over n values its interval is roughly mean ± 1.96·s/√n
shrunk by √((n − 1)/n), where Student's t with n − 1 degrees of freedom asks for ± 2.78·s/√n at
n = 5 (the bootstrap's plug-in standard error; Efron & Tibshirani, *An Introduction to the
Bootstrap*, 1993), so with 4–5 seeds the bootstrap alone calls differences "better" that a
t-test does not. The sign test assumes nothing about the shape of the differences
but cannot reach p < 0.05 with fewer than 6 pairs (5 of 5 gives p = 0.0625); it is shown, not
used in the verdict.

Reads only the stage table (``tables.stage_table``) built from run directories.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

from stqe.errors import StqeError
from stqe.experiments import stats
from stqe.experiments.formatting import _mean_ci


def parse_pairs(values: Sequence[str] | None) -> list[tuple[str, str]]:
    """``--pair A:B`` values as (A, B) tuples; a clear error for anything else."""
    pairs: list[tuple[str, str]] = []
    for v in values or []:
        a, sep, b = v.partition(":")
        a, b = a.strip(), b.strip()
        if not sep or not a or not b or ":" in b:
            raise StqeError(f"--pair {v!r}: give two group names as A:B, e.g. stqe:aqe")
        if a == b:
            raise StqeError(f"--pair {v!r}: the two groups must differ")
        if (a, b) not in pairs:
            pairs.append((a, b))
    return pairs


#: Two-sided level of the paired t-test a verdict needs (see the module docstring).
ALPHA = 0.05


def verdict(
    s: stats.Summary,
    a: str,
    b: str,
    t_p: float,
    min_n: int = stats.MIN_SEEDS_FOR_BEST,
) -> str:
    """ "A better" / "B better" when the interval of A − B excludes 0 and the paired t-test's
    ``t_p`` < ``ALPHA``, else "tied"; "tied (n<3)" with fewer than ``min_n`` pairs."""
    if s.n < min_n:
        return f"tied (n<{min_n})"
    if not t_p < ALPHA:
        return "tied"
    if s.ci_low > 0:
        return f"{a} better"
    if s.ci_high < 0:
        return f"{b} better"
    return "tied"


def paired_table(envs: dict[str, Any], pairs: Sequence[tuple[str, str]]) -> list[dict[str, Any]]:
    """Per requested pair and env that has both groups: one row per stage (see the module). A
    pair naming a group without runs gets one entry with ``missing`` (a study that has not
    started B yet), so the same command works before and after."""
    known = sorted({a for t in envs.values() for a in t["algos"]})
    out: list[dict[str, Any]] = []
    for a, b in pairs:
        missing = [g for g in (a, b) if g not in known]
        if missing:  # e.g. a study whose runs of B have not started yet: said, not fatal
            out.append({"a": a, "b": b, "missing": missing, "groups": known})
            continue
        for env, t in envs.items():
            if a not in t["algos"] or b not in t["algos"]:
                continue
            rows = []
            for row in t["stages"]:
                va = {s["seed"]: s["value"] for s in row["cells"][a]["seeds"]}
                vb = {s["seed"]: s["value"] for s in row["cells"][b]["seeds"]}
                seeds = sorted(set(va) & set(vb), key=str)
                diffs = [va[s] - vb[s] for s in seeds]
                s = stats.summarize(diffs)
                t_p = stats.t_test_p(diffs)
                rows.append(
                    {
                        "stage": row["stage"],
                        "label": row["label"],
                        "seeds": seeds,
                        "diff": s.to_dict(),
                        "a_ahead": sum(d > 0 for d in diffs),
                        "sign_test_p": stats.sign_test_p(diffs),
                        "t_test_p": t_p,
                        "verdict": verdict(s, a, b, t_p),
                    }
                )
            out.append({"a": a, "b": b, "env": env, "stages": rows})
    return out


def markdown(table: list[dict[str, Any]], ci_text: str) -> list[str]:
    """The report.md section (empty when no pair was asked for)."""
    if not table:
        return []
    most = max((len(r["seeds"]) for p in table for r in p.get("stages", [])), default=0)
    floor = (
        f"with the most pairs here, {most}, it cannot go below {min(1.0, 2 * 0.5**most):.3g}"
        if most
        else "it needs at least one pair"
    )
    lines = [
        "## Paired differences by stage (same seeds)",
        "",
        "*A − B of the per-seed stage means, over the seeds both groups cover in the stage. Runs "
        "with the same seed share their initial states, warm-up actions and evaluation start "
        "states, so the per-seed difference removes the spread between seeds. Mean difference "
        f"[95 % CI] ({ci_text}); > 0: A is ahead. p: two-sided exact sign test "
        f"(scipy.stats.binomtest; {floor}) and paired t-test "
        "(scipy.stats.ttest_1samp) of no difference. A verdict needs at least "
        f"{stats.MIN_SEEDS_FOR_BEST} paired seeds, the interval to exclude 0 and the t-test "
        f"p < {ALPHA:g} (the percentile bootstrap alone is too narrow with few seeds); it says "
        "the difference is unlikely to be 0, not that it matters: weigh it against Table 1's "
        "stage means.*",
        "",
    ]
    for p in table:
        if p.get("missing"):
            names = ", ".join(f"'{g}'" for g in p["missing"])
            lines += [
                f"**{p['a']} − {p['b']}**: no runs of {names} in this report (its groups: "
                f"{', '.join(p['groups'])}).",
                "",
            ]
            continue
        if not any(r["diff"]["n"] for r in p["stages"]):
            lines += [
                f"**{p['a']} − {p['b']}, {p['env']}**: no stage is covered by the same seed in "
                "both groups yet.",
                "",
            ]
            continue
        lines += [f"**{p['a']} − {p['b']}, {p['env']}**", ""]
        lines += [
            f"| stage | {p['a']} − {p['b']} [95 % CI] | paired seeds | {p['a']} ahead in | "
            "sign test p | t-test p | verdict |",
            "|---|---|---|---|---|---|---|",
        ]
        for r in p["stages"]:
            d = r["diff"]
            cell = "—" if d["n"] == 0 else _mean_ci(d, "+.1f")
            lines.append(
                f"| {r['label']} | {cell} | {d['n']} | {r['a_ahead']}/{d['n']} | "
                f"{_p(r['sign_test_p'])} | {_p(r['t_test_p'])} | {r['verdict']} |"
            )
        lines.append("")
    return lines


def _p(v: float | None) -> str:
    """A p-value cell: 3 significant digits, "<0.001" below that, "—" when undefined."""
    if v is None or not math.isfinite(v):
        return "—"
    return "<0.001" if v < 0.001 else f"{v:.3g}"
