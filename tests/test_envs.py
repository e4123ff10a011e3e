"""Environment wrapping: [-1, 1] policy actions rescaled to asymmetric bounds; clear errors."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

from stqe import SAC, StqeError
from stqe.envs import make_env


class RecordingEnv(gym.Env):
    """A 2-d observation, a 1-d action in [-2, 3]; remembers every action it receives."""

    def __init__(self, low=(-2.0,), high=(3.0,), obs_space=None) -> None:
        self.action_space = gym.spaces.Box(
            np.asarray(low, np.float32), np.asarray(high, np.float32), dtype=np.float32
        )
        self.observation_space = obs_space or gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.received: list[np.ndarray] = []
        self.t = 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return np.zeros(2, np.float32), {}

    def step(self, action):
        self.received.append(np.array(action, dtype=np.float64, copy=True))
        self.t += 1
        obs = np.array([np.sin(self.t), np.cos(self.t)], np.float32)
        return obs, -float(np.sum(np.square(action))), False, self.t >= 20, {}


def test_make_env_maps_unit_actions_onto_asymmetric_bounds():
    raw = RecordingEnv()
    env = make_env(raw)
    assert env.unwrapped is raw
    np.testing.assert_array_equal(env.action_space.low, [-1.0])
    np.testing.assert_array_equal(env.action_space.high, [1.0])
    env.reset(seed=0)
    for a, expected in [(-1.0, -2.0), (1.0, 3.0), (0.0, 0.5), (0.5, 1.75)]:
        env.step(np.array([a], np.float32))
        assert raw.received[-1][0] == pytest.approx(expected, abs=1e-6)


def test_make_env_rescales_each_dimension_separately():
    raw = RecordingEnv(low=(-2.0, 0.0), high=(3.0, 10.0))
    env = make_env(raw)
    env.reset(seed=0)
    env.step(np.array([-1.0, 1.0], np.float32))
    np.testing.assert_allclose(raw.received[-1], [-2.0, 10.0], atol=1e-6)
    env.step(np.array([0.0, 0.0], np.float32))
    np.testing.assert_allclose(raw.received[-1], [0.5, 5.0], atol=1e-6)


def _set_policy_mean(model: SAC, mu: float) -> None:
    """Make the policy's mean action tanh(mu) for every observation."""
    last = model.agent.actor.net[-1]
    with torch.no_grad():
        last.weight.zero_()
        last.bias.zero_()
        last.bias[0] = mu


def test_predict_returns_env_unit_actions_within_bounds(tiny_overrides):
    raw = RecordingEnv()
    model = SAC(raw, seed=0, tensorboard=False, **tiny_overrides)
    obs = np.array([0.1, -0.2], np.float32)
    for mu, expected in [(50.0, 3.0), (-50.0, -2.0), (0.0, 0.5), (float(np.arctanh(0.2)), 1.0)]:
        _set_policy_mean(model, mu)
        action, state = model.predict(obs, deterministic=True)
        assert state is None
        assert action.shape == (1,) and action.dtype == np.float32
        assert action[0] == pytest.approx(expected, abs=1e-5)
    # Stochastic actions too stay inside the env's own bounds.
    model = SAC(raw, seed=0, tensorboard=False, **tiny_overrides)
    acts = np.stack([model.predict(obs, deterministic=False)[0] for _ in range(200)])
    assert acts.min() >= -2.0 and acts.max() <= 3.0
    assert acts.std() > 0


def test_training_sends_rescaled_actions_and_stores_normalized_ones(tiny_overrides):
    raw = RecordingEnv()
    model = SAC(raw, seed=0, tensorboard=False, **{**tiny_overrides, "warmup": 30})
    trainer = model.trainer
    for _ in range(60):  # 30 uniform warm-up steps, then 30 policy steps with updates
        trainer.step()
    sent = np.array([r[0] for r in raw.received[:60]])
    stored = trainer.replay.act[:60, 0].numpy().astype(np.float64)
    assert stored.min() >= -1.0 and stored.max() <= 1.0
    assert sent.min() >= -2.0 and sent.max() <= 3.0
    assert sent.min() < -1.0 and sent.max() > 1.0  # the warm-up spans the whole env range
    np.testing.assert_allclose(sent, -2.0 + (stored + 1.0) * 2.5, atol=1e-5)


# ---------------------------------------------------------------------------------- errors
def test_unknown_env_id():
    with pytest.raises(StqeError, match=r"unknown environment id 'NoSuchEnv-v0'"):
        make_env("NoSuchEnv-v0")


def test_unknown_mujoco_id_hints_at_the_extra():
    with pytest.raises(StqeError, match=r"stqe\[mujoco\]"):
        make_env("NoSuchCheetah-v5")


def test_discrete_action_space_names_box():
    with pytest.raises(StqeError, match=r"Discrete.*not supported.*bounded Box action"):
        make_env("CartPole-v1")
    with pytest.raises(StqeError, match="Box"):
        SAC("CartPole-v1", device="cpu")


def test_unbounded_action_space():
    env = RecordingEnv(low=(-np.inf,), high=(np.inf,))
    with pytest.raises(StqeError, match=r"unbounded.*finite low and high"):
        make_env(env)
    half = RecordingEnv(low=(0.0,), high=(np.inf,))
    with pytest.raises(StqeError, match="unbounded"):
        make_env(half)


def test_degenerate_action_bounds():
    with pytest.raises(StqeError, match="high <= low"):
        make_env(RecordingEnv(low=(1.0,), high=(1.0,)))


def test_non_box_observation_space():
    env = RecordingEnv(obs_space=gym.spaces.Discrete(4))
    with pytest.raises(StqeError, match=r"observation space Discrete\(4\) is not supported.*Box"):
        make_env(env)
    env = RecordingEnv(obs_space=gym.spaces.Dict({"x": gym.spaces.Box(-1, 1, (2,))}))
    with pytest.raises(StqeError, match="FlattenObservation"):
        make_env(env)


def test_factory_must_return_an_env():
    with pytest.raises(StqeError, match=r"not a gymnasium\.Env"):
        make_env(lambda: 42)
    with pytest.raises(StqeError, match="env must be a Gymnasium id"):
        make_env(3.5)


def test_factory_and_instance_are_accepted():
    env = make_env(RecordingEnv)
    assert isinstance(env.unwrapped, RecordingEnv)
    env = make_env(gym.make("Pendulum-v1"))
    np.testing.assert_array_equal(env.action_space.high, [1.0])
    env.reset(seed=0)
    env.step(np.array([1.0], np.float32))
