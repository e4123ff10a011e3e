"""The ``compile`` setting (stqe/nn/compiling.py): torch.compile of the critic passes of the
critic steps equals the eager update within float tolerance, keeps the state-dict layout, and
falls back to eager when compilation cannot run."""

from __future__ import annotations

import os
import subprocess
import sys

import torch

from stqe.agent import Agent
from stqe.replay import Batch


def _batch(b: int = 32) -> Batch:
    g = torch.Generator().manual_seed(0)
    return Batch(
        torch.randn(b, 3, generator=g),
        torch.rand(b, 1, generator=g) * 2 - 1,
        -torch.rand(b, 1, generator=g) * 10,
        torch.randn(b, 3, generator=g),
        torch.zeros(b, 1),
        torch.zeros(b, 1),
    )


def test_compiled_critic_steps_equal_eager_ones(tiny_config):
    for algo in ("redq", "stqe"):  # a member subset in the target, and the sort-and-drop
        eager = Agent(tiny_config(algo, ensemble_size=4), 3, 1, torch.device("cpu"))
        comp = Agent(tiny_config(algo, ensemble_size=4, compile=True), 3, 1, torch.device("cpu"))
        comp.actor.load_state_dict(eager.actor.state_dict())
        comp.critic.load_state_dict(eager.critic.state_dict())
        assert list(comp.critic.state_dict()) == list(eager.critic.state_dict())
        batch, alpha = _batch(), torch.tensor(0.2)
        for _ in range(3):
            l_e, _ = eager.critic_step(batch, alpha)
            l_c, _ = comp.critic_step(batch, alpha)
            torch.testing.assert_close(l_c, l_e, rtol=1e-5, atol=1e-5)
        assert comp._online_net is not comp.critic.online  # really compiled, no fallback
        for p_c, p_e in zip(comp.critic.parameters(), eager.critic.parameters(), strict=True):
            torch.testing.assert_close(p_c, p_e, rtol=1e-5, atol=1e-6)


# A tiny compiled training run in a fresh process whose C++ compiler does not exist and whose
# inductor cache is empty: the run must finish (eagerly) instead of failing.
_NO_COMPILER = """
import torch._inductor.config as c
c.cpp.cxx = ("/nonexistent/c++",)
from stqe import SAC
m = SAC("Pendulum-v1", compile=True, steps=80, warmup=40, batch_size=16, buffer_size=1000,
        critic_hidden=[16, 16], actor_hidden=[16, 16], eval_every=10**6, probe_episodes=0,
        plots=False, seed=0)
m.learn(80)
print("finished")
"""


def test_compile_falls_back_to_eager_without_a_compiler(tmp_path):
    env = dict(os.environ, TORCHINDUCTOR_CACHE_DIR=str(tmp_path / "cache"))
    env["TORCHINDUCTOR_FX_GRAPH_CACHE"] = "0"
    out = subprocess.run(
        [sys.executable, "-c", _NO_COMPILER],
        env=env,
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    assert "finished" in out.stdout
    assert "training continues eagerly" in out.stderr


def test_compiled_discrete_critic_steps_equal_eager_ones(tiny_config):
    from stqe.discrete import DiscreteAgent

    cpu = torch.device("cpu")
    eager = DiscreteAgent(tiny_config("stqe", ensemble_size=4), 3, 2, cpu)
    comp = DiscreteAgent(tiny_config("stqe", ensemble_size=4, compile=True), 3, 2, cpu)
    comp.actor.load_state_dict(eager.actor.state_dict())
    comp.critic.load_state_dict(eager.critic.state_dict())
    b = _batch()
    batch = b._replace(act=(b.act > 0).float())  # action indices 0/1
    for _ in range(3):
        l_e, _ = eager.critic_step(batch, torch.tensor(0.2))
        l_c, _ = comp.critic_step(batch, torch.tensor(0.2))
        torch.testing.assert_close(l_c, l_e, rtol=1e-5, atol=1e-5)
    assert comp._online_net is not comp.critic.online
