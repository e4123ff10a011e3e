"""Per-environment hyperparameters as package data (stqe/hyperparams/ALGO.toml): every file
parses into valid configs, the published per-env values are what a run gets, user overrides
win, and ``stqe train --help`` shows the values of the chosen env."""

from __future__ import annotations

import contextlib
import io
import re
from importlib import resources

import pytest

from stqe.cli import main
from stqe.config import resolve
from stqe.presets import PRESETS, env_overrides, make_config

MUJOCO = ["Hopper-v5", "Walker2d-v5", "HalfCheetah-v5", "Ant-v5", "Humanoid-v5",
          "InvertedPendulum-v5", "InvertedDoublePendulum-v5", "Reacher-v5"]  # fmt: skip
ACT_DIMS = {"Hopper-v5": 3, "Walker2d-v5": 6, "HalfCheetah-v5": 6, "Ant-v5": 8,
            "Humanoid-v5": 17, "InvertedPendulum-v5": 1, "InvertedDoublePendulum-v5": 1,
            "Reacher-v5": 2, "Pendulum-v1": 1}  # fmt: skip


@pytest.mark.parametrize("algo", list(PRESETS))
def test_every_preset_file_lists_the_mujoco_envs_and_builds_valid_configs(algo):
    text = resources.files("stqe").joinpath("hyperparams", f"{algo}.toml").read_text()
    for env in MUJOCO:
        assert f'["{env}"]' in text, (algo, env)
    for env in [*MUJOCO, "Pendulum-v1"]:
        cfg = make_config(algo, env)  # unknown fields or bad types would raise here
        resolve(cfg, ACT_DIMS[env])


def test_published_values_reach_the_config():
    assert make_config("tqc", "Hopper-v5").target.drop == 5  # TQC README per-env d
    assert make_config("tqc", "HalfCheetah-v5").target.drop == 0
    assert make_config("tqc", "Reacher-v5").target.drop == 2  # main.py default
    assert make_config("tqc", "Hopper-v5").critic.critic_hidden == [512, 512, 512]
    assert make_config("tqc", "Pendulum-v1").critic.critic_hidden == [256, 256]
    assert make_config("redq", "Ant-v5").optim.target_entropy == -4.0  # REDQ mbpo table
    assert make_config("redq", "Reacher-v5").optim.target_entropy is None  # -dim(A)
    assert make_config("acc-tqc", "Walker2d-v5").calibrator.calib_start == 25_000
    assert make_config("acc-tqc", "Pendulum-v1").calibrator.calib_start == 5000
    assert env_overrides("stqe", "Hopper-v5") == {}
    assert env_overrides("sac", "NoSuchEnv-v0") == {}


def test_user_overrides_win_and_tables_are_not_shared():
    assert make_config("tqc", "Hopper-v5", drop=1).target.drop == 1
    cfg = make_config("tqc", "Pendulum-v1")
    cfg.critic.critic_hidden.append(7)  # mutating one config leaves the table alone
    assert make_config("tqc", "Pendulum-v1").critic.critic_hidden == [256, 256]


def _help(*args: str) -> str:
    out = io.StringIO()
    with contextlib.redirect_stdout(out), pytest.raises(SystemExit):
        main(["train", *args, "--help"])
    return " ".join(out.getvalue().split())


def test_help_shows_the_values_of_the_chosen_env():
    hopper = _help("--algo", "tqc", "--env", "Hopper-v5")
    assert "the tqc preset on Hopper-v5" in hopper
    assert re.search(r"--drop DROP .*?\(default: 5\.0\)", hopper)
    cheetah = _help("--algo", "tqc", "--env=HalfCheetah-v5")
    assert re.search(r"--drop DROP .*?\(default: 0\.0\)", cheetah)
    pendulum = _help("--algo", "tqc")
    assert re.search(r"--critic-hidden N \[N \.\.\.\] .*?\(default: \[256, 256\]\)", pendulum)


def test_acrobot_gets_its_measured_discrete_values():
    for algo in ("sac", "redq", "aqe", "stqe"):
        o = make_config(algo, "Acrobot-v1").optim
        assert (o.init_alpha, o.target_entropy_scale) == (0.1, 0.5), algo
    assert make_config("stqe", "CartPole-v1").optim.target_entropy_scale == 0.7  # the default
