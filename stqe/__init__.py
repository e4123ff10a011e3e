"""stqe: sample-efficient, self-tuning off-policy deep RL (SAC, REDQ, AQE, STQE, TQC, ACC-TQC).

All six algorithms are presets of one vectorized ensemble actor-critic (docs/architecture.md).
"""

from stqe.api import ACCTQC, AQE, REDQ, SAC, STQE, TQC, Algorithm, STQEHonest, load
from stqe.config import Config
from stqe.errors import StqeError
from stqe.multiseed import train_seeds
from stqe.presets import PRESETS, make_config

__version__ = "0.1.0"
__all__ = [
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
