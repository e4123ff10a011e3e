"""The report's "Calibration by stage" table (stqe/experiments/calibstages.py), on hand-built
runs: per-seed stage means of κ, K, b̃ and Q̄ − R̄, summarised over seeds."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from stqe.experiments.calibstages import calibration_stages, markdown
from stqe.experiments.runs import Run, group_runs


def _run(
    seed: int,
    steps: list[int],
    knob: list[float],
    bias: list[float],
    *,
    tail: list[float] | None = None,
    status: str = "finished",
    reached: int = 20,
    algo: str = "stqe",
) -> Run:
    calib = {
        "env_step": np.asarray(steps, float),
        "knob_after": np.asarray(knob, float),
        "drop": np.round(np.asarray(knob, float)),
        "bias_normalized": np.asarray(bias, float) / 10.0,
        "bias": np.asarray(bias, float),
    }
    if tail is not None:
        calib["tail_weight"] = np.asarray(tail, float)
    at = [x for x in (10.0, 20.0) if x <= reached]  # evaluations up to where it stopped
    ev = {"env_step": np.asarray(at), "return_mean": np.ones(len(at))}
    return Run(
        path=Path(f"/runs/{algo}/s{seed}"),
        algo=algo,
        env="E-v0",
        seed=seed,
        steps=20,
        eval_every=10,
        eval_episodes=1,
        eval=ev,
        calib=calib,
        status=status,
        status_source="status.json",
        reason="",
        reached=reached,
    )


def test_stage_means_per_seed_then_over_seeds() -> None:
    runs = [
        _run(0, [4, 8, 14, 18], [5.0, 6.0, 7.0, 9.0], [2.0, 4.0, -1.0, -3.0]),
        _run(1, [5, 9, 15, 19], [5.0, 5.0, 6.0, 6.0], [0.0, 2.0, 1.0, 1.0]),
    ]
    (row,) = calibration_stages(group_runs(runs), width=10)
    assert (row["algo"], row["env"], row["n"]) == ("stqe", "E-v0", 2)
    first, second = row["stages"]
    assert first["label"] == "0–10" and second["label"] == "10–20"
    # seed 0: (5 + 6) / 2 = 5.5, seed 1: 5.0 -> 5.25; second stage (7 + 9) / 2 = 8 and 6 -> 7
    assert first["kappa"]["mean"] == pytest.approx(5.25)
    assert second["kappa"]["mean"] == pytest.approx(7.0)
    assert first["bias"]["mean"] == pytest.approx((3.0 + 1.0) / 2)
    assert second["bias_normalized"]["mean"] == pytest.approx((-0.2 + 0.1) / 2)
    assert [s["value"] for s in second["bias"]["seeds"]] == pytest.approx([-2.0, 1.0])
    assert "tail_weight" not in first  # no run has the column


def test_an_unfinished_run_adds_no_partial_stage_and_tail_needs_every_run() -> None:
    runs = [
        _run(0, [4, 14], [5.0, 6.0], [1.0, 1.0], tail=[0.1, 0.3]),
        _run(1, [4, 14], [4.0, 3.0], [-1.0, -1.0], status="running", reached=15),
    ]
    (row,) = calibration_stages(group_runs(runs), width=10)
    first, second = row["stages"]
    assert first["kappa"]["n"] == 2 and second["kappa"]["n"] == 1  # seed 1 stopped at 15
    assert second["kappa"]["mean"] == pytest.approx(6.0)
    assert "tail_weight" not in first  # seed 1 has no tail_weight column
    runs[1].calib["tail_weight"] = np.asarray([0.2, 0.4])
    (row,) = calibration_stages(group_runs(runs), width=10)
    assert row["stages"][0]["tail_weight"]["mean"] == pytest.approx(0.15)


def test_runs_without_calibrations_are_left_out_and_markdown_has_one_table_per_env() -> None:
    plain = _run(0, [], [], [], algo="aqe")
    tuned = [_run(s, [4, 14], [5.0, 6.0], [1.0, -1.0], algo="stqe") for s in (0, 1, 2)]
    rows = calibration_stages(group_runs([plain, *tuned]), width=10)
    assert [r["algo"] for r in rows] == ["stqe"]
    text = "\n".join(markdown(rows))
    assert "## Calibration by stage" in text and "### E-v0" in text
    assert "| 0–10 | stqe | 3 | 5.00 [5.00, 5.00] |" in text
    assert markdown([]) == []
