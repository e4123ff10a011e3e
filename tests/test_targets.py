"""benchmarks/targets.py: learning targets checked against a report's final returns."""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("targets", ROOT / "benchmarks" / "targets.py")
assert _spec is not None and _spec.loader is not None
targets = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(targets)


def _group(algo: str, values: list[float], runs: int, ci: tuple[Any, Any]) -> dict[str, Any]:
    mean = sum(values) / len(values) if values else None
    return {
        "algo": algo,
        "env": "CartPole-v1",
        "n": len(values),
        "n_runs": runs,
        "mean": mean,
        "ci_low": ci[0],
        "ci_high": ci[1],
        "seeds": [{"value": v} for v in values],
    }


def test_met_incomplete_and_one_seed_without_an_interval() -> None:
    report = {
        "final_return": [
            _group("sac", [500.0, 480.0, 460.0], 3, (460.0, 500.0)),  # met, CI low not
            _group("aqe", [500.0], 2, (None, None)),  # one of two finished: incomplete
            _group("stqe", [490.0], 1, (None, None)),  # one run, finished: met, no interval
            _group("redq", [], 3, (None, None)),  # nothing finished
        ]
    }
    rows = targets.check(report, {"CartPole-v1": {"value": 475.0, "source": "given"}})
    by = {r["algo"]: r for r in rows}
    assert (by["sac"]["met"], by["sac"]["ci_low_met"], by["sac"]["complete"]) == (True, False, True)
    assert (by["aqe"]["met"], by["aqe"]["complete"]) == (False, False)
    assert (by["stqe"]["met"], by["stqe"]["ci_low_met"]) == (True, False)
    assert by["redq"]["met"] is False
    md = targets.markdown(rows, "cmd")
    assert "| sac | CartPole-v1 | 475 (given) | 3/3 | 480.0 [460.0, 500.0] |" in md
    assert "| aqe | CartPole-v1 | 475 (given) | 1/2 | 500.0 (n<2) | 500.0 | incomplete | no |" in md
    assert "| stqe | CartPole-v1 | 475 (given) | 1/1 | 490.0 (n<2) | 490.0 | yes | no |" in md
    assert "| redq | CartPole-v1 | 475 (given) | 0/3 | — |  | incomplete | no |" in md


def test_planned_seeds_not_yet_started_read_as_incomplete() -> None:
    """Two of three planned seeds finished and at the target: not met until the third runs."""
    report = {"final_return": [_group("aqe", [500.0, 500.0], 2, (500.0, 500.0))]}
    goal = {"CartPole-v1": {"value": 475.0, "source": "given"}}
    (row,) = targets.check(report, goal, seeds=3)
    assert (row["met"], row["ci_low_met"], row["complete"], row["runs"]) == (False, False, False, 3)
    (row,) = targets.check(report, goal)  # without --seeds: the runs the report has
    assert (row["met"], row["complete"], row["runs"]) == (True, True, 2)
    assert "| aqe | CartPole-v1 | 475 (given) | 2/3 |" in targets.markdown(
        targets.check(report, goal, seeds=3), "cmd"
    )


def test_an_env_without_a_target_is_an_error_that_names_the_flag(tmp_path: Path) -> None:
    """Walker2d-v5 has no reward_threshold: the checker stops and says which --target to pass,
    writes nothing; with the flag it checks."""
    group = {**_group("sac", [900.0], 1, (None, None)), "env": "Walker2d-v5"}
    path = tmp_path / "report.json"
    path.write_text(json.dumps({"final_return": [group]}))
    script = [sys.executable, str(ROOT / "benchmarks" / "targets.py"), str(path)]
    bare = subprocess.run([*script, "--out", str(tmp_path / "t")], capture_output=True, text=True)
    assert bare.returncode == 2
    assert (
        "no target for Walker2d-v5" in bare.stderr and "--target Walker2d-v5=RETURN" in bare.stderr
    )
    assert not (tmp_path / "t.json").exists()
    given = [*script, "--target", "Walker2d-v5=800", "--out", str(tmp_path / "t")]
    subprocess.run(given, check=True, capture_output=True)
    (row,) = json.loads((tmp_path / "t.json").read_text())["rows"]
    assert (row["target"], row["met"]) == (800.0, True)
