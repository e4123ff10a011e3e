"""The torch-free stack stays torch-free for real, and OpenMP's wait policy is set first.

Each check imports the real package (its own ``stqe/__init__.py``) in a fresh interpreter and
reads ``sys.modules`` afterwards.
"""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

import stqe

#: Modules a user reads run directories, configs and reports with: no torch.
TORCH_FREE = (
    "stqe",
    "stqe.errors",
    "stqe.omp",
    "stqe.checks",
    "stqe.memory",
    "stqe.config",
    "stqe.presets",
    "stqe.status",
    "stqe.segments",
    "stqe.csvlog",
    "stqe.plotting",
    "stqe.cli",
    "stqe.experiments.grid",
    "stqe.experiments.spec_toml",
    "stqe.experiments.spec",
    "stqe.experiments.sweeper",
    "stqe.experiments.sweep",
    "stqe.experiments.progress",
    "stqe.experiments.stats",
    "stqe.experiments.runs",
    "stqe.experiments.pairs",
    "stqe.experiments.dropsweep",
    "stqe.experiments.figures",
    "stqe.experiments.markdown",
    "stqe.experiments.tables",
    "stqe.experiments.report",
)
#: ... and of those, the ones that read run directories only: no gymnasium either.
GYM_FREE = (
    "stqe.checks",
    "stqe.memory",
    "stqe.status",
    "stqe.segments",
    "stqe.csvlog",
    "stqe.experiments.stats",
    "stqe.experiments.runs",
    "stqe.experiments.dropsweep",
    "stqe.experiments.figures",
    "stqe.experiments.markdown",
    "stqe.experiments.tables",
    "stqe.experiments.report",
)


def _loaded(module: str, env: dict[str, str] | None = None) -> list[str]:
    code = (
        f"import sys, {module}; "
        "print(*sorted(m for m in ('torch', 'gymnasium') if m in sys.modules))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, env=env
    )
    assert out.returncode == 0, out.stderr
    return out.stdout.split()


@pytest.mark.parametrize("module", TORCH_FREE)
def test_the_torch_free_stack_does_not_load_torch(module: str) -> None:
    loaded = _loaded(module)
    assert "torch" not in loaded
    if module in GYM_FREE:
        assert "gymnasium" not in loaded


def test_the_cli_parser_loads_neither_torch_nor_scipy() -> None:
    """Every command builds the whole parser (report and sweep included): ``stqe train`` and
    each run a sweep starts must not pay scipy's import for the report's statistics."""
    code = (
        "import sys; from stqe.cli import build_parser; build_parser(); "
        "print(*sorted(m for m in ('torch', 'scipy') if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == []


def test_public_names_load_on_first_use() -> None:
    assert sorted(stqe.__all__) == sorted([*stqe._EXPORTS, "__version__"])
    from stqe import SAC, StqeError

    assert SAC.__module__ == "stqe.api" and issubclass(StqeError, Exception)
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        _ = stqe.nope  # type: ignore[attr-defined]


def _policy(env: dict[str, str], first: str = "") -> str:
    code = f"{first}import os, stqe; print(os.environ.get('OMP_WAIT_POLICY', '-'))"
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, env=env
    )
    assert out.returncode == 0, out.stderr
    return out.stdout.strip()


def test_omp_wait_policy_is_passive_unless_the_user_says_otherwise() -> None:
    base = {k: v for k, v in os.environ.items() if k not in ("OMP_WAIT_POLICY", "STQE_OMP_PASSIVE")}
    assert _policy(base) == "PASSIVE"
    assert _policy({**base, "OMP_WAIT_POLICY": "ACTIVE"}) == "ACTIVE"  # the user's value
    assert _policy({**base, "STQE_OMP_PASSIVE": "0"}) == "-"  # opted out
    assert _policy(base, first="import torch; ") == "-"  # too late: OpenMP is loaded
