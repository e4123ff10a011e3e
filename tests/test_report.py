"""``stqe report``: stage binning, bootstrap CIs, IQM, verdicts, unfinished runs, files, errors.

Synthetic run directories with known numbers (evaluations every 2000 steps to 30 000):

* sac seeds 0–2 (status.json: finished): return = −1000 + step/100 + 10·seed up to 20 000,
  then −150 + 10·seed;
* stqe seeds 0–2 (no status.json, finished by eval steps): −500 + step/100 + 10·seed up to
  20 000, then −149 + 10·seed; stqe seed 3 interrupted at 15 000 (evals to 14 000), seed 4
  "running" with no lock held (stale) at 9 000 (evals to 8 000).

So stage 0–10k is stqe ≫ sac (separated intervals: "best"), stage 20–30k overlaps ("tied").
"""

from __future__ import annotations

import argparse
import ast
import csv
import json
import math
import shutil
import subprocess
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from scipy import stats as sst

from stqe.errors import StqeError
from stqe.experiments import pairs, report, stats

REPO = Path(__file__).resolve().parents[1]
EVAL_COLS = [
    "env_step", "return_mean", "return_std", "return_min", "return_max", "episode_length",
    "bias_mean", "bias_std", "bias_mean_plain", "bias_std_plain", "probe_q_mean",
    "probe_return_mean", "probe_pairs", "drop", "knob", "wall_time",
]  # fmt: skip
CALIB_COLS = [
    "env_step", "grad_step", "knob_before", "knob_after", "drop", "q_mean", "return_mean",
    "bias", "nu", "bias_normalized", "pairs",
]  # fmt: skip
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def sac_return(step: int, seed: int) -> float:
    return -1000 + step / 100 + 10 * seed if step <= 20_000 else -150.0 + 10 * seed


def stqe_return(step: int, seed: int) -> float:
    return -500 + step / 100 + 10 * seed if step <= 20_000 else -149.0 + 10 * seed


def make_run(
    root: Path,
    algo: str,
    seed: int,
    last_eval: int,
    ret: Any,
    *,
    env: str = "Pendulum-v1",
    steps: int = 30_000,
    status: dict[str, Any] | None = None,
    calibrated: bool = False,
) -> Path:
    """A run directory written by hand (config.json, eval.csv, calibration.csv, status.json)."""
    run = root / f"{algo}_{env}_s{seed}"
    run.mkdir(parents=True)
    cfg = {
        "algo": algo,
        "critic": {},
        "target": {},
        "calibrator": {"calibrate": calibrated},
        "optim": {},
        "run": {"env": env, "seed": seed, "steps": steps, "eval_every": 2000, "eval_episodes": 10},
    }
    (run / "config.json").write_text(json.dumps(cfg))
    with open(run / "eval.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(EVAL_COLS)
        for step in range(2000, last_eval + 1, 2000):
            bias = 0.5 - step / 30_000 + 0.01 * seed
            w.writerow([step, ret(step, seed), 1, 0, 0, 200, bias, 0.1, bias, 0.1, 0, 0, 600,
                        5, 5, step / 10])  # fmt: skip
    with open(run / "calibration.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(CALIB_COLS)
        if calibrated:
            for step in range(5200, min(last_eval, 20_000) + 1, 400):
                knob = 5 + step / 20_000 + 0.05 * seed
                bn = 1 - step / 10_000
                w.writerow([step, step - 5000, knob, knob, int(knob), 0, 0, bn, 1, bn, 200])
    if status is not None:
        (run / "status.json").write_text(
            json.dumps({"env_step": last_eval, "steps": steps, "reason": "", **status})
        )
    return run


@pytest.fixture(scope="module")
def sweep(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("sweep") / "seed_study"
    for s in range(3):
        make_run(root / "sac", "sac", s, 30_000, sac_return, status={"status": "finished"})
        make_run(root / "stqe", "stqe", s, 30_000, stqe_return, calibrated=True)
    make_run(root / "stqe", "stqe", 3, 14_000, stqe_return, calibrated=True,
             status={"status": "interrupted", "env_step": 15_000, "reason": "SIGTERM"})  # fmt: skip
    make_run(root / "stqe", "stqe", 4, 8000, stqe_return, calibrated=True,
             status={"status": "running", "env_step": 9000})  # fmt: skip
    return root


@pytest.fixture(scope="module")
def built(sweep: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, Any]]:
    out = tmp_path_factory.mktemp("out") / "report"
    md = report.write_report([sweep], out, command="stqe report seed_study --out report")
    return md, json.loads((out / "report.json").read_text())


def _stage(data: dict[str, Any], label: str) -> dict[str, Any]:
    rows = data["table1"]["envs"]["Pendulum-v1"]["stages"]
    return next(r for r in rows if r["label"] == label)


# ------------------------------------------------------------------------------- statistics
def test_probe_median_skips_the_warmup_and_probe_off_evaluations() -> None:
    from stqe.experiments.runs import Run
    from stqe.experiments.tables import _median_after_warmup

    def run(steps: list[int], bias: list[float], warmup: int) -> Run:
        ev = {"env_step": np.array(steps, float), "bias_mean": np.array(bias, float)}
        return Run(Path("r"), "sac", "Pendulum-v1", 0, 30, 10, 1, ev, {}, "finished",
                   "status.json", "", 30, config={"run": {"warmup": warmup}})  # fmt: skip

    # after the warm-up (10): 3.0, NaN (probe off), 1.0, 7.0 → median of 3, 1, 7
    assert _median_after_warmup(run([10, 20, 30, 40, 50], [99, 3, math.nan, 1, 7], 10)) == 3.0
    assert _median_after_warmup(run([10, 20], [1.0, 2.0], 0)) == 1.5
    assert math.isnan(_median_after_warmup(run([10], [5.0], 10)))  # nothing after it
    assert math.isnan(_median_after_warmup(run([20, 30], [math.nan, math.nan], 10)))


def test_stage_binning_rule() -> None:
    assert stats.stage_index(10_000, 10_000) == 0  # (0, 10k]
    assert stats.stage_index(10_002, 10_000) == 1  # (10k, 20k]
    assert stats.stage_index(1, 10_000) == 0
    assert stats.stage_index(20_000, 10_000) == 1
    assert stats.stage_index(0, 10_000) == -1
    assert stats.stage_label(0, 10_000) == "0–10k"
    assert stats.stage_label(1, 10_000) == "10–20k"
    means = stats.stage_means([2000, 10_000, 10_002, 20_000, 22_000], [1, 3, 10, 20, 99], 10_000)
    assert means == {0: 2.0, 1: 15.0}  # 22 000 is in an uncovered stage (run ends there)
    assert stats.stage_means([2000, 10_000], [1, 3], 10_000, covered_until=9999) == {}


def test_bootstrap_ci_matches_scipy_and_brackets_mean() -> None:
    x = np.array([-940.0, -930.0, -905.0, -921.0, -915.0])
    lo, hi = stats.bootstrap_ci(x, seed=7)
    ref = sst.bootstrap(
        (x,), np.mean, method="percentile", n_resamples=9999, rng=np.random.default_rng(7)
    )
    assert (lo, hi) == pytest.approx((ref.confidence_interval.low, ref.confidence_interval.high))
    assert lo <= x.mean() <= hi
    # one environment = one stratum: the stratified bootstrap is the plain one
    assert stats.stratified_bootstrap_ci([x], seed=7) == pytest.approx((lo, hi))
    assert all(math.isnan(v) for v in stats.bootstrap_ci([1.0]))
    s = stats.summarize([3.0])
    assert s.n == 1 and s.mean == 3.0 and math.isnan(s.ci_low)


def test_iqm_is_trim_mean() -> None:
    x = np.array([1.0, 2.0, 3.0, 4.0, 100.0, -50.0, 7.0, 8.0])
    assert stats.iqm(x) == pytest.approx(sst.trim_mean(x, 0.25))
    assert math.isnan(stats.iqm([]))


def test_best_only_when_intervals_do_not_overlap() -> None:
    far = {
        "a": stats.summarize([10.0, 11.0, 12.0]),
        "b": stats.summarize([0.0, 1.0, 2.0]),
        "c": stats.summarize([-5.0, -4.0]),
    }
    assert stats.compare_best(far) == ("a", "best")
    close = {"a": stats.summarize([1.0, 3.0, 5.0]), "b": stats.summarize([0.0, 2.0, 4.0])}
    assert stats.compare_best(close) == (None, "tied")
    single_seed = {"a": stats.summarize([10.0]), "b": stats.summarize([0.0, 1.0])}
    assert stats.compare_best(single_seed) == (None, "tied (n<3)")
    # far apart, but the runner-up has 2 seeds: too few to rank on (MIN_SEEDS_FOR_BEST = 3)
    two_seeds = {"a": far["a"], "b": stats.summarize([0.0, 1.0])}
    assert stats.compare_best(two_seeds) == (None, "tied (n<3)")
    assert stats.compare_best(two_seeds, min_n=2) == ("a", "best")
    assert stats.compare_best({"a": far["a"]}) == (None, "n/a")


def test_performance_profile() -> None:
    taus = np.array([0.0, 0.5, 1.0])
    prof = stats.performance_profile([[0.0, 1.0], [0.25, 0.75, 1.0, 1.0]], taus)
    assert prof == pytest.approx([1.0, (0.5 + 0.75) / 2, (0.5 + 0.5) / 2])
    lo, hi = stats.performance_profile_ci([[0.0, 1.0], [0.25, 0.75, 1.0, 1.0]], taus)
    assert np.all(lo <= prof + 1e-12) and np.all(prof <= hi + 1e-12)


# ---------------------------------------------------------------------------------- report
def test_table1_stage_means_ci_iqm_and_counts(built: tuple[Path, dict[str, Any]]) -> None:
    _, data = built
    s0 = _stage(data, "0–10k")
    sac = s0["cells"]["sac"]
    # sac seed k, stage 0: mean of −1000 + {20, 40, 60, 80, 100} + 10k = −940 + 10k
    assert sorted(sac["values"]) == pytest.approx([-940.0, -930.0, -920.0])
    assert sac["mean"] == pytest.approx(-930.0)
    assert sac["iqm"] == pytest.approx(sst.trim_mean([-940.0, -930.0, -920.0], 0.25))
    ref = sst.bootstrap(
        (np.array(sac["values"]),), np.mean, method="percentile", rng=np.random.default_rng(0)
    )
    assert (sac["ci_low"], sac["ci_high"]) == pytest.approx(
        (ref.confidence_interval.low, ref.confidence_interval.high)
    )
    assert sac["ci_low"] <= sac["mean"] <= sac["ci_high"]
    stqe = s0["cells"]["stqe"]
    # seeds 0–3 cover 0–10k (seed 3 reached 15 000); the stale "running" seed 4 stopped at 9000
    assert (stqe["n"], stqe["n_seeds"]) == (4, 5)
    assert stqe["mean"] == pytest.approx(np.mean([-440.0, -430.0, -420.0, -410.0]))
    s1 = _stage(data, "10–20k")
    assert s1["cells"]["stqe"]["n"] == 3  # seed 3's evaluations stop inside the stage
    # stage 10–20k: −1000 + {120, ..., 200}/1 + 10k → −840 + 10k
    assert s1["cells"]["sac"]["mean"] == pytest.approx(-830.0)
    assert (s0["best"], s0["verdict"]) == ("stqe", "best")
    s2 = _stage(data, "20–30k")
    assert (s2["best"], s2["verdict"]) == (None, "tied")
    assert [r["label"] for r in data["table1"]["envs"]["Pendulum-v1"]["stages"]] == [
        "0–10k",
        "10–20k",
        "20–30k",
    ]


def test_unfinished_runs_are_not_final(built: tuple[Path, dict[str, Any]]) -> None:
    md, data = built
    final = {r["algo"]: r for r in data["final_return"]}
    assert final["stqe"]["n"] == 3 and final["stqe"]["n_unfinished"] == 2
    assert sorted(s["seed"] for s in final["stqe"]["seeds"]) == [0, 1, 2]
    assert final["sac"]["mean"] == pytest.approx(-140.0)
    # sac seed s: evaluations at 2000..30 000; −1000 + step/100 + 10s to 20 000, then −150 + 10s
    per_seed = [
        np.mean([sac_return(step, s) for step in range(2000, 30_001, 2000)]) for s in range(3)
    ]
    over = final["sac"]["mean_over_evals"]
    assert over["mean"] == pytest.approx(np.mean(per_seed)) and over["n"] == 3
    assert over["ci_low"] < over["mean"] < over["ci_high"]
    assert [s["mean_over_evals"] for s in final["sac"]["seeds"]] == pytest.approx(per_seed)
    assert "mean over evaluations" in md.read_text()
    # probe bias at the last evaluation (30 000): 0.5 − 30 000/30 000 + 0.01·seed
    probe = final["sac"]["probe_bias"]
    assert probe["values"] == pytest.approx([-0.5, -0.49, -0.48])
    assert [s["probe_bias"] for s in final["sac"]["seeds"]] == pytest.approx([-0.5, -0.49, -0.48])
    assert "-0.490 [-0.500, -0.480]" in md.read_text()
    # its median over the evaluations after the warm-up (the default 5000: 6000, ..., 30 000),
    # at their middle step 18 000: 0.5 − 0.6 + 0.01·seed
    med = final["sac"]["probe_bias_median"]
    assert med["values"] == pytest.approx([-0.1, -0.09, -0.08])
    assert [s["probe_bias_median"] for s in final["sac"]["seeds"]] == pytest.approx(
        [-0.1, -0.09, -0.08]
    )
    assert "-0.090 [-0.100, -0.080]" in md.read_text()
    unf = {u["seed"]: u for u in data["unfinished"]}
    assert set(unf) == {3, 4}
    assert (unf[3]["status"], unf[3]["last_eval_step"], unf[3]["reached"]) == (
        "interrupted",
        14_000,
        15_000,
    )
    assert unf[4]["status"] == "interrupted"  # "running" but nobody holds the lock
    assert unf[4]["last_eval_step"] == 8000
    text = md.read_text()
    section = text.split("## Unfinished and failed runs")[1].split("##")[0]
    assert "interrupted" in section and "14,000" in section and "8,000" in section
    assert "no status.json" in text


def test_calibration_at_the_end(built: tuple[Path, dict[str, Any]]) -> None:
    md, data = built
    cal = {r["algo"]: r for r in data["calibration"]}
    assert set(cal) == {"stqe"}  # sac has no calibration rows
    # finished stqe seeds 0-2: last row at 20 000 → κ = 5 + 1 + 0.05·seed, b̃ = 1 − 2 = −1
    c = cal["stqe"]
    assert c["n"] == 3 and [s["env_step"] for s in c["seeds"]] == [20_000] * 3
    assert [s["kappa"] for s in c["seeds"]] == pytest.approx([6.0, 6.05, 6.1])
    assert c["kappa"]["mean"] == pytest.approx(6.05)
    assert c["bias_normalized"]["mean"] == pytest.approx(-1.0)
    assert [s["drop"] for s in c["seeds"]] == [6, 6, 6]
    assert "## Calibration at the end" in md.read_text()


def test_steps_to_threshold(sweep: Path) -> None:
    groups = report.group_runs([report.load_run(p) for p in report.find_runs([sweep])])
    rows = {r["algo"]: r for r in report.threshold_table(groups, -450.0)}
    # stqe: −500 + step/100 + 10·seed >= −450 first at 6000, 4000, 4000, 2000, 2000
    assert [s["step"] for s in rows["stqe"]["seeds"]] == [6000, 4000, 4000, 2000, 2000]
    assert rows["stqe"]["median"] == 4000 and rows["stqe"]["reached"] == 5
    assert [s["step"] for s in rows["sac"]["seeds"]] == [22_000] * 3
    never = {r["algo"]: r for r in report.threshold_table(groups, 0.0)}
    assert never["sac"]["reached"] == 0 and math.isnan(never["sac"]["median"])


def test_thresholds_per_env_default_to_gymnasium_then_pendulums_minus_200_else_none() -> None:
    envs = ["CartPole-v1", "Acrobot-v1", "Pendulum-v1", "Walker2d-v5", "NoSuchEnv-v0"]
    got = report.env_thresholds(envs)
    assert {e: t["value"] for e, t in got.items()} == {
        "CartPole-v1": 475.0,
        "Acrobot-v1": -100.0,
        "Pendulum-v1": -200.0,  # no registered reward_threshold: the project's line
        "Walker2d-v5": None,  # none registered, and no line of ours: no threshold
        "NoSuchEnv-v0": None,
    }
    assert got["CartPole-v1"]["source"] == "Gymnasium reward_threshold"
    assert got["Pendulum-v1"]["source"] == "default"
    assert "--threshold ENV=RETURN" in got["Walker2d-v5"]["source"]
    given = report.env_thresholds(["Walker2d-v5"], {"Walker2d-v5": 3000.0})
    assert given["Walker2d-v5"] == {"value": 3000.0, "source": "given"}
    mixed = report.env_thresholds(envs[:2], {"CartPole-v1": 400.0})
    assert (mixed["CartPole-v1"]["value"], mixed["CartPole-v1"]["source"]) == (400.0, "given")
    assert mixed["Acrobot-v1"]["value"] == -100.0
    assert {t["value"] for t in report.env_thresholds(envs, -150.0).values()} == {-150.0}


def test_an_env_without_a_threshold_gets_no_steps_to_threshold_rows(tmp_path: Path) -> None:
    """Walker2d-v5 has no reward_threshold: no made-up line (−200 would be reached by every run
    at 2000), the heading says how to give one, Fig. 9 zooms on the curves alone, and
    ``--threshold Walker2d-v5=R`` brings the rows back."""
    root = tmp_path / "runs"
    for s in range(2):
        make_run(root, "sac", s, 10_000, lambda step, seed: step / 10 + seed, env="Walker2d-v5",
                 steps=10_000, status={"status": "finished"})  # fmt: skip
    make_run(root, "sac", 0, 10_000, sac_return, steps=10_000, status={"status": "finished"})
    md = report.write_report([root], tmp_path / "o1").read_text()
    data = json.loads((tmp_path / "o1" / "report.json").read_text())
    st = data["steps_to_threshold"]
    assert st["threshold"]["Walker2d-v5"]["value"] is None
    assert [g["env"] for g in st["groups"]] == ["Pendulum-v1"]
    assert "Walker2d-v5: none (no Gymnasium reward_threshold; pass --threshold ENV=RETURN)" in md
    # mean curve (seeds 0, 1) 200.5, 400.5, …, 1000.5 at 2k, 4k, …, 10k; after the first third
    # (> 3333): 400.5 … 1000.5, less 10 % of that range (60): 340.5, floored to 340
    assert data["fig9_zoom"]["Walker2d-v5"] == 340.0
    assert "Walker2d-v5: 340; Walker2d-v5: no threshold, the curves alone" in md
    report.write_report([root], tmp_path / "o2", threshold={"Walker2d-v5": 600.0})
    given = json.loads((tmp_path / "o2" / "report.json").read_text())["steps_to_threshold"]
    walker = next(g for g in given["groups"] if g["env"] == "Walker2d-v5")
    assert [s["step"] for s in walker["seeds"]] == [6000, 6000]  # 600 + seed ≥ 600 at 6000


def test_fig9_zoom_keeps_pendulums_minus_300_and_follows_other_thresholds() -> None:
    assert report.zoom_bottom(-200.0) == -300.0  # Pendulum-v1's default threshold
    assert report.zoom_bottom(475.0) == 237.5  # CartPole-v1
    assert report.zoom_bottom(-100.0) == -150.0  # Acrobot-v1
    assert report.zoom_bottom(0.0) == -50.0


def test_fig11_mean_covers_the_steps_the_seeds_reached() -> None:
    """Fig. 11's bold line: at each step, the mean of the seeds whose calibrations reach it. An
    unfinished seed neither cuts the line short nor carries its last value forward."""
    from stqe.experiments.figures import _mean_over_reached

    done = (np.array([10.0, 20.0, 30.0, 40.0]), np.array([1.0, 2.0, 3.0, 4.0]))
    cut = (np.array([15.0, 25.0]), np.array([10.0, 20.0]))  # starts later, stops at 25
    grid, mean = _mean_over_reached([done, cut])
    np.testing.assert_array_equal(grid, [10, 15, 20, 25, 30, 40])
    # 10: only `done` has begun; 15-25: both (step values); 30, 40: `cut` has stopped
    np.testing.assert_allclose(mean, [1.0, 5.5, 6.0, 11.0, 3.0, 4.0])


def test_fig11_and_fig12_hold_each_seeds_drop_to_the_step_its_run_reached() -> None:
    """κ stays in force after a run's last calibration: two finished seeds that last calibrated
    at 40 and 45 of a 50-step run both count at 45 and 50. Before, the mean's last point was
    the one seed that calibrated last (Fig. 12's κ fell from 1.2 to 0.3 at 50 000 on Hopper)."""
    from stqe.experiments.figures import _mean_over_reached, _range_band, held_to

    a = held_to(np.array([10.0, 40.0]), np.array([4.0, 2.0]), 50)
    b = held_to(np.array([20.0, 45.0]), np.array([6.0, 0.0]), 50)
    np.testing.assert_array_equal(a[0], [10, 40, 50])
    np.testing.assert_array_equal(a[1], [4, 2, 2])
    grid, mean = _mean_over_reached([a, b])
    np.testing.assert_array_equal(grid, [10, 20, 40, 45, 50])
    np.testing.assert_allclose(mean, [4.0, 5.0, 4.0, 1.0, 1.0])  # 50: (2 + 0) / 2, not 0
    _, _, lo, hi = _range_band([a, b])
    np.testing.assert_allclose(lo, [4.0, 4.0, 2.0, 0.0, 0.0])
    np.testing.assert_allclose(hi, [4.0, 6.0, 6.0, 2.0, 2.0])
    # a run that reached no further than its last calibration is left as it is
    x, y = held_to(np.array([10.0, 40.0]), np.array([4.0, 2.0]), 40)
    np.testing.assert_array_equal(x, [10, 40])
    np.testing.assert_array_equal(y, [4, 2])
    assert held_to(np.zeros(0), np.zeros(0), 50)[0].size == 0


def test_fig9_title_says_whether_the_zoom_cuts_a_curve() -> None:
    from stqe.experiments.figures import zoom_title

    assert zoom_title("Pendulum-v1", -300, [-1200.0, -150.0]) == (
        "Pendulum-v1: y from -300 (early returns below the axis)"
    )
    assert zoom_title("Hopper-v5", -40, [12.5, 56.0]) == "Hopper-v5: y from -40 (no mean curve cut)"


def test_bias_probe_panel_goes_symlog_only_past_three() -> None:
    """A collapsed policy's probe reads 30 (Hopper-v5 aqe-k0 at 15k) and would flatten every
    other curve; within ±3 the axis stays linear. NaN (no probe, no interval) is ignored."""
    from stqe.experiments.figures import needs_symlog

    assert not needs_symlog([np.array([0.5, -0.9, np.nan]), np.array([2.9])])
    assert needs_symlog([np.array([0.2, 0.1]), np.array([np.nan, 32.8])])
    assert needs_symlog([np.array([-4.0])])  # underestimation counts too
    assert not needs_symlog([])


def test_steps_per_s_is_the_median_after_the_warm_up(tmp_path: Path) -> None:
    """The final-return table's steps/s: per run, the median env_steps_per_s of the logging
    windows wholly after the warm-up (this row's and the previous row's grad_step > 0)."""
    from stqe.experiments.runs import median_rate

    grad = np.array([0, 0, 5, 2505, 5005, 7505, 10005])
    rate = np.array([4000.0, 3000.0, 900.0, 10.0, 12.0, 2.0, 11.0])  # warm-up fast, one slow
    assert median_rate(grad, rate) == 10.5  # of 10, 12, 2, 11: the first trained window is out
    assert math.isnan(median_rate(np.array([0, 0]), np.array([1.0, 2.0])))
    run = make_run(tmp_path / "r", "sac", 0, 10_000, sac_return, steps=10_000,
                   status={"status": "finished"})  # fmt: skip
    with open(run / "train.csv", "w", newline="") as fh:
        fh.write("env_step,grad_step,env_steps_per_s,wall_time\n")
        for i, (g, r) in enumerate(zip(grad, rate, strict=True)):
            fh.write(f"{500 * (i + 1)},{g},{r},{10.0 * (i + 1)}\n")
    assert report.load_run(run).steps_per_s == 10.5
    _, data = report.build_report([run])
    (row,) = data["final_return"]
    assert row["steps_per_s"]["values"] == [10.5] and row["seeds"][0]["steps_per_s"] == 10.5
    md = report.write_report([run], tmp_path / "out").read_text()
    assert "| 10.5 (10.5–10.5) |" in md


def test_commit_mark_ignores_the_reports_own_data(tmp_path: Path) -> None:
    """The protocol's commit is marked dirty for changed code, not for changed logs of a run
    directory (one with status.json) that a running sweep is still writing, nor for a report's
    own files (a directory with report.json)."""
    repo = tmp_path / "repo"
    run = repo / "runs" / "sac" / "Pendulum-v1" / "s0"
    (run / "plots").mkdir(parents=True)
    (repo / "results").mkdir()
    (repo / "code.py").write_text("x = 1\n")
    (run / "status.json").write_text("{}")
    (run / "plots" / "curve.png").write_text("a")
    (repo / "results" / "report.json").write_text("{}")
    (repo / "results" / "fig8.png").write_text("a")

    def git(*args: str) -> None:
        subprocess.run(
            ["git", "-c", "user.name=t", "-c", "user.email=t@t", *args],
            cwd=repo,
            check=True,
            capture_output=True,
        )

    git("init", "-q")
    git("add", ".")
    git("commit", "-qm", "c")
    clean = report.git_commit(cwd=repo)
    assert len(clean) == 40 and "uncommitted" not in clean
    for data in (run / "status.json", run / "plots" / "curve.png", repo / "results" / "fig8.png"):
        data.write_text("changed")
    assert report.git_commit(cwd=repo) == clean
    assert report.git_commit(cwd=repo / "results") == clean  # from a subdirectory too
    (repo / "code.py").write_text("x = 2\n")
    assert report.git_commit(cwd=repo).endswith("(with uncommitted changes)")
    assert report.git_commit(cwd=tmp_path / "nowhere") == "unknown"


def test_threshold_flags_parse_and_refuse_mixtures() -> None:
    assert report.parse_thresholds(None) is None
    assert report.parse_thresholds(["-180"]) == -180.0
    pairs = report.parse_thresholds(["CartPole-v1=450", "Acrobot-v1=-120"])
    assert pairs == {"CartPole-v1": 450.0, "Acrobot-v1": -120.0}
    for bad, msg in (
        (["-180", "CartPole-v1=450"], "not both"),
        (["-180", "-150"], "not both"),
        (["CartPole-v1=x"], "ENV=RETURN"),
        (["nan"], "finite"),
    ):
        with pytest.raises(StqeError, match=msg):
            report.parse_thresholds(bad)


def test_paired_differences_by_stage(sweep: Path, tmp_path: Path) -> None:
    """A − B over the seeds both cover, by hand: stqe − sac is +500 in every seed up to 20k and
    +1 after it; seed 3 (stqe only) is left out; a verdict needs 3 pairs and an interval off 0."""
    md = report.write_report([sweep], tmp_path / "out", command="t", pairs=[("stqe", "sac")])
    data = json.loads((tmp_path / "out" / "report.json").read_text())
    (table,) = data["paired_differences"]
    assert (table["a"], table["b"], table["env"]) == ("stqe", "sac", "Pendulum-v1")
    by = {r["label"]: r for r in table["stages"]}
    assert by["0–10k"]["seeds"] == [0, 1, 2]  # stqe's seed 3 has no sac partner
    assert by["0–10k"]["diff"]["mean"] == pytest.approx(500.0)
    assert by["0–10k"]["a_ahead"] == 3 and by["0–10k"]["verdict"] == "stqe better"
    assert by["20–30k"]["diff"]["mean"] == pytest.approx(1.0)
    assert by["20–30k"]["verdict"] == "stqe better"
    text = md.read_text()
    assert "## Paired differences by stage (same seeds)" in text
    assert "with the most pairs here, 3, it cannot go below 0.25" in text  # 2 · 0.5**3
    assert by["20–30k"]["sign_test_p"] == pytest.approx(0.25)  # 3 of 3: 2 · 0.5**3
    assert by["20–30k"]["t_test_p"] == 0.0  # three identical non-zero differences
    assert "| 20–30k | +1.0 [+1.0, +1.0] | 3 | 3/3 | 0.25 | <0.001 | stqe better |" in text

    # differences of +1, -1 and +3 across seeds: the interval spans 0 -> tied; 2 pairs -> n<3
    root = tmp_path / "mixed"
    for seed, d in enumerate((1.0, -1.0, 3.0)):
        make_run(root, "x", seed, 10_000, lambda st, sd, d=d: -200.0 + d, steps=10_000)
        make_run(root, "y", seed, 10_000, lambda st, sd: -200.0, steps=10_000)
    make_run(root, "z", 0, 10_000, lambda st, sd: -100.0, steps=10_000)
    make_run(root, "z", 1, 10_000, lambda st, sd: -100.0, steps=10_000)
    _, mixed = report.build_report([root], pairs=[("x", "y"), ("z", "y")])
    xy, zy = mixed["paired_differences"]
    row = xy["stages"][0]
    assert row["diff"]["mean"] == pytest.approx(1.0) and row["a_ahead"] == 2
    assert row["diff"]["ci_low"] < 0 < row["diff"]["ci_high"] and row["verdict"] == "tied"
    assert zy["stages"][0]["seeds"] == [0, 1] and zy["stages"][0]["verdict"] == "tied (n<3)"

    # p-values by hand. Differences 1, -1, 3: mean 1, sd 2, t = 1/(2/sqrt 3) = 0.866 on 2 df;
    # t with 2 df has F(t) = 1/2 + t / (2 sqrt(2 + t²)), so the two-sided p = 1 - t / sqrt(2 + t²)
    # = 0.478
    assert row["t_test_p"] == pytest.approx(1 - 0.8660254 / math.sqrt(2 + 0.75), rel=1e-6)
    assert row["sign_test_p"] == pytest.approx(1.0)  # 2 of 3 ahead: as likely as not
    assert stats.sign_test_p([1.0, 2.0, 0.0, 3.0, 4.0]) == pytest.approx(0.125)  # tie dropped
    assert math.isnan(stats.sign_test_p([0.0, 0.0])) and math.isnan(stats.t_test_p([1.0]))
    assert stats.t_test_p([0.0, 0.0, 0.0]) == 1.0

    # the bootstrap interval alone is too narrow with few pairs: 0.2, 0.3, 0.4, 0.6, 1.5 has a
    # percentile interval above 0 but a paired t-test p = 0.063 (t = 2.558 on 4 df) -> tied
    loose = stats.summarize([0.2, 0.3, 0.4, 0.6, 1.5])
    t_p = stats.t_test_p([0.2, 0.3, 0.4, 0.6, 1.5])
    assert loose.ci_low > 0 and t_p == pytest.approx(0.06274, abs=1e-4)
    assert pairs.verdict(loose, "x", "y", t_p) == "tied"
    assert pairs.verdict(loose, "x", "y", 0.01) == "x better"

    # groups that share no seed yet: one line instead of a table of dashes
    make_run(root, "w", 7, 10_000, lambda st, sd: -150.0, steps=10_000)
    md = report.write_report([root], tmp_path / "o1", command="t", pairs=[("w", "y")])
    assert "**w − y, Pendulum-v1**: no stage is covered by the same seed in both groups yet." in (
        md.read_text()
    )
    # a group without runs (yet): said in the report, not fatal
    md = report.write_report([root], tmp_path / "o2", command="t", pairs=[("tqc", "y")])
    assert (
        "**tqc − y**: no runs of 'tqc' in this report (its groups: w, x, y, z)." in md.read_text()
    )
    assert report.parse_pairs(["stqe:aqe", "stqe:aqe", "sac:aqe"]) == [
        ("stqe", "aqe"),
        ("sac", "aqe"),
    ]
    for bad, msg in (("stqe", "A:B"), ("stqe:", "A:B"), ("a:b:c", "A:B"), ("a:a", "must differ")):
        with pytest.raises(StqeError, match=msg):
            report.parse_pairs([bad])


def test_wall_time_sums_the_processes_that_ran_a_run(tmp_path: Path) -> None:
    """train.csv's wall_time restarts in each process (a resume); the run's time is the sum of
    each segment's last value, shown in hours in the final-return table."""
    from stqe.experiments.runs import segment_seconds

    assert segment_seconds(np.array([10.0, 20.0, 30.0, 5.0, 15.0, 2.0, 4.0])) == 49.0
    assert segment_seconds(np.array([1.0, math.nan, 3.0])) == 3.0
    assert math.isnan(segment_seconds(np.array([])))
    run = make_run(tmp_path / "r", "sac", 0, 10_000, sac_return, steps=10_000,
                   status={"status": "finished"})  # fmt: skip
    with open(run / "train.csv", "w", newline="") as fh:
        fh.write("env_step,critic_loss,wall_time\n")
        for step, wall in ((2500, 1800.0), (5000, 3600.0), (7500, 900.0), (10000, 5400.0)):
            fh.write(f"{step},0.5,{wall}\n")  # resumed after 5000: the clock restarts
    assert report.load_run(run).wall_s == 9000.0
    _, data = report.build_report([run])
    (row,) = data["final_return"]
    assert row["wall_hours"]["values"] == [2.5] and row["seeds"][0]["wall_hours"] == 2.5
    assert data["compute"] == {"hours": 2.5, "runs": 1, "runs_without_time": 0}
    # beside a finished run without a train.csv: its time is unknown, the sum leaves it out
    other = make_run(tmp_path / "r2", "sac", 1, 10_000, sac_return, steps=10_000,
                     status={"status": "finished"})  # fmt: skip
    _, data = report.build_report([run, other])
    assert data["compute"] == {"hours": 2.5, "runs": 1, "runs_without_time": 1}
    md = report.write_report([run, other], tmp_path / "out")
    assert (
        "Compute: the 1 finished run(s) with a wall time took 2.5 run-hours in all"
        in md.read_text()
    )
    assert "1 finished run(s) have no train.csv wall time." in md.read_text()
    assert math.isnan(report.load_run(make_run(tmp_path / "q", "sac", 1, 2000, sac_return)).wall_s)


def test_until_reads_every_run_up_to_one_step(sweep: Path, tmp_path: Path) -> None:
    """``--until 12000``: the 30 000-step runs and stqe seed 3 (interrupted at 15 000) count as
    finished at 12 000, with that evaluation as their final return; seed 4 (at 9000) stays
    unfinished; calibrations and train.csv rows after 12 000 are left out."""
    run = sweep / "sac" / "sac_Pendulum-v1_s0"
    with open(run / "train.csv", "w", newline="") as fh:
        fh.write("env_step,grad_step,env_steps_per_s,wall_time\n")
        for step in range(6000, 30_001, 6000):  # 10 steps/s to 12 000, 1 step/s after it
            fh.write(f"{step},{step - 5000},{10.0 if step <= 12_000 else 1.0},{step / 10}\n")
    try:
        cut = report.cut_at(report.load_run(run), 12_000)
        assert (cut.status, cut.reached, cut.steps, cut.last_eval_step) == (
            "finished", 12_000, 12_000, 12_000,
        )  # fmt: skip
        assert cut.config["run"]["steps"] == 12_000 and "--until" in cut.reason
        assert (cut.wall_s, cut.steps_per_s) == (1200.0, 10.0)
        out = tmp_path / "until"
        args = argparse.ArgumentParser(prog="stqe")
        report.add_parser(args.add_subparsers(dest="command", required=True))
        ns = args.parse_args(["report", str(sweep), "--out", str(out), "--until", "12000"])
        assert ns.func(ns) == 0
    finally:
        (run / "train.csv").unlink()
    data = json.loads((out / "report.json").read_text())
    final = {r["algo"]: r for r in data["final_return"]}
    # sac seed s at 12 000: −1000 + 120 + 10s; stqe seeds 0–3: −500 + 120 + 10s
    assert final["sac"]["mean"] == pytest.approx(-870.0) and final["sac"]["n"] == 3
    assert final["stqe"]["n"] == 4 and final["stqe"]["n_unfinished"] == 1
    assert final["stqe"]["mean"] == pytest.approx(np.mean([-380 + 10 * s for s in range(4)]))
    per_seed = [np.mean([sac_return(t, s) for t in range(2000, 12_001, 2000)]) for s in range(3)]
    assert final["sac"]["mean_over_evals"]["mean"] == pytest.approx(np.mean(per_seed))
    assert [u["seed"] for u in data["unfinished"]] == [4]
    assert data["protocol"]["seeds_unfinished"] == {"stqe / Pendulum-v1": [4]}
    cal = {r["algo"]: r for r in data["calibration"]}["stqe"]  # last row ≤ 12 000: κ 5.6 + .05s
    assert [s["env_step"] for s in cal["seeds"]] == [12_000] * 4
    assert [s["kappa"] for s in cal["seeds"]] == pytest.approx([5.6, 5.65, 5.7, 5.75])
    stages = [r["label"] for r in data["table1"]["envs"]["Pendulum-v1"]["stages"]]
    assert stages == [stats.stage_label(0, 10_000)]  # 10–20k is covered to 12 000 only
    md = (out / "report.md").read_text()
    assert "- Read up to env step 12,000 (--until)" in md and "--until 12000" in md
    with pytest.raises(StqeError, match="--until must be a positive"):
        report.build_report([sweep], until=0)
    short = report.load_run(make_run(tmp_path / "s", "sac", 0, 10_000, sac_return, steps=10_000))
    assert report.cut_at(short, 12_000) is short  # configured for fewer steps: as it is


def test_files_protocol_and_json(built: tuple[Path, dict[str, Any]]) -> None:
    md, data = built
    out = md.parent
    for name in (
        "fig8_learning_curves.png",
        "fig9_learning_curves_zoom.png",
        "fig10_stage_table.png",
        "fig11_stqe_calibration.png",
        "bias_probe.png",
    ):
        assert (out / name).read_bytes()[:8] == PNG_MAGIC, name
        assert f"]({name})" in md.read_text()
    assert not (out / "performance_profile.png").exists()  # one env only
    assert not list(out.glob(".*tmp*"))  # atomic writes leave no temporary files
    text = md.read_text()
    for line in (
        "Evaluation policy: deterministic",
        "Episodes per evaluation: 10",
        "Seeds: sac / Pendulum-v1: 3 (0, 1, 2); "
        "stqe / Pendulum-v1: 5 (0, 1, 2, 3, 4; unfinished: 3, 4)",
        "s = 10,000 is in 0–10k",
        "percentile bootstrap",
        "trim_mean(x, 0.25)",
        "Commit: ",
        "torch ",
        "stqe ",
        "Command: `stqe report seed_study --out report`",
        "## Table 1",
        "| stage | sac | stqe | best |",
        "**stqe**",
        "tied",
        "published (seed report), not comparable: mixed protocols",
    ):
        assert line in text, line

    def no_nan(name: str) -> None:
        raise AssertionError(f"report.json holds {name}, which is not JSON")

    # strict JSON (no NaN/Infinity tokens), so any JSON reader can load it
    assert json.loads((out / "report.json").read_text(), parse_constant=no_nan) == data
    assert data["protocol"]["stage_width"] == 10_000
    assert data["protocol"]["seeds_unfinished"] == {"stqe / Pendulum-v1": [3, 4]}  # sac: none
    assert data["published_table1"]["rows"][0]["stqe_rebinned"] == -855.98


def test_colours_are_fixed_per_algorithm() -> None:
    a = report.colour_map(["stqe", "sac"])
    b = report.colour_map(["zeta", "sac", "alpha", "stqe"])
    assert a["sac"] == b["sac"] and a["stqe"] == b["stqe"] and a["sac"] != a["stqe"]
    assert len({b[k] for k in ("zeta", "alpha", "sac", "stqe")}) == 4


def test_performance_profile_figure_with_two_envs(tmp_path: Path) -> None:
    for env in ("Pendulum-v1", "MountainCarContinuous-v0"):
        for s in range(2):
            make_run(tmp_path / "runs", "sac", s, 10_000, sac_return, env=env, steps=10_000)
            make_run(tmp_path / "runs", "aqe", s, 10_000, stqe_return, env=env, steps=10_000)
    md = report.write_report([tmp_path / "runs"], tmp_path / "out")
    assert (md.parent / "performance_profile.png").read_bytes()[:8] == PNG_MAGIC
    prof = json.loads((md.parent / "report.json").read_text())["performance_profile"]
    # per env, min–max over all final returns: aqe seeds → 0.98, 1.0; sac seeds → 0.0, 0.02
    assert prof["taus"][50] == pytest.approx(0.5)
    assert prof["algos"]["aqe"]["profile"][50] == pytest.approx(1.0)
    assert prof["algos"]["sac"]["profile"][50] == pytest.approx(0.0)
    assert prof["algos"]["aqe"]["profile"][-1] == pytest.approx(0.5)  # only the best seed
    assert prof["algos"]["sac"]["profile"][0] == pytest.approx(1.0)


# --------------------------------------------------------------------------------- errors
def test_bad_inputs_raise_stqe_error(tmp_path: Path, sweep: Path) -> None:
    (tmp_path / "empty").mkdir()
    with pytest.raises(StqeError, match="no run directories"):
        report.write_report([tmp_path / "empty"], tmp_path / "o1")
    with pytest.raises(StqeError, match="does not exist"):
        report.write_report([tmp_path / "missing"], tmp_path / "o1")
    bad = make_run(tmp_path / "bad", "sac", 0, 4000, sac_return)
    (bad / "config.json").write_text("{not json")
    with pytest.raises(StqeError, match="not valid JSON"):
        report.write_report([bad], tmp_path / "o2")
    garbage = make_run(tmp_path / "garbage", "sac", 0, 4000, sac_return)
    (garbage / "eval.csv").write_text("env_step,return_mean\n2000,abc\n4000,-1\n")
    with pytest.raises(StqeError, match="not a number"):
        report.write_report([garbage], tmp_path / "o3")
    (garbage / "eval.csv").write_bytes(b"\x00\xff\xfe garbage")
    with pytest.raises(StqeError, match=r"eval\.csv"):
        report.write_report([garbage], tmp_path / "o3")
    afile = tmp_path / "report.txt"
    afile.write_text("x")
    with pytest.raises(StqeError, match="existing file"):
        report.write_report([sweep], afile)
    assert not (tmp_path / "o1").exists() and not (tmp_path / "o2").exists()


def test_partial_last_line_is_ignored(tmp_path: Path) -> None:
    run = make_run(tmp_path, "sac", 0, 4000, sac_return, steps=4000)
    with open(run / "eval.csv", "a") as fh:
        fh.write("6000,-12")  # a row being written right now
    assert report.load_run(run).last_eval_step == 4000


# ------------------------------------------------------------------------------------ CLI
def test_cli_hook(sweep: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    parser = argparse.ArgumentParser(prog="stqe")
    report.add_parser(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(["report", str(sweep / "sac"), "--out", str(tmp_path / "o")])
    assert (args.threshold, args.stage) == (None, 10_000)
    assert args.func(args) == 0
    assert capsys.readouterr().out.strip() == str(tmp_path / "o" / "report.md")
    assert "--stage 10000" in (tmp_path / "o" / "report.md").read_text()


# ------------------------------------------------------------------------ no training code
def test_report_imports_no_training_code() -> None:
    """report, its tables and stats import only the torch-free stack (the layers themselves are
    import-linter contracts in pyproject.toml; tests/test_imports.py imports the real package)."""
    allowed = {"stqe.errors", "stqe.status", "stqe.fsio", "stqe.experiments"}
    for mod in ("report", "tables", "stats"):
        tree = ast.parse((REPO / "stqe" / "experiments" / f"{mod}.py").read_text())
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                names = [node.module or ""]
            else:
                continue
            for name in names:
                assert not name.startswith("torch"), (mod, name)
                if name.split(".")[0] == "stqe":
                    assert any(name == a or name.startswith(a + ".") for a in allowed), name


# ----------------------------------------------------------------------- real committed runs
def _copy_real_run(name: str, dest: Path) -> bool:
    """Copy benchmarks/runs/core/NAME into dest (working tree, else git HEAD's copy)."""
    src = REPO / "benchmarks" / "runs" / "core" / name
    if (src / "config.json").is_file() and (src / "eval.csv").is_file():
        shutil.copytree(src, dest, ignore=shutil.ignore_patterns("plots", "*.pt", ".lock"))
        return True
    dest.mkdir(parents=True)
    for f in ("config.json", "eval.csv", "calibration.csv"):
        got = subprocess.run(
            ["git", "show", f"HEAD:benchmarks/runs/core/{name}/{f}"],
            cwd=REPO,
            capture_output=True,
            timeout=60,
        )
        if got.returncode != 0:
            return False
        (dest / f).write_bytes(got.stdout)
    return True


def test_real_core_runs(tmp_path: Path) -> None:
    names = [f"{a}_s{s}" for a in ("sac", "aqe") for s in range(3)]
    assert all(_copy_real_run(n, tmp_path / "runs" / n) for n in names), (
        "benchmarks/runs/core is committed with the repository"
    )
    # one run as an older run directory without status.json: finished by its last evaluation
    (tmp_path / "runs" / "aqe_s2" / "status.json").unlink()
    md = report.write_report(
        [tmp_path / "runs" / n for n in names], tmp_path / "out", command="test"
    )
    data = json.loads((md.parent / "report.json").read_text())
    stages = data["table1"]["envs"]["Pendulum-v1"]["stages"]
    assert [s["label"] for s in stages] == ["0–10k"]
    assert {a: c["n"] for a, c in stages[0]["cells"].items()} == {"sac": 3, "aqe": 3}
    assert all(r["status"] == "finished" for r in data["runs"])
    sources = sorted(r["status_source"] for r in data["runs"])
    assert sources == ["no status.json"] + ["status.json"] * 5
    assert "1 run(s) have no status.json (older runs)" in md.read_text()


def test_a_sweep_variant_label_is_its_own_column(tmp_path: Path) -> None:
    from stqe.experiments.report import group_runs, load_run

    plain = make_run(tmp_path, "redq", 0, 10_000, sac_return)
    variant = make_run(tmp_path / "v", "redq", 0, 10_000, sac_return)
    cfg = json.loads((variant / "config.json").read_text())
    cfg["run"]["label"] = "redq-g20"  # written by `stqe sweep` for a [variants.redq-g20] table
    (variant / "config.json").write_text(json.dumps(cfg))
    groups = group_runs([load_run(plain), load_run(variant)])
    assert sorted(algo for algo, _ in groups) == ["redq", "redq-g20"]
