"""README's result tables are the committed runs' and reports' numbers.

The robustness tables ("Does STQE replace tuning K?"):
Each row of a per-run table is checked against its run directory's eval.csv: the evaluation
returns, the final return, the score (the mean over evaluations), the per-seed normalised score
(that seed's best fixed K = 1, worst = 0) and the bias probe at the last evaluation. Every
finished run of the study must have its row, so a run committed without one fails here.
Phase 1's per-env and across-env summary tables (now in docs/robustness.md, the study's record)
are checked cell by cell against the phase-1 report's report.json (its drop sweep).
The seed study's Table 1 is checked cell by cell against its report's stage table.
"""

from __future__ import annotations

import csv
import json
import re
from pathlib import Path

import pytest

from stqe.experiments.formatting import fnum
from stqe.experiments.spec_toml import read_toml

ROOT = Path(__file__).resolve().parents[1]
STUDY = read_toml(ROOT / "experiments/robustness.toml")
RUNS = [ROOT / STUDY["out"], *(ROOT / r for r in STUDY.get("reuse", []))]
HEADER = ["seed", "evaluations at 5k, 10k, …, 50k", "final", "score", "normalised", "probe"]
SECTION = "### Does STQE replace tuning K?"


def _num(x: float, fmt: str) -> str:
    """A figure as the README writes it: a typographic minus, e.g. ``−0.011``, and no negative
    zero (a return of −0.3 reads "0", as in the report's tables)."""
    return fnum(x, fmt).replace("-", "−")


def _section_text(heading: str, doc: str = "README.md") -> str:
    """``doc``'s text under ``heading``, to the next heading of its level."""
    text = (ROOT / doc).read_text(encoding="utf-8")
    start = text.index(heading) + len(heading)
    end = text.find("\n" + heading.split(" ")[0] + " ", start)
    return text[start : end if end >= 0 else len(text)]


def _cells(line: str) -> list[str]:
    """The cells of one markdown table row."""
    return [c.strip() for c in line.strip().strip("|").split("|")]


def _rows() -> list[tuple[str, str, list[str]]]:
    """(env, label, cells after the first) of every per-run table row in the section."""
    rows, env = [], None
    for line in _section_text(SECTION).splitlines():
        cells = _cells(line) if line.startswith("|") else []
        if not cells:
            env = None
        elif cells[1:] == HEADER and re.fullmatch(r"[A-Za-z0-9]+-v\d+", cells[0]):
            env = cells[0]
        elif env and not set(cells[0]) <= set("-: "):
            label = re.match(r"`([^`]+)`", cells[0])
            assert label, f"README {env} row without a `label`: {line}"
            rows.append((env, label.group(1), cells[1:]))
    return rows


def _run(label: str, env: str, seed: int) -> Path | None:
    for root in RUNS:
        d = root / label / env / f"s{seed}"
        if (d / "eval.csv").exists():
            return d
    return None


def _finished(d: Path | None) -> bool:
    if d is None or not (d / "status.json").exists():
        return False
    return json.loads((d / "status.json").read_text())["status"] == "finished"


def _returns(d: Path) -> list[dict[str, str]]:
    with (d / "eval.csv").open(newline="") as f:
        return list(csv.DictReader(f))


def _score(d: Path) -> float:
    rows = _returns(d)
    return sum(float(r["return_mean"]) for r in rows) / len(rows)


def _section_of(label: str) -> dict:
    return STUDY.get("variants", {}).get(label) or STUDY.get("algos", {}).get(label, {})


FIXED = sorted(k for k, v in STUDY.get("variants", {}).items() if v.get("algo") == "aqe")
ROWS = _rows()


def test_the_tables_are_found() -> None:
    envs = {env for env, _, _ in ROWS}
    assert {"Hopper-v5", "HalfCheetah-v5"} <= envs and len(ROWS) >= 10
    assert FIXED == ["aqe-k0", "aqe-k2", "aqe-k5"]


@pytest.mark.parametrize(
    ("env", "label", "cells"), ROWS, ids=[f"{e}-{lb}-s{c[0]}" for e, lb, c in ROWS]
)
def test_a_row_is_its_runs_numbers(env: str, label: str, cells: list[str]) -> None:
    seed = int(cells[0])
    d = _run(label, env, seed)
    assert _finished(d), f"README lists {label} {env} s{seed}, which is not a finished run"
    rows = _returns(d)
    returns = [float(r["return_mean"]) for r in rows]
    score = _score(d)
    assert cells[1] == " ".join(_num(x, ".0f") for x in returns)
    assert cells[2] == _num(returns[-1], ".1f")
    assert cells[3] == _num(score, ".1f")
    assert cells[5] == _num(float(rows[-1]["bias_mean"]), "+.3f")
    fixed = {k: _run(k, env, seed) for k in FIXED}
    same_g = _section_of(label).get("utd") == _section_of(FIXED[0]).get("utd")
    if not cells[4]:
        assert not same_g or not all(map(_finished, fixed.values())), (
            f"{label} {env} s{seed}: every fixed K of this seed is finished, fill in the score"
        )
        return
    assert all(map(_finished, fixed.values())), f"{label} {env} s{seed}: a fixed K is unfinished"
    by_k = {k: _score(v) for k, v in fixed.items()}
    best, worst = max(by_k.values()), min(by_k.values())
    assert cells[4] == _num((score - worst) / (best - worst), ".2f")


def test_every_finished_run_of_the_study_has_its_row() -> None:
    listed = {(env, label, int(c[0])) for env, label, c in ROWS}
    out = ROOT / STUDY["out"]
    finished = {
        (s.parent.parent.name, s.parent.parent.parent.name, int(s.parent.name[1:]))
        for s in out.glob("*/*/s*/status.json")
        if _finished(s.parent)
    }
    assert finished, "no finished run of the study found"
    assert finished <= listed, f"finished runs missing from README: {sorted(finished - listed)}"


SEED_STUDY = ROOT / "benchmarks/results/seed_study/report.md"


def _rows_under(text: str, header: str) -> tuple[list[str], list[list[str]]]:
    """The header cells and the row cells of the markdown table whose header starts so."""
    start = text.index("\n" + header) + 1
    lines = text[start:].splitlines()
    rows = []
    for line in lines[2:]:
        if not line.startswith("|"):
            break
        rows.append(_cells(line))
    return _cells(lines[0]), rows


def _table(text: str, header: str) -> dict[str, list[str]]:
    """The rows (first cell -> the other cells) of the markdown table under ``header``."""
    return {cells[0]: cells[1:] for cells in _rows_under(text, header)[1]}


def test_the_seed_study_table_is_its_reports_stage_table() -> None:
    """README's Table 1 cells ("m [lo, hi] (n=k)") are the report's ("m [lo, hi], IQM x, n=k")."""
    readme = _table(_section_text("### The seed study (Table 1)"), "| stage | SAC | REDQ |")
    report = _table(SEED_STUDY.read_text(encoding="utf-8"), "| stage | sac | redq | aqe | stqe |")
    assert len(readme) == 7 and readme.keys() <= report.keys()
    for stage, cells in readme.items():
        for mine, theirs in zip(cells, report[stage][: len(cells)], strict=True):
            m = re.fullmatch(r"(\S+ \[\S+, \S+\]), IQM \S+, (n=\d+)", theirs)
            assert m, theirs
            assert mine.replace("−", "-") == f"{m.group(1)} ({m.group(2)})", stage


PHASE1 = ROOT / "benchmarks/results/robustness/phase1/report.json"
PHASE1_SECTION = "## Phase 1: Hopper-v5 and HalfCheetah-v5, seeds 0–2"
PER_ENV = "| env | best, worst fixed K (score) | tuned | score |"
ACROSS = "| across "


def _verdict(c: dict, tuned: str) -> str:
    """The `--pair` verdict in one word, from the tuned variant's side."""
    if c["verdict"] == f"{tuned} better":
        return "better"
    if c["verdict"].endswith(" better"):
        return "worse"
    return "undecided" if c.get("undecided") else "tied"


def _diff(c: dict, tuned: str, fmt: str) -> str:
    """'mean [t low, t high] verdict', as README's summary tables write a paired difference."""
    lo, hi = c["t_interval"]
    return f"{_num(c['diff']['mean'], fmt)} [{_num(lo, fmt)}, {_num(hi, fmt)}] {_verdict(c, tuned)}"


def _ci(s: dict) -> str:
    return f"{_num(s['mean'], '.2f')} [{_num(s['ci_low'], '.2f')}, {_num(s['ci_high'], '.2f')}]"


def _k(sweep: dict, label: str) -> str:
    return _num(sweep["fixed"][label], "g")


def _joined(names: list[str]) -> str:
    """``A and B``, ``A, B and C``: how the across-env table's header lists the envs."""
    return names[0] if len(names) == 1 else f"{', '.join(names[:-1])} and {names[-1]}"


#: (doc, the heading of its section, the report whose drop sweep its summary tables are)
SUMMARIES = {
    "phase 1": ("docs/robustness.md", PHASE1_SECTION, PHASE1),
    "seeds 0-2": (
        "README.md",
        SECTION,
        ROOT / "benchmarks/results/robustness/seeds0-2/report.json",
    ),
}


@pytest.mark.parametrize("name", SUMMARIES)
def test_a_summary_table_is_its_reports_drop_sweep(name: str) -> None:
    """A per-env and an across-env summary table (phase 1's in the study's record,
    docs/robustness.md; seeds 0–2 of the three tasks in README) are the named report's drop
    sweep, cell by cell; an across-env table with an IQM column has it checked too."""
    doc, heading, report = SUMMARIES[name]
    sweep = json.loads(report.read_text(encoding="utf-8"))["drop_sweep"][0]
    text = _section_text(heading, doc)
    _, rows = _rows_under(text, PER_ENV)
    expected = []
    for env, e in sweep["envs"].items():
        fixed = (
            f"K = {_k(sweep, e['best'])} ({e['best_mean']:.1f}), "
            f"K = {_k(sweep, e['worst'])} ({e['worst_mean']:.1f})"
        )
        for t in sweep["tuned"]:
            v, c = e["variants"][t], e["tuned"][t]
            score = format(v["score"]["mean"], ".1f")
            best, worst = _diff(c["vs_best"], t, "+.1f"), _diff(c["vs_worst"], t, "+.1f")
            expected.append([env, fixed, f"`{t}`", score, best, worst, _ci(v["normalized"])])
    assert rows == expected

    across, single = sweep["across"], sweep["across"]["single"]
    seeds = across["seeds"]
    head, rows = _rows_under(text, ACROSS)
    assert head[0] == f"across {_joined(across['envs'])}, seeds {seeds[0]}–{seeds[-1]}"
    iqm = head[2] == "IQM normalised [95 % CI]"
    assert head[-1] == f"− best single K (K = {_k(sweep, single['label'])}) [t interval]"
    assert len(head) == 3 + iqm
    expected = []
    for lb in [*sweep["fixed"], *sweep["tuned"]]:
        name = f"`{lb}` (K = {_k(sweep, lb)})" if lb in sweep["fixed"] else f"`{lb}`"
        c = single["vs"][single["label"]].get(lb)
        diff = "" if c is None else _diff(c, lb, "+.2f")
        v = across["variants"][lb]
        q = v["iqm_normalized"]
        cells = [_ci(v["mean_normalized"])]
        cells += [_ci({"mean": q["point"], "ci_low": q["ci_low"], "ci_high": q["ci_high"]})] * iqm
        expected.append([name, *cells, diff])
    assert rows == expected
