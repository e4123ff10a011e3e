"""The calibrator's two MC-return corrections (issue 28; ALGORITHMS.md §5 pitfalls 1 and 2).

``calib_tail = "bootstrap"`` closes a time-limit cut with γ^(T−t)·V̂(s_T) (never a true
terminal); ``calib_soft_return`` adds the entropy bonuses −α·log π of the later actions, as
REDQ's bias metric (§2). Unit tests on hand-built episodes first (closed forms, the discount of
the bonuses, V̂ of Box, Discrete and quantile critics, b̃ = 0 for a critic equal to the true soft
value), then short ``stqe-honest`` runs on Pendulum-v1 and CartPole-v1, a seed group, resume
exactness and the loading of checkpoints written before the options existed.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from test_resume import _assert_same_run

import stqe
from stqe import STQE, STQEHonest
from stqe.agent import Agent
from stqe.api import algorithm_class
from stqe.build import make_agent
from stqe.calibration import ReturnTracker, discounted_returns, soft_returns, tail_weights
from stqe.checkpoint import CHECKPOINT_FILE
from stqe.discrete import DiscreteAgent
from stqe.envs import Spaces
from stqe.errors import StqeError
from stqe.presets import PRESETS, canonical, make_config
from stqe.replay import ReplayBuffer
from stqe.trainer import calib_columns

CPU = torch.device("cpu")
CALIB = ["env_step", "grad_step", "knob_before", "knob_after", "drop", "q_mean",
         "return_mean", "bias", "nu", "bias_normalized", "pairs"]  # fmt: skip


def _header(path: Path) -> list[str]:
    with open(path, newline="") as fh:
        return next(csv.reader(fh))


def _rows(path: Path) -> list[dict[str, float]]:
    with open(path, newline="") as fh:
        return [{k: float(v) for k, v in r.items()} for r in csv.DictReader(fh)]


# -------------------------------------------------------------------------- pure returns
@pytest.mark.parametrize("gamma", [0.5, 0.9, 0.99])
@pytest.mark.parametrize("length", [1, 7, 200])
def test_truncated_constant_reward_bootstrapped_returns_equal_the_closed_form(gamma, length):
    """r_t = c for T steps, cut with tail V: G_t = c·(1 − γ^(T−t))/(1 − γ) + γ^(T−t)·V."""
    c, v = -3.25, 41.5
    tr = ReturnTracker(gamma)
    for t in range(length):
        tr.observe(t, c, in_warmup=False)
    tr.end_episode(tail=v)
    (ep,) = tr.episodes
    steps_left = length - np.arange(length)
    want = c * (1 - gamma**steps_left) / (1 - gamma) + gamma**steps_left * v
    np.testing.assert_allclose(ep.returns, want, rtol=1e-12)
    assert ep.bootstrapped
    np.testing.assert_allclose(tr.tail_weights(10**6), gamma**steps_left, rtol=1e-15)
    # the infinite-horizon value as the tail makes every return that value
    tr2 = ReturnTracker(gamma)
    for t in range(length):
        tr2.observe(t, c, in_warmup=False)
    tr2.end_episode(tail=c / (1 - gamma))
    np.testing.assert_allclose(tr2.episodes[0].returns, c / (1 - gamma), rtol=1e-12)


def test_no_tail_keeps_the_plain_sums_bit_for_bit():
    r = np.random.default_rng(1).normal(size=50).astype(np.float32)
    tr = ReturnTracker(0.99)
    for t, x in enumerate(r):
        tr.observe(t, float(x), in_warmup=False)
    tr.end_episode()
    assert np.array_equal(tr.episodes[0].returns, discounted_returns(r, 0.99))
    assert not tr.episodes[0].bootstrapped
    assert np.array_equal(tr.tail_weights(100), np.zeros(50))


@pytest.mark.parametrize("tail", [0.0, 12.5])
def test_entropy_bonuses_are_summed_with_the_rewards_discount(tail):
    """G_t = Σ_{k≥t} γ^{k−t} r_k + Σ_{k>t} γ^{k−t} bonus_k + γ^{T−t}·V: the bonus of a_t itself
    is not in G_t (REDQ: G_t = r_t + γ(G_{t+1} − α log π(a_{t+1}|s_{t+1})))."""
    g, n = 0.9, 13
    rng = np.random.default_rng(7)
    r, bonus = rng.normal(size=n), rng.uniform(-1, 2, size=n)
    want = [
        sum(g ** (k - t) * r[k] for k in range(t, n))
        + sum(g ** (k - t) * bonus[k] for k in range(t + 1, n))
        + g ** (n - t) * tail
        for t in range(n)
    ]
    got = soft_returns(r, bonus, g, tail)
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)
    assert got[-1] == pytest.approx(r[-1] + g * tail, rel=1e-15)  # no bonus of a_{T−1}
    for t in range(n - 1):  # REDQ's recursion
        assert got[t] == pytest.approx(r[t] + g * (got[t + 1] + bonus[t + 1]), rel=1e-12)
    tr = ReturnTracker(g, soft=True)
    for t in range(n):
        tr.observe(t, r[t], in_warmup=False, bonus=bonus[t])
    tr.end_episode(tail=tail if tail else None)
    np.testing.assert_allclose(tr.episodes[0].returns, want, rtol=1e-12, atol=1e-12)
    assert tr.episodes[0].bootstrapped == bool(tail)


def test_cutoff_and_tail_weights_follow_the_kept_pairs():
    tr = ReturnTracker(0.5, cutoff=2)
    for length, tail in ((4, 1.0), (3, None), (5, 2.0)):
        start = tr._newest
        for t in range(start, start + length):
            tr.observe(t, 0.0, in_warmup=False)
        tr.end_episode(tail)
    np.testing.assert_array_equal(tr.tail_weights(100), [0.5**4, 0.5**3, 0, 0, 0.5**5, 0.5**4])
    np.testing.assert_array_equal(tail_weights(5, 2, 0.5), [0.5**5, 0.5**4])
    # the ring check of pairs(): both arrays keep the same pairs
    idx, ret = tr.pairs(capacity=8)  # 12 transitions seen: the first episode is overwritten
    assert idx.tolist() == [4, 5, 7, 0] and len(ret) == 4
    np.testing.assert_array_equal(tr.tail_weights(8), [0, 0, 0.5**5, 0.5**4])


def test_tracker_state_roundtrip_keeps_tails_and_bonuses_and_reads_older_checkpoints():
    tr = ReturnTracker(0.9, soft=True)
    for t in range(3):
        tr.observe(t, 1.0, False, bonus=0.5)
    tr.end_episode(tail=4.0)
    tr.observe(3, 2.0, False, bonus=0.25)  # a running episode
    other = ReturnTracker(0.9, soft=True)
    other.load_state_dict(tr.state_dict())
    assert other.episodes[0].bootstrapped and other._bonuses == [0.25]
    for x in (tr, other):
        x.observe(4, 1.0, False, bonus=0.75)
        x.end_episode()
    np.testing.assert_array_equal(other.episodes[-1].returns, tr.episodes[-1].returns)
    np.testing.assert_array_equal(other.tail_weights(10), tr.tail_weights(10))
    # written before the options: (start, returns, length) and no bonuses
    state = tr.state_dict()
    state["episodes"] = [e[:3] for e in state["episodes"]]
    del state["bonuses"]
    old = ReturnTracker(0.9)
    old.load_state_dict(state)
    assert [e.bootstrapped for e in old.episodes] == [False, False]
    assert old._bonuses == []


# ---------------------------------------------------------------------------- the agent
def _box(tiny_config, algo: str = "stqe-honest", **kw) -> Agent:
    return make_agent(tiny_config(algo, **kw), Spaces(3, 1, False), CPU)


def _episode(agent: Agent, rewards: list[float], bonus: float = 0.0) -> None:
    """Feed one running episode of ``rewards`` (consecutive transitions) to the tracker."""
    tracker = agent.tracker
    assert tracker is not None
    for r in rewards:
        tracker.observe(tracker._newest, r, False, bonus)


def test_a_true_terminal_gets_no_tail_and_draws_nothing(tiny_config):
    agent = _box(tiny_config)
    final = np.array([0.1, -0.2, 0.3], np.float32)
    for term, trunc in ((True, False), (True, True)):
        _episode(agent, [1.0, 2.0, 3.0])
        state = agent.generator.get_state()
        agent.end_episode(final, terminated=term, truncated=trunc)
        assert torch.equal(agent.generator.get_state(), state)  # no policy sample
        ep = agent.tracker.episodes[-1]  # type: ignore[union-attr]
        assert not ep.bootstrapped
        np.testing.assert_array_equal(
            ep.returns, soft_returns(np.array([1.0, 2, 3]), np.zeros(3), 0.99)
        )
    weights = agent.tracker.tail_weights(10**6)  # type: ignore[union-attr]
    assert np.array_equal(weights, np.zeros(6))


@pytest.mark.parametrize("soft", [True, False])
def test_a_time_limit_cut_adds_the_discounted_soft_value_of_the_final_state(tiny_config, soft):
    agent = _box(tiny_config, calib_soft_return=soft)
    final = np.array([0.4, 0.5, -1.0], np.float32)
    rewards = [1.0, -2.0, 0.5, 3.0]
    _episode(agent, rewards)
    state = agent.generator.get_state()
    agent.end_episode(final, terminated=False, truncated=True)
    agent.generator.set_state(state)
    with torch.no_grad():  # V̂ by hand: all target members at one policy action
        x = torch.as_tensor(final).unsqueeze(0)
        a, logp = agent.actor.sample(x, agent.generator)
        q = agent.critic.target(torch.cat([x, a], -1))  # (E, 1, 1)
        v = float(q.mean()) - (float(agent.alpha) * float(logp) if soft else 0.0)
    ep = agent.tracker.episodes[-1]  # type: ignore[union-attr]
    assert ep.bootstrapped
    plain = discounted_returns(np.array(rewards), 0.99)
    np.testing.assert_allclose(ep.returns - plain, 0.99 ** (4 - np.arange(4)) * v, rtol=1e-9)


def test_no_tail_option_means_no_tail_even_at_a_cut(tiny_config):
    agent = _box(tiny_config, "stqe", calib_soft_return=True)
    _episode(agent, [1.0, 1.0])
    state = agent.generator.get_state()
    agent.end_episode(np.zeros(3, np.float32), terminated=False, truncated=True)
    assert torch.equal(agent.generator.get_state(), state)
    assert not agent.tracker.episodes[-1].bootstrapped  # type: ignore[union-attr]


def test_acc_tqc_tail_is_the_mean_of_every_atom_of_every_target_net(tiny_config):
    agent = _box(
        tiny_config,
        "acc-tqc",
        outputs=5,
        drop=0.5,
        calib_max=1.0,
        calib_tail="bootstrap",
        calib_soft_return=True,
    )
    obs = np.array([0.2, 0.1, -0.3], np.float32)
    state = agent.generator.get_state()
    got = agent.tail_value(obs)
    agent.generator.set_state(state)
    with torch.no_grad():
        x = torch.as_tensor(obs).unsqueeze(0)
        a, logp = agent.actor.sample(x, agent.generator)
        atoms = agent.critic.target(torch.cat([x, a], -1))
    assert atoms.shape == (5, 1, 5)  # E nets × M atoms, none dropped
    want = sum(float(atoms[e, 0, m]) for e in range(5) for m in range(5)) / 25
    assert got == pytest.approx(want - float(agent.alpha) * float(logp), rel=1e-5)


def test_act_with_log_prob_draws_the_action_act_draws(tiny_config):
    for agent, obs in (
        (_box(tiny_config), np.array([0.3, -0.9, 0.5], np.float32)),
        (make_agent(tiny_config("stqe-honest"), Spaces(4, 3, True), CPU), np.ones(4, np.float32)),
    ):
        state = agent.generator.get_state()
        a1 = agent.act(obs)
        agent.generator.set_state(state)
        a2, logp = agent.act_with_log_prob(obs)
        np.testing.assert_array_equal(a1, a2)
        agent.generator.set_state(state)
        with torch.no_grad():
            _, want = agent.actor.sample(torch.as_tensor(obs).unsqueeze(0), agent.generator)
        assert logp == float(want)
        assert agent.entropy_bonus(logp) == -float(agent.alpha) * logp
    assert _box(tiny_config).uniform_log_prob() == -math.log(2.0)
    discrete = make_agent(tiny_config("stqe-honest"), Spaces(4, 3, True), CPU)
    assert discrete.uniform_log_prob() == -math.log(3.0)


def _constant_discrete(agent: DiscreteAgent, q: float) -> None:
    """Every critic output (online and target) q, and the uniform policy."""
    with torch.no_grad():
        for net in (agent.critic.online, agent.critic.target):
            net.layers[-1].weight.zero_()
            net.layers[-1].bias.fill_(q)
        agent.actor.net[-1].weight.zero_()
        agent.actor.net[-1].bias.zero_()


def test_discrete_tail_is_the_exact_soft_value_over_the_actions(tiny_config):
    agent = make_agent(tiny_config("stqe-honest"), Spaces(4, 3, True), CPU)
    obs = np.array([0.5, -1.0, 0.25, 2.0], np.float32)
    with torch.no_grad():
        x = torch.as_tensor(obs).unsqueeze(0)
        probs, logp = agent.actor.probs(x)
        q = agent.critic.split(agent.critic.target(x))  # (E, 1, n, 1)
        q_bar = q.mean(dim=(0, 3))[0]
        alpha = float(agent.alpha)
        want = sum(
            float(probs[0, a]) * (float(q_bar[a]) - alpha * float(logp[0, a])) for a in range(3)
        )
        plain = sum(float(probs[0, a]) * float(q_bar[a]) for a in range(3))
    state = agent.generator.get_state()
    assert agent.tail_value(obs) == pytest.approx(want, rel=1e-5)
    assert torch.equal(agent.generator.get_state(), state)  # exact: no sample drawn
    agent.cfg.calibrator.calib_soft_return = False
    assert agent.tail_value(obs) == pytest.approx(plain, rel=1e-5)


@pytest.mark.parametrize("algo", ["stqe-honest", "stqe"])
def test_calibrator_reads_zero_bias_for_a_critic_equal_to_the_true_soft_value(tiny_config, algo):
    """A chain with reward c and a uniform policy over n = 3 actions: the true soft value is
    Q* = (c + γ·α·log n)/(1 − γ) at every (s, a). Critics equal to Q* read b̃ = 0 with both
    corrections on; ACC's plain, truncated returns read them as overestimating."""
    c, n, gamma, length = 1.0, 3, 0.99, 30
    agent = make_agent(
        tiny_config(algo, "CartPole-v1", calib_interval=1, buffer_size=1000, calib_window=500),
        Spaces(4, n, True),
        CPU,
    )
    assert isinstance(agent, DiscreteAgent)
    alpha = float(agent.alpha)
    q_star = (c + gamma * alpha * math.log(n)) / (1 - gamma)
    _constant_discrete(agent, q_star)
    replay = ReplayBuffer(1000, 4, 1, CPU)
    obs = np.random.default_rng(0).normal(size=(length + 1, 4)).astype(np.float32)
    for t in range(length):
        bonus = agent.entropy_bonus(-math.log(n)) if agent.soft_return else 0.0
        agent.tracker.observe(replay.total, c, False, bonus)  # type: ignore[union-attr]
        replay.add(obs[t], [t % n], c, obs[t + 1], False, t == length - 1)
    agent.end_episode(obs[length], terminated=False, truncated=True)
    agent.calibrator.nu = 100.0  # type: ignore[union-attr]  # as after earlier calibrations
    before = agent.calibrator.kappa  # type: ignore[union-attr]
    agent.grad_steps = 1
    rec = agent.maybe_calibrate(length, replay)
    assert rec is not None and rec.pairs == length
    assert rec.q_mean == pytest.approx(q_star, rel=1e-6)
    if algo == "stqe-honest":
        assert rec.return_mean == pytest.approx(q_star, rel=1e-6)  # fp32 critic and policy
        assert abs(rec.bias) < 1e-4 and abs(rec.bias_normalized) < 1e-6
        assert rec.knob_after == pytest.approx(before, abs=1e-7)
        np.testing.assert_allclose(rec.tail_weight, np.mean(gamma ** (length - np.arange(length))))
    else:
        plain = np.mean(discounted_returns(np.full(length, c), gamma))
        assert rec.return_mean == pytest.approx(plain, rel=1e-9)
        assert rec.bias > 100 and rec.bias_normalized > 1 and rec.knob_after > before
        assert rec.tail_weight is None and "tail_weight" not in rec.row()


# -------------------------------------------------------------------- config and preset
def test_the_preset_and_its_names():
    cfg = make_config("stqe-honest")
    assert cfg.calibrator.calib_tail == "bootstrap" and cfg.calibrator.calib_soft_return
    base = make_config("stqe").to_dict()
    honest = cfg.to_dict()
    diff = {
        (sec, k)
        for sec in base
        if isinstance(base[sec], dict)
        for k in base[sec]
        if base[sec][k] != honest[sec][k]
    }
    assert diff == {("calibrator", "calib_tail"), ("calibrator", "calib_soft_return")}
    assert make_config("stqe").calibrator.calib_tail == "none"
    assert not make_config("stqe").calibrator.calib_soft_return
    assert "stqe-honest" in PRESETS and canonical("STQE_honest") == "stqe-honest"
    assert algorithm_class("stqe-honest") is algorithm_class("stqe_honest") is STQEHonest
    assert calib_columns(cfg) == ("tail_weight",)
    assert calib_columns(make_config("stqe", calib_soft_return=True)) == ()
    for env in ("Hopper-v5", "Acrobot-v1", "Pendulum-v1"):  # the same per-env tables as stqe
        a, b = make_config("stqe", env).to_dict(), make_config("stqe-honest", env).to_dict()
        a["algo"] = b["algo"]
        a["calibrator"] = b["calibrator"]
        assert a == b, env


def test_bad_values_name_the_field_and_the_choices():
    with pytest.raises(StqeError, match=r"^calib_tail must be one of none, bootstrap, got 'yes'$"):
        make_config("stqe", calib_tail="yes")
    cfg = make_config("stqe")
    cfg.calibrator.calib_tail = "Bootstrap"  # set behind the checks: resolve still refuses
    from stqe.config import resolve

    with pytest.raises(StqeError, match=r"^calib_tail must be one of none, bootstrap, got 'Bootst"):
        resolve(cfg, 1)


def test_cli_flags_and_help(capsys):
    from stqe.cli import main

    with pytest.raises(SystemExit):
        main(["train", "--help"])
    out = " ".join(capsys.readouterr().out.split())
    assert "stqe-honest" in out
    assert "--calib-tail {none,bootstrap}" in out
    assert "--calib-soft-return, --no-calib-soft-return" in out


# ------------------------------------------------------------------------- training runs
RUN = dict(
    critic_hidden=[32, 32], actor_hidden=[32, 32], batch_size=32, warmup=100,
    buffer_size=5000, eval_every=200, eval_episodes=1, probe_episodes=1, log_every=50,
    device="cpu", plots=False, precision="fp32", threads=1, seed=2, ensemble_size=4, utd=2,
    calib_interval=60, calib_window=400, checkpoint_every=100,
)  # fmt: skip


def _learn(cls, env: str, run_dir: Path, steps: int, **kw):
    threads = torch.get_num_threads()
    model = cls(env, run_dir=run_dir, tensorboard=False, **{**RUN, **kw})
    try:
        model.learn(steps)
    finally:
        model.close()
        torch.set_num_threads(threads)
    return model


def test_stqe_honest_on_pendulum_logs_the_tail_weight(tmp_path):
    model = _learn(STQEHonest, "Pendulum-v1", tmp_path / "run", 800)
    path = tmp_path / "run" / "calibration.csv"
    assert _header(path) == [*CALIB, "tail_weight"]
    rows = _rows(path)
    assert len(rows) >= 3
    # every Pendulum episode is cut at 200 steps: mean_t γ^(200−t) = γ(1 − γ^200)/(200(1 − γ))
    want = 0.99 * (1 - 0.99**200) / (200 * 0.01)
    for r in rows:
        assert r["tail_weight"] == pytest.approx(want, rel=1e-7)
        assert math.isfinite(r["return_mean"]) and r["pairs"] % 200 == 0
    assert all(e.bootstrapped for e in model.agent.tracker.episodes)
    assert model.config.calibrator.calib_soft_return


def test_stqe_honest_on_cartpole_logs_the_tail_weight(tmp_path):
    model = _learn(STQEHonest, "CartPole-v1", tmp_path / "run", 600)
    assert isinstance(model.agent, DiscreteAgent)
    path = tmp_path / "run" / "calibration.csv"
    assert _header(path) == [*CALIB, "tail_weight"]
    rows = _rows(path)
    assert len(rows) >= 3
    for r in rows:  # short episodes end in true terminals (a fall): no tail
        assert 0.0 <= r["tail_weight"] < 1.0 and math.isfinite(r["bias"])


def test_stqe_honest_discrete_run_resumes_exactly(tmp_path):
    """Interrupted (a checkpoint at an episode end, a new process's load) and resumed equals an
    uninterrupted run, with the bonuses and tails in the tracker's state."""
    _learn(STQEHonest, "CartPole-v1", tmp_path / "whole", 600)
    _learn(STQEHonest, "CartPole-v1", tmp_path / "parts", 300)
    second = stqe.load(tmp_path / "parts", device="cpu")
    assert type(second) is STQEHonest and second.num_timesteps <= 300
    threads = torch.get_num_threads()
    try:
        second.trainer.run_until(600)
    finally:
        second.close()
        torch.set_num_threads(threads)
    _assert_same_run(tmp_path / "whole", tmp_path / "parts")


def test_a_checkpoint_from_before_the_options_resumes_exactly(tmp_path):
    """Checkpoints written before issue 28 hold (start, returns, length) episodes and no
    bonuses; they load and resume (default options) as the uninterrupted run."""
    _learn(STQE, "Pendulum-v1", tmp_path / "whole", 800)
    _learn(STQE, "Pendulum-v1", tmp_path / "parts", 400)
    path = tmp_path / "parts" / CHECKPOINT_FILE
    data = torch.load(path, weights_only=True)
    tracker = data["agent"]["tracker"]
    assert tracker["episodes"]  # episodes are tracked, so the old format is exercised
    tracker["episodes"] = [tuple(e[:3]) for e in tracker["episodes"]]
    del tracker["bonuses"]
    torch.save(data, path)
    second = stqe.load(tmp_path / "parts", device="cpu")
    assert second.num_timesteps == 400
    threads = torch.get_num_threads()
    try:
        second.learn(400)
    finally:
        second.close()
        torch.set_num_threads(threads)
    _assert_same_run(tmp_path / "whole", tmp_path / "parts")


def test_a_seed_group_trains_stqe_honest(tmp_path):
    """Several seeds in one process (multiseed.py): each seed's trainer closes its episodes
    with its own agent, so both options work there; every run logs the tail weight."""
    kw = {k: v for k, v in RUN.items() if k != "seed"}
    threads = torch.get_num_threads()
    try:
        dirs = stqe.train_seeds("stqe-honest", "0,1", out=tmp_path, steps=600, **kw)
    finally:
        torch.set_num_threads(threads)
    want = 0.99 * (1 - 0.99**200) / (200 * 0.01)
    for d in dirs:
        assert _header(d / "calibration.csv") == [*CALIB, "tail_weight"]
        rows = _rows(d / "calibration.csv")
        assert len(rows) == 2
        assert all(r["tail_weight"] == pytest.approx(want, rel=1e-7) for r in rows)
