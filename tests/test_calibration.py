"""The ACC drop-count calibrator, MC return tracking and the calibration schedule (§5, §6.2).

Unit tests on the pure pieces first, then real short STQE trainings on Pendulum-v1.
"""

from __future__ import annotations

import csv
import itertools
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from stqe import AQE, STQE
from stqe.calibration import DropCalibrator, ReturnTracker, Schedule, discounted_returns
from stqe.replay import Batch, ReplayBuffer

LR, EMA = 0.1, 0.05


def _cal(init: float = 5.0, maximum: float = 9.0, scale: float = 1.0, lr: float = LR):
    applied: list[int] = []
    return DropCalibrator(init, maximum, scale, lr, EMA, applied.append), applied


# ------------------------------------------------------------------------------ calibrator
@pytest.mark.parametrize("kind", ["constant", "varying"])
def test_overestimation_raises_drop_step_by_step_to_the_clip(kind: str) -> None:
    cal, applied = _cal()
    rng = np.random.default_rng(0)
    biases = [10.0] * 60 if kind == "constant" else list(rng.uniform(0.5, 80.0, 300))
    nu = None
    kappas, drops = [cal.kappa], [cal.drop]
    for b in biases:
        before = cal.kappa
        got_nu, bt = cal.update(b)
        nu = abs(b) if nu is None else (1 - EMA) * nu + EMA * abs(b)
        assert got_nu == pytest.approx(nu, rel=1e-12)
        assert bt == b / (got_nu + 1e-8)
        assert bt > 0
        assert cal.kappa == min(before + LR * bt, 9.0)  # exactly +λ·b̃, then the clip
        kappas.append(cal.kappa)
        drops.append(cal.drop)
        assert applied[-1] == cal.drop == round(cal.kappa)
    assert all(b >= a for a, b in itertools.pairwise(kappas))
    assert all(b >= a for a, b in itertools.pairwise(drops))
    assert set(np.diff(drops)) <= {0, 1}  # one K at a time
    assert kappas[-1] == 9.0 and drops[-1] == 9  # stops at N − 1
    first_at_max = kappas.index(9.0)
    assert first_at_max < len(kappas) - 5  # and stays clipped there
    assert all(k == 9.0 for k in kappas[first_at_max:])
    if kind == "constant":
        assert kappas[1] == pytest.approx(5.1, abs=1e-9)
        assert kappas[2] == pytest.approx(5.2, abs=1e-9)


def test_underestimation_lowers_drop_to_zero() -> None:
    cal, applied = _cal()
    drops = [cal.drop]
    for i in range(80):
        before = cal.kappa
        _, bt = cal.update(-5.0 - 3.0 * math.sin(i))
        assert bt < 0
        assert cal.kappa == max(before + LR * bt, 0.0)
        drops.append(cal.drop)
    assert all(b <= a for a, b in itertools.pairwise(drops))
    assert cal.kappa == 0.0 and cal.drop == 0 and applied[-1] == 0


@pytest.mark.parametrize("b", [1.0, -1.0, 525.0, -525.0, 3.7e6, -0.02e3])
def test_first_normalized_step_is_plus_minus_lambda(b: float) -> None:
    cal, _ = _cal()
    nu, bt = cal.update(b)
    assert nu == abs(b)
    assert bt == pytest.approx(math.copysign(1.0, b), rel=1e-8)
    assert cal.kappa - 5.0 == pytest.approx(math.copysign(LR, b), rel=1e-7)


@pytest.mark.parametrize(
    ("init", "scale", "drop"),
    [(4.5, 1.0, 4), (5.5, 1.0, 6), (3.5, 1.0, 4), (2.5, 1.0, 2), (4.49, 1.0, 4), (4.51, 1.0, 5),
     (2.5, 5.0, 12), (2.7, 5.0, 14), (0.1, 5.0, 0), (0.0, 1.0, 0)],
)  # fmt: skip
def test_round_half_even(init: float, scale: float, drop: int) -> None:
    cal, applied = _cal(init=init, scale=scale)
    assert cal.drop == drop
    assert applied == [drop]  # pushed into the rule at construction


def test_step_lands_on_half_rounds_to_even() -> None:
    cal, applied = _cal(init=4.0)
    cal.step_normalized(5.0)  # κ = 4.5 → K 4, not 5
    assert cal.kappa == 4.5 and cal.drop == 4 and applied[-1] == 4
    cal.step_normalized(10.0)  # κ = 5.5 → K 6
    assert cal.kappa == 5.5 and cal.drop == 6 and applied[-1] == 6


def test_zero_lr_and_bad_bias_leave_kappa_alone() -> None:
    cal, applied = _cal(init=3.0, lr=0.0)
    for b in (400.0, -3.0, 1e5):
        cal.update(b)
    assert cal.kappa == 3.0 and cal.drop == 3 and set(applied) == {3}
    for bad in (float("nan"), float("inf"), -float("inf")):
        with pytest.raises(FloatingPointError):
            cal.update(bad)
    assert cal.kappa == 3.0 and cal.count == 3


def test_calibrator_state_roundtrip() -> None:
    cal, _ = _cal()
    for b in (30.0, -2.0, 7.0):
        cal.update(b)
    other, applied = _cal(init=0.0)
    other.load_state_dict(cal.state_dict())
    assert (other.kappa, other.nu, other.count) == (cal.kappa, cal.nu, cal.count)
    assert applied[-1] == cal.drop
    assert other.update(11.0) == cal.update(11.0)


# ------------------------------------------------------------------------------ MC returns
@pytest.mark.parametrize("gamma", [0.0, 0.5, 0.99, 1.0])
@pytest.mark.parametrize("n", [0, 1, 2, 37])
def test_discounted_returns_brute_force(gamma: float, n: int) -> None:
    r = np.random.default_rng(n).normal(size=n).astype(np.float32)
    want = [sum(gamma ** (k - t) * float(r[k]) for k in range(t, n)) for t in range(n)]
    got = discounted_returns(r, gamma)
    assert got.dtype == np.float64 and got.shape == (n,)
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)
    if n:
        assert got[-1] == float(r[-1])  # truncated: no bootstrap after the last step


def _feed(tracker: ReturnTracker, lengths: list[int], warmup: int, t0: int = 0) -> int:
    """Observe consecutive episodes with reward = the transition number; returns the next t."""
    t = t0
    for length in lengths:
        for _ in range(length):
            tracker.observe(t, float(t), in_warmup=t < warmup)
            t += 1
        tracker.end_episode()
    return t


@pytest.mark.parametrize("include", [False, True])
def test_tracker_warmup_episodes(include: bool) -> None:
    tr = ReturnTracker(0.9, include_warmup=include)
    tr.end_episode()  # nothing running: no-op
    # warm-up = 6 transitions; the second episode *starts* inside it and ends after it
    _feed(tr, [4, 4, 3], warmup=6)
    starts = [e.start for e in tr.episodes]
    assert starts == ([0, 4, 8] if include else [8])
    for e in tr.episodes:
        rewards = np.arange(e.start, e.start + len(e.returns), dtype=float)
        np.testing.assert_allclose(e.returns, discounted_returns(rewards, 0.9))
    assert tr.num_pairs == (11 if include else 3)


def test_pairs_wrap_around_and_point_at_the_stored_transitions() -> None:
    cap = 7
    buf = ReplayBuffer(cap, 1, 1, torch.device("cpu"))
    tr = ReturnTracker(0.5)
    t = 0

    def run(length: int, warm: bool = False) -> None:
        nonlocal t
        for _ in range(length):
            tr.observe(buf.total, float(t), in_warmup=warm)
            buf.add(np.array([t]), np.array([-t]), float(t), np.array([t + 1]), False, False)
            t += 1
        tr.end_episode()

    run(4, warm=True)  # t 0..3, excluded
    run(2)  # t 4, 5
    run(3)  # t 6, 7, 8: crosses the end of the ring (slots 6, 0, 1)
    idx, ret = tr.pairs(cap)
    assert idx.tolist() == [4, 5, 6, 0, 1]
    assert buf.obs[torch.as_tensor(idx), 0].tolist() == [4, 5, 6, 7, 8]
    np.testing.assert_allclose(ret[:2], discounted_returns(np.array([4.0, 5.0]), 0.5))
    np.testing.assert_allclose(ret[2:], discounted_returns(np.array([6.0, 7.0, 8.0]), 0.5))

    run(2)  # t 9, 10 overwrite slots 2, 3: every slot now holds a tracked pair exactly once
    idx, _ = tr.pairs(cap)
    assert sorted(idx.tolist()) == list(range(cap))
    assert buf.obs[torch.as_tensor(idx), 0].tolist() == list(range(4, 11))

    run(3)  # t 11..13 overwrite t 4..6: those pairs are no longer stored and must be left out
    idx, ret = tr.pairs(cap)
    assert buf.obs[torch.as_tensor(idx), 0].tolist() == list(range(7, 14))
    assert len(ret) == len(idx) == cap
    np.testing.assert_allclose(ret[0], discounted_returns(np.array([6.0, 7.0, 8.0]), 0.5)[1])


def test_pairs_empty() -> None:
    idx, ret = ReturnTracker(0.99).pairs(10)
    assert idx.shape == ret.shape == (0,)


def test_prune_drops_whole_episodes_oldest_first() -> None:
    tr = ReturnTracker(0.99)
    _feed(tr, [3, 3, 3, 3], warmup=0)
    tr.prune(window=12, newest=12, capacity=100)
    assert [e.start for e in tr.episodes] == [0, 3, 6, 9]
    tr.prune(window=7, newest=12, capacity=100)  # 12 → 9 → 6 ≤ 7
    assert [e.start for e in tr.episodes] == [6, 9]
    tr.prune(window=5, newest=12, capacity=100)  # never splits an episode
    assert [e.start for e in tr.episodes] == [9]
    tr.prune(window=1, newest=12, capacity=100)
    assert not tr.episodes and tr.num_pairs == 0


def test_prune_drops_episodes_the_ring_overwrote() -> None:
    tr = ReturnTracker(0.99)
    _feed(tr, [3, 3, 3, 3], warmup=0)
    tr.prune(window=1000, newest=12, capacity=10)  # t 0 and 1 overwritten: episode 0 goes
    assert [e.start for e in tr.episodes] == [3, 6, 9]
    tr.prune(window=1000, newest=13, capacity=10)  # t 3 exactly kept (13 − 3 = 10)
    assert [e.start for e in tr.episodes] == [3, 6, 9]
    tr.prune(window=1000, newest=14, capacity=10)
    assert [e.start for e in tr.episodes] == [6, 9]


def test_pendulum_window_keeps_25_episodes() -> None:
    tr = ReturnTracker(0.99)
    t = _feed(tr, [200] * 26, warmup=0)
    tr.prune(window=5000, newest=t, capacity=10**6)
    assert len(tr.episodes) == 25 and tr.num_pairs == 5000
    t = _feed(tr, [200], warmup=0, t0=t)
    assert tr.num_pairs == 5200  # the next update sees "slightly > 5000"


def test_tracker_state_roundtrip() -> None:
    tr = ReturnTracker(0.9)
    _feed(tr, [3, 4], warmup=0)
    tr.observe(7, 1.0, False)  # a running episode
    other = ReturnTracker(0.9)
    other.load_state_dict(tr.state_dict())
    for a, b in zip(tr.pairs(5), other.pairs(5), strict=True):
        np.testing.assert_array_equal(a, b)
    for x in (tr, other):
        x.observe(8, 2.0, False)
        x.end_episode()
    assert [e.start for e in other.episodes] == [e.start for e in tr.episodes] == [0, 3, 7]
    np.testing.assert_array_equal(other.episodes[-1].returns, tr.episodes[-1].returns)


def test_cutoff_keeps_the_first_pairs_with_whole_episode_returns() -> None:
    """REDQ-style cutoff: the first c pairs of each episode, their G_t summed to the episode's
    end (not to the cutoff); shorter episodes keep all their pairs."""
    tr = ReturnTracker(0.9, cutoff=3)
    _feed(tr, [5, 2, 4], warmup=0)  # t 0..4, 5..6, 7..10; reward r_t = t
    whole = [
        discounted_returns(np.arange(a, b, dtype=float), 0.9) for a, b in [(0, 5), (5, 7), (7, 11)]
    ]
    assert [e.start for e in tr.episodes] == [0, 5, 7]
    assert [e.length for e in tr.episodes] == [5, 2, 4]
    for e, w in zip(tr.episodes, whole, strict=True):
        np.testing.assert_allclose(e.returns, w[:3])
    idx, ret = tr.pairs(capacity=100)
    assert idx.tolist() == [0, 1, 2, 5, 6, 7, 8, 9]
    np.testing.assert_allclose(ret, np.concatenate([w[:3] for w in whole]))
    assert tr.num_pairs == 8 and tr.num_steps == 11
    # the window counts env steps, so a cutoff never reaches further back in time
    tr.prune(window=6, newest=11, capacity=100)
    assert [e.start for e in tr.episodes] == [5, 7]


@pytest.mark.parametrize("cutoff", [0, 5, 50])
def test_cutoff_at_least_the_episode_length_changes_nothing(cutoff: int) -> None:
    ref, tr = ReturnTracker(0.95), ReturnTracker(0.95, cutoff=cutoff)
    for x in (ref, tr):
        _feed(x, [5, 3, 4], warmup=0)
        x.prune(window=8, newest=12, capacity=100)
    for a, b in zip(ref.pairs(100), tr.pairs(100), strict=True):
        np.testing.assert_array_equal(a, b)


def test_tracker_state_roundtrip_with_cutoff_and_old_format() -> None:
    tr = ReturnTracker(0.9, cutoff=2)
    _feed(tr, [3, 4], warmup=0)
    other = ReturnTracker(0.9, cutoff=2)
    other.load_state_dict(tr.state_dict())
    assert [e.length for e in other.episodes] == [3, 4]
    for a, b in zip(tr.pairs(10), other.pairs(10), strict=True):
        np.testing.assert_array_equal(a, b)
    # a checkpoint written before the cutoff option: (start, returns) pairs
    old = ReturnTracker(0.9)
    _feed(old, [3, 4], warmup=0)
    state = old.state_dict()
    state["episodes"] = [(e[0], e[1]) for e in state["episodes"]]
    state.pop("newest")
    back = ReturnTracker(0.9)
    back.load_state_dict(state)
    assert [e.length for e in back.episodes] == [3, 4] and back.num_steps == 7
    back.observe(7, 1.0, False)  # the next transition continues at 7
    back.end_episode()
    assert back.episodes[-1].start == 7


# -------------------------------------------------------------------------------- schedule
def test_schedule_grad_steps() -> None:
    s = Schedule(100, "grad_steps", start=0)
    assert not s.due(env_step=200, grad_step=0)  # nothing before training
    assert not s.due(200, 99)
    assert s.due(200, 100)  # the first counts from grad step 0
    s.mark(200, 130)
    assert not s.due(10**6, 229)  # env steps do not count
    assert s.due(400, 230)


def test_schedule_env_steps() -> None:
    s = Schedule(1000, "env_steps", start=0)
    assert not s.due(999, 10**6)  # grad steps do not count
    assert s.due(1000, 1)
    s.mark(1200, 5)
    assert not s.due(2199, 10**6)
    assert s.due(2200, 6)


def test_schedule_start() -> None:
    s = Schedule(1000, "env_steps", start=25_000)
    assert not s.due(24_999, 10**6)
    assert s.due(25_000, 1)  # first: 25 000 − 0 ≥ 1000, counted from 0
    g = Schedule(1000, "grad_steps", start=5000)
    assert not g.due(4999, 10**6)
    assert g.due(5000, 1000)
    with pytest.raises(ValueError, match="calib_interval_unit"):
        Schedule(10, "episodes", 0)


# ------------------------------------------------------------------------- real training
SMALL: dict[str, Any] = dict(
    seed=0,
    precision="fp32",  # the by-hand targets below are fp32
    warmup=200,
    batch_size=32,
    critic_hidden=[32, 32],
    actor_hidden=[32, 32],
    utd=2,
    eval_every=400,
    eval_episodes=1,
    probe_episodes=1,
    log_every=100,
    threads=1,
    device="cpu",
    tensorboard=False,
    plots=False,
)
WINDOW, BUFFER, EP = 300, 700, 200


def _read(path: Path) -> tuple[list[str], list[dict[str, float]]]:
    with open(path, newline="") as fh:
        reader = csv.DictReader(fh)
        rows = [{k: float(v) if v != "" else math.nan for k, v in r.items()} for r in reader]
        return list(reader.fieldnames or []), rows


@pytest.fixture(scope="module")
def stqe_run(tmp_path_factory: pytest.TempPathFactory):
    threads = torch.get_num_threads()
    run_dir = tmp_path_factory.mktemp("calib") / "run"
    model = STQE(
        "Pendulum-v1",
        run_dir=run_dir,
        calib_interval=100,
        calib_window=WINDOW,
        buffer_size=BUFFER,  # the ring wraps (1200 > 700) with episodes crossing its end
        **SMALL,
    )
    model.learn(1200)
    model.trainer.finish()
    torch.set_num_threads(threads)
    return model, run_dir


CALIB_COLUMNS = [
    "env_step",
    "grad_step",
    "knob_before",
    "knob_after",
    "drop",
    "q_mean",
    "return_mean",
    "bias",
    "nu",
    "bias_normalized",
    "pairs",
]


def test_calibration_csv_rows_follow_the_rule(stqe_run) -> None:
    model, run_dir = stqe_run
    cols, rows = _read(run_dir / "calibration.csv")
    assert cols == CALIB_COLUMNS
    assert len(rows) >= 3
    first = rows[0]
    assert first["knob_before"] == 5.0  # κ₀ = ⌈N/2⌉ for N = 10
    assert abs(first["bias_normalized"]) == pytest.approx(1.0, rel=1e-8)
    assert first["nu"] == pytest.approx(abs(first["bias"]), rel=1e-7)
    nu = None
    for i, r in enumerate(rows):
        assert r["bias"] == pytest.approx(r["q_mean"] - r["return_mean"], rel=1e-6, abs=1e-5)
        nu = abs(r["bias"]) if nu is None else (1 - EMA) * nu + EMA * abs(r["bias"])
        assert r["nu"] == pytest.approx(nu, rel=1e-6)
        assert r["bias_normalized"] == pytest.approx(r["bias"] / r["nu"], rel=1e-6)
        want = min(max(r["knob_before"] + LR * r["bias_normalized"], 0.0), 9.0)
        assert r["knob_after"] == pytest.approx(want, abs=1e-6)
        assert r["drop"] == round(r["knob_after"])
        if i:
            assert r["knob_before"] == rows[i - 1]["knob_after"]
    cal = model.agent.calibrator
    assert cal.count == len(rows)
    assert cal.kappa == pytest.approx(rows[-1]["knob_after"], abs=1e-6)
    assert model.agent.rule.drop == cal.drop == round(cal.kappa) == rows[-1]["drop"]


def test_calibration_cadence_and_batch(stqe_run) -> None:
    _, run_dir = stqe_run
    _, rows = _read(run_dir / "calibration.csv")
    steps = [int(r["env_step"]) for r in rows]
    # at episode ends only; the warm-up episode (0..199) is excluded and no gradient step has
    # run at env step 200, so the first calibration closes the first post-warm-up episode
    assert all(s % EP == 0 for s in steps)
    assert steps == list(range(400, 1201, 200))  # 400 grad steps per episode ≥ interval 100
    grads = [int(r["grad_step"]) for r in rows]
    assert grads[0] >= 100
    assert all(b - a >= 100 for a, b in itertools.pairwise(grads))
    for r in rows:
        assert r["pairs"] % EP == 0
        assert EP <= r["pairs"] <= WINDOW + EP
        assert r["pairs"] <= BUFFER


def test_train_and_eval_logs_show_the_calibrated_drop(stqe_run) -> None:
    _, run_dir = stqe_run
    _, calib = _read(run_dir / "calibration.csv")
    for name in ("train.csv", "eval.csv"):
        _, rows = _read(run_dir / name)
        assert rows
        for r in rows:
            assert r["drop"] == round(r["knob"])
            done = [c for c in calib if c["env_step"] <= r["env_step"]]
            knob = done[-1]["knob_after"] if done else 5.0
            assert r["knob"] == pytest.approx(knob, abs=1e-6), (name, r)


def test_maybe_calibrate_uses_online_mean_at_stored_pairs(stqe_run) -> None:
    """Recompute Q̄ (all online critics, stored actions) and R̄ (MC returns rebuilt from the
    replay rewards) by hand and compare with a calibration run now."""
    model, _ = stqe_run
    agent, replay = model.agent, model.trainer.replay
    assert replay.total > replay.capacity  # wrapped
    tracker = agent.tracker
    glob = np.concatenate([e.start + np.arange(len(e.returns)) for e in tracker.episodes])
    idx = torch.as_tensor(glob % replay.capacity)
    rets = []
    for e in tracker.episodes:
        ring = (e.start + np.arange(len(e.returns))) % replay.capacity
        rew = replay.rew[torch.as_tensor(ring), 0].double().numpy()
        n = len(rew)
        rets += [sum(0.99 ** (k - t) * rew[k] for k in range(t, n)) for t in range(n)]
    with torch.no_grad():
        q_all = agent.critic(replay.obs[idx], replay.act[idx])  # (E, n, 1)
    q_mean = float(q_all.mean())
    np.testing.assert_allclose(
        agent.q_estimate(replay.obs[idx], replay.act[idx]).numpy(),
        q_all.mean(dim=(0, 2)).numpy(),
        rtol=1e-6,
    )
    kept = agent.q_estimate(replay.obs[idx], replay.act[idx], "kept")
    k = agent.rule.drop
    want_kept = q_all[:, :, 0].T.sort(dim=1).values[:, : 10 - k].mean(dim=1)
    torch.testing.assert_close(kept, want_kept)

    state = (agent.calibrator.state_dict(), tracker.state_dict(), agent.schedule.last)
    before = agent.calibrator.kappa
    nu_prev = agent.calibrator.nu
    agent.schedule.last = agent.grad_steps - agent.schedule.interval
    rec = agent.maybe_calibrate(model.trainer.env_step, replay)
    try:
        assert rec is not None
        assert rec.pairs == len(rets) == len(glob)
        assert rec.q_mean == pytest.approx(q_mean, rel=1e-5)
        assert rec.return_mean == pytest.approx(float(np.mean(rets)), rel=1e-6)
        b = rec.q_mean - rec.return_mean
        assert rec.bias == b
        assert rec.nu == pytest.approx(0.95 * nu_prev + 0.05 * abs(b), rel=1e-12)
        assert rec.knob_before == before
        assert rec.knob_after == min(max(before + 0.1 * rec.bias_normalized, 0.0), 9.0)
        assert tracker.num_pairs <= WINDOW
    finally:
        agent.calibrator.load_state_dict(state[0])
        tracker.load_state_dict(state[1])
        agent.schedule.last = state[2]


def test_agent_target_uses_round_kappa(stqe_run) -> None:
    model, _ = stqe_run
    agent, replay = model.agent, model.trainer.replay
    k = round(agent.calibrator.kappa)
    assert agent.rule.drop == k and 0 < k < 9
    b = replay.gather(torch.arange(64))
    batch = Batch(*b)
    alpha = agent.alpha

    def by_hand(drop: int) -> torch.Tensor:
        agent.generator.manual_seed(7)
        with torch.no_grad():
            a, logp = agent.actor.sample(batch.next_obs, agent.generator)
            q = agent.critic.target_values(batch.next_obs, a)[:, :, 0]  # (E, B)
        kept = q.T.sort(dim=1).values[:, : 10 - drop].mean(dim=1, keepdim=True)
        return batch.rew + 0.99 * (1 - batch.terminated) * (kept - alpha * logp)

    agent.generator.manual_seed(7)
    y = agent.critic_target(batch, alpha)
    torch.testing.assert_close(y, by_hand(k), rtol=0, atol=1e-6)
    assert not torch.allclose(y, by_hand(k - 1), rtol=0, atol=1e-6)
    assert not torch.allclose(y, by_hand(k + 1), rtol=0, atol=1e-6)


def test_calibration_skips_pairs_the_ring_overwrote(tmp_path: Path) -> None:
    """A buffer smaller than the tracked episodes: only still-stored pairs may be used."""
    threads = torch.get_num_threads()
    model = STQE(
        "Pendulum-v1",
        **{**SMALL, "utd": 1, "eval_every": 10_000, "probe_episodes": 0},
        calib_interval=600,
        calib_interval_unit="env_steps",
        calib_window=200,
        buffer_size=300,
    )
    model.learn(600)
    torch.set_num_threads(threads)
    rec = model.trainer.logger.latest["calibration"]
    assert rec["env_step"] == 600
    # episodes 200..399 and 400..599 are tracked, but the ring holds only 300..599
    assert rec["pairs"] == 300


def test_training_with_mc_cutoff_uses_the_first_pairs_of_each_episode(tmp_path: Path) -> None:
    """Pendulum's 200-step episodes with calib_mc_cutoff=50: each calibration reads 50 pairs
    per tracked episode, and R̄ is the mean of whole-episode returns at those steps."""
    threads = torch.get_num_threads()
    model = STQE(
        "Pendulum-v1",
        run_dir=tmp_path / "run",
        **{**SMALL, "utd": 1, "eval_every": 10_000, "probe_episodes": 0},
        calib_interval=200,
        calib_interval_unit="env_steps",
        calib_window=400,
        calib_mc_cutoff=50,
        buffer_size=2000,
    )
    model.learn(800)
    model.trainer.finish()
    torch.set_num_threads(threads)
    rows = _read(tmp_path / "run" / "calibration.csv")[1]
    assert [r["env_step"] for r in rows] == [400, 600, 800]
    assert [r["pairs"] for r in rows] == [50, 100, 150]  # episodes 200–399; + 400–599; + 600–799
    tr = model.agent.tracker
    assert [e.length for e in tr.episodes] == [200, 200]  # pruned to the 400-step window
    replay = model.trainer.replay
    rewards = replay.rew[600:800].cpu().numpy().astype(float).ravel()
    np.testing.assert_allclose(
        tr.episodes[-1].returns, discounted_returns(rewards, 0.99)[:50], rtol=1e-5
    )


# ------------------------------------------------------------------ degenerate equivalence
def _state(agent) -> dict[str, torch.Tensor]:
    out = {f"actor.{k}": v for k, v in agent.actor.state_dict().items()}
    out |= {f"critic.{k}": v for k, v in agent.critic.state_dict().items()}
    out["log_alpha"] = agent.log_alpha.detach()
    for name in ("critic_opt", "actor_opt", "alpha_opt"):
        for pid, st in getattr(agent, name).state_dict()["state"].items():
            for k, v in st.items():
                out[f"{name}.{pid}.{k}"] = torch.as_tensor(v)
    out["generator"] = agent.generator.get_state()
    return out


def test_stqe_with_frozen_kappa_is_aqe(tmp_path: Path) -> None:
    """κ fixed at 3 (λ = 0): STQE must train bit-identically to AQE with K = 3, so the
    calibrator's bookkeeping consumes no torch randomness and changes nothing else."""
    threads = torch.get_num_threads()
    kw = {**SMALL, "seed": 3}
    stqe = STQE("Pendulum-v1", calib_lr=0.0, calib_init=3, calib_interval=100, **kw)
    stqe.learn(800)
    aqe = AQE("Pendulum-v1", drop=3, **kw)
    aqe.learn(800)
    torch.set_num_threads(threads)
    assert stqe.agent.calibrator.count >= 2  # calibrations did run ...
    assert stqe.trainer.logger.latest["calibration"]["knob_after"] == 3.0  # ... without effect
    assert stqe.agent.rule.drop == aqe.agent.rule.drop == 3
    assert stqe.agent.grad_steps == aqe.agent.grad_steps > 0
    a, b = _state(stqe.agent), _state(aqe.agent)
    assert a.keys() == b.keys()
    differ = [k for k in a if not torch.equal(a[k], b[k])]
    assert not differ, f"STQE(λ=0, κ=3) and AQE(K=3) differ in {differ}"
    obs = np.array([0.3, -0.9, 0.5], np.float32)
    np.testing.assert_array_equal(stqe.predict(obs)[0], aqe.predict(obs)[0])
