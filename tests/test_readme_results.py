"""README's result tables are the committed runs' and reports' numbers.

The robustness tables ("Does STQE replace tuning K?"):
Each row of a per-run table is checked against its run directory's eval.csv: the evaluation
returns, the final return, the score (the mean over evaluations), the per-seed normalised score
(that seed's best fixed K = 1, worst = 0) and the bias probe at the last evaluation. Every
finished run of the study must have its row, so a run committed without one fails here.
The seed study's Table 1 is checked cell by cell against its report's stage table.
"""

from __future__ import annotations

import csv
import json
import re
from pathlib import Path

import pytest

from stqe.experiments.spec_toml import read_toml

ROOT = Path(__file__).resolve().parents[1]
STUDY = read_toml(ROOT / "experiments/robustness.toml")
RUNS = [ROOT / STUDY["out"], *(ROOT / r for r in STUDY.get("reuse", []))]
HEADER = ["seed", "evaluations at 5k, 10k, …, 50k", "final", "score", "normalised", "probe"]
SECTION = "### Does STQE replace tuning K?"


def _num(x: float, fmt: str) -> str:
    """A figure as the README writes it: a typographic minus, e.g. ``−0.011``."""
    return format(x, fmt).replace("-", "−")


def _section_text(heading: str) -> str:
    """README's text under ``heading``, to the next heading of its level."""
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    start = text.index(heading) + len(heading)
    end = text.find("\n### ", start)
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


def _table(text: str, header: str) -> dict[str, list[str]]:
    """The rows (first cell -> the other cells) of the markdown table under ``header``."""
    lines = text[text.index(header) :].splitlines()[2:]
    rows = {}
    for line in lines:
        if not line.startswith("|"):
            break
        cells = _cells(line)
        rows[cells[0]] = cells[1:]
    return rows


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
