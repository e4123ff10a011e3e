"""Every bad input is refused up front: rc 2, one line ``stqe: error: ...`` naming the field and
the fix, and nothing created on disk. A run that fails once started (bad env data, divergence,
an exception in the env, a full disk) stops with one line too and says so in status.json.

The issue's cases and where each one is tested (in this file unless noted):

- negative or too-large seed ............................ CONFIG_CASES / CLI_CASES "seed ..."
  (a seed past 2**64 through the CLI: test_seed_past_torch_range_through_cli)
- NaN or ±inf in any float field ......................... test_non_finite_float_is_refused,
  test_non_finite_float_through_cli (every float field, generically)
- --drop given to STQE (ignored, yet recorded) ........... "stqe drop"; ACC-TQC keeps its drop:
  test_drop_rules_that_stay_valid
- fractional drop for AQE ................................ "aqe fractional drop"
- --ensemble-size 1 for STQE ............................. "stqe ensemble_size 1" (and ACC-TQC)
- buffer smaller than the batch .......................... "buffer < batch"
- warm-up at or past the run's steps ..................... test_check_run_length;
  through the CLI: test_warmup_past_steps_through_cli
- buffer too large for memory ............................ test_replay_bytes_*,
  test_check_buffer_memory_*; through the CLI: test_huge_buffer_through_cli
- --name ../.. escaping --out ............................ test_name_escaping_out_is_refused
  (../.., .., ., a/b, ../escaped, a leading space)
- stqe eval of a model whose config does not match ....... test_eval_of_weights_that_do_not_
  match_the_config (critic_hidden edited in a saved file)
- stqe plot of a garbage / header-only CSV, a bad
  config.json, --out that is a file ...................... PLOT_CASES, test_plot_* below
- predict with the wrong observation shape ............... test_predict_refuses_a_wrong_
  observation_shape (and a batch (n, 3) gives (n, 1))
- learn(np.int64(10)); numpy scalars as config values .... test_numpy_values_are_stored_plain,
  test_as_int, test_learn_accepts_numpy_int; learn(True), learn(2.5), learn("10"):
  test_learn_refuses_non_integers; evaluate(0), evaluate(seed=-1), stqe eval --seed=-1:
  test_evaluate_refuses_bad_episodes_and_seeds
- a bool where an int is expected (utd=True, seed=False) . CONFIG_CASES "bool ..." (and the
  other type checks of apply_overrides); not reachable through the CLI (argparse parses ints)
- two API runs sharing one run_dir ....................... test_two_api_runs_cannot_share_a_
  run_dir ("in use" while the first is alive, "already holds a run" after it finished)
- full disk (a real ENOSPC: a file symlinked to /dev/full) test_full_disk_through_the_api,
  test_full_disk_through_the_cli (train.csv), test_full_disk_on_resume_through_the_cli (the
  writability probe), test_full_disk_on_resume_names_enospc, test_disk_error_message
- env that raises mid-run ................................ test_env_that_raises_mid_run_through_
  the_api, test_env_that_raises_mid_run_through_the_cli (error.log holds the traceback)
- any other exception in the CLI (rc 1, a crash log) ..... test_unexpected_exception_in_the_cli_
  logs_a_traceback

Guards on a running run (§2):

- non-finite reward / observation / reset observation ... test_non_finite_env_data_stops_the_
  run, test_non_finite_env_data_through_the_cli
- non-finite loss (rewards of 1e38) ...................... test_training_divergence_keeps_the_
  last_good_files (model.pt and checkpoint.pt are not overwritten)
- an env that never ends, in evaluation .................. test_evaluation_of_an_env_that_never_
  ends_is_capped (eval_max_steps)

The evaluation env (a copy of an instance, a factory called again), loading a user env's model,
the evaluation streams and safe loading of crafted files are in tests/test_envs.py.
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch

import stqe
from stqe.api import algorithm_class
from stqe.cli import main
from stqe.config import (
    SECTIONS,
    Config,
    as_int,
    check_buffer_memory,
    check_run_length,
    replay_bytes,
    resolve,
)
from stqe.errors import StqeError
from stqe.logger import RunLogger
from stqe.plotting import plot_runs, read_csv
from stqe.presets import make_config
from stqe.replay import ReplayBuffer

FLOAT_FIELDS = [
    f.name
    for typ in SECTIONS.values()
    for f in dataclasses.fields(typ)
    if str(f.type).startswith("float")
]
#: Small, valid train flags: a case that slipped through validation would still finish fast.
BASE = [
    *("--steps", "10", "--warmup", "5", "--eval-episodes", "1", "--probe-episodes", "0"),
    *("--critic-hidden", "8", "--actor-hidden", "8", "--no-plots", "--no-progress"),
    *("--device", "cpu"),
]


def _refused(rc: int, err: str, needle: str) -> None:
    """rc 2 and exactly one stderr line ``stqe: error: ...`` that matches ``needle``."""
    assert rc == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("stqe: error: "), lines[0]
    assert re.search(needle, lines[0]), (needle, lines[0])


def _train(args: list[str], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> str:
    """Run ``stqe train`` in-process into tmp_path/runs; the stderr it printed."""
    out = tmp_path / "runs"
    rc = main(["train", "--out", str(out), *BASE, *args])
    err = capsys.readouterr().err
    assert rc == 2, err
    assert not out.exists(), sorted(out.rglob("*"))  # no stub run directory
    return err


# ----------------------------------------------------------------------- config: API and CLI
#: name -> (algo, keyword overrides, regex the error must match)
CONFIG_CASES: dict[str, tuple[str, dict[str, Any], str]] = {
    "seed -1": (
        "sac",
        {"seed": -1},
        r"^seed must lie in \[0, 4294967295\] \(numpy's seed range\), got -1$",
    ),
    "seed 2**32": ("sac", {"seed": 2**32}, r"seed must lie in \[0, 4294967295\].*4294967296"),
    "seed 2**64": ("sac", {"seed": 2**64}, r"seed must lie in \[0, 4294967295\]"),
    "stqe drop": ("stqe", {"drop": 3}, r"^drop=3 is not used by STQE .*--calib-init"),
    "aqe fractional drop": ("aqe", {"drop": 2.5}, r"^drop=2\.5 must be a whole number"),
    "stqe ensemble_size 1": (
        "stqe",
        {"ensemble_size": 1},
        r"^STQE/mean_of_lowest with the calibrator needs ensemble_size\*outputs >= 2 .*"
        r"ensemble_size=1 x outputs=1 = 1; raise --ensemble-size or --outputs$",
    ),
    "acc-tqc 1x1": (
        "acc-tqc",
        {"ensemble_size": 1, "outputs": 1},
        r"^ACC-TQC/truncated_quantiles with the calibrator needs ensemble_size\*outputs >= 2",
    ),
    "buffer < batch": (
        "sac",
        {"buffer_size": 100, "batch_size": 256},
        r"^buffer_size \(100\) is smaller than batch_size \(256\).*--buffer-size",
    ),
    "bool utd": ("sac", {"utd": True}, r"^utd must be an integer, got True \(bool\)$"),
    "bool seed": ("sac", {"seed": False}, r"^seed must be an integer, got False \(bool\)$"),
    "numpy bool int": ("sac", {"utd": np.bool_(True)}, r"^utd must be an integer"),
    "float utd": ("sac", {"utd": 2.0}, r"^utd must be an integer, got 2\.0 \(float\)$"),
    "str lr": ("sac", {"lr": "0.1"}, r"^lr must be a number, got '0\.1' \(str\)$"),
    "bool lr": ("sac", {"lr": True}, r"^lr must be a number, got True \(bool\)$"),
    "None lr": ("sac", {"lr": None}, r"^lr must not be None"),
    "int plots": ("sac", {"plots": 1}, r"^plots must be true or false \(a bool\), got 1"),
    "int str": ("sac", {"actor_reads": 1}, r"^actor_reads must be a string, got 1 \(int\)$"),
    "bool in list": (
        "sac",
        {"critic_hidden": [True, 8]},
        r"^critic_hidden must be a list of integers",
    ),
    "int list": ("sac", {"actor_hidden": 64}, r"^actor_hidden must be a list of integers"),
    "choices": ("sac", {"rule": "median"}, r"^rule must be one of min_of_subset, mean_of_lowest"),
    "negative mc cutoff": (
        "stqe",
        {"calib_mc_cutoff": -1},
        r"^calib_mc_cutoff must be >= 0 \(0 uses every step\), got -1$",
    ),
    "calib_tail choice": (
        "stqe",
        {"calib_tail": "mc"},
        r"^calib_tail must be one of none, bootstrap, got 'mc'$",
    ),
    "calib_soft_return int": (
        "stqe",
        {"calib_soft_return": 1},
        r"^calib_soft_return must be true or false \(a bool\), got 1 \(int\)$",
    ),
}


@pytest.mark.parametrize("case", list(CONFIG_CASES))
def test_config_is_refused(case: str) -> None:
    algo, overrides, needle = CONFIG_CASES[case]
    with pytest.raises(StqeError, match=needle):
        resolve(make_config(algo, "Pendulum-v1", **overrides), 1)


@pytest.mark.parametrize("case", [c for c in CONFIG_CASES if c != "seed 2**64"])
def test_config_is_refused_by_the_api(case: str, tmp_path: Path) -> None:
    algo, overrides, needle = CONFIG_CASES[case]
    kw = {"device": "cpu", **overrides}
    with pytest.raises(StqeError, match=needle):
        algorithm_class(algo)("Pendulum-v1", run_dir=tmp_path / "runs", tensorboard=False, **kw)
    assert not (tmp_path / "runs").exists()


def test_api_class_refuses_bools_for_ints() -> None:
    with pytest.raises(StqeError, match=r"utd must be an integer, got True \(bool\)"):
        stqe.SAC("Pendulum-v1", utd=True, device="cpu")
    with pytest.raises(StqeError, match=r"seed must be an integer, got False \(bool\)"):
        stqe.SAC("Pendulum-v1", seed=False, device="cpu")


#: name -> (train flags, regex the one error line must match)
CLI_CASES: dict[str, tuple[list[str], str]] = {
    "seed -1": (
        ["--seed=-1"],
        r"seed must lie in \[0, 4294967295\] \(numpy's seed range\), got -1",
    ),
    "seed 2**32": (["--seed", str(2**32)], r"seed must lie in \[0, 4294967295\]"),
    "stqe drop": (["--algo", "stqe", "--drop", "3"], r"drop=3 is not used by STQE.*--calib-init"),
    "stqe drop 0.5": (["--algo", "stqe", "--drop", "0.5"], r"drop=0\.5 is not used by STQE"),
    "aqe fractional drop": (["--algo", "aqe", "--drop", "2.5"], r"drop=2\.5 must be a whole"),
    "stqe ensemble_size 1": (
        ["--algo", "stqe", "--ensemble-size", "1"],
        r"STQE/mean_of_lowest with the calibrator needs ensemble_size\*outputs >= 2.*--outputs$",
    ),
    "buffer < batch": (
        ["--buffer-size", "100", "--batch-size", "256"],
        r"buffer_size \(100\) is smaller than batch_size \(256\)",
    ),
    "lr inf": (["--lr=inf"], r"lr must be a finite number, got inf"),
    "tau -inf": (["--tau=-inf"], r"tau must be a finite number, got -inf"),
    "gamma inf": (["--gamma", "inf"], r"gamma must be a finite number"),
    "negative mc cutoff": (
        ["--algo", "stqe", "--calib-mc-cutoff=-5"],
        r"calib_mc_cutoff must be >= 0 \(0 uses every step\), got -5$",
    ),
    "T3 negative threads": (["--threads=-3"], r"threads must be >= 0 .*got -3$"),
}


@pytest.mark.parametrize("case", list(CLI_CASES))
def test_cli_refuses(case: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    args, needle = CLI_CASES[case]
    _refused(2, _train(args, tmp_path, capsys), needle)


def test_stqe_ensemble_message_names_no_unset_field() -> None:
    with pytest.raises(StqeError) as info:
        resolve(make_config("stqe", ensemble_size=1), 1)
    assert "calib_init" not in str(info.value) and "calib_max" not in str(info.value)


def test_seed_past_torch_range_through_cli(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    _refused(2, _train(["--seed", str(2**64)], tmp_path, capsys), r"seed must lie in")


# --------------------------------------------------------------------- non-finite float fields
@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
@pytest.mark.parametrize("name", FLOAT_FIELDS)
def test_non_finite_float_is_refused(name: str, value: float) -> None:
    cfg = make_config("stqe", **{name: value})
    with pytest.raises(StqeError, match=rf"^{name} must be a finite number, got -?(nan|inf)$"):
        resolve(cfg, 1)


@pytest.mark.parametrize("name", FLOAT_FIELDS)
def test_non_finite_float_through_cli(
    name: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    err = _train(["--" + name.replace("_", "-"), "nan"], tmp_path, capsys)
    _refused(2, err, rf"{name} must be a finite number, got nan")


def test_float_fields_are_all_covered() -> None:
    expected = {"drop", "calib_init", "calib_max", "calib_lr", "calib_ema", "lr", "gamma", "tau"}
    assert expected | {"init_alpha", "target_entropy"} <= set(FLOAT_FIELDS)


# --------------------------------------------------------------------------- still valid
def test_drop_rules_that_stay_valid() -> None:
    acc = resolve(make_config("acc-tqc", drop=2.0), 1)  # ACC-TQC starts d from drop
    assert (acc.knob_init, acc.knob_max, acc.knob_scale) == (2.0, 5.0, 5.0)
    stqe_ = resolve(make_config("stqe", drop=0, calib_init=3), 1)  # drop 0 is the default
    assert (stqe_.knob_init, stqe_.knob_max) == (3.0, 9.0)
    assert resolve(make_config("stqe", ensemble_size=2), 1).knob_init == 1.0
    assert make_config("aqe", drop=3.0).target.drop == 3.0  # a whole float is fine
    resolve(make_config("sac", buffer_size=256, batch_size=256, seed=2**32 - 1), 1)


@pytest.mark.parametrize("algo", ["sac", "redq", "aqe", "stqe", "tqc", "acc-tqc"])
def test_presets_resolve_as_before(algo: str) -> None:
    expected = {
        "sac": (0.0, 0.0, 1.0),
        "redq": (0.0, 0.0, 1.0),
        "aqe": (5.0, 9.0, 1.0),
        "stqe": (5.0, 9.0, 1.0),
        "tqc": (2.0, 5.0, 5.0),
        "acc-tqc": (2.5, 5.0, 5.0),
    }[algo]
    res = resolve(make_config(algo), 1)
    assert (res.knob_init, res.knob_max, res.knob_scale) == expected
    assert res.target_entropy == -1.0


# ------------------------------------------------------------------ numpy scalars and as_int
def test_numpy_values_are_stored_plain() -> None:
    cfg = make_config(
        "sac",
        utd=np.int64(3),
        seed=np.uint32(7),
        lr=np.float32(1e-3),
        gamma=np.float64(0.98),
        drop=np.int32(0),
        plots=np.bool_(False),
        critic_hidden=(np.int64(16), 16),
        calib_init=2,
    )
    o, r = cfg.optim, cfg.run
    assert type(o.utd) is int and type(r.seed) is int and type(cfg.target.drop) is float
    assert type(o.lr) is float and o.lr == float(np.float32(1e-3)) and type(o.gamma) is float
    assert type(r.plots) is bool and cfg.critic.critic_hidden == [16, 16]
    assert type(cfg.critic.critic_hidden[0]) is int and type(cfg.calibrator.calib_init) is float
    d = json.loads(json.dumps(cfg.to_dict()))  # config.json is written with json.dumps
    assert Config.from_dict(d) == cfg


def test_from_dict_checks_types() -> None:
    with pytest.raises(StqeError, match=r"utd must be an integer, got True \(bool\)"):
        Config.from_dict({"algo": "sac", "optim": {"utd": True}})
    with pytest.raises(StqeError, match="config section 'optim' must be an object"):
        Config.from_dict({"optim": [1]})


def test_as_int() -> None:
    assert as_int(np.int64(10), "total_timesteps") == 10
    assert type(as_int(np.uint8(3), "n")) is int and as_int(7, "n") == 7
    for bad in (True, np.bool_(False), 10.0, "10", None):
        with pytest.raises(StqeError, match=r"^total_timesteps must be an integer, got "):
            as_int(bad, "total_timesteps")


def test_learn_accepts_numpy_int() -> None:
    model = stqe.SAC(
        "Pendulum-v1",
        device="cpu",
        tensorboard=False,
        **dict(warmup=5, batch_size=4, buffer_size=100, critic_hidden=[8], actor_hidden=[8]),
        **dict(eval_episodes=1, probe_episodes=0, plots=False),
    )
    model.learn(np.int64(10))
    assert model.num_timesteps == 10


# ------------------------------------------------------------------------ warm-up vs steps
def test_check_run_length() -> None:
    msg = (
        "warmup (10) >= steps (10): this run would end before its first gradient step; "
        "lower --warmup or raise --steps"
    )
    with pytest.raises(StqeError, match=f"^{re.escape(msg)}$"):
        check_run_length(make_config("sac", warmup=10, steps=10))
    with pytest.raises(StqeError, match=r"warmup \(5000\) >= steps \(100\)"):
        check_run_length(make_config("sac", steps=100))
    check_run_length(make_config("sac", warmup=9, steps=10))
    with pytest.raises(StqeError, match=r"^steps must be a positive integer"):
        check_run_length(make_config("sac", warmup=0, steps=0))
    resolve(make_config("sac", warmup=10, steps=10), 1)  # not a resolve() check (API learn(n))


def test_warmup_past_steps_through_cli(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    err = _train(["--warmup", "10", "--steps", "10"], tmp_path, capsys)
    _refused(2, err, r"warmup \(10\) >= steps \(10\).*lower --warmup or raise --steps$")


# --------------------------------------------------------------------- replay buffer memory
def test_replay_bytes_matches_the_buffer() -> None:
    assert replay_bytes(10, 3, 1) == 10 * (2 * 3 + 1 + 3) * 4
    buf = ReplayBuffer(7, 5, 2, torch.device("cpu"))
    tensors = [v for v in vars(buf).values() if isinstance(v, torch.Tensor)]
    assert sum(t.numel() * t.element_size() for t in tensors) == replay_bytes(7, 5, 2)


def test_check_buffer_memory_refuses_too_large() -> None:
    cfg = make_config("sac", buffer_size=100_000_000)
    msg = (
        "replay buffer of 100000000 transitions needs 3.7 GiB but only 1.0 GiB of memory is "
        "available; lower --buffer-size"
    )
    with pytest.raises(StqeError, match=f"^{re.escape(msg)}$"):
        check_buffer_memory(cfg, 3, 1, "cpu", available=2**30)
    with pytest.raises(StqeError, match="lower --buffer-size"):
        check_buffer_memory(cfg, 3, 1, "cuda", available=2**30)


def test_check_buffer_memory_passes() -> None:
    cfg = make_config("sac", buffer_size=1000)
    check_buffer_memory(cfg, 3, 1, "cpu", available=replay_bytes(1000, 3, 1))
    check_buffer_memory(cfg, 3, 1, "cpu")  # this machine's MemAvailable
    check_buffer_memory(cfg, 3, 1, "meta")  # unknown device type: not measured, not refused
    with pytest.raises(StqeError, match=r"needs 37252903\.0 GiB but only [\d.]+ GiB"):  # 40 PB
        check_buffer_memory(make_config("sac", buffer_size=10**15), 3, 1, "cpu")


def test_huge_buffer_through_cli(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # 10**15 transitions (40 PB) is past any address space, so even unwired it fails at once.
    err = _train(["--buffer-size", str(10**15)], tmp_path, capsys)
    _refused(2, err, r"replay buffer of 1000000000000000 transitions needs .* GiB")


# ----------------------------------------------------------------------------------- plot
GOOD_CONFIG = json.dumps({"algo": "sac", "run": {"env": "Pendulum-v1"}})
HEADER = ",".join(RunLogger.EVAL) + "\n"


def _eval_rows(n: int = 2) -> str:
    rows = []
    for i in range(1, n + 1):
        row = {k: "0.5" for k in RunLogger.EVAL}
        row.update(env_step=str(200 * i), return_mean=str(-1000.0 + i))
        rows.append(",".join(row[k] for k in RunLogger.EVAL))
    return HEADER + "\n".join(rows) + "\n"


def _run(root: Path, name: str, files: dict[str, str | bytes]) -> Path:
    """A hand-made run directory (no training): eval.csv with rows and config.json, replaced by
    ``files``."""
    run = root / name
    run.mkdir()
    for fname, content in {"eval.csv": _eval_rows(), "config.json": GOOD_CONFIG, **files}.items():
        path = run / fname
        if isinstance(content, bytes):
            path.write_bytes(content)
        else:
            path.write_text(content)
    return run


JUNK = bytes(range(256)) * 8
#: name -> (files of the run, regex of the error; RUN is the run directory)
PLOT_CASES: dict[str, tuple[dict[str, str | bytes], str]] = {
    "binary eval.csv": ({"eval.csv": JUNK}, r"'RUN/eval\.csv' is not a readable CSV log"),
    "no env_step": ({"eval.csv": "foo,bar\n1,2\n"}, r"'RUN/eval\.csv' .*no env_step column"),
    "extra fields": ({"eval.csv": "env_step,a\n1,2,3\n"}, r"'RUN/eval\.csv' .*line 2 has 3"),
    "env_step text": ({"eval.csv": "env_step,a\nabc,2\n"}, r"'RUN/eval\.csv' .*env_step 'abc'"),
    "binary calibration.csv": ({"calibration.csv": JUNK}, r"'RUN/calibration\.csv' is not a"),
    "header-only eval.csv": (
        {"eval.csv": HEADER},
        r"^'RUN' has no evaluation rows yet \(eval\.csv is empty\); "
        r"plot it after its first evaluation$",
    ),
    "empty eval.csv": ({"eval.csv": ""}, r"^'RUN' has no evaluation rows yet"),
    "config not JSON": ({"config.json": "{not json"}, r"^'RUN/config\.json' is not valid JSON"),
    "config a list": ({"config.json": "[1, 2]"}, r"^'RUN/config\.json' must hold a JSON object"),
    "config binary": ({"config.json": JUNK}, r"^'RUN/config\.json' is not valid JSON"),
}


def _needle(pattern: str, run: Path) -> str:
    return pattern.replace("RUN", re.escape(str(run)))


@pytest.mark.parametrize("case", list(PLOT_CASES))
def test_plot_is_refused(case: str, tmp_path: Path) -> None:
    files, pattern = PLOT_CASES[case]
    run = _run(tmp_path, "run", files)
    with pytest.raises(StqeError, match=_needle(pattern, run)):
        plot_runs([run], tmp_path / "figs")
    assert not (tmp_path / "figs").exists() and not (run / "plots").exists()


@pytest.mark.parametrize("case", list(PLOT_CASES))
def test_plot_is_refused_through_cli(
    case: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    files, pattern = PLOT_CASES[case]
    run = _run(tmp_path, "run", files)
    rc = main(["plot", str(run), "--out", str(tmp_path / "figs")])
    captured = capsys.readouterr()
    _refused(rc, captured.err, _needle(pattern, run).lstrip("^"))
    assert captured.out == ""
    assert not (tmp_path / "figs").exists() and not (run / "plots").exists()


def test_plot_default_out_not_created_on_error(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    run = _run(tmp_path, "run", {"eval.csv": HEADER})
    assert main(["plot", str(run)]) == 2
    assert "no evaluation rows yet" in capsys.readouterr().err
    assert not (run / "plots").exists()


@pytest.mark.parametrize("where", ["is", "under"])
def test_plot_out_is_a_file(where: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    run = _run(tmp_path, "run", {})
    blocker = tmp_path / "a_file"
    blocker.write_text("keep me")
    out = blocker if where == "is" else blocker / "sub"
    needle = (
        f"--out '{out}' is a file; give a directory"
        if where == "is"
        else f"--out '{out}' lies under the file '{blocker}'; give a directory"
    )
    with pytest.raises(StqeError, match=f"^{re.escape(needle)}$"):
        plot_runs([run], out)
    rc = main(["plot", str(run), "--out", str(out)])
    _refused(rc, capsys.readouterr().err, re.escape(needle))
    assert blocker.read_text() == "keep me" and not (run / "plots").exists()


def test_plot_skips_an_empty_run_beside_full_ones(tmp_path: Path) -> None:
    full = _run(tmp_path, "full", {})
    empty = _run(tmp_path, "empty", {"eval.csv": HEADER})
    with pytest.warns(UserWarning, match=f"skipping '{re.escape(str(empty))}': no evaluation"):
        written = plot_runs([empty, full], tmp_path / "figs")
    assert [p.name for p in written] == ["learning_curve.png", "bias_probe.png"]
    assert all(p.is_file() for p in written)


def test_read_csv_empty_and_missing(tmp_path: Path) -> None:
    (tmp_path / "h.csv").write_text(HEADER)
    (tmp_path / "z.csv").write_text("")
    assert read_csv(tmp_path / "h.csv") == {}
    assert read_csv(tmp_path / "z.csv") == {}
    assert read_csv(tmp_path / "missing.csv") == {}
    (tmp_path / "partial.csv").write_text("env_step,a,b\n1,2,3\n2,4")  # a row being written
    cols = read_csv(tmp_path / "partial.csv")
    assert cols["env_step"].tolist() == [1.0] and cols["b"].tolist() == [3.0]
    (tmp_path / "short.csv").write_text("env_step,a,b\n1,2,3\n2,4\n")  # a row cut short
    with pytest.raises(StqeError, match=r"short\.csv' is not an stqe CSV log: line 3 has 2 "):
        read_csv(tmp_path / "short.csv")
    (tmp_path / "gaps.csv").write_text("env_step,a,b\n1,,3\n")  # empty cells
    assert np.isnan(read_csv(tmp_path / "gaps.csv")["a"][0])


# ============================================================ trainer / CLI cases of the issue
#: Small, valid API overrides for the runs below (a few hundred env steps at most).
SMALL: dict[str, Any] = dict(
    critic_hidden=[16, 16],
    actor_hidden=[16, 16],
    batch_size=16,
    warmup=32,
    buffer_size=1000,
    eval_every=100_000,
    eval_episodes=1,
    probe_episodes=0,
    log_every=100_000,
    device="cpu",
    plots=False,
)


class ToyEnv(gym.Env):
    """A 2-d observation, a 1-d action, 20-step episodes (no TimeLimit) and one optional fault,
    counted in env steps since construction (the eval env is a separate copy)."""

    def __init__(
        self,
        raise_at: int | None = None,
        nan_reward_at: int | None = None,
        nan_obs_at: int | None = None,
        nan_reset_from: int | None = None,
        huge_reward_from: int | None = None,
        episode: int | None = 20,
    ) -> None:
        self.action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
        self.observation_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.raise_at, self.nan_reward_at, self.nan_obs_at = raise_at, nan_reward_at, nan_obs_at
        self.nan_reset_from, self.huge_reward_from = nan_reset_from, huge_reward_from
        self.episode = episode
        self.total = self.t = 0

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        self.t = 0
        obs = np.zeros(2, np.float32)
        if self.nan_reset_from is not None and self.total >= self.nan_reset_from:
            obs[1] = np.nan
        return obs, {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        self.total += 1
        self.t += 1
        if self.total == self.raise_at:
            raise RuntimeError(f"boom at env step {self.total}")
        obs = np.array([np.sin(self.t), np.cos(self.t)], np.float32)
        reward = 1.0 - float(np.square(action).sum())
        if self.total == self.nan_obs_at:
            obs[0] = np.nan
        if self.total == self.nan_reward_at:
            reward = math.nan
        if self.huge_reward_from is not None and self.total >= self.huge_reward_from:
            reward = 1e38  # finite, but its squared TD error overflows float32
        truncated = self.episode is not None and self.t >= self.episode
        return obs, reward, False, truncated, {}


def _failed(rc: int, err: str, needle: str, code: int = 2) -> str:
    """rc ``code``, no traceback, and exactly one stderr line ``stqe: error: ...`` matching
    ``needle`` (beside the 'stqe: training ...' banner of a run that started); that line."""
    assert rc == code, err
    assert "Traceback" not in err, err
    lines = err.strip().splitlines()
    errors = [ln for ln in lines if ln.startswith("stqe: error: ")]
    assert len(errors) == 1, err
    assert all(ln.startswith(("stqe: training ", "stqe: error: ")) for ln in lines), err
    assert re.search(needle, errors[0]), (needle, errors[0])
    return errors[0]


def _status(run: Path) -> dict[str, Any]:
    return json.loads((run / "status.json").read_text())


@pytest.fixture(scope="module")
def saved_sac(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny SAC trained for a few steps on Pendulum-v1 and saved with the API."""
    path = tmp_path_factory.mktemp("saved") / "sac.pt"
    model = stqe.SAC("Pendulum-v1", tensorboard=False, **{**SMALL, "warmup": 8, "batch_size": 8})
    model.learn(16)
    model.save(path)
    return path


# ------------------------------------------------------------------- --name escaping --out
@pytest.mark.parametrize("name", ["../..", "..", ".", "a/b", "../escaped", " run"])
def test_name_escaping_out_is_refused(
    name: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    work = tmp_path / "work"
    work.mkdir()
    before = sorted(tmp_path.parent.iterdir())
    err = _train(["--name", name], work, capsys)
    _refused(2, err, rf"--name '{re.escape(name)}' must be a plain directory name .*--out")
    assert not any(work.iterdir()) and [p.name for p in tmp_path.iterdir()] == ["work"]
    assert sorted(tmp_path.parent.iterdir()) == before


# ------------------------------------------------------- eval of weights that do not fit
def test_eval_of_weights_that_do_not_match_the_config(
    saved_sac: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    data = torch.load(saved_sac, map_location="cpu", weights_only=True)
    assert data["config"]["critic"]["critic_hidden"] == [16, 16]
    data["config"]["critic"]["critic_hidden"] = [64, 64]
    crafted = tmp_path / "crafted.pt"
    torch.save(data, crafted)
    rc = main(["eval", str(crafted), "--episodes", "1", "--device", "cpu"])
    captured = capsys.readouterr()
    _refused(
        rc,
        captured.err,
        rf"'{re.escape(str(crafted))}''s weights do not match its config \(ensemble_size, "
        r"outputs, hidden sizes\): ",
    )
    assert captured.out == ""
    with pytest.raises(StqeError, match="weights do not match its config"):
        stqe.load(crafted, device="cpu")
    assert main(["eval", str(saved_sac), "--episodes", "1", "--device", "cpu"]) == 0  # the original


# ------------------------------------------------------------------------ predict shapes
def test_predict_refuses_a_wrong_observation_shape() -> None:
    model = stqe.SAC("Pendulum-v1", tensorboard=False, **SMALL)
    for bad in (np.zeros(4), np.zeros((2, 4)), np.zeros((0, 3)), np.zeros((1, 1, 3)), 0.5):
        shape = np.shape(bad)
        msg = f"predict: observation has shape {shape}, expected (3,) or (n, 3) for a batch"
        with pytest.raises(StqeError, match=f"^{re.escape(msg)}$"):
            model.predict(bad)
    action, state = model.predict(np.zeros(3))
    assert action.shape == (1,) and state is None
    batch, _ = model.predict(np.random.default_rng(0).normal(size=(5, 3)))
    assert batch.shape == (5, 1) and batch.dtype == np.float32
    assert np.all(np.abs(batch) <= 2.0)  # Pendulum's torque bounds
    single = np.stack([model.predict(np.full(3, v))[0] for v in (0.1, 0.2)])
    np.testing.assert_allclose(model.predict(np.array([[0.1] * 3, [0.2] * 3]))[0], single)


# ------------------------------------------------------------------- learn(total_timesteps)
# learn(np.int64(10)) is test_learn_accepts_numpy_int above.
@pytest.mark.parametrize(
    "bad, shown",
    [
        (True, r"True \(bool\)"),
        (2.5, r"2\.5 \(float\)"),
        (np.bool_(True), r"\S*True\S* \(bool\)"),
        ("10", "'10'"),
    ],
)
def test_learn_refuses_non_integers(bad: Any, shown: str) -> None:
    model = stqe.SAC("Pendulum-v1", tensorboard=False, **SMALL)
    with pytest.raises(StqeError, match=rf"^total_timesteps must be an integer, got {shown}"):
        model.learn(bad)
    assert model.num_timesteps == 0


# ---------------------------------------------------------------- two runs, one run_dir
def test_two_api_runs_cannot_share_a_run_dir(tmp_path: Path) -> None:
    run = tmp_path / "run"
    first = stqe.SAC("Pendulum-v1", run_dir=run, tensorboard=False, **SMALL)
    with pytest.raises(StqeError, match=rf"^run directory '{re.escape(str(run))}' is in use by"):
        stqe.SAC("Pendulum-v1", run_dir=run, tensorboard=False, **SMALL)
    first.learn(60)
    first.close()
    files = {p.name: p.read_bytes() for p in sorted(run.iterdir()) if p.is_file()}
    assert {"train.csv", "eval.csv", "model.pt", "checkpoint.pt", "status.json"} <= set(files)
    assert len(read_csv(run / "eval.csv")["env_step"]) == 1
    msg = (
        rf"^run directory '{re.escape(str(run))}' already holds a run \(status: finished\); "
        rf"continue it with `stqe train --resume {re.escape(str(run))}` or "
        rf"stqe\.load\('{re.escape(str(run))}'\), or choose a new one$"
    )
    with pytest.raises(StqeError, match=msg):
        stqe.SAC("Pendulum-v1", run_dir=run, tensorboard=False, **SMALL)
    with pytest.raises(StqeError, match="already holds a run"):  # another algorithm too
        stqe.AQE("Pendulum-v1", run_dir=run, tensorboard=False, **SMALL)
    assert {p.name: p.read_bytes() for p in sorted(run.iterdir()) if p.is_file()} == files


# ------------------------------------------------------------------------------ full disk
needs_dev_full = pytest.mark.skipif(not Path("/dev/full").exists(), reason="no /dev/full")


@needs_dev_full
def test_full_disk_through_the_api(tmp_path: Path) -> None:
    run = tmp_path / "run"
    model = stqe.SAC("Pendulum-v1", run_dir=run, tensorboard=False, **SMALL)
    (run / "train.csv").symlink_to("/dev/full")  # every write there fails with ENOSPC
    msg = f"cannot write '{run / 'train.csv'}': No space left on device (ENOSPC)"
    with pytest.raises(StqeError, match=f"^{re.escape(msg)}$"):
        model.learn(40)
    model.close()
    assert not (run / "model.pt").exists() and not (run / "checkpoint.pt").exists()


@needs_dev_full
def test_full_disk_through_the_cli(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    # `stqe train` only writes into a new or empty run directory, so the disk "fills up" just
    # after the trainer created it: its train.csv becomes /dev/full before the first row.
    from stqe.trainer import Trainer

    real = Trainer.run_until

    def run_until(self: Trainer, *args: Any, **kw: Any) -> None:
        assert self.run_dir is not None
        (self.run_dir / "train.csv").symlink_to("/dev/full")
        real(self, *args, **kw)

    monkeypatch.setattr(Trainer, "run_until", run_until)
    out = tmp_path / "runs"
    rc = main(["train", "--out", str(out), "--name", "run", *BASE, "--algo", "sac"])
    msg = f"cannot write '{out / 'run' / 'train.csv'}': No space left on device (ENOSPC)"
    line = _failed(rc, capsys.readouterr().err, re.escape(msg))
    assert line == f"stqe: error: {msg}"
    assert not (out / "run" / "model.pt").exists()


def _hand_made_run(run: Path) -> None:
    """A run directory killed before its first checkpoint: config.json only."""
    run.mkdir(parents=True)
    cfg = make_config("sac", **{**SMALL, "steps": 40})
    (run / "config.json").write_text(json.dumps(cfg.to_dict()))


@needs_dev_full
def test_full_disk_on_resume_through_the_cli(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # No patching: `--resume` of a run with no checkpoint restarts it in place, and the
    # writability probe RUN/.write-test (a plain write, not an atomic rename) hits the kernel's
    # ENOSPC. The restart checks everything before it says so or deletes anything: one line.
    run = tmp_path / "run"
    _hand_made_run(run)
    (run / ".write-test").symlink_to("/dev/full")
    config = (run / "config.json").read_bytes()
    rc = main(["train", "--resume", str(run), "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 2 and "Traceback" not in err, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("stqe: error: "), err
    assert f"'{run}'" in lines[0] and "No space left on device" in lines[0], lines[0]
    assert not (run / "model.pt").exists() and not (run / "train.csv").exists()
    assert (run / "config.json").read_bytes() == config


@needs_dev_full
def test_full_disk_on_resume_names_enospc(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    run = tmp_path / "run"
    _hand_made_run(run)
    (run / ".write-test").symlink_to("/dev/full")
    assert main(["train", "--resume", str(run), "--no-progress"]) == 2
    line = capsys.readouterr().err.strip().splitlines()[-1]
    assert "(ENOSPC)" in line and str(run) in line and "--out" not in line, line


def test_disk_error_message() -> None:
    import errno

    from stqe.checkpoint import disk_error

    exc = OSError(errno.ENOSPC, "No space left on device")
    err = disk_error(exc, Path("/runs/x/train.csv"))
    assert isinstance(err, StqeError)
    assert str(err) == "cannot write '/runs/x/train.csv': No space left on device (ENOSPC)"
    err = disk_error(OSError(errno.EROFS, "Read-only file system"), "/m.pt", "read")
    assert str(err) == "cannot read '/m.pt': Read-only file system (EROFS)"


# ------------------------------------------------------------------- an env that raises
def test_env_that_raises_mid_run_through_the_api(tmp_path: Path) -> None:
    from stqe.trainer import RunFailed

    run = tmp_path / "run"
    model = stqe.SAC(ToyEnv(raise_at=50), run_dir=run, tensorboard=False, **SMALL)
    log = run / "error.log"
    msg = f"training stopped in env step 50: RuntimeError: boom at env step 50 (traceback in {log})"
    with pytest.raises(RunFailed, match=f"^{re.escape(msg)}$") as info:
        model.learn(100)
    assert isinstance(info.value, StqeError) and isinstance(info.value.__cause__, RuntimeError)
    st = _status(run)
    assert st["status"] == "failed" and st["env_step"] == 49
    assert st["reason"] == "RuntimeError: boom at env step 50"
    text = log.read_text()
    assert text.startswith("env step 49: RuntimeError: boom at env step 50\n")
    assert "Traceback (most recent call last)" in text and "in step" in text
    assert not (run / "model.pt").exists()
    model.close()


@pytest.fixture
def raising_env_id() -> Any:
    env_id = "StqeTestRaisingEnv-v0"
    gym.register(id=env_id, entry_point=ToyEnv, kwargs={"raise_at": 50})
    yield env_id
    gym.registry.pop(env_id)


def test_env_that_raises_mid_run_through_the_cli(
    raising_env_id: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "runs"
    args = ["--out", str(out), "--name", "r", *BASE, "--env", raising_env_id, "--steps", "100"]
    rc = main(["train", "--algo", "sac", *args])
    log = out / "r" / "error.log"
    _failed(
        rc,
        capsys.readouterr().err,
        rf"^stqe: error: training stopped in env step 50: RuntimeError: boom at env step 50 "
        rf"\(traceback in {re.escape(str(log))}\)$",
    )
    assert "Traceback (most recent call last)" in log.read_text()
    assert _status(out / "r")["status"] == "failed"


# -------------------------------------------------------- any other exception in the CLI
def test_unexpected_exception_in_the_cli_logs_a_traceback(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    import tempfile

    import stqe.plotting

    def boom(*args: Any, **kw: Any) -> None:
        raise RuntimeError("boom\n  on two lines")

    monkeypatch.setattr(stqe.plotting, "plot_runs", boom)
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path / "tmp"))
    (tmp_path / "tmp").mkdir()
    run = _run(tmp_path, "run", {})
    rc = main(["plot", str(run)])
    line = _failed(
        rc, capsys.readouterr().err, r"^stqe: error: RuntimeError: boom on two lines ", 1
    )
    m = re.fullmatch(r"stqe: error: RuntimeError: boom on two lines \(traceback in (.+)\)", line)
    assert m, line
    log = Path(m.group(1))
    assert log.parent == tmp_path / "tmp" and log.name.startswith("stqe-error-")
    text = log.read_text()
    assert text.splitlines()[0] == f"stqe plot {run}"  # the command that failed
    assert "Traceback (most recent call last)" in text and "RuntimeError: boom" in text
    assert "in boom" in text


# ==================================================================== guards on env data (§2)
@pytest.mark.parametrize(
    "fault, needle",
    [
        ({"nan_reward_at": 45}, r"a non-finite reward \(nan\) at env step 45"),
        ({"nan_obs_at": 45}, r"a non-finite observation at env step 45 \(\[nan, "),
        ({"nan_reset_from": 40}, r"a non-finite reset observation at reset \(\[0\.0, nan\]\)"),
    ],
    ids=["reward", "observation", "reset observation"],
)
def test_non_finite_env_data_stops_the_run(
    fault: dict[str, int], needle: str, tmp_path: Path
) -> None:
    from stqe.trainer import RunFailed, TrainingDiverged

    run = tmp_path / "run"
    model = stqe.SAC(ToyEnv(**fault), run_dir=run, tensorboard=False, **SMALL)
    pattern = rf"^environment ToyEnv returned {needle}.*; fix the environment \(stqe does not"
    with pytest.raises(RunFailed, match=pattern) as info:
        model.learn(100)
    assert not isinstance(info.value, TrainingDiverged)
    assert len(str(info.value).splitlines()) == 1
    st = _status(run)
    assert st["status"] == "failed" and re.search(needle, st["reason"])
    assert not (run / "model.pt").exists()
    assert model.num_timesteps < 50
    model.close()


def test_non_finite_env_data_through_the_cli(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    env_id = "StqeTestNanRewardEnv-v0"
    gym.register(id=env_id, entry_point=ToyEnv, kwargs={"nan_reward_at": 30})
    try:
        out = tmp_path / "runs"
        rc = main(
            ["train", "--out", str(out), "--name", "r", *BASE, "--steps", "50", "--env", env_id]
        )
    finally:
        gym.registry.pop(env_id)
    _failed(
        rc,
        capsys.readouterr().err,
        rf"^stqe: error: environment {env_id} returned a non-finite reward \(nan\) at env step 30",
    )


# =========================================================================== divergence (§2)
def test_training_divergence_keeps_the_last_good_files(tmp_path: Path) -> None:
    from stqe.trainer import TrainingDiverged

    run = tmp_path / "run"
    env = ToyEnv(huge_reward_from=130)  # rewards of 1e38 from env step 130 on
    model = stqe.SAC(env, run_dir=run, tensorboard=False, **{**SMALL, "checkpoint_every": 20})
    model.learn(120)  # ends at an episode end: checkpoint.pt and model.pt at env step 120
    good = {name: (run / name).read_bytes() for name in ("model.pt", "checkpoint.pt")}
    with pytest.raises(TrainingDiverged) as info:
        model.learn(100)
    msg = str(info.value)
    m = re.fullmatch(
        r"training diverged at env step (\d+) \(a non-finite critic or actor loss\); last good "
        rf"checkpoint at env step 120 \({re.escape(str(run / 'checkpoint.pt'))}\); try a smaller "
        r"--lr, or check the rewards' scale",
        msg,
    )
    assert m, msg
    assert 130 <= int(m.group(1)) < 140  # before the next episode end (and checkpoint) at 140
    assert isinstance(info.value, StqeError)
    st = _status(run)
    assert (st["status"], st["reason"], st["checkpoint_step"]) == ("failed", msg, 120)
    for name, data in good.items():  # neither file was overwritten with the diverged state
        assert (run / name).read_bytes() == data, name
    assert "TrainingDiverged" in (run / "error.log").read_text()
    model.close()
    resumed = stqe.load(run, env=ToyEnv(), device="cpu")  # the last good state loads
    assert resumed.num_timesteps == 120
    resumed.close()


# ============================================================== evaluation of an endless env
def test_evaluation_of_an_env_that_never_ends_is_capped(tmp_path: Path) -> None:
    from stqe.evaluation import episode_cap, evaluate

    run = tmp_path / "run"
    cfg = {**SMALL, "warmup": 8, "batch_size": 8, "eval_max_steps": 50, "eval_episodes": 2}
    model = stqe.SAC(ToyEnv(episode=None), run_dir=run, tensorboard=False, **cfg)
    model.learn(20)  # the final evaluation: 2 episodes of 50 steps
    cols = read_csv(run / "eval.csv")
    assert cols["env_step"].tolist() == [20.0] and cols["episode_length"].tolist() == [50.0]
    env = model.trainer.eval_env
    assert episode_cap(env, 50) == 50
    res = evaluate(model.agent, env, [0, 1, 2], episode_cap(env, 50))
    assert res.length == 50.0
    mean, std = model.evaluate(episodes=2)  # each reward lies in [0, 1]: 50 steps, return <= 50
    assert 0.0 <= mean <= 50.0 and std >= 0.0
    model.close()


# ----------------------------------------------------------- evaluate(episodes, seed) inputs
def test_evaluate_refuses_bad_episodes_and_seeds(
    saved_sac: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    model = stqe.load(saved_sac, device="cpu")
    for bad, needle in [
        (0, r"^episodes must be a positive integer, got 0$"),
        (-2, r"^episodes must be a positive integer, got -2$"),
        (2.5, r"^episodes must be an integer, got 2\.5 \(float\)$"),
        (True, r"^episodes must be an integer, got True \(bool\)$"),
    ]:
        with pytest.raises(StqeError, match=needle):
            model.evaluate(bad)
    with pytest.raises(StqeError, match=r"^seed must be a non-negative integer, got -1$"):
        model.evaluate(1, seed=-1)
    with pytest.raises(StqeError, match=r"^seed must be an integer, got 1\.5 \(float\)$"):
        model.evaluate(1, seed=1.5)  # type: ignore[arg-type]
    assert model.evaluate(1, seed=np.int64(2**40)) == model.evaluate(1, seed=2**40)
    rc = main(["eval", str(saved_sac), "--seed=-1", "--episodes", "1", "--device", "cpu"])
    _refused(rc, capsys.readouterr().err, r"seed must be a non-negative integer, got -1$")
    rc = main(["eval", str(saved_sac), "--episodes", "0", "--device", "cpu"])
    _refused(rc, capsys.readouterr().err, r"--episodes must be >= 1, got 0$")


# ------------------------------------------------------------------ issue 27, smaller cases
def test_a37_env_none_is_named_as_such() -> None:
    with pytest.raises(StqeError, match=r"^env must be a Gymnasium id .*got None \(NoneType\)$"):
        stqe.SAC(env=None)  # type: ignore[arg-type]


@pytest.mark.parametrize("plots", [True, False])
def test_t10_final_line_names_only_what_was_written(
    plots: bool, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "runs"
    flag = "--plots" if plots else "--no-plots"
    args = [a for a in BASE if a != "--no-plots"]
    assert main(["train", "--out", str(out), "--name", "r", *args, flag]) == 0
    last = capsys.readouterr().out.strip().splitlines()[-1]
    files = "logs, model.pt and plots" if plots else "logs and model.pt"
    assert last.endswith(f"; {files} in {out / 'r'}"), last
    assert (out / "r" / "plots").is_dir() == plots


def test_s31_non_utf8_toml_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    spec = tmp_path / "s.toml"
    spec.write_bytes(b'out = "x"\n# caf\xe9\n')
    rc = main(["sweep", str(spec), "--dry-run"])
    _refused(rc, capsys.readouterr().err, rf"{re.escape(str(spec))}: not valid TOML \(not UTF-8")


@pytest.mark.parametrize("cut", [0.5, 0.02])
def test_c1_truncated_checkpoint_says_so_with_a_hint(
    cut: float, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "runs"
    assert main(["train", "--out", str(out), "--name", "r", *BASE]) == 0
    run = out / "r"
    ckpt = run / "checkpoint.pt"
    data = ckpt.read_bytes()
    ckpt.write_bytes(data[: int(len(data) * cut)])
    capsys.readouterr()
    rc = main(["train", "--resume", str(run), "--steps", "20", "--no-progress"])
    err = capsys.readouterr().err
    where, hint = re.escape(str(ckpt)), re.escape(f"--resume {run} --restart")
    _refused(rc, err, rf"'{where}' is truncated or damaged.*{hint}")
    assert "EINVAL" not in err
