"""stqe: sample-efficient, self-tuning off-policy deep RL (SAC, REDQ, AQE, STQE, TQC, ACC-TQC).

All six algorithms are presets of one vectorized ensemble actor-critic (docs/architecture.md).

The public names load on first use (PEP 562), so ``import stqe.status`` or
``stqe.experiments.report`` does not load torch and gymnasium; ``from stqe import SAC`` does.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from stqe.omp import prefer_passive_wait

prefer_passive_wait()  # before anything imports torch (stqe/omp.py)

__version__ = "0.1.0"
#: Public name -> the module that defines it.
_EXPORTS = {
    "ACCTQC": "stqe.api",
    "AQE": "stqe.api",
    "REDQ": "stqe.api",
    "SAC": "stqe.api",
    "STQE": "stqe.api",
    "STQEHonest": "stqe.api",
    "TQC": "stqe.api",
    "Algorithm": "stqe.api",
    "load": "stqe.api",
    "Config": "stqe.config",
    "StqeError": "stqe.errors",
    "train_seeds": "stqe.multiseed",
    "PRESETS": "stqe.presets",
    "make_config": "stqe.presets",
}
__all__ = [  # the names of _EXPORTS and __version__ (tests/test_imports.py checks)
    "ACCTQC",
    "AQE",
    "PRESETS",
    "REDQ",
    "SAC",
    "STQE",
    "TQC",
    "Algorithm",
    "Config",
    "STQEHonest",
    "StqeError",
    "__version__",
    "load",
    "make_config",
    "train_seeds",
]

if TYPE_CHECKING:
    from stqe.api import ACCTQC, AQE, REDQ, SAC, STQE, TQC, Algorithm, STQEHonest, load
    from stqe.config import Config
    from stqe.errors import StqeError
    from stqe.multiseed import train_seeds
    from stqe.presets import PRESETS, make_config


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'stqe' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # the next lookup is a plain attribute
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *_EXPORTS})
