"""Existing presets train bit-identically to the code before issue 28's calibrator options.

``tests/data/defaults_reference.json`` holds digests of short CPU runs (fp32, one thread) made
by the code *before* ``calib_tail`` and ``calib_soft_return`` existed (commit d7a019f, run in a
separate worktree): train.csv, eval.csv and calibration.csv without the clock columns, and the
final actor and critic weights. The same runs now must give the same digests, so the defaults
(``calib_tail = "none"``, ``calib_soft_return = false``) change no number: STQE (Box and
Discrete) and ACC-TQC, the presets with the calibrator the options live in.

The digests are exact float bits, so they hold on the CPU kind they were made on (x86-64,
this project's torch); ``STQE_REGEN_DEFAULTS=1`` prints fresh ones for another machine, to be
made with the code before the change, never after it.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import os
from pathlib import Path
from typing import Any

import pytest
import torch

from stqe.api import algorithm_class

REFERENCE = Path(__file__).parent / "data" / "defaults_reference.json"
CLOCK = {"wall_time", "grad_updates_per_s", "env_steps_per_s"}
SMALL: dict[str, Any] = dict(
    critic_hidden=[32, 32], actor_hidden=[32, 32], batch_size=32, warmup=100,
    buffer_size=10_000, eval_every=300, eval_episodes=1, probe_episodes=1, log_every=50,
    device="cpu", plots=False, precision="fp32", threads=1, seed=5,
)  # fmt: skip
CASES: dict[str, tuple[str, str, int, dict[str, Any]]] = {
    "stqe-Pendulum-v1": ("stqe", "Pendulum-v1", 800,
                         dict(ensemble_size=4, utd=2, calib_interval=60)),
    "acc-tqc-Pendulum-v1": ("acc-tqc", "Pendulum-v1", 800,
                            dict(calib_start=0, calib_interval=100, outputs=5, drop=0.5,
                                 calib_max=1.0)),
    "stqe-CartPole-v1": ("stqe", "CartPole-v1", 600,
                         dict(ensemble_size=4, utd=2, calib_interval=60)),
}  # fmt: skip


def digest(run: Path) -> dict[str, str]:
    """sha256 of each CSV's values (clock columns left out) and of the final weights."""
    out = {}
    for name in ("train.csv", "eval.csv", "calibration.csv"):
        with open(run / name, newline="") as fh:
            rows = [[v for k, v in r.items() if k not in CLOCK] for r in csv.DictReader(fh)]
        buf = io.StringIO()
        csv.writer(buf).writerows(rows)
        out[name] = hashlib.sha256(buf.getvalue().encode()).hexdigest()
    agent = torch.load(run / "model.pt", weights_only=True)["agent"]
    h = hashlib.sha256()
    for part in ("actor", "critic"):
        for key in sorted(agent[part]):
            h.update(key.encode())
            h.update(agent[part][key].numpy().tobytes())
    out["weights"] = h.hexdigest()
    return out


def run_case(case: str, root: Path) -> dict[str, str]:
    algo, env, steps, extra = CASES[case]
    threads = torch.get_num_threads()
    model = algorithm_class(algo)(env, run_dir=root / case, tensorboard=False, **{**SMALL, **extra})
    try:
        model.learn(steps)
    finally:
        model.close()
        torch.set_num_threads(threads)
    return digest(root / case)


@pytest.mark.parametrize("case", list(CASES))
def test_default_presets_are_bit_identical_to_before_the_options(case, tmp_path) -> None:
    got = run_case(case, tmp_path)
    if os.environ.get("STQE_REGEN_DEFAULTS"):
        print(json.dumps({case: got}, indent=1))
    want = json.loads(REFERENCE.read_text())[case]
    assert got == want, f"{case}: the default run changed ({got} != {want})"
    header = (tmp_path / case / "calibration.csv").read_text().splitlines()[0]
    assert "tail_weight" not in header  # the default header is the ACC one, byte for byte
