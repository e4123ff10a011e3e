"""Fixed drop counts against a tuned one: does one self-tuning default replace tuning K?

``stqe report`` finds, in the runs it reads, every *drop family*: groups (labels) whose runs
share every config field but the drop count and the calibrator (same preset rule, N, outputs,
G, networks, steps, warm-up, evaluation, ...). In a family, the groups with the calibrator off
are *fixed-K* variants (``target.drop`` = K) and those with it on are *tuned* variants (STQE,
ACC-TQC, or a variant of theirs). Nothing depends on the labels. With at least two fixed-K
variants and one tuned variant the report adds (docs/report.md, "Fixed K against tuned K"):

* per env: each variant's score — the mean over a run's evaluations (the area under its
  learning curve per evaluation) — over seeds; the best and the worst fixed K (highest and
  lowest mean score); each tuned variant minus the best and minus the worst fixed K, paired on
  seeds, with the verdict rule of ``--pair`` (stqe/experiments/pairs.py). While a sweep is
  under way the fixed K can have different finished seeds: the best and the worst (and the
  normalisation below) are then chosen on the seeds every fixed K has finished;
* across envs: whether the best fixed K differs between envs (the premise of the question);
  each variant's normalised score — per env ``(x − worst) / (best − worst)`` with best and
  worst the fixed-K means, so the best fixed K scores 1 and the worst 0 — as the mean over envs
  per seed with a CI over seeds, and as the IQM over all (env, seed) scores with a stratified
  bootstrap CI; the best single fixed K (highest mean normalised score, one K for every env)
  and each tuned variant minus it, paired on seeds; and the probability of improvement
  P(tuned > fixed K) with a stratified CI. All of these use the seeds every variant has
  finished in every env, so the grid they read is balanced while a sweep fills it.

The best fixed K is picked on the same runs it is scored on: it is an oracle with hindsight,
an upper bound for anyone who must choose K before seeing the results. Only finished runs
count. Bias sign conventions do not enter here.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from stqe.experiments import stats
from stqe.experiments.formatting import _md_table, _mean_ci, _num
from stqe.experiments.pairs import verdict
from stqe.experiments.runs import Run, _algo_key, _envs, planned_by_group

#: Config fields that may differ inside a drop family (plus the whole calibrator section).
FREE_FIELDS = {
    ("", "algo"),
    ("target", "drop"),
    ("run", "seed"),
    ("run", "label"),
    ("run", "threads"),
    ("run", "device"),
    ("run", "plots"),
}
#: Target rules whose drop count a calibrator tunes.
DROP_RULES = ("mean_of_lowest", "truncated_quantiles")


def _family_key(cfg: dict[str, Any]) -> str:
    """Every config field a family shares, as one comparable string (fields a config.json
    lacks read as their defaults: runs.with_defaults, in load_run)."""
    parts = []
    for sec, body in sorted(cfg.items()):
        if sec == "calibrator":
            continue
        if not isinstance(body, dict):
            if ("", sec) not in FREE_FIELDS:
                parts.append(f"{sec}={body!r}")
            continue
        parts += [
            f"{sec}.{k}={v!r}" for k, v in sorted(body.items()) if (sec, k) not in FREE_FIELDS
        ]
    return ";".join(parts)


def _score(run: Run) -> float:
    """A run's score: the mean of its evaluation returns (area under the curve per eval)."""
    return float(np.mean(run.eval["return_mean"]))


def _finished(runs: Sequence[Run]) -> list[Run]:
    return [r for r in runs if r.finished and r.eval["env_step"].size]


def find_families(groups: dict[tuple[str, str], list[Run]]) -> list[dict[str, Any]]:
    """The drop families of ``groups``: ``{"fixed": {label: K}, "tuned": [labels]}``, each
    with at least two fixed-K labels and one tuned label in some env."""
    found: dict[tuple[str, ...], dict[str, Any]] = {}
    for env in _envs(groups):
        by_key: dict[str, dict[str, Any]] = {}
        for (label, e), runs in groups.items():
            cfg = runs[0].config if e == env and runs else {}
            rule = cfg.get("target", {}).get("rule") if cfg else None
            if rule not in DROP_RULES:
                continue
            fam = by_key.setdefault(_family_key(cfg), {"fixed": {}, "tuned": set()})
            if cfg.get("calibrator", {}).get("calibrate"):
                fam["tuned"].add(label)
            else:
                fam["fixed"][label] = float(cfg["target"]["drop"])
        for fam in by_key.values():
            if len(fam["fixed"]) < 2 or not fam["tuned"]:
                continue
            key = tuple(sorted(fam["fixed"]))
            merged = found.setdefault(key, {"fixed": dict(fam["fixed"]), "tuned": set()})
            merged["tuned"] |= fam["tuned"]
    out = []
    for fam in found.values():
        fixed = dict(sorted(fam["fixed"].items(), key=lambda kv: (kv[1], kv[0])))
        out.append({"fixed": fixed, "tuned": sorted(fam["tuned"], key=_algo_key)})
    return out


def _shared_seeds(*by_seed: dict[Any, Any]) -> list[Any]:
    """The seeds that every one of ``by_seed`` (seed -> value) has, sorted."""
    return sorted(set.intersection(*(set(d) for d in by_seed)), key=str)


def _paired(a: dict[Any, float], b: dict[Any, float], la: str, lb: str) -> dict[str, Any]:
    """A − B over the seeds both have: summary, t-test p, how often A is ahead, verdict."""
    seeds = _shared_seeds(a, b)
    diffs = [a[s] - b[s] for s in seeds]
    s = stats.summarize(diffs)
    t_p = stats.t_test_p(diffs)
    t_lo, t_hi = stats.t_interval(diffs)
    return {
        "seeds": seeds,
        "diff": s.to_dict(),
        "t_interval": [t_lo, t_hi],
        "a_ahead": sum(d > 0 for d in diffs),
        "t_test_p": t_p,
        "verdict": verdict(s, la, lb, t_p),
    }


def undecided(p: dict[str, Any], mid: float) -> bool | None:
    """Whether more seeds could change what a tuned-vs-fixed comparison says: its paired t
    interval holds both 0 and ``mid``, the midpoint between the best and the worst fixed K
    (−gap/2 against the best, +gap/2 against the worst), so the data cannot tell whether the
    tuned variant is nearer the best K or nearer the worst. None with fewer than 2 pairs."""
    lo, hi = p["t_interval"]
    if not (math.isfinite(lo) and math.isfinite(hi)):
        return None
    return lo <= min(0.0, mid) and hi >= max(0.0, mid)


def env_table(
    fam: dict[str, Any], env: str, groups: dict[tuple[str, str], list[Run]]
) -> dict[str, Any] | None:
    """One env of a family (see the module); None when the env has none of its runs."""
    labels = [*fam["fixed"], *fam["tuned"]]
    per: dict[str, dict[Any, float]] = {}
    finals: dict[str, list[float]] = {}
    for label in labels:
        done = _finished(groups.get((label, env), []))
        per[label] = {r.seed: _score(r) for r in done}
        finals[label] = [float(r.eval["return_mean"][-1]) for r in done]
    if not any(per.values()):
        return None
    variants = {
        label: {
            "drop": fam["fixed"].get(label),
            "tuned": label in fam["tuned"],
            "n_runs": len(groups.get((label, env), [])),
            "score": stats.summarize(list(per[label].values())).to_dict(),
            "final": stats.summarize(finals[label]).to_dict(),
            "seeds": [{"seed": s, "score": v} for s, v in per[label].items()],
        }
        for label in labels
    }
    missing = [k for k in fam["fixed"] if not per[k]]
    out: dict[str, Any] = {"variants": variants, "missing_fixed": missing}
    if missing:
        return out
    # Choose on the seeds every fixed K has finished, so that a K with an extra (lucky or
    # unlucky) seed is not ranked against one seed of another while a sweep is under way.
    # With no seed shared by every fixed K, each K's own finished seeds.
    common = _shared_seeds(*(per[k] for k in fam["fixed"]))
    means = {k: float(np.mean([per[k][s] for s in common or per[k]])) for k in fam["fixed"]}
    best = max(means, key=lambda k: means[k])
    worst = min(means, key=lambda k: means[k])
    lo, hi = means[worst], means[best]
    out.update(best=best, worst=worst, best_mean=hi, worst_mean=lo, gap=hi - lo)
    out["choice_seeds"] = common
    out["uneven"] = any(len(per[k]) > len(common) for k in fam["fixed"])
    for label in labels:
        norm = {s: float(stats.min_max_normalize(v, lo, hi)) for s, v in per[label].items()}
        variants[label]["normalized"] = stats.summarize(list(norm.values())).to_dict()
        variants[label]["normalized_seeds"] = norm
    out["tuned"] = {
        t: {
            "vs_best": _paired(per[t], per[best], t, best),
            "vs_worst": _paired(per[t], per[worst], t, worst),
        }
        for t in fam["tuned"]
    }
    for d in out["tuned"].values():
        d["vs_best"]["undecided"] = undecided(d["vs_best"], -(hi - lo) / 2)
        d["vs_worst"]["undecided"] = undecided(d["vs_worst"], (hi - lo) / 2)
        for p in (d["vs_best"], d["vs_worst"]):
            p["seeds_to_decide"] = seeds_to_decide(p, hi - lo)
    return out


def seeds_to_decide(p: dict[str, Any], gap: float) -> int | None:
    """How many paired seeds make a comparison's t interval, at the SD its differences have
    now, narrower than ``gap`` / 2, the distance from 0 to the best-worst midpoint, so that it
    can no longer hold both (:func:`undecided` is then False whatever the mean). A projection
    from the seeds at hand; None with fewer than 2 pairs or no gap."""
    diffs = p["diff"]["values"]
    if len(diffs) < 2:
        return None
    return stats.seeds_for_width(float(np.std(diffs, ddof=1)), gap / 2)


def across_envs(fam: dict[str, Any], envs: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """The family over the envs where every fixed K has finished runs (see the module)."""
    full = {e: t for e, t in envs.items() if "best" in t}
    best = {e: t["best"] for e, t in full.items()}
    out: dict[str, Any] = {
        "envs": sorted(full),
        "best_by_env": best,
        "winner_differs": len(set(best.values())) > 1 if len(best) > 1 else None,
        "variants": {},
        "improvement": {},
    }
    if not full:
        return out
    labels = [*fam["fixed"], *fam["tuned"]]
    norms = {
        label: [full[e]["variants"][label].get("normalized_seeds", {}) for e in full]
        for label in labels
    }
    present = {label: norms[label] for label in labels if all(norms[label])}
    seeds, left_out = _balanced(present, list(full))
    out.update(seeds=seeds, left_out=left_out)
    kept = set(seeds)  # empty: no seed is shared by all, each variant keeps its own
    for label, by_env in present.items():
        norm = [{s: v for s, v in n.items() if not kept or s in kept} for n in by_env]
        common = _shared_seeds(*norm)
        per_seed = [float(np.mean([n[s] for n in norm])) for s in common]
        point, lo, hi = stats.stratified_interval(
            [list(n.values()) for n in norm], stats.pooled_iqm
        )
        out["variants"][label] = {
            "mean_normalized": stats.summarize(per_seed).to_dict(),
            "mean_normalized_by_seed": dict(zip(common, per_seed, strict=True)),
            "iqm_normalized": {"point": point, "ci_low": lo, "ci_high": hi},
        }
    out["single"] = _best_single(fam, out["variants"])
    for t in fam["tuned"]:
        row = {}
        for f in fam["fixed"]:
            samples: list[list[float]] = []
            for e in full:
                for label in (t, f):
                    samples.append(
                        [
                            s["score"]
                            for s in full[e]["variants"][label]["seeds"]
                            if not kept or s["seed"] in kept
                        ]
                    )
            if all(samples):
                point, lo, hi = stats.stratified_interval(samples, stats.probability_of_improvement)
                row[f] = {"point": point, "ci_low": lo, "ci_high": hi}
        out["improvement"][t] = row
    return out


def _balanced(
    norms: dict[str, list[dict[Any, float]]], envs: Sequence[str]
) -> tuple[list[Any], dict[str, list[Any]]]:
    """The seeds that every variant of ``norms`` (label -> per env in ``envs`` order, seed ->
    normalised score) has finished in every env, and per env the finished seeds this leaves
    out. The across-env figures use these seeds only, so that while a sweep fills the grid no
    env or variant weighs more for having more finished seeds (rliable's score matrices are
    runs × tasks, one row per seed). No seeds (and nothing left out) when none is shared by
    all; each variant then uses its own."""
    if not norms:
        return [], {}
    seeds = _shared_seeds(*(n for by_env in norms.values() for n in by_env))
    left_out: dict[str, list[Any]] = {}
    for i, env in enumerate(envs):
        extra = set().union(*(by_env[i] for by_env in norms.values())) - set(seeds)
        if seeds and extra:
            left_out[env] = sorted(extra, key=str)
    return seeds, left_out


def _best_single(fam: dict[str, Any], variants: dict[str, Any]) -> dict[str, Any] | None:
    """The one fixed K a user would keep for every env, picked with hindsight: the highest
    mean normalised score over envs. Each tuned variant minus it, paired on seeds (per seed
    the mean normalised score over envs). None when no fixed K has a mean normalised score.

    Several fixed K can share the top exactly: with two envs, a K that is best on one and
    worst on the other scores 0.5, as does the K with the mirror image. ``tied`` then names
    them all (in the family's order; ``label`` is the first) and ``vs[k][t]`` pairs each
    tuned variant ``t`` with every one of them, so no tie is broken silently."""
    means = {
        f: variants[f]["mean_normalized"]["mean"]
        for f in fam["fixed"]
        if f in variants and math.isfinite(variants[f]["mean_normalized"]["mean"])
    }
    if not means:
        return None
    top = max(means.values())
    tied = [f for f in means if math.isclose(means[f], top, rel_tol=1e-9, abs_tol=1e-12)]
    vs = {
        k: {
            t: _paired(
                variants[t]["mean_normalized_by_seed"], variants[k]["mean_normalized_by_seed"], t, k
            )
            for t in fam["tuned"]
            if t in variants
        }
        for k in tied
    }
    return {"label": tied[0], "mean_normalized": means[tied[0]], "tied": tied, "vs": vs}


def drop_sweep(groups: dict[tuple[str, str], list[Run]]) -> list[dict[str, Any]]:
    """Every drop family of ``groups`` with its per-env and across-env tables (report.json's
    ``drop_sweep``)."""
    out = []
    for fam in find_families(groups):
        envs = {}
        for env in _envs(groups):
            t = env_table(fam, env, groups)
            if t is not None:
                envs[env] = t
        out.append({**fam, "envs": envs, "across": across_envs(fam, envs)})
    return out


# ================================================================================== markdown
def _k(fam: dict[str, Any], label: str) -> str:
    k = fam["fixed"].get(label)
    return label if k is None else f"{label} (K = {k:g})"


def _interval(d: dict[str, Any], digits: int = 2) -> str:
    point = d.get("point")
    if point is None or not math.isfinite(point):  # a point of 0.0 is a value, not a blank
        return "—"
    if not math.isfinite(d["ci_low"]):
        return f"{_num(d['point'], digits)} (n<2)"
    return f"{_num(d['point'], digits)} [{_num(d['ci_low'], digits)}, {_num(d['ci_high'], digits)}]"


def _summ(s: dict[str, Any], digits: int = 1, signed: bool = False) -> str:
    if s["n"] == 0:
        return "—"
    fmt = f"+.{digits}f" if signed else f".{digits}f"
    return f"{_mean_ci(s, fmt)}, n={s['n']}"


def _not_started(fam: dict[str, Any], planned: Sequence[dict[str, Any]]) -> list[str]:
    """A line naming the runs a sweep plans in the family's envs that have no results yet
    (runs.planned_runs): the best and worst fixed K are chosen without them."""
    todo = planned_by_group(p for p in planned if p["env"] in fam["envs"])
    if not todo:
        return []
    runs = "; ".join(
        f"{label} on {env} (seed{'s' if len(seeds) > 1 else ''} {', '.join(map(str, seeds))})"
        for (_, label, env), seeds in todo.items()
    )
    return [
        f"Planned by a sweep in these envs, no results yet: {runs}. The best and the worst "
        "fixed K below are chosen among the fixed K with finished runs, and may change as the "
        "rest finish.",
        "",
    ]


def _uneven(fam: dict[str, Any]) -> list[str]:
    """A line naming the envs whose fixed K have different finished seeds, and the seeds
    the best and the worst fixed K (and the normalisation) were chosen on there."""
    parts = []
    for env, t in fam["envs"].items():
        if not t.get("uneven"):
            continue
        seeds = t["choice_seeds"]
        if seeds:
            word = "seed" if len(seeds) == 1 else "seeds"
            parts.append(f"{env} on {word} {', '.join(map(str, seeds))}")
        else:
            parts.append(f"{env} on each fixed K's own seeds (none is shared by all)")
    if not parts:
        return []
    return [
        "The fixed K have different finished seeds, so the best and the worst fixed K and the "
        f"normalisation are chosen on the seeds every fixed K has finished: {'; '.join(parts)}. "
        "The score column averages each variant's own finished seeds, so a fixed K's mean "
        "normalised score there need not be 1 or 0.",
        "",
    ]


def markdown(families: list[dict[str, Any]], planned: Sequence[dict[str, Any]] = ()) -> list[str]:
    """report.md's section "Fixed K against tuned K" (nothing without a drop family);
    ``planned``: the runs a sweep plans without results yet (runs.planned_runs)."""
    lines: list[str] = []
    for fam in families:
        fixed = ", ".join(_k(fam, k) for k in fam["fixed"])
        lines += [
            "## Fixed K against tuned K",
            "",
            f"Fixed drop counts: {fixed}; tuned: {', '.join(fam['tuned'])} (every other config "
            "field equal). Score of a run: the mean of its evaluation returns (area under the "
            "curve per evaluation); finished runs only. Normalised score per env: (x − worst "
            "fixed K) / (best fixed K − worst fixed K), so the best fixed K scores 1 and the "
            "worst 0. The best fixed K is chosen on these same runs (an oracle with hindsight). "
            "Verdicts: the `--pair` rule (interval excludes 0 and paired t-test p < 0.05, at "
            "least 3 pairs).",
            "",
            *_not_started(fam, planned),
            *_uneven(fam),
        ]
        rows = []
        for env, t in fam["envs"].items():
            for label, v in t["variants"].items():
                mark = ""
                if t.get("best") == label:
                    mark = " **best K**"
                elif t.get("worst") == label:
                    mark = " worst K"
                norm = v.get("normalized")
                rows.append(
                    [
                        env,
                        _k(fam, label) + mark,
                        _summ(v["score"]),
                        _summ(v["final"]),
                        _summ(norm, 2) if norm else "—",
                    ]
                )
        head = ["env", "variant", "score (mean over evals)", "final return", "normalised"]
        lines += _table(head, rows)
        rows, judged = [], []
        for env, t in fam["envs"].items():
            if "best" not in t:
                missing = ", ".join(t["missing_fixed"])
                rows.append([env, "—", f"no finished run of {missing} yet", "", "", ""])
                continue
            for tl, d in t["tuned"].items():
                for which in ("vs_best", "vs_worst"):
                    other = t["best" if which == "vs_best" else "worst"]
                    p = d[which]
                    rows.append([env, f"{tl} − {other}", *_pair_cells(p), _t_cell(p)])
                    n = p["seeds_to_decide"]
                    need = f"; {n} seeds" if n is not None else ""
                    judged.append((f"{env} ({tl} − {other}{need})", p["undecided"]))
        head = ["env", "difference", "mean [95 % CI], n", "tuned ahead", "verdict", "t interval"]
        lines += [
            "Tuned against the best and the worst fixed K, paired on seeds (score units; the "
            "t interval is the paired t-test's 95 % interval, honest at 3 seeds where the "
            "bootstrap's is too narrow):",
            "",
            *_table(head, rows),
            *_more_seeds(judged),
        ]
        lines += _across_markdown(fam)
    return lines


def _pair_cells(p: dict[str, Any], digits: int = 1) -> list[str]:
    """A paired difference's cells (:func:`_paired`): mean [CI], n; tuned ahead; verdict."""
    return [
        _summ(p["diff"], digits, signed=True),
        f"{p['a_ahead']}/{len(p['seeds'])}",
        f"{p['verdict']} (t-test p {_num(p['t_test_p'], 3)})",
    ]


def _t_cell(p: dict[str, Any]) -> str:
    if p["undecided"] is None:  # no t interval with fewer than 2 pairs
        return "—"
    lo, hi = p["t_interval"]
    return f"[{lo:+.1f}, {hi:+.1f}]" + (" undecided" if p["undecided"] else "")


def _more_seeds(judged: Sequence[tuple[str, bool | None]]) -> list[str]:
    """The sentence on which comparisons more seeds could change; ``judged``: (comparison,
    :func:`undecided`) for every tuned-vs-fixed comparison."""
    open_ = [name for name, u in judged if u]
    rule = (
        "undecided means that the t interval holds both 0 and the midpoint between the best "
        "and the worst fixed K, so the seeds cannot tell whether the tuned variant is nearer "
        "the best K or the worst"
    )
    need = (
        "; n seeds: at the present SD of the paired differences, the t interval is narrower "
        "than the distance from 0 to that midpoint from n paired seeds on, so it can no longer "
        "hold both (a projection from the seeds at hand)"
    )
    if all(u is None for _, u in judged):
        return ["No comparison has 2 or more paired seeds yet, so none is decided.", ""]
    if not open_:
        return [f"No comparison with 2 or more seeds is undecided ({rule}).", ""]
    return [f"Undecided, so more seeds could decide: {', '.join(open_)} ({rule}{need}).", ""]


def _across_markdown(fam: dict[str, Any]) -> list[str]:
    a = fam["across"]
    if not a["envs"]:
        return ["No env has finished runs of every fixed K yet.", ""]
    best = "; ".join(f"{e}: {_k(fam, k)}" for e, k in a["best_by_env"].items())
    if a["winner_differs"] is None:
        premise = (
            "only one env has finished runs of the fixed K, so whether the best K differs "
            "between envs is not known yet"
        )
    elif a["winner_differs"]:
        premise = "the best fixed K differs between envs (the premise of the question holds)"
    else:
        premise = (
            "the best fixed K is the same in every env: the premise that K must be tuned per "
            "task does not hold on these envs"
        )
    lines = [f"Best fixed K per env: {best} — {premise}.", ""]
    rows = []
    for label, v in a["variants"].items():
        mn = v["mean_normalized"]
        rows.append([_k(fam, label), _summ(mn, 2), _interval(v["iqm_normalized"])])
    lines += _balance_line(a)
    lines += [
        f"Across {len(a['envs'])} env(s) ({', '.join(a['envs'])}): mean normalised score per "
        "seed over envs (CI over seeds), and the IQM of all (env, seed) normalised scores "
        "(stratified bootstrap CI, runs resampled within each env):",
        "",
        *_table(
            ["variant", "mean normalised [95 % CI], n seeds", "IQM normalised [95 % CI]"], rows
        ),
    ]
    lines += _single_markdown(fam)
    for t, row in a["improvement"].items():
        cells = [f"{_k(fam, f)}: {_interval(d)}" for f, d in row.items()]
        if not cells:  # a tuned variant with no finished run yet: nothing to say
            continue
        lines += [
            f"Probability of improvement P({t} > fixed K), averaged over envs, stratified "
            f"bootstrap 95 % CI: {'; '.join(cells)}.",
            "",
        ]
    for t in fam["tuned"]:
        v = a["variants"].get(t)
        if v is None or v["mean_normalized"]["n"] == 0:
            continue
        m = v["mean_normalized"]
        to_best, to_worst = m["mean"] - 1, m["mean"]
        lines += [
            f"In one line: {t} scores {_mean_ci(m, '.2f')} on the scale where the "
            f"per-env best fixed K is 1 and the worst 0: {_gap(to_best)} the best K chosen "
            f"with hindsight, and {_gap(to_worst, 'of it ')} a wrongly chosen K.",
            "",
        ]
    return lines


def _balance_line(a: dict[str, Any]) -> list[str]:
    """A line naming the seeds the across-env figures use, when finished seeds are left out
    (or when no seed is shared and each variant uses its own); nothing on a balanced grid."""
    seeds, left = a["seeds"], a["left_out"]
    if not a["variants"] or (seeds and not left):
        return []
    if not seeds:
        return [
            "No seed is finished by every variant in every env yet, so each variant's "
            "across-env figures use its own seeds shared over the envs.",
            "",
        ]
    word = "seed" if len(seeds) == 1 else "seeds"
    out = "; ".join(
        f"{e} seed{'s' if len(v) > 1 else ''} {', '.join(map(str, v))}" for e, v in left.items()
    )
    return [
        f"The across-env figures below (normalised scores, IQM, the best single K, the "
        f"probability of improvement) use the {word} that every variant has finished in every "
        f"env, {', '.join(map(str, seeds))}, so that no env or variant weighs more for having "
        f"more finished seeds. Left out until the rest catch up: {out}.",
        "",
    ]


def _gap(x: float, of: str = "of the best-to-worst gap ") -> str:
    """``x`` gaps as words with its side: "0.24 of the best-to-worst gap above"."""
    return f"{abs(x):.2f} {of}{'above' if x >= 0 else 'below'}"


def _single_markdown(fam: dict[str, Any]) -> list[str]:
    """The best single fixed K over envs against each tuned variant (only with 2+ envs: with
    one env it is the best K of that env, already in the table above)."""
    single = fam["across"].get("single")
    if single is None or len(fam["across"]["envs"]) < 2:
        return []
    tied = single["tied"]
    if len(tied) > 1:
        which = (
            f"{', '.join(_k(fam, k) for k in tied[:-1])} and {_k(fam, tied[-1])}, tied at mean "
            f"normalised score {single['mean_normalized']:.2f} (no one K is best)"
        )
    else:
        which = f"{_k(fam, tied[0])}, mean normalised score {single['mean_normalized']:.2f}"
    head = (
        "Best single fixed K over these envs (one K kept for every env, chosen with "
        f"hindsight): {which}."
    )
    rows = [
        [f"{t} − {k}", *_pair_cells(p, 2)]
        for k, by_tuned in single["vs"].items()
        for t, p in by_tuned.items()
        if p["seeds"]
    ]
    if not rows:
        return [head, ""]
    return [
        f"{head} Each tuned variant minus {'each of them' if len(tied) > 1 else 'it'}, "
        "paired on seeds (normalised units):",
        "",
        *_table(["difference", "mean [95 % CI], n seeds", "tuned ahead", "verdict"], rows),
    ]


def _table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> list[str]:
    return [*_md_table(header, rows), ""]
