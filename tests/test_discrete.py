"""Discrete actions (SAC-discrete family): targets and losses by hand, presets on real envs.

Contracts: with constant critics and a constant policy, the soft target, the critic loss, the
actor loss and the α loss equal a hand computation for the min-of-subset (SAC) and the
mean-of-lowest (AQE/STQE) rules; every supported preset trains on CartPole-v1 and Acrobot-v1;
Discrete(n, start) envs get their own actions; a discrete run resumes exactly; TQC, ACC-TQC and
several seeds in one process refuse a Discrete env with a clear error.
"""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
import torch
from test_envs import RecordingEnv
from test_resume import _assert_same_run

import stqe
from stqe import StqeError
from stqe.build import make_agent
from stqe.config import resolve
from stqe.discrete import DiscreteAgent
from stqe.envs import Spaces, check_spaces, make_env
from stqe.replay import Batch

CPU = torch.device("cpu")
OBS, N = 3, 3
#: Q(s, a) of each member (rows) for each action (columns), the same for every state.
Q = torch.tensor([[1.0, 4.0, -2.0], [3.0, 0.0, 5.0], [2.0, 6.0, -1.0]])
LOGITS = torch.tensor([0.5, -1.0, 2.0])


def _agent(tiny_config, algo: str, **kw) -> DiscreteAgent:
    if algo == "aqe":  # E = 3 members, drop the highest of the three per action
        kw = {"ensemble_size": 3, "drop": 1, **kw}
    if algo == "redq":  # E = 3, min over a random pair
        kw = {"ensemble_size": 3, "subset_size": 2, **kw}
    agent = make_agent(tiny_config(algo, **kw), Spaces(OBS, N, True), CPU)
    assert isinstance(agent, DiscreteAgent)
    return agent


def _constant(agent: DiscreteAgent, q: torch.Tensor) -> None:
    """Make every critic output Q[e, a] (online and target) and the policy softmax(LOGITS)."""
    e = agent.cfg.critic.ensemble_size
    with torch.no_grad():
        for net in (agent.critic.online, agent.critic.target):
            last = net.layers[-1]
            last.weight.zero_()
            last.bias.copy_(q[:e].reshape(e, 1, N))
        agent.actor.net[-1].weight.zero_()
        agent.actor.net[-1].bias.copy_(LOGITS)


def _batch(b: int = 4, terminated: float = 0.0) -> Batch:
    g = torch.Generator().manual_seed(0)
    return Batch(
        torch.randn(b, OBS, generator=g),
        torch.tensor([[0.0], [2.0], [1.0], [2.0]])[:b],
        torch.arange(b, dtype=torch.float32).reshape(b, 1),
        torch.randn(b, OBS, generator=g),
        torch.full((b, 1), terminated),
        torch.zeros(b, 1),
    )


def _by_hand(rule_value: list[float], alpha: float, gamma: float, b: Batch) -> torch.Tensor:
    """y = r + γ(1 − d)·Σ_a π(a)(rule_a − α log π(a)) in float64 from the raw numbers."""
    z = [math.exp(x) for x in LOGITS.tolist()]
    pi = [v / sum(z) for v in z]
    v = sum(p * (q - alpha * math.log(p)) for p, q in zip(pi, rule_value, strict=True))
    return b.rew.double() + gamma * (1.0 - b.terminated.double()) * v


@pytest.mark.parametrize(
    "algo, rule_value",
    [
        # SAC: E = 2, min over both members per action: min(1, 3), min(4, 0), min(−2, 5)
        ("sac", [1.0, 0.0, -2.0]),
        # AQE: E = 3, drop the highest per action, mean of the other two
        ("aqe", [(1.0 + 2.0) / 2, (0.0 + 4.0) / 2, (-2.0 - 1.0) / 2]),
    ],
)
@pytest.mark.parametrize("terminated", [0.0, 1.0])
def test_discrete_target_equals_a_hand_computation(tiny_config, algo, rule_value, terminated):
    agent = _agent(tiny_config, algo, init_alpha=0.3)
    _constant(agent, Q)
    b = _batch(terminated=terminated)
    y = agent.critic_target(b, agent.alpha)
    assert y.shape == (4, 1)
    want = _by_hand(rule_value, 0.3, agent.cfg.optim.gamma, b)
    torch.testing.assert_close(y.double(), want, atol=1e-5, rtol=1e-6)


def test_redq_discrete_target_takes_one_member_pair_for_every_action(tiny_config):
    agent = _agent(tiny_config, "redq", init_alpha=0.3)
    _constant(agent, Q)
    g = agent.generator.get_state()
    pair = torch.randperm(3, generator=agent.generator)[:2]  # the draw the target will make
    agent.generator.set_state(g)
    b = _batch()
    y = agent.critic_target(b, agent.alpha)
    rule_value = Q[pair].min(dim=0).values.tolist()  # the same pair for all actions
    torch.testing.assert_close(
        y.double(), _by_hand(rule_value, 0.3, agent.cfg.optim.gamma, b), atol=1e-5, rtol=1e-6
    )


def test_critic_loss_regresses_the_taken_actions_only(tiny_config):
    agent = _agent(tiny_config, "aqe")
    _constant(agent, Q)
    b = _batch()
    q = agent._online_q(b)  # (E, B, 1)
    taken = b.act.long().squeeze(-1)
    torch.testing.assert_close(q[:, :, 0], Q[:, taken])
    y = torch.full((4, 1), 0.5)
    loss = agent.rule.loss(q, y)
    torch.testing.assert_close(loss, ((Q[:, taken] - 0.5) ** 2).mean(dim=1).sum())
    loss.backward()
    grad = agent.critic.online.layers[-1].bias.grad  # (E, 1, n)
    assert grad is not None
    counts = torch.bincount(taken, minlength=N).float()  # actions 0, 2, 1, 2
    expected = 2 * (Q - 0.5) * counts / 4  # d/dQ[e, a] of Σ_e mean_B (Q[e, a_b] − y)²
    torch.testing.assert_close(grad[:, 0, :], expected)


@pytest.mark.parametrize("algo, reads", [("sac", "min"), ("aqe", "mean")])
def test_actor_and_alpha_losses_equal_a_hand_computation(tiny_config, algo, reads):
    agent = _agent(tiny_config, algo, init_alpha=0.5)
    e = agent.cfg.critic.ensemble_size
    _constant(agent, Q)
    obs = torch.randn(5, OBS)
    actor_loss, alpha_loss, neg_entropy = agent.actor_losses(obs)
    pi = torch.softmax(LOGITS.double(), 0)
    q_read = Q[:e].double().min(0).values if reads == "min" else Q[:e].double().mean(0)
    want_actor = float((pi * (0.5 * pi.log() - q_read)).sum())
    assert actor_loss.item() == pytest.approx(want_actor, rel=1e-5)
    h = float(-(pi * pi.log()).sum())
    assert float(neg_entropy.mean()) == pytest.approx(-h, rel=1e-5)
    te = agent.target_entropy
    assert te == pytest.approx(0.7 * math.log(N))  # the default: 0.7·log n
    assert alpha_loss.item() == pytest.approx(-math.log(0.5) * (-h + te), rel=1e-5)
    # the actor's gradient flows through π only; the critic gets none
    actor_loss.backward()
    assert all(p.grad is None for p in agent.critic.online.parameters())
    assert agent.actor.net[-1].bias.grad is not None


def test_alpha_grows_while_the_entropy_is_below_its_target(tiny_config):
    agent = _agent(tiny_config, "sac", init_alpha=0.5)
    _constant(agent, Q)  # H(softmax(LOGITS)) ≈ 0.62 < 0.7·log 3 ≈ 0.77
    before = agent.log_alpha.item()
    agent.actor_step(torch.randn(8, OBS))
    assert agent.log_alpha.item() > before


def test_target_entropy_default_and_its_checks(tiny_config):
    cfg = tiny_config("stqe")
    assert resolve(cfg, 4, discrete=True).target_entropy == pytest.approx(0.7 * math.log(4))
    assert resolve(cfg, 4).target_entropy == -4.0  # a 4-d Box: −dim(A)
    scaled = tiny_config("sac", target_entropy_scale=0.5)
    assert resolve(scaled, 2, discrete=True).target_entropy == pytest.approx(0.5 * math.log(2))
    with pytest.raises(StqeError, match=r"target_entropy 0.7 is not below log\(2\)"):
        resolve(tiny_config("sac", target_entropy=0.7), 2, discrete=True)
    with pytest.raises(StqeError, match=r"target_entropy_scale must lie in \(0, 1\]"):
        resolve(tiny_config("sac", target_entropy_scale=1.5), 2, discrete=True)


# ------------------------------------------------------------------------ training on real envs
@pytest.mark.parametrize("env_id", ["CartPole-v1", "Acrobot-v1"])
@pytest.mark.parametrize("algo", ["sac", "redq", "aqe", "stqe"])
def test_every_supported_preset_trains_on_a_discrete_env(tiny_overrides, env_id, algo, tmp_path):
    kw = {**tiny_overrides, "utd": 2, "eval_every": 200, "eval_episodes": 2}
    kw.update(probe_episodes=1, log_every=100, calib_interval=50, eval_max_steps=200)
    if algo != "stqe":
        kw.pop("calib_interval")
    cls = stqe.api.algorithm_class(algo)
    model = cls(env_id, seed=1, run_dir=tmp_path / "run", tensorboard=False, **kw)
    model.learn(400)
    saved = model.save(tmp_path / "model.pt")
    model.close()
    run = tmp_path / "run"
    assert (run / "eval.csv").read_text().count("\n") == 3  # header + evals at 200 and 400
    obs, _ = gym.make(env_id).reset(seed=0)
    action, _ = model.predict(obs)
    assert isinstance(action, np.integer) and model.trainer.env.action_space.contains(action)
    batch, _ = model.predict(np.stack([obs, obs]))
    assert batch.shape == (2,) and batch.dtype == np.int64
    if algo == "stqe" and env_id == "CartPole-v1":  # (Acrobot's first episode ends later)
        # the calibrator ran on the discrete critics at the taken actions
        rows = (run / "calibration.csv").read_text().splitlines()
        assert len(rows) > 1
    loaded = stqe.load(saved, device="cpu")
    assert loaded.predict(obs)[0] == action
    loaded.close()


class _ShiftedActions(RecordingEnv):
    """Discrete(3, start=-1): actions −1, 0, 1; remembers what it receives (episodes of 10)."""

    def __init__(self) -> None:
        super().__init__()
        self.action_space = gym.spaces.Discrete(3, start=-1)
        self.received: list[int] = []  # type: ignore[assignment]

    def step(self, action):
        assert self.action_space.contains(action), action
        self.received.append(int(action))
        self.t += 1
        return np.full(2, 0.1 * self.t, np.float32), float(action), False, self.t >= 10, {}


def test_a_discrete_space_with_a_start_gets_its_own_actions(tiny_overrides):
    raw = _ShiftedActions()
    env = make_env(raw)
    assert check_spaces(env) == Spaces(2, 3, True)
    model = stqe.SAC(raw, **{**tiny_overrides, "warmup": 32, "batch_size": 16})
    model.learn(60)
    assert set(model.trainer.env.unwrapped.received) <= {-1, 0, 1}
    assert {-1, 1} <= set(model.trainer.env.unwrapped.received)  # warm-up explored them
    action, _ = model.predict(np.zeros(2, np.float32))
    assert int(action) in (-1, 0, 1)
    model.close()


def test_a_discrete_run_resumes_exactly(tiny_overrides, tmp_path):
    kw = {**tiny_overrides, "eval_every": 200, "log_every": 50, "checkpoint_every": 200}
    kw.update(ensemble_size=4, utd=2, calib_interval=60, probe_episodes=1, eval_max_steps=200)
    whole = stqe.STQE("CartPole-v1", seed=2, run_dir=tmp_path / "whole", tensorboard=False, **kw)
    whole.learn(600)
    whole.close()
    first = stqe.STQE("CartPole-v1", seed=2, run_dir=tmp_path / "parts", tensorboard=False, **kw)
    first.learn(300)
    first.close()
    second = stqe.load(tmp_path / "parts", device="cpu")  # the last episode end before 300
    assert 0 < second.num_timesteps <= 300
    second.learn(600 - second.num_timesteps)
    second.close()
    _assert_same_run(tmp_path / "whole", tmp_path / "parts")


def test_a_discrete_model_refuses_a_box_env(tiny_overrides, tmp_path):
    model = stqe.SAC("CartPole-v1", **tiny_overrides)
    model.learn(70)
    path = model.save(tmp_path / "m.pt")
    model.close()
    with pytest.raises(StqeError, match=r"4-d observations, 2 discrete actions"):
        stqe.load(path, env="MountainCarContinuous-v0", device="cpu")


def test_several_seeds_in_one_process_refuse_a_discrete_env(tmp_path, tiny_overrides):
    with pytest.raises(StqeError, match=r"--seeds\) support Box action spaces only"):
        stqe.train_seeds("sac", "0-1", env="CartPole-v1", out=tmp_path, **tiny_overrides)
    assert not any(tmp_path.iterdir())  # refused before any run directory was made


def test_cli_trains_evaluates_and_records_a_discrete_env(tmp_path, capsys):
    from stqe.cli import main

    tiny = [*("--critic-hidden", "32", "32", "--actor-hidden", "32", "32", "--batch-size", "32")]
    tiny += [*("--warmup", "64", "--eval-every", "100", "--eval-episodes", "1", "--no-plots")]
    args = ["train", "--algo", "aqe", "--env", "CartPole-v1", "--steps", "200", "--utd", "2"]
    rc = main([*args, *tiny, "--out", str(tmp_path), "--device", "cpu", "--no-progress"])
    assert rc == 0, capsys.readouterr().err
    run = tmp_path / "aqe_CartPole-v1_s0"
    assert main(["eval", str(run), "--episodes", "2", "--video", str(tmp_path / "v")]) == 0
    assert "over 2 deterministic episodes" in capsys.readouterr().out
    assert sorted((tmp_path / "v").glob("*.mp4"))  # CartPole renders rgb_array frames


def test_bf16_discrete_update_stays_close_to_fp32(tiny_config):
    fp32 = _agent(tiny_config, "aqe")
    bf16 = _agent(tiny_config, "aqe", precision="bf16")
    bf16.actor.load_state_dict(fp32.actor.state_dict())
    bf16.critic.load_state_dict(fp32.critic.state_dict())
    b = _batch()
    for agent in (fp32, bf16):
        agent.generator.manual_seed(0)
    y32, y16 = fp32.critic_target(b, fp32.alpha), bf16.critic_target(b, bf16.alpha)
    assert y16.dtype == torch.float32  # targets come back in fp32
    assert bf16._bf16 and not fp32._bf16
    assert not torch.equal(y16, y32)  # the hidden matmuls really ran in bf16 ...
    torch.testing.assert_close(y16, y32, rtol=2e-2, atol=2e-2)  # ... within its precision
    obs = torch.randn(16, OBS)
    a32, _, h32 = fp32.actor_losses(obs)
    a16, _, h16 = bf16.actor_losses(obs)
    assert not torch.equal(a16, a32)
    torch.testing.assert_close(a16, a32, rtol=2e-2, atol=2e-2)
    torch.testing.assert_close(h16, h32, rtol=2e-2, atol=2e-2)
