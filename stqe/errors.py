"""User-facing errors: one short message that names the problem and how to fix it."""

from __future__ import annotations


class StqeError(ValueError):
    """Raised for bad user input (config, environment, paths).

    The CLI prints ``stqe: error: <message>`` and exits with status 2 instead of a traceback.
    """
