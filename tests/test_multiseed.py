"""Several seeds in one process (stqe/multiseed.py): the batched update of a seed group equals
each seed's single-run update, the agents' own state (as checkpoints see it) follows the group,
and ``stqe train --seeds`` writes one ordinary run directory per seed that resumes alone or
together."""

from __future__ import annotations

import contextlib
import io
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from stqe.agent import Agent
from stqe.cli import main
from stqe.errors import StqeError
from stqe.multiseed import SeedGroup
from stqe.replay import ReplayBuffer

OBS, ACT = 3, 1


def _replay(seed: int) -> ReplayBuffer:
    replay = ReplayBuffer(2000, OBS, ACT, torch.device("cpu"))
    rng = np.random.default_rng(seed)
    for i in range(300):
        replay.add(
            rng.normal(size=OBS),
            rng.uniform(-1, 1, ACT),
            float(rng.normal()),
            rng.normal(size=OBS),
            i % 97 == 0,  # a few terminal transitions: the mask is exercised
            False,
        )
    return replay


def _pairs(tiny_config, algo: str, seeds: list[int], **extra):
    """Single-run agents and group agents with the same seeds and the same initial weights."""
    singles, members = [], []
    for s in seeds:
        cfg = tiny_config(algo, seed=s, ensemble_size=4 if algo != "sac" else 2, utd=2, **extra)
        torch.manual_seed(100 + s)
        a = Agent(cfg, OBS, ACT, torch.device("cpu"))
        b = Agent(cfg, OBS, ACT, torch.device("cpu"))
        b.load_state_dict(a.state_dict())
        singles.append(a)
        members.append(b)
    return singles, members


def _close(x, y, what: str) -> None:
    torch.testing.assert_close(x, y, rtol=1e-5, atol=1e-5, msg=lambda m: f"{what}: {m}")


def _update_both(singles, group, replays, rounds: int, close=_close) -> None:
    """``rounds`` updates of the single agents and of the group; every metric must agree."""
    for _ in range(rounds):
        single_metrics = [a.update(r) for a, r in zip(singles, replays, strict=True)]
        group_metrics = group.update(replays)
        for s, (m1, m2) in enumerate(zip(single_metrics, group_metrics, strict=True)):
            for k in m1:
                close(m2[k], m1[k], f"seed {s} {k}")


@pytest.mark.parametrize("algo", ["sac", "redq", "stqe", "tqc"])
def test_group_update_equals_each_seeds_single_update(tiny_config, algo):
    extra = {"outputs": 5, "drop": 2} if algo == "tqc" else {}
    singles, members = _pairs(tiny_config, algo, [0, 1, 2], **extra)
    if algo == "stqe":  # seeds whose calibrated drops differ: each target uses its own drop
        for a, d in zip(singles + members, [0, 1, 3, 0, 1, 3], strict=True):
            a._set_drop(d)
    group = SeedGroup(members)
    replays = [_replay(s) for s in range(3)]
    _update_both(singles, group, replays, 3)
    for s, (a, b) in enumerate(zip(singles, members, strict=True)):
        assert a.grad_steps == b.grad_steps == 6
        # the same number and order of draws from each seed's own generator
        assert torch.equal(a.generator.get_state(), b.generator.get_state()), s
        for (name, p), q in zip(a.critic.named_parameters(), b.critic.parameters(), strict=True):
            _close(q, p, f"seed {s} critic {name}")
        for (name, p), q in zip(a.actor.named_parameters(), b.actor.parameters(), strict=True):
            _close(q, p, f"seed {s} actor {name}")
        _close(b.log_alpha, a.log_alpha, f"seed {s} log alpha")


def test_agents_state_dicts_follow_the_group(tiny_config):
    """What a checkpoint of one seed stores (its agent's state dict, optimisers included) is the
    state a single run would have: the Adam moments are views of the group's."""
    singles, members = _pairs(tiny_config, "aqe", [3, 4], drop=1)
    group = SeedGroup(members)
    replays = [_replay(s) for s in range(2)]
    for _ in range(2):
        for a, r in zip(singles, replays, strict=True):
            a.update(r)
        group.update(replays)
    for a, b in zip(singles, members, strict=True):
        sa, sb = a.state_dict(), b.state_dict()
        for opt in ("critic_opt", "actor_opt", "alpha_opt"):
            for i, st in sa[opt]["state"].items():
                for k in ("step", "exp_avg", "exp_avg_sq"):
                    _close(sb[opt]["state"][i][k], st[k], f"{opt} {i} {k}")
        # a fresh single agent loaded from the group member's state continues like the single
        c = Agent(a.cfg, OBS, ACT, torch.device("cpu"))
        c.load_state_dict(_detached(sb))
        r = _replay(9)
        m_a, m_c = a.update(r), c.update(r)
        _close(m_c["critic_loss"], m_a["critic_loss"], "continued critic loss")


def _detached(state):
    if isinstance(state, torch.Tensor):
        return state.detach().clone()
    if isinstance(state, dict):
        return {k: _detached(v) for k, v in state.items()}
    if isinstance(state, list):
        return [_detached(v) for v in state]
    return state


def test_group_refuses_mixed_configs_and_compile(tiny_config):
    a = Agent(tiny_config("aqe", seed=0), OBS, ACT, torch.device("cpu"))
    b = Agent(tiny_config("aqe", seed=1, utd=3), OBS, ACT, torch.device("cpu"))
    with pytest.raises(StqeError, match="share one config"):
        SeedGroup([a, b])
    c = Agent(tiny_config("aqe", seed=0, compile=True), OBS, ACT, torch.device("cpu"))
    with pytest.raises(StqeError, match="compile"):
        SeedGroup([c])


def _cli(*args: str) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main(list(args))
    return rc, out.getvalue(), err.getvalue()


TINY_FLAGS = [
    "--critic-hidden", "32", "32", "--actor-hidden", "32", "32", "--batch-size", "32",
    "--warmup", "100", "--buffer-size", "10000", "--eval-every", "200", "--eval-episodes", "1",
    "--probe-episodes", "1", "--log-every", "100", "--no-plots", "--no-progress",
    "--device", "cpu", "--ensemble-size", "3", "--utd", "2", "--precision", "fp32",
]  # fmt: skip


def test_cli_seeds_writes_single_run_directories_that_resume(tmp_path):
    rc, _, err = _cli(
        "train", "--algo", "stqe", "--seeds", "0-1", "--steps", "300", "--out", str(tmp_path),
        *TINY_FLAGS,
    )  # fmt: skip
    assert rc == 0, err
    dirs = [tmp_path / f"stqe_Pendulum-v1_s{s}" for s in (0, 1)]
    for s, d in enumerate(dirs):
        for f in ("config.json", "train.csv", "eval.csv", "checkpoint.pt", "model.pt"):
            assert (d / f).is_file(), (d, f)
        assert json.loads((d / "config.json").read_text())["run"]["seed"] == s
        status = json.loads((d / "status.json").read_text())
        assert status["status"] == "finished" and status["env_step"] == 300
    evals = [(d / "eval.csv").read_text() for d in dirs]
    assert evals[0] != evals[1]  # two seeds, two learning runs
    # together, then one alone (the single-run format), then together again is refused
    rc, _, err = _cli("train", "--resume", str(dirs[0]), str(dirs[1]), "--steps", "400")
    assert rc == 0, err
    # (checkpoints are at episode ends: Pendulum's 200-step episodes put both at 400 now)
    rc, _, err = _cli("train", "--resume", str(dirs[0]), "--steps", "600", "--no-progress")
    assert rc == 0, err
    assert json.loads((dirs[0] / "status.json").read_text())["env_step"] == 600
    # checkpoints at 600 and 400: the lagging seed catches up alone, then they step together
    rc, _, err = _cli("train", "--resume", str(dirs[0]), str(dirs[1]), "--steps", "800")
    assert rc == 0, err
    for d in dirs:
        status = json.loads((d / "status.json").read_text())
        assert (status["status"], status["env_step"]) == ("finished", 800)
        rows = (d / "eval.csv").read_text().splitlines()
        assert rows[-1].startswith("800,")


def test_cli_seeds_bad_input(tmp_path):
    rc, _, err = _cli("train", "--seeds", "0-1", "--seed", "3", "--out", str(tmp_path))
    assert rc == 2 and "either --seed or --seeds" in err
    rc, _, err = _cli("train", "--seeds", "1,1", "--out", str(tmp_path))
    assert rc == 2 and "listed twice" in err
    assert not any(Path(tmp_path).iterdir())


def test_api_train_seeds_returns_loadable_runs(tmp_path, tiny_overrides):
    import stqe

    dirs = stqe.train_seeds(
        "aqe", "0,3", out=tmp_path, steps=150, drop=1, ensemble_size=3, **tiny_overrides
    )
    assert [d.name for d in dirs] == ["aqe_Pendulum-v1_s0", "aqe_Pendulum-v1_s3"]
    for d in dirs:
        model = stqe.load(d)
        assert model.predict(np.zeros(OBS, np.float32))[0].shape == (ACT,)
    with pytest.raises(StqeError, match="seeds="):
        stqe.train_seeds("aqe", [0], out=tmp_path, seed=1)


def _logs(path: Path, name: str) -> list[dict[str, str]]:
    import csv

    clock = {"wall_time", "env_steps_per_s", "grad_updates_per_s"}
    with (path / name).open() as f:
        return [{k: v for k, v in row.items() if k not in clock} for row in csv.DictReader(f)]


def test_group_resumed_from_uneven_checkpoints_writes_the_single_runs_logs(tmp_path):
    """SAC seeds 0 and 1: as single runs to 800 steps, and as a group stopped at 300, seed 0
    continued alone to 600, then both resumed together to 800 (seed 1 catches up from its
    checkpoint at 200 alone, then the group forms). Same eval.csv and train.csv."""
    flags = [*TINY_FLAGS, "--algo", "sac", "--ensemble-size", "2"]
    for s in (0, 1):
        rc, _, err = _cli("train", "--seed", str(s), "--steps", "800", "--out",
                          str(tmp_path / "single"), *flags)  # fmt: skip
        assert rc == 0, err
    group = tmp_path / "group"
    rc, _, err = _cli("train", "--seeds", "0,1", "--steps", "300", "--out", str(group), *flags)
    assert rc == 0, err
    g0, g1 = (group / f"sac_Pendulum-v1_s{s}" for s in (0, 1))
    assert _cli("train", "--resume", str(g0), "--steps", "600", "--no-progress")[0] == 0
    rc, _, err = _cli("train", "--resume", str(g0), str(g1), "--steps", "800", "--no-progress")
    assert rc == 0, err
    for s, g in ((0, g0), (1, g1)):
        ref = tmp_path / "single" / f"sac_Pendulum-v1_s{s}"
        for name in ("eval.csv", "train.csv"):
            assert _logs(g, name) == _logs(ref, name), (s, name)


def test_group_bf16_update_matches_each_seeds_single_bf16_update(tiny_config):
    """bf16 (fp32 thin layers, nn/mixed.py) follows the same path in a group as alone."""
    singles, members = _pairs(tiny_config, "stqe", [0, 1], precision="bf16")
    group = SeedGroup(members)
    replays = [_replay(s) for s in range(2)]

    def close(x, y, what: str) -> None:
        torch.testing.assert_close(x, y, rtol=1e-3, atol=1e-3, msg=lambda m: f"{what}: {m}")

    _update_both(singles, group, replays, 2, close)
    for a, b in zip(singles, members, strict=True):
        for p, q in zip(a.actor.parameters(), b.actor.parameters(), strict=True):
            torch.testing.assert_close(q, p, rtol=1e-4, atol=1e-4)
        for p, q in zip(a.critic.parameters(), b.critic.parameters(), strict=True):
            torch.testing.assert_close(q, p, rtol=1e-4, atol=1e-4)
