"""SB3-shaped callbacks (stqe/callbacks.py): stopping, function callbacks, EvalCallback with
its files, and CheckpointCallback files that resume exactly."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

import stqe
from stqe import SAC, StqeError
from stqe.callbacks import (
    BaseCallback,
    CheckpointCallback,
    EvalCallback,
    StopTrainingOnRewardThreshold,
)


def _sac(tiny_overrides, **kw):
    return SAC("Pendulum-v1", tensorboard=False, **{**tiny_overrides, **kw})


class StopAt(BaseCallback):
    def __init__(self, at: int) -> None:
        super().__init__()
        self.at, self.started, self.ended = at, 0, 0

    def _on_training_start(self) -> None:
        self.started += 1

    def _on_step(self) -> bool:
        assert self.locals["env_step"] == self.num_timesteps
        return self.num_timesteps < self.at

    def _on_training_end(self) -> None:
        self.ended += 1


def test_on_step_false_stops_and_the_run_can_continue(tiny_overrides, tmp_path):
    model = _sac(tiny_overrides, run_dir=tmp_path / "run")
    cb = StopAt(150)
    model.learn(400, callback=cb)
    assert model.num_timesteps == 150 and cb.n_calls == 150
    assert (cb.started, cb.ended) == (1, 1) and cb.model is model
    status = json.loads((tmp_path / "run" / "status.json").read_text())
    assert status["status"] == "interrupted" and "callback" in status["reason"]
    model.learn(50)  # the same object continues counting
    assert model.num_timesteps == 200
    model.close()


def test_function_and_list_callbacks(tiny_overrides):
    seen: list[int] = []

    def f(locals_, globals_):
        seen.append(locals_["env_step"])
        return None  # None keeps training (SB3's ConvertCallback treats it the same)

    model = _sac(tiny_overrides)
    model.learn(120, callback=[f, StopAt(10**9)])
    assert seen == list(range(1, 121))
    with pytest.raises(StqeError, match="callback must be"):
        model.learn(10, callback=42)


def test_eval_callback_writes_evaluations_and_best_model(tiny_overrides, tmp_path):
    model = _sac(tiny_overrides)
    cb = EvalCallback(
        n_eval_episodes=2,
        eval_freq=100,
        best_model_save_path=tmp_path / "best",
        log_path=tmp_path / "logs",
        verbose=0,
    )
    model.learn(300, callback=cb)
    data = np.load(tmp_path / "logs" / "evaluations.npz")
    assert list(data["timesteps"]) == [100, 200, 300]
    assert data["results"].shape == (3, 2) and data["ep_lengths"].shape == (3, 2)
    assert cb.best_mean_reward == pytest.approx(data["results"].mean(axis=1).max())
    best = stqe.load(tmp_path / "best" / "best_model.pt")
    assert best.predict(np.zeros(3, np.float32))[0].shape == (1,)
    # the stop-on-threshold child ends training at the first new best
    model2 = _sac(tiny_overrides)
    stop = StopTrainingOnRewardThreshold(reward_threshold=-1e9)
    model2.learn(300, callback=EvalCallback(eval_freq=100, n_eval_episodes=1,
                                            callback_on_new_best=stop, verbose=0))  # fmt: skip
    assert model2.num_timesteps == 100
    with pytest.raises(StqeError, match="eval_freq"):
        EvalCallback(eval_freq=0)


def test_checkpoint_callback_files_resume_exactly(tiny_overrides, tmp_path):
    """Files hold the last episode end (Pendulum: every 200 steps); loading the 400-step file
    and training to 450 gives the networks of the run that went on to 450 itself."""
    model = _sac(tiny_overrides)
    cb = CheckpointCallback(save_freq=100, save_path=tmp_path / "ckpt", name_prefix="sac")
    model.learn(450, callback=cb)
    names = sorted(p.name for p in (tmp_path / "ckpt").glob("*.pt"))
    assert names == ["sac_200_steps.pt", "sac_400_steps.pt"]
    resumed = stqe.load(tmp_path / "ckpt" / "sac_400_steps.pt")
    assert resumed.num_timesteps == 400
    resumed.learn(50)
    for p, q in zip(model.agent.actor.parameters(), resumed.agent.actor.parameters(), strict=True):
        assert torch.equal(p, q)
    resumed.close()
    keep = CheckpointCallback(save_freq=200, save_path=tmp_path / "k", keep_last=1)
    _sac(tiny_overrides).learn(600, callback=keep)
    assert [p.name for p in (tmp_path / "k").glob("*.pt")] == ["stqe_checkpoint_600_steps.pt"]
