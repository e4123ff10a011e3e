"""The lifecycle around the training loop: signals, the progress bar and callbacks, the final
evaluation, and the mapping of failures to run status (docs/checkpoints.md). ``run_loop``
drives one trainer or a seed group; the env step itself is the trainers' ``step``."""

from __future__ import annotations

import signal
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

from tqdm.auto import tqdm

from stqe.errors import RunFailed, RunInterrupted, StqeError


@contextmanager
def _stop_on_signals() -> Iterator[dict[str, int | None]]:
    """SIGINT/SIGTERM set a flag that the loop checks after each env step (a second signal
    interrupts at once). Outside the main thread no handlers can be installed: no-op."""
    flag: dict[str, int | None] = {"signum": None}
    previous: dict[signal.Signals, Any] = {}

    def handler(signum: int, frame: Any) -> None:
        if flag["signum"] is not None:
            raise KeyboardInterrupt
        flag["signum"] = signum

    try:
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, handler)
    except ValueError:  # not the main thread
        pass
    try:
        yield flag
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)


def run_loop(
    trainers: list[Any],
    end: int,
    step: Callable[[], None],
    progress_bar: bool = False,
    callback: Any = None,
) -> None:
    """Call ``step`` until every trainer is at env step ``end``, a signal arrives or the
    callback returns False (one trainer, or a seed group stepping all of them), evaluate at the
    end, and write each one's checkpoint, model.pt and status. An error marks every trainer
    failed."""
    lead = trainers[0]
    steps = max(end - lead.env_step, 0)
    for t in trainers:
        t.warn_new_phase()
    stopped: int | None = None
    by_callback = False
    try:
        with (
            _stop_on_signals() as flag,
            tqdm(
                total=steps,
                disable=not progress_bar,
                unit="step",
                dynamic_ncols=True,
                desc=lead.cfg.algo,
            ) as bar,
        ):
            for t in trainers:
                t._begin(end)
            if callback is not None:
                callback.on_training_start(lead.callback_locals())
            while lead.env_step < end and flag["signum"] is None:
                step()
                bar.update(1)
                row = lead.logger.latest.get("eval")
                if row is not None and row["env_step"] == lead.env_step:
                    bar.set_postfix(ret=f"{row['return_mean']:.1f}", drop=row["drop"])
                if callback is not None and not callback.on_step(lead.callback_locals()):
                    by_callback = lead.env_step < end
                    break
            stopped = flag["signum"]
            if stopped is None and not by_callback and lead.env_step % lead.cfg.run.eval_every:
                for t in trainers:
                    t.evaluate_now()
    except RunFailed as exc:
        for t in trainers:
            t._fail(str(exc), exc)
        raise
    except StqeError as exc:
        for t in trainers:
            t._fail(str(exc), exc)
        raise RunFailed(str(exc)) from None
    except KeyboardInterrupt:  # a second signal: stop at once, keep the last checkpoint
        for t in trainers:
            t._set_status("interrupted", "interrupted twice: stopped without a new checkpoint")
        raise
    except Exception as exc:
        wheres = [t._fail(f"{type(exc).__name__}: {exc}", exc) for t in trainers]
        where = wheres[0]
        raise RunFailed(
            f"training stopped in env step {lead.env_step + 1}: {type(exc).__name__}: {exc}"
            + (f" (traceback in {where})" if where else "")
        ) from exc
    for t in trainers:
        t.finish_run(stopped, by_callback and stopped is None)
    if callback is not None:
        callback.on_training_end()
    if stopped is not None:
        raise RunInterrupted(stopped, lead.env_step, lead.checkpoint_step)
