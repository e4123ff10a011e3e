"""User-facing errors: one short message that names the problem and how to fix it."""

from __future__ import annotations

import signal


def one_line(exc: BaseException) -> str:
    """An exception's message on one line (its type's name if it has none)."""
    return " ".join(str(exc).split()) or type(exc).__name__


class StqeError(ValueError):
    """Raised for bad user input (config, environment, paths).

    The CLI prints ``stqe: error: <message>`` and exits with status 2 instead of a traceback.
    """


class RunFailed(StqeError):
    """The run stopped on an error (bad env data, divergence, an exception in the env)."""


class TrainingDiverged(RunFailed):
    """A loss or parameter became non-finite."""


class RunInterrupted(KeyboardInterrupt):
    """``learn`` stopped on SIGINT/SIGTERM after writing a checkpoint."""

    def __init__(self, signum: int, env_step: int, checkpoint_step: int | None) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum, self.env_step, self.checkpoint_step = signum, env_step, checkpoint_step
