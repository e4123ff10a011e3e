"""Process settings of CPU training (stqe/runtime.py): the denormal flush reaches torch's worker
threads when a run configures the CPU, and the opt-out leaves the floating-point mode alone."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

# In a fresh process: build a trainer with 2 threads, then multiply subnormals with a parallel
# op (4M elements: split over both threads). Prints how many results stayed nonzero.
_PROBE = """
import torch
from stqe.trainer import Trainer
from stqe.presets import make_config
cfg = make_config("sac", "Pendulum-v1", steps=10, warmup=10, buffer_size=1000, threads=2)
Trainer(cfg)
x = torch.full((4_000_000,), 1e-39)
print(int((x * 1.5).count_nonzero()))
"""


def _nonzero(flag: str | None) -> int:
    env = dict(os.environ)
    env.pop("STQE_FLUSH_DENORMAL", None)
    if flag is not None:
        env["STQE_FLUSH_DENORMAL"] = flag
    out = subprocess.run(
        [sys.executable, "-c", _PROBE], env=env, capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 0, out.stderr
    return int(out.stdout.strip().splitlines()[-1])


@pytest.mark.parametrize("flag", [None, "1"])
def test_training_flushes_denormals_on_every_thread(flag: str | None) -> None:
    assert _nonzero(flag) == 0


def test_opt_out_keeps_subnormal_arithmetic() -> None:
    assert _nonzero("0") == 4_000_000
