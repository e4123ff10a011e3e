"""Characterization: short CPU runs whose every CSV and final weights are recorded, so that a
refactor that changes what the library computes fails here (the redesign's safety net).

Five runs at tiny sizes, one thread, fp32, through the CLI: SAC, STQE and ACC-TQC on
Pendulum-v1, STQE on CartPole-v1 (discrete), and a two-seed STQE group (``--seeds 0-1``). The
recorded outputs live in ``tests/data/characterization/``: each CSV without its clock columns,
and per weight tensor its shape, sum and sum of squares plus one SHA-256 of all weight bytes
(``expected.json``).

Floating point differs between CPU kinds (the instruction set picks other matmul kernels), so:
on the CPU kind that recorded the data (``cpu_kind``: torch's CPU capability and the machine)
everything must be **bit-identical** (CSV text and the weights' hash); on another kind the
numbers must agree to ``RTOL`` / ``ATOL``. That rests on an assumption, not yet checked on a
second CPU kind: in 500 steps rounding differences stay far below what any change of logic
moves. If another kind fails with small differences only, record its data there.

Also: a checkpoint written before the redesign (the training code of commit b5f9ca0,
unchanged up to the commit that added this file;
``tests/data/characterization/resume_fixture/``: the STQE run trained to 300 of its steps)
resumes to 500 steps with the same CSVs and weights as an uninterrupted run of the code under
test.

Regenerate after a deliberate change of numbers (and say so in the CHANGELOG):
``python tests/test_characterization.py --write``.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import os
import platform
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

DATA = Path(__file__).resolve().parent / "data" / "characterization"
#: Columns that measure time, not learning (they may differ between any two runs).
CLOCK = {"wall_time", "grad_updates_per_s", "env_steps_per_s"}
RTOL, ATOL = 1e-3, 1e-5
TINY = [
    *("--steps", "500", "--warmup", "100", "--batch-size", "32", "--utd", "2"),
    *("--critic-hidden", "16", "16", "--actor-hidden", "16", "16", "--buffer-size", "400"),
    *("--eval-every", "100", "--eval-episodes", "1", "--probe-episodes", "1"),
    *("--log-every", "50", "--checkpoint-every", "100", "--calib-window", "200"),
    *("--no-progress", "--device", "cpu", "--threads", "1", "--no-plots", "--precision", "fp32"),
]
RUNS: dict[str, list[str]] = {
    "sac": ["--algo", "sac", "--env", "Pendulum-v1", "--seed", "1"],
    "stqe": [
        *("--algo", "stqe", "--env", "Pendulum-v1", "--seed", "1", "--ensemble-size", "4"),
        *("--calib-interval", "50"),
    ],
    "acc-tqc": [
        *("--algo", "acc-tqc", "--env", "Pendulum-v1", "--seed", "1", "--outputs", "5"),
        *("--drop", "0.5", "--calib-max", "1", "--calib-start", "0", "--calib-interval", "100"),
    ],
    "stqe-discrete": [
        *("--algo", "stqe", "--env", "CartPole-v1", "--seed", "1", "--ensemble-size", "4"),
        *("--calib-interval", "50"),
    ],
    "stqe-group": [
        *("--algo", "stqe", "--env", "Pendulum-v1", "--seeds", "0-1", "--ensemble-size", "4"),
        *("--calib-interval", "50"),
    ],
}
GROUP_SEEDS = ("s0", "s1")
CSVS = ("train.csv", "eval.csv", "calibration.csv")


def cpu_kind() -> str:
    """What decides the floating-point kernels: torch's CPU capability and the machine."""
    import torch

    return f"{torch.backends.cpu.get_cpu_capability()}/{platform.machine()}"


def _env() -> dict[str, str]:
    return {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONWARNINGS": "ignore"}


def _stqe(*args: str) -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "stqe", *args], env=_env(), capture_output=True, text=True
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr


def run_dirs(name: str, out: Path) -> list[Path]:
    """Train ``name`` of RUNS under ``out``; its run directories (two for the group)."""
    _stqe("train", *RUNS[name], *TINY, "--out", str(out), "--name", name)
    if name == "stqe-group":
        return [out / f"{name}_{s}" for s in GROUP_SEEDS]
    return [out / name]


def strip_clock(path: Path) -> str:
    """A CSV's text without its clock columns ("" for a missing file)."""
    if not path.is_file():
        return ""
    rows = list(csv.reader(io.StringIO(path.read_text())))
    if not rows:
        return ""
    keep = [i for i, c in enumerate(rows[0]) if c not in CLOCK]
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    for r in rows:
        w.writerow([r[i] for i in keep if i < len(r)])
    return buf.getvalue()


def weights(run: Path) -> dict[str, Any]:
    """Per tensor of model.pt's state: shape, sum, sum of squares; and one hash of all bytes."""
    import torch

    state = torch.load(run / "model.pt", map_location="cpu", weights_only=True)
    tensors: dict[str, Any] = {}

    def walk(prefix: str, obj: Any) -> None:
        if isinstance(obj, torch.Tensor):
            tensors[prefix] = obj.detach().to(torch.float64)
        elif isinstance(obj, dict):
            for k in sorted(obj, key=str):
                walk(f"{prefix}.{k}" if prefix else str(k), obj[k])

    walk("", state)
    digest = hashlib.sha256()
    out: dict[str, Any] = {}
    for k, t in tensors.items():
        digest.update(k.encode())
        digest.update(t.numpy().tobytes())
        out[k] = [list(t.shape), float(t.sum()), float((t * t).sum())]
    return {"sha256": digest.hexdigest(), "tensors": out}


def record(run: Path) -> dict[str, Any]:
    """What the test compares of one run directory."""
    return {"csv": {f: strip_clock(run / f) for f in CSVS}, "weights": weights(run)}


def _close_csv(got: str, want: str, where: str) -> None:
    g = list(csv.reader(io.StringIO(got)))
    w = list(csv.reader(io.StringIO(want)))
    assert len(g) == len(w) and (not g or g[0] == w[0]), f"{where}: rows or columns differ"
    for rg, rw in zip(g[1:], w[1:], strict=True):
        a = np.array([float(x) if x else np.nan for x in rg])
        b = np.array([float(x) if x else np.nan for x in rw])
        assert np.allclose(a, b, rtol=RTOL, atol=ATOL, equal_nan=True), f"{where}: {rg} != {rw}"


def compare(got: dict[str, Any], want: dict[str, Any], exact: bool, where: str) -> None:
    """Bit-identical on the recording CPU kind, close to RTOL/ATOL on another."""
    for f in CSVS:
        if exact:
            assert got["csv"][f] == want["csv"][f], f"{where}/{f} differs"
        else:
            _close_csv(got["csv"][f], want["csv"][f], f"{where}/{f}")
    gw, ww = got["weights"], want["weights"]
    assert sorted(gw["tensors"]) == sorted(ww["tensors"]), f"{where}: other weight tensors"
    if exact:
        assert gw["sha256"] == ww["sha256"], f"{where}: final weights differ"
        return
    for k, (shape, s, sq) in ww["tensors"].items():
        gs, gsum, gsq = gw["tensors"][k]
        assert gs == shape, f"{where}: {k} has shape {gs}, recorded {shape}"
        assert np.allclose([gsum, gsq], [s, sq], rtol=RTOL, atol=ATOL), f"{where}: {k}"


def _expected() -> dict[str, Any]:
    return json.loads((DATA / "expected.json").read_text())


@pytest.mark.parametrize("name", list(RUNS))
def test_outputs_are_unchanged(name: str, tmp_path: Path) -> None:
    want = _expected()
    exact = want["cpu_kind"] == cpu_kind()
    for run in run_dirs(name, tmp_path):
        compare(record(run), want["runs"][run.name], exact, run.name)


def test_a_checkpoint_of_the_old_code_resumes_to_the_same_run(tmp_path: Path) -> None:
    """The fixture (a 300-step run with its checkpoint.pt, written by the code of b5f9ca0) is
    extended to 500 steps by the code under test, and ends where an uninterrupted 500-step run
    of it ends (the resume contract: docs/checkpoints.md)."""
    run = tmp_path / "stqe"
    shutil.copytree(DATA / "resume_fixture", run)
    _stqe("train", "--resume", str(run), "--steps", "500", "--no-progress")
    fresh = run_dirs("stqe", tmp_path / "fresh")[0]
    exact = _expected()["cpu_kind"] == cpu_kind()
    compare(record(run), record(fresh), exact, "resumed fixture")


def test_the_comparison_tolerates_rounding_and_catches_a_change() -> None:
    """Across CPU kinds the check is numeric: a relative 1e-7 (rounding) passes, 1 % fails."""
    want = _expected()["runs"]["stqe"]
    rows = list(csv.reader(io.StringIO(want["csv"]["eval.csv"])))
    col = rows[0].index("return_mean")

    def scaled(factor: float) -> dict[str, Any]:
        new = [
            rows[0],
            *[[*r[:col], repr(float(r[col]) * factor), *r[col + 1 :]] for r in rows[1:]],
        ]
        buf = io.StringIO()
        csv.writer(buf, lineterminator="\n").writerows(new)
        return {"csv": {**want["csv"], "eval.csv": buf.getvalue()}, "weights": want["weights"]}

    compare(scaled(1 + 1e-7), want, exact=False, where="rounding")
    with pytest.raises(AssertionError):
        compare(scaled(1.01), want, exact=False, where="a change")
    with pytest.raises(AssertionError):
        compare(scaled(1 + 1e-7), want, exact=True, where="exact")


def write(root: Path) -> None:
    """Record every run (``--write``) and the resume fixture, with the code as it is now."""
    root.mkdir(parents=True, exist_ok=True)
    data: dict[str, Any] = {"cpu_kind": cpu_kind(), "runs": {}}
    work = root / "_work"
    shutil.rmtree(work, ignore_errors=True)
    for name in RUNS:
        for run in run_dirs(name, work):
            data["runs"][run.name] = record(run)
    (root / "expected.json").write_text(json.dumps(data, indent=1, sort_keys=True) + "\n")
    fixture = root / "resume_fixture"
    shutil.rmtree(fixture, ignore_errors=True)
    # the STQE run of RUNS trained to 300 of its 500 steps; it keeps its checkpoint at 300
    short = ["300" if i == 1 else a for i, a in enumerate(TINY)]
    _stqe("train", *RUNS["stqe"], *short, "--out", str(work), "--name", "f")
    shutil.copytree(work / "f", fixture, ignore=shutil.ignore_patterns("tb", "plots", ".lock"))
    shutil.rmtree(work)


if __name__ == "__main__":
    if sys.argv[1:] != ["--write"]:
        raise SystemExit("usage: python tests/test_characterization.py --write")
    write(DATA)
    print(f"recorded {DATA} on {cpu_kind()}")
