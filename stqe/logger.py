"""Run logging: CSV files always, TensorBoard events when tensorboard is installed.

Rows are appended and flushed as they come, so a stopped run keeps everything logged so far.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import Any


class CsvLog:
    """One CSV file with a fixed header; rows are dicts with those keys."""

    def __init__(self, path: Path, fields: tuple[str, ...]) -> None:
        self.path, self.fields = path, list(fields)
        new = not path.exists() or path.stat().st_size == 0
        self._fh = open(path, "a", newline="")  # noqa: SIM115 - kept open for the run
        self._w = csv.DictWriter(self._fh, fieldnames=fields, extrasaction="ignore")
        if new:
            self._w.writeheader()
            self._fh.flush()

    def write(self, row: dict[str, Any]) -> None:
        self._w.writerow({k: _fmt(row.get(k, "")) for k in self.fields})
        self._fh.flush()

    def close(self) -> None:
        self._fh.close()


def _fmt(v: Any) -> Any:
    if isinstance(v, float):
        return "nan" if math.isnan(v) else f"{v:.8g}"
    return v


class RunLogger:
    """Writers for train.csv, eval.csv and calibration.csv plus optional TensorBoard.

    With ``run_dir=None`` nothing is written to disk; the last rows stay in ``latest``.
    """

    TRAIN = (
        "env_step",
        "grad_step",
        "train_return",
        "critic_loss",
        "actor_loss",
        "alpha",
        "entropy",
        "mean_q",
        "drop",
        "knob",
        "grad_updates_per_s",
        "env_steps_per_s",
        "wall_time",
    )
    EVAL = (
        "env_step",
        "return_mean",
        "return_std",
        "return_min",
        "return_max",
        "episode_length",
        "bias_mean",
        "bias_std",
        "bias_mean_plain",
        "bias_std_plain",
        "probe_q_mean",
        "probe_return_mean",
        "probe_pairs",
        "drop",
        "knob",
        "wall_time",
    )
    CALIB = (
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
    )

    def __init__(self, run_dir: Path | None, tensorboard: bool = True) -> None:
        self.run_dir = run_dir
        self.latest: dict[str, dict[str, Any]] = {}
        self._csv: dict[str, CsvLog] = {}
        self._tb: Any = None
        if run_dir is None:
            return
        for name, fields in (
            ("train", self.TRAIN),
            ("eval", self.EVAL),
            ("calibration", self.CALIB),
        ):
            self._csv[name] = CsvLog(run_dir / f"{name}.csv", fields)
        if tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter
            except ImportError:  # tensorboard is an optional extra
                self._tb = None
            else:
                self._tb = SummaryWriter(log_dir=str(run_dir / "tb"))

    def log(self, kind: str, row: dict[str, Any]) -> None:
        self.latest[kind] = row
        if kind in self._csv:
            self._csv[kind].write(row)
        if self._tb is not None:
            step = int(row["env_step"])
            for k, v in row.items():
                if k != "env_step" and isinstance(v, (int, float)) and math.isfinite(v):
                    self._tb.add_scalar(f"{kind}/{k}", v, step)

    def close(self) -> None:
        for f in self._csv.values():
            f.close()
        if self._tb is not None:
            self._tb.flush()
            self._tb.close()
