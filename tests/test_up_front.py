"""Issue 27, the cases left after the run-directory part: spaces checked up front (A32,
A4/A33/A34/A35, A22/A24), predict with non-finite observations (A7), non-finite report data
(R14), bounds on grids (S21/T12), ``stqe eval --video`` outputs (E1c/E1d), hints that can help
(C9/T11), a report ``--out`` inside a run (R10), sweep outputs (S17/S28) and the run's segments.

Every refusal is one line (rc 2 from the CLI); a refused command leaves every run directory
byte-identical (``tree`` hashes it before and after). Where each case is tested:

- A32, A33, A34, A35 (spaces) ........... SPACE_CASES, test_spaces_refused_through_the_cli,
  test_a33_a_flattened_observation_trains (the FlattenObservation the message names)
- A4 (observation shape), A22/A24 (reward) DATA_CASES; valid rewards: test_valid_scalar_rewards_*
- A7 ..................................... test_a7_predict_refuses_non_finite_observations
- R14 .................................... test_r14_report_refuses_non_finite_returns,
  test_r14_an_inf_never_reaches_a_threshold
- R10 .................................... test_r10_report_out_inside_a_run_is_refused
- S21, T12 ............................... test_s21_*, test_t12_seed_group_checks_memory_*
- E1c, E1d ............................... test_e1_eval_video_dir_is_checked_first
- C9, T11 ................................ test_t11_*, test_c9_resume_hint_never_names_out
- S17, S28 ............................... test_s17_*, test_s28_*
- segments.jsonl, threads in config.json . test_segments_*, test_api_learn_twice_*,
  test_append_segment_keeps_what_is_there
"""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from test_bad_inputs import SMALL, ToyEnv, _status

import stqe
from stqe.envs import check_spaces
from stqe.errors import StqeError
from stqe.trainer import RunFailed


# ============================================================= spaces up front (A32, A4, A33-35)
class SpaceEnv(ToyEnv):
    """ToyEnv with other declared spaces (the data it returns is ToyEnv's)."""

    def __init__(self, action: gym.spaces.Space, observation: gym.spaces.Space) -> None:
        super().__init__()
        self.action_space, self.observation_space = action, observation


F32 = np.float32
#: name -> (action space, observation space, regex of the error)
SPACE_CASES: dict[str, tuple[gym.spaces.Space, gym.spaces.Space, str]] = {
    "A32 int64 Box action": (
        gym.spaces.Box(-2, 2, (1,), np.int64),
        gym.spaces.Box(-1.0, 1.0, (2,), F32),
        r"^action space Box\(-2, 2, \(1,\), int64\) has dtype int64: stqe needs a float Box "
        r"action space .*use Discrete for integer actions",
    ),
    "A32 uint8 Box action": (
        gym.spaces.Box(0, 255, (3,), np.uint8),
        gym.spaces.Box(-1.0, 1.0, (2,), F32),
        r"has dtype uint8: stqe needs a float Box action space",
    ),
    "A34 2-d Box action": (
        gym.spaces.Box(-1.0, 1.0, (2, 2), F32),
        gym.spaces.Box(-1.0, 1.0, (2,), F32),
        r"has shape \(2, 2\): stqe needs a 1-d Box action space",
    ),
    "A33 2-d Box observation": (
        gym.spaces.Box(-1.0, 1.0, (1,), F32),
        gym.spaces.Box(-1.0, 1.0, (3, 4), F32),
        r"^observation space Box\(-1\.0, 1\.0, \(3, 4\), float32\) has shape \(3, 4\): stqe needs "
        r"a 1-d Box observation space; wrap the env in gymnasium\.wrappers\.FlattenObservation",
    ),
    "A35 0-d Box observation": (
        gym.spaces.Box(-1.0, 1.0, (1,), F32),
        gym.spaces.Box(-1.0, 1.0, (), F32),
        r"has shape \(\): stqe needs a 1-d Box observation space",
    ),
}


@pytest.mark.parametrize("case", list(SPACE_CASES))
def test_unsupported_spaces_are_refused_at_construction(case: str, tmp_path: Path) -> None:
    act, obs, needle = SPACE_CASES[case]
    with pytest.raises(StqeError, match=needle):
        check_spaces(SpaceEnv(act, obs))
    run = tmp_path / "run"
    with pytest.raises(StqeError, match=needle):
        stqe.SAC(SpaceEnv(act, obs), run_dir=run, tensorboard=False, **SMALL)
    assert not run.exists()


def test_spaces_refused_through_the_cli(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from test_bad_inputs import BASE, _refused

    from stqe.cli import main

    env_id = "StqeTestIntActionEnv-v0"
    act, obs, needle = SPACE_CASES["A32 int64 Box action"]
    gym.register(id=env_id, entry_point=lambda: SpaceEnv(act, obs))
    try:
        rc = main(["train", "--out", str(tmp_path / "runs"), *BASE, "--env", env_id])
    finally:
        gym.registry.pop(env_id)
    _refused(rc, capsys.readouterr().err, needle.lstrip("^"))
    assert not (tmp_path / "runs").exists()


class ImageEnv(ToyEnv):
    """A (2, 3) Box observation: refused as it is, trained once flattened."""

    def __init__(self) -> None:
        super().__init__()
        self.observation_space = gym.spaces.Box(-1.0, 1.0, (2, 3), F32)

    def reset(self, **kw: Any) -> tuple[np.ndarray, dict[str, Any]]:
        _, info = super().reset(**kw)
        return np.zeros((2, 3), F32), info

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        obs, reward, term, trunc, info = super().step(action)
        return np.resize(obs, (2, 3)), reward, term, trunc, info


def test_a33_a_flattened_observation_trains(tmp_path: Path) -> None:
    with pytest.raises(StqeError, match="FlattenObservation"):
        stqe.SAC(ImageEnv(), tensorboard=False, **SMALL)
    model = stqe.SAC(
        gym.wrappers.FlattenObservation(ImageEnv()),
        run_dir=tmp_path / "r",
        tensorboard=False,
        **SMALL,
    )
    model.learn(40)  # past the warm-up (32): the networks see 6-d observations
    assert model.num_timesteps == 40
    action, _ = model.predict(np.zeros(6, F32))
    assert action.shape == (1,)
    model.close()


class FaultyEnv(ToyEnv):
    """ToyEnv whose reset observation, step observation or reward is replaced at one step."""

    def __init__(
        self,
        reset_obs: Any = None,
        obs_at: int = 0,
        obs: Any = None,
        reward_at: int = 0,
        reward: Any = None,
    ) -> None:
        super().__init__()
        self.reset_obs, self.obs_at, self.obs, self.reward_at = reset_obs, obs_at, obs, reward_at
        self.bad_reward = reward

    def reset(self, **kw: Any) -> tuple[np.ndarray, dict[str, Any]]:
        obs, info = super().reset(**kw)
        return (obs if self.reset_obs is None else self.reset_obs), info

    def step(self, action: np.ndarray) -> tuple[Any, Any, bool, bool, dict[str, Any]]:
        obs, reward, term, trunc, info = super().step(action)
        if self.total == self.obs_at:
            obs = self.obs
        if self.total == self.reward_at:
            reward = self.bad_reward
        return obs, reward, term, trunc, info


ENV = "environment FaultyEnv returned"
#: name -> (FaultyEnv arguments, regex of the one-line error)
DATA_CASES: dict[str, tuple[dict[str, Any], str]] = {
    "A4 reset observation (3,)": (
        {"reset_obs": np.zeros(3, F32)},
        rf"^{ENV} a reset observation of shape \(3,\) at reset, expected \(2,\) \(its "
        r"observation_space\); fix the environment$",
    ),
    "A4 reset observation (1, 2)": (
        {"reset_obs": np.zeros((1, 2), F32)},
        rf"^{ENV} a reset observation of shape \(1, 2\) at reset, expected \(2,\)",
    ),
    "A4 step observation (3,)": (
        {"obs_at": 40, "obs": np.zeros(3, F32)},
        rf"^{ENV} an observation of shape \(3,\) at env step 40, expected \(2,\)",
    ),
    "A4 step observation scalar": (
        {"obs_at": 7, "obs": 0.5},
        rf"^{ENV} an observation of shape \(\) at env step 7, expected \(2,\)",
    ),
    "A22 reward of shape (1,)": (
        {"reward_at": 45, "reward": np.ones(1, F32)},
        rf"^{ENV} a reward that is not a real scalar at env step 45: an array of shape \(1,\); "
        r"return a float from step\(\)",
    ),
    "A24 reward None": (
        {"reward_at": 3, "reward": None},
        rf"^{ENV} a reward that is not a real scalar at env step 3: None \(NoneType\)",
    ),
    "reward a string": (
        {"reward_at": 5, "reward": "1.0"},
        rf"^{ENV} a reward that is not a real scalar at env step 5: '1\.0' \(str\)",
    ),
    "reward inf as a 0-d array": (
        {"reward_at": 9, "reward": np.array(np.inf)},
        rf"^{ENV} a non-finite reward \(inf\) at env step 9",
    ),
}


@pytest.mark.parametrize("case", list(DATA_CASES))
def test_env_data_of_the_wrong_kind_stops_the_run(case: str, tmp_path: Path) -> None:
    kw, needle = DATA_CASES[case]
    run = tmp_path / "run"
    model = stqe.SAC(FaultyEnv(**kw), run_dir=run, tensorboard=False, **SMALL)
    with pytest.raises(RunFailed, match=needle) as info:
        model.learn(60)
    assert len(str(info.value).splitlines()) == 1
    st = _status(run)
    assert st["status"] == "failed" and re.search(needle.lstrip("^").rstrip("$"), st["reason"])
    assert not (run / "model.pt").exists()
    model.close()


def test_valid_scalar_rewards_of_every_kind_train(tmp_path: Path) -> None:
    for reward in (np.float32(0.5), np.float64(0.5), np.array(0.5), 1, np.int64(1), True):
        model = stqe.SAC(FaultyEnv(reward_at=2, reward=reward), tensorboard=False, **SMALL)
        model.learn(5)
        assert model.trainer.replay.total == 5
        model.close()


# =================================================================== A7: predict with NaN / inf
@pytest.mark.parametrize(
    "obs, where",
    [
        (np.array([np.nan, 0.0], F32), ""),
        (np.array([0.0, np.inf], F32), ""),
        (np.array([[0.0, 0.0], [0.0, -np.inf], [np.nan, 1.0]], F32), " in batch rows [1, 2]"),
    ],
    ids=["nan", "inf", "batch"],
)
def test_a7_predict_refuses_non_finite_observations(obs: np.ndarray, where: str) -> None:
    model = stqe.SAC(ToyEnv(), tensorboard=False, **SMALL)
    msg = f"predict: the observation holds NaN or inf{where}; the policy's action"
    with pytest.raises(StqeError, match=f"^{re.escape(msg)}"):
        model.predict(obs)
    assert model.predict(np.zeros((3, 2), F32))[0].shape == (3, 1)  # finite rows still act
    model.close()


# ============================================== R14: non-finite returns, R10: --out inside a run
def _report_run(root: Path, returns: list[str]) -> Path:
    """A hand-made finished run: config.json, status.json and eval.csv with ``returns``."""
    import json

    from test_report import EVAL_COLS

    run = root / "sac_Pendulum-v1_s0"
    run.mkdir(parents=True)
    cfg = {"algo": "sac", "run": {"env": "Pendulum-v1", "seed": 0, "steps": 100 * len(returns)}}
    (run / "config.json").write_text(json.dumps(cfg))
    status = {"status": "finished", "env_step": 100 * len(returns), "steps": 100 * len(returns)}
    (run / "status.json").write_text(json.dumps(status))
    rows = [",".join(EVAL_COLS)]
    for i, ret in enumerate(returns, start=1):
        rows.append(",".join([str(100 * i), ret, *["0"] * (len(EVAL_COLS) - 2)]))
    (run / "eval.csv").write_text("\n".join(rows) + "\n")
    return run


@pytest.mark.parametrize(
    "returns, line, step, value",
    [
        (["-500", "inf", "-300"], 3, 200, "inf"),
        (["nan", "-400"], 2, 100, "nan"),
        (["-500", "-400", "-inf"], 4, 300, "-inf"),
        (["-500", ""], 3, 200, "nan"),  # an empty cell
    ],
    ids=["inf", "nan", "-inf", "empty"],
)
def test_r14_report_refuses_non_finite_returns(
    returns: list[str],
    line: int,
    step: int,
    value: str,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    from test_bad_inputs import _refused
    from test_rundir import tree

    from stqe.cli import main

    run = _report_run(tmp_path / "sweep", returns)
    before = tree(tmp_path)
    out = tmp_path / "report"
    rc = main(["report", str(tmp_path / "sweep"), "--out", str(out), "--threshold", "-450"])
    csv_path = re.escape(str(run / "eval.csv"))
    needle = rf"^stqe: error: '{csv_path}' line {line} \(env_step {step}\): return_mean is {value}"
    _refused(rc, capsys.readouterr().err, needle + r", not a finite return; .*out of the report$")
    assert tree(tmp_path) == before and not out.exists()


def test_r14_an_inf_never_reaches_a_threshold() -> None:
    from stqe.experiments.report import first_step_at

    steps = np.array([100, 200, 300])
    assert first_step_at(steps, np.array([np.inf, -300.0, -100.0]), -200.0) == 300
    assert first_step_at(steps, np.array([np.nan, np.inf, -500.0]), -200.0) is None
    assert first_step_at(steps, np.array([-500.0, -150.0, np.inf]), -200.0) == 200


@pytest.mark.parametrize("where", ["plots", "plots/sub", ".", "deeper/x"])
def test_r10_report_out_inside_a_run_is_refused(
    where: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from test_bad_inputs import _refused
    from test_rundir import tree

    from stqe.cli import main

    run = _report_run(tmp_path / "sweep", ["-500", "-400"])
    (run / "plots").mkdir()
    (run / "plots" / "bias_probe.png").write_bytes(b"the run's own plot")
    before = tree(tmp_path)
    out = run / where
    rc = main(["report", str(run), "--out", str(out)])
    needle = (
        rf"--out '{re.escape(str(out))}' lies inside the run directory "
        rf"'{re.escape(str(run.resolve()))}': a report would overwrite the run's own files"
    )
    _refused(rc, capsys.readouterr().err, needle)
    assert tree(tmp_path) == before
    assert main(["report", str(run), "--out", str(tmp_path / "report")]) == 0  # beside it: fine
    assert (run / "plots" / "bias_probe.png").read_bytes() == b"the run's own plot"


# ==================================================== S21 / T12: bounds on grids and seed groups
@pytest.mark.parametrize(
    "argv, needle",
    [
        (
            ["train", "--seeds", "0-4294967295"],
            r"--seeds: seeds '0-4294967295' gives 4294967296 runs, more than the limit of 10000 "
            r"\(stqe\.experiments\.spec\.MAX_RUNS\); split them over several commands$",
        ),
        (["train", "--seeds", "0-9999,20000"], r"--seeds: seeds '0-9999,20000' gives 10001 runs"),
        (["sweep", "--algos", "sac", "--seeds", "0-100000", "--dry-run"], r"gives 100001 runs"),
        (
            ["sweep", "--algos", "sac", "redq", "--seeds", "0-5000", "--dry-run"],
            r"2 algorithms x 1 envs x 5001 seeds gives 10002 runs, more than the limit of 10000",
        ),
    ],
    ids=["train 2**32 seeds", "train 10001 seeds", "sweep 100001 seeds", "sweep 2 x 5001"],
)
def test_s21_grids_are_bounded(
    argv: list[str], needle: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    import time

    from test_bad_inputs import _refused

    from stqe.cli import main

    out = tmp_path / "runs"
    t0 = time.perf_counter()
    rc = main([*argv, "--out", str(out)])
    assert time.perf_counter() - t0 < 10  # refused before anything is expanded or built
    _refused(rc, capsys.readouterr().err, needle)
    assert not out.exists()


def test_s21_parse_seeds_counts_before_expanding() -> None:
    from stqe.experiments.spec import MAX_RUNS, parse_seeds

    assert len(parse_seeds(f"0-{MAX_RUNS - 1}")) == MAX_RUNS  # the limit itself is allowed
    with pytest.raises(StqeError, match=r"gives 10001 runs"):
        parse_seeds(list(range(MAX_RUNS + 1)))
    with pytest.raises(StqeError, match=r"seed 3 is listed twice"):
        parse_seeds("0-5,3")


def test_t12_seed_group_checks_memory_for_every_seed(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    from test_bad_inputs import BASE, _refused

    import stqe.memory
    from stqe.cli import main
    from stqe.config import replay_bytes

    one = replay_bytes(1000, 3, 1)  # Pendulum-v1: 3-d observations, 1-d actions
    monkeypatch.setattr(stqe.memory, "_available_memory", lambda *a: int(2.5 * one))
    out = tmp_path / "runs"
    rc = main(
        [
            "train",
            "--out",
            str(out),
            *BASE,
            "--algo",
            "sac",
            "--buffer-size",
            "1000",
            "--seeds",
            "0-2",
        ]
    )
    _refused(
        rc,
        capsys.readouterr().err,
        r"replay buffers of 3 seeds x 1000 transitions need 0\.0 GiB but only 0\.0 GiB of memory "
        r"is available; lower --buffer-size or train fewer seeds at once$",
    )
    assert not out.exists()  # no stub run directory
    rc = main(
        [
            "train",
            "--out",
            str(out),
            *BASE,
            "--algo",
            "sac",
            "--buffer-size",
            "1000",
            "--seeds",
            "0-1",
        ]
    )
    assert rc == 0 and sorted(p.name for p in out.iterdir()) == [
        "sac_Pendulum-v1_s0",
        "sac_Pendulum-v1_s1",
    ]


# ================================================ E1c / E1d: stqe eval --video into a bad place
def _video_target(case: str, tmp_path: Path) -> tuple[Path, str]:
    """(--video DIR, regex of the error) of one case."""
    blocker = tmp_path / "a_file"
    blocker.write_text("keep me")
    if case == "a file":
        return blocker, rf"--video '{re.escape(str(blocker))}' is a file; give a directory$"
    if case == "under a file":
        out = blocker / "videos"
        return out, rf"lies under the file '{re.escape(str(blocker))}'; give a directory$"
    if case == "read-only folder":
        if os.geteuid() == 0:
            pytest.skip("root writes into a read-only folder")
        ro = tmp_path / "ro"
        ro.mkdir(mode=0o555)
        return ro / "videos", r"is not writable \(Permission denied, EACCES\)"
    sysfs = Path("/sys/stqe-video")
    try:
        sysfs.mkdir()
    except OSError:  # sysfs takes no new directories, root or not
        return sysfs, r"--video '/sys/stqe-video' is not writable \(.*\); choose"
    sysfs.rmdir()
    pytest.skip("/sys takes new directories here")


@pytest.mark.parametrize("case", ["a file", "under a file", "read-only folder", "unwritable fs"])
def test_e1_eval_video_dir_is_checked_first(
    case: str,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    from test_bad_inputs import BASE, _refused
    from test_rundir import tree

    import stqe.api
    from stqe.cli import main

    if case == "unwritable fs" and not Path("/sys").is_dir():
        pytest.skip("no /sys")
    assert main(["train", "--out", str(tmp_path / "runs"), "--name", "r", *BASE]) == 0
    run = tmp_path / "runs" / "r"
    video, needle = _video_target(case, tmp_path)
    before = tree(tmp_path)
    capsys.readouterr()

    def never(*args: Any, **kw: Any) -> None:
        raise AssertionError("the model was loaded before --video was checked")

    monkeypatch.setattr(stqe.api, "load", never)
    rc = main(["eval", str(run), "--video", str(video), "--episodes", "1", "--device", "cpu"])
    _refused(rc, capsys.readouterr().err, needle)
    assert tree(tmp_path) == before and not Path("/sys/stqe-video").exists()


def test_check_output_dir_leaves_no_trace(tmp_path: Path) -> None:
    from stqe.fsio import check_output_dir

    assert check_output_dir(tmp_path / "a" / "b", "--video") == tmp_path / "a" / "b"
    assert list(tmp_path.iterdir()) == []
    (tmp_path / "v").mkdir()
    check_output_dir(tmp_path / "v", "--video")
    assert list((tmp_path / "v").iterdir()) == []


# ======================================================= C9 / T11: hints that can help, no trace
def test_t11_too_long_name_is_refused_up_front(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from test_bad_inputs import _refused, _train

    err = _train(["--name", "n" * 300], tmp_path, capsys)  # asserts no --out directory is left
    _refused(2, err, r"--name 'n{40}\.\.\.' is 300 bytes; .*choose a shorter --name$")
    assert "--out" not in err


def test_t11_prepare_run_dir_removes_what_it_made(tmp_path: Path) -> None:
    from stqe.trainer import prepare_run_dir

    run = tmp_path / "out" / "deeper" / ("x" * 300)
    with pytest.raises(StqeError, match=r"is 300 bytes, longer than the file system allows "):
        prepare_run_dir(run)
    assert list(tmp_path.iterdir()) == []  # neither out/ nor out/deeper/ is left behind


@pytest.mark.parametrize("checkpoint", [False, True], ids=["restart path", "continue path"])
def test_c9_resume_hint_never_names_out(
    checkpoint: bool, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from test_bad_inputs import BASE, _hand_made_run, _refused
    from test_rundir import tree

    from stqe.cli import main

    run = tmp_path / "runs" / "r"
    if checkpoint:
        assert main(["train", "--out", str(run.parent), "--name", "r", *BASE]) == 0
    else:
        _hand_made_run(run)  # config.json only: --resume restarts it in place
    (run / ".write-test").mkdir()  # the writability probe fails (EISDIR), not a disk error
    before = tree(tmp_path)
    capsys.readouterr()
    rc = main(["train", "--resume", str(run), "--steps", "60", "--no-progress"])
    err = capsys.readouterr().err
    _refused(rc, err, rf"run directory '{re.escape(str(run))}' is not writable \(Is a directory\)")
    assert "a resumed run is written in place" in err and "--out" not in err
    assert tree(tmp_path) == before


# ============================================= S17 / S28: a sweep's out: a file, or a home path
@pytest.mark.parametrize("dry", [True, False], ids=["dry run", "run"])
@pytest.mark.parametrize("how", ["--out", "toml", "under a file"])
def test_s17_sweep_out_that_is_a_file_is_refused(
    how: str,
    dry: bool,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    from test_bad_inputs import _refused
    from test_rundir import tree

    from stqe.cli import main

    monkeypatch.chdir(tmp_path)
    blocker = tmp_path / "results"
    blocker.write_text("not a directory")
    out = blocker / "sub" if how == "under a file" else blocker
    spec = tmp_path / "s.toml"
    spec.write_text(f'out = "{out}"\n[algos.sac]\n')
    argv = ["sweep", str(spec)] if how == "toml" else ["sweep", "--algos", "sac", "--out", str(out)]
    before = tree(tmp_path)
    rc = main([*argv, "--steps", "100", "--warmup", "10", *(["--dry-run"] if dry else [])])
    where = "is a file" if how != "under a file" else f"lies under the file '{blocker}'"
    name = r"--out" if how != "toml" else rf"{re.escape(str(spec))}: `out`"
    needle = rf"{name} '{re.escape(str(out))}' {where}; give a directory for the sweep's runs$"
    _refused(rc, capsys.readouterr().err, needle)
    assert tree(tmp_path) == before


@pytest.mark.parametrize("how", ["--out", "toml"])
def test_s28_sweep_out_expands_the_home_directory(
    how: str,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    from stqe.cli import main

    home, work = tmp_path / "home", tmp_path / "work"
    home.mkdir()
    work.mkdir()
    monkeypatch.setenv("HOME", str(home))
    monkeypatch.chdir(work)
    spec = work / "s.toml"
    spec.write_text('out = "~/sweeps/x"\n[algos.sac]\n')
    argv = ["sweep", str(spec)] if how == "toml" else ["sweep", "--algos", "sac", "--out", "~/y"]
    assert main([*argv, "--steps", "100", "--warmup", "10", "--dry-run"]) == 0
    listed = capsys.readouterr().out
    expected = home / ("sweeps/x" if how == "toml" else "y") / "sac" / "Pendulum-v1" / "s0"
    assert f"pending            0  {expected}\n" in listed, listed
    assert "~" not in listed
    assert sorted(p.name for p in work.iterdir()) == ["s.toml"]  # no literal ./~ directory


# ============================================================ segments.jsonl, threads recorded
def test_segments_one_row_per_process_and_threads_in_config(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    import json
    import socket

    import torch
    from test_bad_inputs import BASE

    from stqe.cli import main
    from stqe.segments import SEGMENTS_FILE, cpu_model, read_segments

    run = tmp_path / "runs" / "r"
    # 200 steps: one Pendulum episode, so the checkpoint the resume starts from is at step 200
    assert main(["train", "--out", str(run.parent), "--name", "r", *BASE, "--steps", "200"]) == 0
    threads = torch.get_num_threads()
    assert json.loads((run / "config.json").read_text())["run"]["threads"] == threads > 0
    (first,) = read_segments(run)
    assert set(first) == {"start", "host", "cpu_model", "torch", "threads", "device", "env_step"}
    assert (first["host"], first["torch"], first["device"]) == (
        socket.gethostname(),
        torch.__version__,
        "cpu",
    )
    assert (first["threads"], first["env_step"], first["cpu_model"]) == (threads, 0, cpu_model())
    if Path("/proc/cpuinfo").is_file() and "model name" in Path("/proc/cpuinfo").read_text():
        assert first["cpu_model"] in " ".join(Path("/proc/cpuinfo").read_text().split())
    assert main(["train", "--resume", str(run), "--steps", "220", "--no-progress"]) == 0
    rows = read_segments(run)
    assert len(rows) == 2 and rows[0] == first  # the first row is never cut back or rewritten
    status = json.loads((run / "status.json").read_text())
    assert rows[1]["env_step"] == 200 and status["env_step"] == 220
    lines = (run / SEGMENTS_FILE).read_text().splitlines()
    assert [json.loads(line) for line in lines] == rows
    assert main(["train", "--resume", str(run), "--restart", "--no-progress"]) == 0
    assert [r["env_step"] for r in read_segments(run)] == [0]  # a restart starts a new history


def test_api_learn_twice_is_one_segment_and_a_model_file_keeps_no_threads(tmp_path: Path) -> None:
    import torch

    from stqe.segments import read_segments

    run = tmp_path / "run"
    model = stqe.SAC(ToyEnv(), run_dir=run, tensorboard=False, **SMALL)
    model.learn(20)
    model.learn(20)
    assert [r["env_step"] for r in read_segments(run)] == [0]
    assert model.config.run.threads == torch.get_num_threads()
    path = model.save(tmp_path / "m.pt")
    model.close()
    data = torch.load(path, weights_only=True)
    assert data["config"]["run"]["threads"] == torch.get_num_threads()
    before = torch.get_num_threads()
    data["config"]["run"]["threads"] = before + 6  # trained on a machine with more threads
    torch.save(data, path)
    loaded = stqe.load(path, env=ToyEnv(), device="cpu")
    assert torch.get_num_threads() == before  # a model file sets no threads in this process
    assert loaded.config.run.threads == before
    loaded.close()


def test_append_segment_keeps_what_is_there(tmp_path: Path) -> None:
    from stqe.segments import SEGMENTS_FILE, append_segment, read_segments

    (tmp_path / SEGMENTS_FILE).write_text('{"env_step": 0}\nnot json\n{"env_step": 5}')
    append_segment(tmp_path, {"env_step": 9})
    assert [r["env_step"] for r in read_segments(tmp_path)] == [0, 5, 9]
    assert (tmp_path / SEGMENTS_FILE).read_text().endswith('{"env_step": 5}\n{"env_step": 9}\n')
    assert [p.name for p in tmp_path.iterdir()] == [SEGMENTS_FILE]  # no temporary file left
