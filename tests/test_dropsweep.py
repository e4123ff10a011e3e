"""``stqe report``'s fixed-K against tuned-K tables (stqe/experiments/dropsweep.py) on
hand-made run directories whose numbers are worked out by hand below.

Every run evaluates at 5000 and 10000 steps with the same return v, so its score (the mean
over its evaluations) and its final return are v. Seeds 0, 1, 2:

| env | aqe-k0 (K=0) | aqe-k2 (K=2) | aqe-k5 (K=5) | stqe (tuned) |
|---|---|---|---|---|
| Hopper-v5 | 100 110 120 | 200 210 220 | 300 310 320 | 290 300 330 |
| HalfCheetah-v5 | 500 520 540 | 400 420 440 | 100 120 140 | 420 460 500 |

Hopper: best K5 (mean 310), worst K0 (110), gap 200; stqe normalised .90 .95 1.10.
HalfCheetah: best K0 (520), worst K5 (120), gap 400; stqe normalised .75 .85 .95.
A SAC group (another config) and a lone fixed-K group of another N are not in the family.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from stqe.experiments import dropsweep, markdown, report, stats
from stqe.experiments.formatting import fnum
from stqe.experiments.runs import find_runs, group_runs, load_run
from stqe.presets import make_config

SCORES = {
    "Hopper-v5": {
        "aqe-k0": [100, 110, 120],
        "aqe-k2": [200, 210, 220],
        "aqe-k5": [300, 310, 320],
        "stqe": [290, 300, 330],
        "sac": [50, 60, 70],
    },
    "HalfCheetah-v5": {
        "aqe-k0": [500, 520, 540],
        "aqe-k2": [400, 420, 440],
        "aqe-k5": [100, 120, 140],
        "stqe": [420, 460, 500],
        "sac": [50, 60, 70],
    },
}
PRESET = {
    "aqe-k0": ("aqe", 0),
    "aqe-k2": ("aqe", 2),
    "aqe-k5": ("aqe", 5),
    "aqe-n5": ("aqe", 3),
    "stqe": ("stqe", None),
}


def _run(root: Path, label: str, env: str, seed: int, value: float, **over: Any) -> None:
    algo, drop = PRESET.get(label, (label, None))
    extra = {"drop": drop} if drop is not None else {}
    cfg = make_config(algo, env, seed=seed, steps=10_000, eval_every=5000, **extra, **over)
    if label != algo:
        cfg.run.label = label
    d = root / label / env / f"s{seed}"
    d.mkdir(parents=True)
    (d / "config.json").write_text(json.dumps(cfg.to_dict()))
    with open(d / "eval.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["env_step", "return_mean"])
        w.writerows([[5000, value], [10_000, value]])
    (d / "status.json").write_text(
        json.dumps({"status": "finished", "env_step": 10_000, "steps": 10_000})
    )
    if cfg.calibrator.calibrate:  # calibration rows for Fig. 12
        with open(d / "calibration.csv", "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(["env_step", "knob_after", "drop", "bias_normalized"])
            w.writerows(
                [[5200 + 1000 * i, 5 - 0.5 * i + seed, int(5 - 0.5 * i), 0.1] for i in range(4)]
            )


@pytest.fixture(scope="module")
def grid(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("grid")
    for env, by_label in SCORES.items():
        for label, values in by_label.items():
            for seed, v in enumerate(values):
                _run(root, label, env, seed, v)
    # a lone fixed-K group with another N: a family of one fixed K, so not reported
    _run(root, "aqe-n5", "Hopper-v5", 0, 1.0, ensemble_size=5)
    return root


@pytest.fixture(scope="module")
def fams(grid: Path) -> list[dict[str, Any]]:
    return dropsweep.drop_sweep(group_runs([load_run(p) for p in find_runs([grid])]))


def test_the_family_is_found_from_configs_not_labels(fams: list[dict[str, Any]]) -> None:
    assert len(fams) == 1
    assert fams[0]["fixed"] == {"aqe-k0": 0.0, "aqe-k2": 2.0, "aqe-k5": 5.0}
    assert fams[0]["tuned"] == ["stqe"]


def test_best_and_worst_fixed_k_per_env(fams: list[dict[str, Any]]) -> None:
    hop, chee = fams[0]["envs"]["Hopper-v5"], fams[0]["envs"]["HalfCheetah-v5"]
    assert (hop["best"], hop["worst"], hop["gap"]) == ("aqe-k5", "aqe-k0", pytest.approx(200))
    assert (chee["best"], chee["worst"], chee["gap"]) == ("aqe-k0", "aqe-k5", pytest.approx(400))
    assert hop["variants"]["stqe"]["score"]["mean"] == pytest.approx(920 / 3)
    norm = hop["variants"]["stqe"]["normalized"]["values"]
    assert norm == pytest.approx([0.90, 0.95, 1.10])
    assert chee["variants"]["stqe"]["normalized"]["mean"] == pytest.approx(0.85)
    assert chee["variants"]["aqe-k0"]["normalized"]["mean"] == pytest.approx(1.0)
    assert chee["variants"]["aqe-k5"]["normalized"]["mean"] == pytest.approx(0.0)


def test_tuned_against_best_and_worst_paired_on_seeds(fams: list[dict[str, Any]]) -> None:
    hop = fams[0]["envs"]["Hopper-v5"]["tuned"]["stqe"]
    assert hop["vs_best"]["diff"]["values"] == pytest.approx([-10, -10, 10])
    assert hop["vs_best"]["a_ahead"] == 1
    assert hop["vs_best"]["verdict"] == "tied"
    assert hop["vs_worst"]["diff"]["mean"] == pytest.approx(590 / 3)
    assert hop["vs_worst"]["verdict"] == "stqe better"  # p of t-test on 190, 190, 210 < 0.05
    chee = fams[0]["envs"]["HalfCheetah-v5"]["tuned"]["stqe"]
    assert chee["vs_best"]["diff"]["values"] == pytest.approx([-80, -60, -40])
    assert chee["vs_best"]["verdict"] == "aqe-k0 better"


def test_the_t_interval_and_undecided_by_hand(fams: list[dict[str, Any]]) -> None:
    """Hopper stqe − aqe-k5: differences −10, −10, +10, mean −10/3, sd √(400/3), so the
    interval is −10/3 ± t(.975, 2) · 20/3 = −10/3 ± 28.684. It holds 0 but not −gap/2 = −100:
    tied, and yet within half the gap of the best K, so more seeds would not change that."""
    hop = fams[0]["envs"]["Hopper-v5"]["tuned"]["stqe"]
    lo, hi = hop["vs_best"]["t_interval"]
    half = 4.302652729911275 * 20 / 3
    assert (lo, hi) == pytest.approx((-10 / 3 - half, -10 / 3 + half))
    assert hop["vs_best"]["undecided"] is False
    assert stats.t_interval([1.0]) == (pytest.approx(np.nan, nan_ok=True),) * 2


def test_an_undecided_comparison_is_named(tmp_path: Path) -> None:
    """aqe-k0 0, 0, 0 and aqe-k2 100, 100, 100 (gap 100); stqe 0, 100, 50. Against the best:
    −100, 0, −50, mean −50, sd 50, interval −50 ± 4.3027 · 50/√3 = [−174.2, +74.2], which
    holds 0 and −50: undecided; against the worst the mirror image, [−74.2, +174.2].
    Seeds to decide: the interval's width 2 · t_{n−1} · 50/√n must be below gap/2 = 50, so
    t_{n−1}/√n < 0.5: n = 17 gives 2.1199/4.1231 = 0.514, n = 18 gives 2.1098/4.2426 = 0.497."""
    for label, values in (("aqe-k0", [0, 0, 0]), ("aqe-k2", [100, 100, 100]),
                          ("stqe", [0, 100, 50])):  # fmt: skip
        for seed, v in enumerate(values):
            _run(tmp_path, label, "Hopper-v5", seed, v)
    fams = dropsweep.drop_sweep(group_runs([load_run(p) for p in find_runs([tmp_path])]))
    d = fams[0]["envs"]["Hopper-v5"]["tuned"]["stqe"]
    assert d["vs_best"]["t_interval"] == pytest.approx([-174.2, 74.2], abs=0.05)
    assert d["vs_worst"]["t_interval"] == pytest.approx([-74.2, 174.2], abs=0.05)
    assert d["vs_best"]["undecided"] is d["vs_worst"]["undecided"] is True
    assert d["vs_best"]["seeds_to_decide"] == d["vs_worst"]["seeds_to_decide"] == 18
    text = "\n".join(dropsweep.markdown(fams))
    assert "| [-174.2, +74.2] undecided |" in text
    assert (
        "Undecided, so more seeds could decide: Hopper-v5 (stqe − aqe-k2; 18 seeds), "
        "Hopper-v5 (stqe − aqe-k0; 18 seeds)"
    ) in text


def test_seeds_for_width_by_hand() -> None:
    """2 · t_{n−1} · sd/√n against a width, sd 1, from a t table (0.975 quantiles 12.706,
    4.303, 3.182 at 1, 2, 3 degrees of freedom): n = 2 gives 17.97, n = 3 4.969, n = 4 3.182.
    So a width of 18 takes 2 seeds, 17.9 and 5 take 3, 3.2 takes 4. At sd 297 and width 90.8
    (README's Hopper-v5 figures) about 170: the normal approximation (2 · 1.96 · 297/90.8)²
    is 164.4, and t_{n−1} > 1.96 adds a few."""
    assert [stats.seeds_for_width(1.0, w) for w in (18, 17.9, 5, 3.2)] == [2, 3, 3, 4]
    assert 165 <= stats.seeds_for_width(297.0, 90.8) <= 175
    assert stats.seeds_for_width(0.0, 1.0) == 2
    assert stats.seeds_for_width(float("nan"), 1.0) is None
    assert stats.seeds_for_width(1.0, 0.0) is None


def test_fixed_k_with_unequal_seeds_are_ranked_on_the_seeds_they_share(tmp_path: Path) -> None:
    """A sweep under way: aqe-k0 has seeds 0, 1 (200, −100: own mean 50, the lowest), aqe-k2
    and aqe-k5 seed 0 only (150, 100). On the shared seed 0 the best is K0 (200) and the worst
    K5 (100), gap 100, not K2 best and K0 worst as the own means (150, 100, 50) would have it.
    stqe 175, 50 normalises to .75, −.5; aqe-k0 to 1, −2 (mean −.5)."""
    for label, values in (("aqe-k0", [200, -100]), ("aqe-k2", [150]), ("aqe-k5", [100]),
                          ("stqe", [175, 50])):  # fmt: skip
        for seed, v in enumerate(values):
            _run(tmp_path, label, "Hopper-v5", seed, v)
    fams = dropsweep.drop_sweep(group_runs([load_run(p) for p in find_runs([tmp_path])]))
    hop = fams[0]["envs"]["Hopper-v5"]
    assert (hop["best"], hop["worst"], hop["gap"]) == ("aqe-k0", "aqe-k5", pytest.approx(100))
    assert (hop["choice_seeds"], hop["uneven"]) == ([0], True)
    assert hop["variants"]["aqe-k0"]["score"]["mean"] == pytest.approx(50)
    assert hop["variants"]["stqe"]["normalized"]["values"] == pytest.approx([0.75, -0.5])
    assert hop["variants"]["aqe-k0"]["normalized"]["mean"] == pytest.approx(-0.5)
    assert hop["tuned"]["stqe"]["vs_best"]["diff"]["values"] == pytest.approx([-25, 150])
    assert hop["tuned"]["stqe"]["vs_worst"]["diff"]["values"] == pytest.approx([75])
    text = "\n".join(dropsweep.markdown(fams))
    assert "chosen on the seeds every fixed K has finished: Hopper-v5 on seed 0." in text
    assert "| Hopper-v5 | aqe-k0 (K = 0) **best K** |" in text


def test_fixed_k_sharing_no_seed_fall_back_to_their_own_seeds(tmp_path: Path) -> None:
    """aqe-k0 seed 1 only (300), aqe-k2 seed 0 only (100): no seed is shared, so each K's own
    mean ranks them (best K0, worst K2, gap 200) and the line says so."""
    for label, seed, v in (("aqe-k0", 1, 300), ("aqe-k2", 0, 100), ("stqe", 0, 200)):
        _run(tmp_path, label, "Hopper-v5", seed, v)
    fams = dropsweep.drop_sweep(group_runs([load_run(p) for p in find_runs([tmp_path])]))
    hop = fams[0]["envs"]["Hopper-v5"]
    assert (hop["best"], hop["worst"], hop["gap"]) == ("aqe-k0", "aqe-k2", pytest.approx(200))
    assert (hop["choice_seeds"], hop["uneven"]) == ([], True)
    assert "Hopper-v5 on each fixed K's own seeds (none is shared by all)" in "\n".join(
        dropsweep.markdown(fams)
    )


def test_a_balanced_grid_says_nothing_of_unequal_seeds(fams: list[dict[str, Any]]) -> None:
    assert fams[0]["envs"]["Hopper-v5"]["uneven"] is False
    assert (fams[0]["across"]["seeds"], fams[0]["across"]["left_out"]) == ([0, 1, 2], {})
    text = "\n".join(dropsweep.markdown(fams))
    assert "different finished seeds" not in text and "Left out until" not in text


def test_across_envs_normalised_scores_iqm_and_improvement(fams: list[dict[str, Any]]) -> None:
    a = fams[0]["across"]
    assert a["best_by_env"] == {"HalfCheetah-v5": "aqe-k0", "Hopper-v5": "aqe-k5"}
    assert a["winner_differs"] is True
    mn = a["variants"]["stqe"]["mean_normalized"]
    # per seed the mean over the two envs: (.90 + .75)/2, (.95 + .85)/2, (1.10 + .95)/2
    assert mn["values"] == pytest.approx([0.825, 0.90, 1.025])
    # pooled (.75 .85 .90 .95 .95 1.10), one value cut from each end: (.85+.90+.95+.95)/4
    iqm = a["variants"]["stqe"]["iqm_normalized"]
    assert iqm["point"] == pytest.approx(0.9125)
    assert iqm["ci_low"] <= iqm["point"] <= iqm["ci_high"]
    # P(stqe > K5): Hopper 3.5/9 (290 < all; 300 ties 300; 330 > all), HalfCheetah 1
    poi = a["improvement"]["stqe"]
    assert poi["aqe-k5"]["point"] == pytest.approx((3.5 / 9 + 1) / 2)
    # P(stqe > K0): Hopper 1, HalfCheetah 0.5/9 (500 ties 500, the rest below)
    assert poi["aqe-k0"]["point"] == pytest.approx((1 + 0.5 / 9) / 2)
    assert poi["aqe-k0"]["ci_low"] <= poi["aqe-k0"]["point"] <= poi["aqe-k0"]["ci_high"]


def test_across_envs_use_the_seeds_every_variant_has_in_every_env(tmp_path: Path) -> None:
    """A sweep under way: Hopper complete (the grid above), HalfCheetah's fixed K at seeds
    0, 1 only, its stqe at 0, 1, 2. Across envs every figure uses seeds 0, 1: HalfCheetah is
    normalised by K0 (510) and K5 (110), so stqe's 420, 460 read .775, .875; Hopper's .90,
    .95 (seed 2's 1.10 left out). Per seed (.90 + .775)/2 = .8375, (.95 + .875)/2 = .9125.
    IQM of (.775 .875 .90 .95), one cut from each end: .8875. P(stqe > K5): Hopper's 290, 300
    against 300, 310 is 0.5/4, HalfCheetah 1, so .5625. Before, stqe's seed 2 entered its IQM
    and probability, and its mean had 3 seeds where each fixed K had 2."""
    for env, by_label in SCORES.items():
        for label, values in by_label.items():
            cheetah_fixed = env == "HalfCheetah-v5" and label.startswith("aqe")
            for seed, v in enumerate(values[:2] if cheetah_fixed else values):
                _run(tmp_path, label, env, seed, v)
    fams = dropsweep.drop_sweep(group_runs([load_run(p) for p in find_runs([tmp_path])]))
    a = fams[0]["across"]
    assert a["seeds"] == [0, 1]
    assert a["left_out"] == {"HalfCheetah-v5": [2], "Hopper-v5": [2]}
    stqe = a["variants"]["stqe"]
    assert stqe["mean_normalized"]["values"] == pytest.approx([0.8375, 0.9125])
    assert stqe["iqm_normalized"]["point"] == pytest.approx(0.8875)
    assert {v["mean_normalized"]["n"] for v in a["variants"].values()} == {2}
    assert a["improvement"]["stqe"]["aqe-k5"]["point"] == pytest.approx((0.5 / 4 + 1) / 2)
    assert a["single"]["vs"][a["single"]["label"]]["stqe"]["seeds"] == [0, 1]
    text = "\n".join(dropsweep.markdown(fams))
    assert (
        "use the seeds that every variant has finished in every env, 0, 1, so that no env or "
        "variant weighs more for having more finished seeds. Left out until the rest catch "
        "up: HalfCheetah-v5 seed 2; Hopper-v5 seed 2."
    ) in text


def test_across_envs_with_no_seed_shared_fall_back_to_each_variants_own(tmp_path: Path) -> None:
    """Hopper: K0 and K2 seed 0, stqe seed 1 only; no seed is shared by every variant, so each
    variant's across-env figures use its own seeds, and a line says so."""
    for label, seed, v in (("aqe-k0", 0, 100), ("aqe-k2", 0, 300), ("stqe", 1, 200)):
        _run(tmp_path, label, "Hopper-v5", seed, v)
    fams = dropsweep.drop_sweep(group_runs([load_run(p) for p in find_runs([tmp_path])]))
    a = fams[0]["across"]
    assert (a["seeds"], a["left_out"]) == ([], {})
    assert a["variants"]["stqe"]["mean_normalized"]["values"] == pytest.approx([0.5])
    assert "No seed is finished by every variant in every env yet" in "\n".join(
        dropsweep.markdown(fams)
    )


def test_the_best_single_fixed_k_over_envs(fams: list[dict[str, Any]]) -> None:
    """Normalised per seed: Hopper K0 −.05 0 .05, K2 .45 .50 .55, K5 .95 1 1.05; HalfCheetah
    K0 .95 1 1.05, K2 .70 .75 .80, K5 −.05 0 .05. Mean over the envs per seed: K0 and K5 .45
    .50 .55 (mean .5), K2 .575 .625 .675 (.625): one K for both envs would be K2. stqe's
    per-seed means .825 .90 1.025, so stqe − K2 = .25 .275 .35 (mean .2917); sd .0520,
    t = 9.71 on 2 degrees of freedom, p = .0104: stqe better."""
    single = fams[0]["across"]["single"]
    assert single["label"] == "aqe-k2"
    assert single["mean_normalized"] == pytest.approx(0.625)
    p = single["vs"]["aqe-k2"]["stqe"]
    assert p["diff"]["values"] == pytest.approx([0.25, 0.275, 0.35])
    assert p["t_test_p"] == pytest.approx(0.0104, abs=5e-4)
    assert p["verdict"] == "stqe better"
    text = "\n".join(dropsweep.markdown(fams))
    assert "Best single fixed K over these envs (one K kept for every env, chosen with " in text
    assert "| stqe − aqe-k2 | +0.29 " in text


def test_a_tie_for_the_best_single_fixed_k_is_named(tmp_path: Path) -> None:
    """K0 and K5 mirror each other: K5 best on Hopper (normalised .95 1 1.05) and worst on
    HalfCheetah (−.05 0 .05), K0 the other way round, so both have mean normalised .45 .50
    .55 over the two envs. stqe: Hopper .90 .95 1.10, HalfCheetah .75 .85 .95, per seed
    .825 .90 1.025, so stqe − K0 = stqe − K5 = .375 .40 .475 (mean .4167)."""
    scores = {
        "Hopper-v5": {"aqe-k0": [100, 110, 120], "aqe-k5": [300, 310, 320],
                      "stqe": [290, 300, 330]},
        "HalfCheetah-v5": {"aqe-k0": [500, 520, 540], "aqe-k5": [100, 120, 140],
                           "stqe": [420, 460, 500]},
    }  # fmt: skip
    for env, by_label in scores.items():
        for label, values in by_label.items():
            for seed, v in enumerate(values):
                _run(tmp_path, label, env, seed, v)
    fams = dropsweep.drop_sweep(group_runs([load_run(p) for p in find_runs([tmp_path])]))
    single = fams[0]["across"]["single"]
    assert single["tied"] == ["aqe-k0", "aqe-k5"]
    assert single["mean_normalized"] == pytest.approx(0.5)
    for k in ("aqe-k0", "aqe-k5"):
        diff = single["vs"][k]["stqe"]["diff"]["values"]
        assert diff == pytest.approx([0.375, 0.40, 0.475])
    text = "\n".join(dropsweep.markdown(fams))
    assert (
        "hindsight): aqe-k0 (K = 0) and aqe-k5 (K = 5), tied at mean normalised score 0.50 "
        "(no one K is best). Each tuned variant minus each of them, paired on seeds"
    ) in text
    assert "| stqe − aqe-k0 | +0.42 " in text and "| stqe − aqe-k5 | +0.42 " in text
    # stqe's mean normalised .9167: below the best K by .08 of the gap, above the worst by .92
    assert "0.08 of the best-to-worst gap below the best K" in text
    assert "and 0.92 of it above a wrongly chosen K." in text


def test_a_tuned_variant_above_the_best_k_reads_above() -> None:
    assert dropsweep._gap(0.53) == "0.53 of the best-to-worst gap above"
    assert dropsweep._gap(-0.52, "of it ") == "0.52 of it below"


def test_the_estimators_by_hand() -> None:
    x = [np.array([1.0, 2, 3]), np.array([0.0, 0.5, 4, 5])]
    assert float(stats.pooled_iqm(*x)) == pytest.approx(2.1)  # (.5 + 1 + 2 + 3 + 4)/5
    assert float(
        stats.probability_of_improvement(np.array([1.0, 2]), np.array([1.0, 0]))
    ) == pytest.approx(3.5 / 4)
    point, lo, hi = stats.stratified_interval([[1.0, 1.0], [1.0, 1.0]], stats.pooled_iqm)
    assert point == lo == hi == 1.0  # no spread, no interval width
    _, lo, hi = stats.stratified_interval([[1.0], [2.0, 3.0]], stats.pooled_iqm)
    assert np.isnan(lo) and np.isnan(hi)  # a stratum of one run: no interval


def test_the_stratified_interval_resamples_within_each_stratum() -> None:
    """A stratified bootstrap never moves runs between strata: with stratum A all 0 and B all
    1, every resample's pooled mean is exactly 0.5 (an unstratified one would vary)."""

    def mean(*xs: np.ndarray, axis: int = -1) -> np.ndarray:
        return np.mean(np.concatenate(xs, axis=axis), axis=axis)

    point, lo, hi = stats.stratified_interval([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]], mean)
    assert point == lo == hi == pytest.approx(0.5)


def test_report_has_the_section_and_fig12(grid: Path, tmp_path: Path) -> None:
    md = report.write_report([grid], tmp_path / "rep", command="stqe report grid")
    text = md.read_text()
    assert "## Fixed K against tuned K" in text
    assert "the best fixed K differs between envs" in text
    assert "| Hopper-v5 | stqe − aqe-k0 | +196.7" in text
    assert "No comparison with 2 or more seeds is undecided" in text
    assert (tmp_path / "rep" / "fig12_drop_by_env.png").read_bytes()[:4] == b"\x89PNG"
    assert "fig12_drop_by_env.png" in text
    data = json.loads((tmp_path / "rep" / "report.json").read_text())
    assert data["drop_sweep"][0]["across"]["winner_differs"] is True


def test_same_winner_everywhere_is_said_plainly(tmp_path: Path) -> None:
    for env in ("Hopper-v5", "HalfCheetah-v5"):
        for label, values in (("aqe-k0", [1, 2]), ("aqe-k2", [5, 6]), ("stqe", [4, 5])):
            for seed, v in enumerate(values):
                _run(tmp_path, label, env, seed, v)
    groups = group_runs([load_run(p) for p in find_runs([tmp_path])])
    lines = "\n".join(dropsweep.markdown(dropsweep.drop_sweep(groups)))
    assert "the best fixed K is the same in every env" in lines


def test_a_sweep_in_progress_names_what_it_has_not_run(tmp_path: Path) -> None:
    """A report over a sweep in progress: its sweep.json plans aqe-k5 on Hopper-v5 (no run
    directory yet), so the best fixed K of the finished ones (aqe-k2 over aqe-k0) is said to be
    chosen without it. A finished entry (a reused run), an entry whose run directory exists,
    and a malformed entry are not listed; a directory without sweep.json adds nothing."""
    from stqe.experiments.runs import SWEEP_FILE, planned_runs
    from stqe.experiments.sweeper import SWEEP_FILE as SWEEPER_FILE

    assert SWEEP_FILE == SWEEPER_FILE  # one name, written twice to keep gymnasium out
    root = tmp_path / "sweep"
    for label, values in (("aqe-k0", [100, 110, 120]), ("aqe-k2", [200, 210, 220]),
                          ("stqe", [150, 160, 170])):  # fmt: skip
        for seed, v in enumerate(values):
            _run(root, label, "Hopper-v5", seed, v)
    # a second tuned variant with one unfinished run: in the family, with nothing to score
    _run(root, "stqe-honest", "Hopper-v5", 0, 90.0)
    (root / "stqe-honest/Hopper-v5/s0/status.json").write_text(
        json.dumps({"status": "running", "env_step": 7000, "steps": 10_000})
    )
    entries = [
        {"run_dir": "aqe-k0/Hopper-v5/s0", "label": "aqe-k0", "env": "Hopper-v5", "seed": 0,
         "status": "finished"},
        {"run_dir": "sac/Hopper-v5/s0", "label": "sac", "env": "Hopper-v5", "seed": 0,
         "status": "finished"},  # reused from elsewhere: finished, no directory here
        {"run_dir": "aqe-k2/Hopper-v5/s1", "label": "aqe-k2", "env": "Hopper-v5", "seed": 1,
         "status": "running"},  # its directory exists with results
        *[{"run_dir": f"aqe-k5/Hopper-v5/s{s}", "label": "aqe-k5", "env": "Hopper-v5",
           "seed": s, "status": "pending"} for s in (0, 2)],
        {"run_dir": "sac/Walker2d-v5/s0", "label": "sac", "env": "Walker2d-v5", "seed": 0,
         "status": "pending"},
        "not an entry",
    ]  # fmt: skip
    (root / SWEEP_FILE).write_text(json.dumps({"format": "stqe-sweep-v1", "runs": entries}))
    planned = planned_runs([root, root / "aqe-k0"])
    assert [(p["label"], p["env"], p["seed"]) for p in planned] == [
        ("aqe-k5", "Hopper-v5", 0), ("aqe-k5", "Hopper-v5", 2), ("sac", "Walker2d-v5", 0)
    ]  # fmt: skip
    text = report.write_report([root], tmp_path / "rep", command="stqe report sweep").read_text()
    fixed_k = text[text.index("## Fixed K against tuned K") : text.index("## Final return")]
    assert (
        "Planned by a sweep in these envs, no results yet: aqe-k5 on Hopper-v5 (seeds 0, 2). "
        "The best and the worst fixed K below are chosen among the fixed K with finished runs"
    ) in fixed_k  # Walker2d-v5 is not an env of this family
    assert "| Hopper-v5 | aqe-k2 (K = 2) **best K** |" in fixed_k
    assert "Planned by a sweep (its sweep.json), no results yet: 3 run(s)." in text
    assert f"| {root} | aqe-k5 | Hopper-v5 | 0, 2 |" in text
    assert f"| {root} | sac | Walker2d-v5 | 0 |" in text
    assert "tuned: stqe, stqe-honest" in fixed_k
    assert "P(stqe > fixed K)" in fixed_k
    assert "P(stqe-honest > fixed K)" not in fixed_k  # no finished run: no empty sentence
    (root / SWEEP_FILE).write_text("{not json")
    assert planned_runs([root]) == []
    assert "Planned by a sweep" not in report.write_report([root], tmp_path / "r2").read_text()


def test_a_run_the_sweep_has_grown_is_not_final(tmp_path: Path) -> None:
    """A study whose TOML grew its steps: s0 finished at 10 000 (status.json says finished),
    but sweep.json now plans 20 000 for it. The report lists it as unfinished, with the reason,
    and leaves it out of the final returns; s1, planned at its own 10 000, stays final; --until
    10000 reads s0 as finished there again."""
    from stqe.experiments.runs import SWEEP_FILE, held_to_plan, planned_steps

    root = tmp_path / "grown"
    for seed, v in enumerate([-150.0, -140.0]):
        _run(root, "stqe", "Pendulum-v1", seed, v)
    entries = [
        {"run_dir": "stqe/Pendulum-v1/s0", "label": "stqe", "env": "Pendulum-v1", "seed": 0,
         "status": "running", "env_step": 10_000, "steps": 20_000},
        {"run_dir": "stqe/Pendulum-v1/s1", "label": "stqe", "env": "Pendulum-v1", "seed": 1,
         "status": "finished", "env_step": 10_000, "steps": 10_000},
        {"run_dir": "stqe/Pendulum-v1/s9", "steps": 20_000},  # no such run directory
    ]  # fmt: skip
    (root / SWEEP_FILE).write_text(json.dumps({"format": "stqe-sweep-v1", "runs": entries}))
    plan = planned_steps([root])
    assert plan == {(root / "stqe/Pendulum-v1/s0").resolve(): 20_000,
                    (root / "stqe/Pendulum-v1/s1").resolve(): 10_000}  # fmt: skip
    s0, s1 = (load_run(root / f"stqe/Pendulum-v1/s{s}") for s in (0, 1))
    grown = held_to_plan(s0, plan)
    assert (grown.status, grown.steps, grown.finished) == ("unfinished", 20_000, False)
    assert "plans 20,000" in grown.reason
    assert held_to_plan(s1, plan) is s1
    data = report.build_report([root])[1]
    assert [u["seed"] for u in data["unfinished"]] == [0]
    (final,) = data["final_return"]
    assert (final["n"], final["n_unfinished"], final["values"]) == (1, 1, [-140.0])
    cut = report.build_report([root], until=10_000)[1]
    assert cut["unfinished"] == []


def test_a_field_added_since_a_run_started_does_not_split_the_family(tmp_path: Path) -> None:
    """The robustness grid's fixed-K runs wrote config.json before `probe_mc_cutoff` existed;
    a tuned run resumed later wrote it (at its default, 0). A missing field reads as its
    default, so they stay one family; a real difference in it still splits them."""
    for label, values in (("aqe-k0", [1, 2, 3]), ("aqe-k2", [5, 6, 7]), ("stqe", [4, 5, 6])):
        for seed, v in enumerate(values):
            _run(tmp_path, label, "Hopper-v5", seed, v)
    for path in (tmp_path / "aqe-k0").rglob("config.json"):
        cfg = json.loads(path.read_text())
        del cfg["run"]["probe_mc_cutoff"]
        path.write_text(json.dumps(cfg))
    fams = dropsweep.drop_sweep(group_runs([load_run(p) for p in find_runs([tmp_path])]))
    assert [f["fixed"] for f in fams] == [{"aqe-k0": 0.0, "aqe-k2": 2.0}]
    assert fams[0]["tuned"] == ["stqe"]
    for path in (tmp_path / "stqe").rglob("config.json"):
        cfg = json.loads(path.read_text())
        cfg["run"]["probe_mc_cutoff"] = 350
        path.write_text(json.dumps(cfg))
    assert dropsweep.drop_sweep(group_runs([load_run(p) for p in find_runs([tmp_path])])) == []


def test_a_probability_of_zero_is_printed() -> None:
    """P(tuned > K) = 0 (every tuned run below every fixed-K run) is a result, not a blank."""
    nan = float("nan")
    assert dropsweep._interval({"point": 0.0, "ci_low": nan, "ci_high": nan}) == "0.00 (n<2)"
    assert dropsweep._interval({"point": 0.0, "ci_low": 0.0, "ci_high": 0.5}) == "0.00 [0.00, 0.50]"
    assert dropsweep._interval({"point": nan, "ci_low": nan, "ci_high": nan}) == "—"
    assert dropsweep._interval({}) == "—"


def test_a_mean_of_zero_is_not_printed_negative() -> None:
    """The worst fixed K's normalised mean is 0 by construction, often a rounding error below
    it: the table reads 0.00, never -0.00 (a real negative value keeps its sign)."""
    tiny = -1e-17
    assert fnum(tiny, ".2f") == "0.00"
    assert fnum(tiny, "+.3f") == "+0.000"
    assert fnum(-0.004, ".2f") == "0.00"
    assert fnum(-0.006, ".2f") == "-0.01"
    assert fnum(0.0, "+.1f") == "+0.0"
    s = {"mean": tiny, "n": 3, "ci_low": -0.32, "ci_high": 0.24}
    assert dropsweep._summ(s, digits=2) == "0.00 [-0.32, 0.24], n=3"
    assert dropsweep._interval({"point": tiny, "ci_low": -0.001, "ci_high": 0.2}) == (
        "0.00 [0.00, 0.20]"
    )
    probe = {"mean": -1e-5, "n": 3, "ci_low": -0.01, "ci_high": 0.01}
    assert markdown._probe_cell(probe) == "+0.000 [-0.010, +0.010]"
