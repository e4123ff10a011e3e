"""The progress line of ``stqe sweep``: runs done / running / failed, steps/s and the time left;
redrawn in place on a terminal, printed on change and periodically in a log (docs/sweep.md).
"""

from __future__ import annotations

import math
import statistics
import sys
import time
from collections import deque
from collections.abc import Callable, Sequence
from typing import TextIO

RATE_WINDOW_S = 300.0  # steps/s over the moves of the last 5 minutes
RATE_MIN_S = 10.0  # two moves at least this far apart before quoting a rate
PROGRESS_EVERY_S = 600.0  # a log file gets a progress line at least this often


def _duration(seconds: float) -> str:
    """A rough duration for the progress line: 45 s, 12 min, 3.4 h."""
    if seconds < 90:
        return f"{seconds:.0f} s"
    if seconds < 5400:
        return f"{seconds / 60:.0f} min"
    return f"{seconds / 3600:.1f} h"


class MoveRate:
    """Steps per second of a counter that moves in jumps (a run's status.json ``env_step``
    moves every ``log_every`` steps, a jump every ~50 s for a 1-thread STQE run): taken
    between the moments the counter moved, over the last ``RATE_WINDOW_S``, since polling
    instants would count 0, 1 or 2 jumps per window and swing the rate."""

    def __init__(self) -> None:
        self._samples: deque[tuple[float, int]] = deque()

    def rate(self, now: float, total: int) -> float | None:
        """Record ``total`` at ``now``; the rate, None until two moves ``RATE_MIN_S`` apart
        were seen, 0 once nothing moved for a whole window."""
        if not self._samples or total != self._samples[-1][1]:
            self._samples.append((now, total))
        while len(self._samples) > 2 and now - self._samples[0][0] > RATE_WINDOW_S:
            self._samples.popleft()
        (t0, d0), (t1, d1) = self._samples[0], self._samples[-1]
        if t1 - t0 < RATE_MIN_S:
            return None
        if now - t1 > RATE_WINDOW_S:
            return 0.0  # stalled
        return (d1 - d0) / (t1 - t0)


def time_left_s(
    runs: Sequence[tuple[int, str, str, float | None]],
    measured: Sequence[tuple[str, str, float]],
    fallback: float,
    jobs: int,
) -> float:
    """Seconds until the unfinished runs are done (docs/sweep.md "Progress").

    ``runs`` holds, per unfinished run, (env steps left, label, env, its own speed when it is
    running and measured, else None); ``measured`` the median env steps/s of finished runs as
    (label, env, speed). A run is timed at its own speed, else at the median of the finished
    runs of its label on its env, else of its label on any env, else at ``fallback`` (the
    running runs' mean speed). Variants of one sweep differ ten-fold in cost (SAC at G = 1
    beside an ensemble at G = 5), and one summed rate for all runs is off by that factor while
    a cheap run is running. The run-seconds are shared by ``jobs`` workers (at least 1)."""
    by_env: dict[tuple[str, str], list[float]] = {}
    by_label: dict[str, list[float]] = {}
    for label, env, v in measured:
        if math.isfinite(v) and v > 0:
            by_env.setdefault((label, env), []).append(v)
            by_label.setdefault(label, []).append(v)
    seconds = 0.0
    for left, label, env, own in runs:
        if left <= 0:
            continue
        if own is not None and own > 0:
            v = own
        elif (label, env) in by_env:
            v = statistics.median(by_env[label, env])
        elif label in by_label:
            v = statistics.median(by_label[label])
        else:
            v = fallback
        if v <= 0:
            return math.inf
        seconds += left / v
    return seconds / max(1, jobs)


class Progress:
    """One line: runs done / running / failed / skipped of total and steps/s; redrawn in place
    on a terminal; otherwise (a log file) printed when the counts change and, so a long sweep's
    log shows its rate, at least every ``every_s`` seconds."""

    def __init__(
        self,
        stream: TextIO | None = None,
        enabled: bool = True,
        every_s: float = PROGRESS_EVERY_S,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.stream = stream or sys.stderr
        self.enabled = enabled
        self.every_s = every_s
        self.clock = clock
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self._last = ""
        self._last_t = -math.inf
        self._drawn = False

    def show(self, counts: str, rate: str) -> None:
        if not self.enabled:
            return
        now = self.clock()
        if self.tty:
            self.stream.write(f"\r\x1b[Kstqe sweep: {counts}{rate}")
            self._drawn = True
        elif counts != self._last or now - self._last_t >= self.every_s:
            self.stream.write(f"stqe sweep: {counts}{rate}\n")
            self._last_t = now
        self._last = counts
        self.stream.flush()

    def close(self) -> None:
        if self._drawn:
            self.stream.write("\n")
            self.stream.flush()
            self._drawn = False
