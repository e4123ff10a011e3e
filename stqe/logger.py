"""Run logging: CSV files always, TensorBoard events when tensorboard is installed.

Rows are appended and flushed as they come, so a stopped run keeps everything logged so far. A
CSV that something else replaces or deletes while the run writes it (``git checkout`` of a
committed run directory, a sync tool) is put back from the run's own open file before the next
row, with a warning: otherwise every later row would go to a file no path names any more.
Files are opened at the first row, not before: loading a run directory to evaluate it never
touches its logs. A resumed run passes the row counts recorded in its checkpoint: each CSV is
first cut back to that many rows (the rows a killed process wrote after its checkpoint), and
TensorBoard purges the events after the checkpoint's step, so nothing is doubled or lost.
"""

from __future__ import annotations

import contextlib
import csv
import math
import os
import time
import warnings
from pathlib import Path
from typing import Any

from stqe.config import Config
from stqe.errors import StqeError
from stqe.fsio import disk_error, save_bytes


def cut_csv(path: Path, fields: tuple[str, ...], rows: int) -> None:
    """Keep the header and the first ``rows`` complete rows of ``path`` (atomically)."""
    header = ",".join(fields)
    try:
        lines = path.read_text().splitlines(keepends=True) if path.exists() else []
    except OSError as exc:
        raise disk_error(exc, path, "read") from None
    if rows == 0 and not lines:
        return
    if not lines or lines[0].rstrip("\r\n") != header:
        raise StqeError(f"'{path}' does not have the expected header; cannot resume its log")
    body = [ln for ln in lines[1:] if ln.endswith("\n")]  # a half-written last row is dropped
    if len(body) < rows:
        raise StqeError(
            f"'{path}' holds {len(body)} rows but the checkpoint recorded {rows}: the log was "
            "edited or truncated, so the run cannot be resumed exactly"
        )
    save_bytes("".join([lines[0], *body[:rows]]).encode(), path)


class CsvLog:
    """One CSV file with a fixed header; rows are dicts with those keys. Opened (and, when
    resuming, cut back to ``rows``) at the first write; ``rows`` counts the data rows."""

    def __init__(self, path: Path, fields: tuple[str, ...], rows: int | None = None) -> None:
        self.path, self.fields = path, list(fields)
        self.rows = 0 if rows is None else rows
        self._resume = rows is not None
        self._fh: Any = None
        self._w: Any = None

    def _open(self) -> None:
        if self._resume:
            cut_csv(self.path, tuple(self.fields), self.rows)
            self._resume = False
        try:
            new = not self.path.exists() or self.path.stat().st_size == 0
            self._attach()
            if new:
                self._w.writeheader()
                self._fh.flush()
        except OSError as exc:
            raise disk_error(exc, self.path) from None

    def _attach(self) -> None:
        """Open ``path`` for the run (a+: appends, and can read back what it wrote for
        ``_restore_if_replaced``) and the CSV writer over it."""
        self._fh = open(self.path, "a+", newline="")  # noqa: SIM115 - kept open for the run
        self._w = csv.DictWriter(self._fh, fieldnames=self.fields, extrasaction="ignore")

    def _restore_if_replaced(self) -> None:
        """If ``path`` no longer names the file this log writes (deleted, or replaced by another
        file), write the open file's whole content back to ``path`` and go on appending there."""
        mine = os.fstat(self._fh.fileno())
        try:
            now = os.stat(self.path)
            if (now.st_dev, now.st_ino) == (mine.st_dev, mine.st_ino):
                return
        except FileNotFoundError:
            pass
        self._fh.seek(0)
        text = self._fh.read()
        self._fh.close()
        self._fh = None
        save_bytes(text.encode(), self.path)
        self._attach()
        warnings.warn(
            f"'{self.path}' was replaced or deleted while this run wrote it (a git checkout or "
            f"sync of the run directory?); restored it with the run's {self.rows} rows",
            stacklevel=4,
        )

    def write(self, row: dict[str, Any]) -> None:
        if self._fh is None:
            self._open()
        try:
            self._restore_if_replaced()
            self._w.writerow({k: _fmt(row.get(k, "")) for k in self.fields})
            self._fh.flush()
        except OSError as exc:
            raise disk_error(exc, self.path) from None
        self.rows += 1

    def close(self) -> None:
        if self._fh is not None:
            with contextlib.suppress(OSError):  # the error was already reported by write
                self._fh.close()
            self._fh = None


def _fmt(v: Any) -> Any:
    if isinstance(v, float):
        return "nan" if math.isnan(v) else f"{v:.8g}"
    return v


class RunLogger:
    """Writers for train.csv, eval.csv and calibration.csv plus optional TensorBoard.

    With ``run_dir=None`` nothing is written to disk; the last rows stay in ``latest``.
    ``rows`` (per CSV name) and ``purge_step`` come from a checkpoint when resuming;
    ``calib_extra``: columns appended to calibration.csv's (``tail_weight`` with calib_tail).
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

    def __init__(
        self,
        run_dir: Path | None,
        tensorboard: bool = True,
        rows: dict[str, int] | None = None,
        purge_step: int | None = None,
        calib_extra: tuple[str, ...] = (),
    ) -> None:
        self.run_dir = run_dir
        self.latest: dict[str, dict[str, Any]] = {}
        self._csv: dict[str, CsvLog] = {}
        self._tb: Any = None
        self._tb_wanted, self._purge_step = tensorboard, purge_step
        if run_dir is None:
            return
        for name, fields in (
            ("train", self.TRAIN),
            ("eval", self.EVAL),
            ("calibration", self.CALIB + tuple(calib_extra)),
        ):
            n = None if rows is None else int(rows.get(name, 0))
            self._csv[name] = CsvLog(run_dir / f"{name}.csv", fields, n)

    def open(self) -> None:
        """Open (create with a header, or cut back when resuming) every CSV now."""
        for log in self._csv.values():
            if log._fh is None:
                log._open()

    @property
    def rows(self) -> dict[str, int]:
        """Data rows per CSV so far (recorded in checkpoints)."""
        return {name: log.rows for name, log in self._csv.items()}

    def _open_tb(self) -> None:
        self._tb_wanted = False
        if self.run_dir is None:
            return
        try:
            from torch.utils.tensorboard import SummaryWriter
        except ImportError:  # tensorboard is an optional extra
            return
        self._tb = SummaryWriter(log_dir=str(self.run_dir / "tb"), purge_step=self._purge_step)

    def log(self, kind: str, row: dict[str, Any]) -> None:
        self.latest[kind] = row
        if kind in self._csv:
            self._csv[kind].write(row)
        if self._tb_wanted:
            self._open_tb()
        if self._tb is not None:
            step = int(row["env_step"])
            for k, v in row.items():
                if k != "env_step" and isinstance(v, (int, float)) and math.isfinite(v):
                    self._tb.add_scalar(f"{kind}/{k}", v, step)

    def flush(self) -> None:
        if self._tb is not None:
            self._tb.flush()

    def close(self) -> None:
        for f in self._csv.values():
            f.close()
        if self._tb is not None:
            self._tb.flush()
            self._tb.close()
            self._tb = None


def calib_columns(cfg: Config) -> tuple[str, ...]:
    """calibration.csv's columns beyond the ACC ones: ``tail_weight`` with ``calib_tail``
    (default runs keep the original header, so their files stay byte-identical)."""
    return ("tail_weight",) if cfg.calibrator.calib_tail != "none" else ()


class Throughput:
    """Wall time since the run's process began, and env/gradient steps per second over the
    window since the last train.csv row."""

    def __init__(self) -> None:
        self.start = self.window = time.perf_counter()
        self.grad_steps = self.env_steps = 0

    def elapsed(self) -> float:
        return time.perf_counter() - self.start

    def take(self) -> dict[str, float]:
        """The rates and wall time of train.csv's row; starts a new window."""
        now = time.perf_counter()
        dt = max(now - self.window, 1e-9)
        row = {
            "grad_updates_per_s": self.grad_steps / dt,
            "env_steps_per_s": self.env_steps / dt,
            "wall_time": now - self.start,
        }
        self.window, self.grad_steps, self.env_steps = now, 0, 0
        return row
