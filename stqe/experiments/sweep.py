"""``stqe sweep``: a grid of ordinary runs, idempotent, on a local process pool or on Ray.

A sweep is a list of run configs (:mod:`stqe.experiments.spec`) and a backend that maps each to
its run directory ``OUT/<label>/<env>/s<seed>`` with :func:`stqe.experiments.runner.run_one`: a
finished run is skipped, an interrupted (or failed) one resumes from its ``checkpoint.pt``, one
killed before its first checkpoint starts again, a missing one starts. Runs share no state, so
re-running a sweep — after Ctrl-C, a crash, or to add seeds — loses nothing and duplicates
nothing. ``OUT/sweep.json`` is
rewritten atomically after every change (docs/sweep.md). A failed run never stops the others.

Backends: ``local`` (stqe.experiments.local, spawned processes) and ``ray``
(stqe.experiments.ray_backend, one Ray task per run). Training code is imported only inside
:func:`~stqe.experiments.runner.run_one`, so ``stqe --help`` stays fast. The progress line is
:mod:`stqe.experiments.progress`.

This module is the command line (``stqe sweep``, ``python -m stqe.experiments.sweep``); the
sweep itself is :mod:`stqe.experiments.sweeper`, whose :class:`Sweep` is importable from here.
"""

from __future__ import annotations

import argparse
import dataclasses
import shlex
import sys
from typing import Any

from stqe.config import SECTIONS, field_sections
from stqe.errors import StqeError
from stqe.experiments.plan import run_order as run_order  # re-exported (docs/sweep.md)
from stqe.experiments.spec import SweepSpec, from_flags, load_toml
from stqe.experiments.sweeper import ACTIONS as ACTIONS
from stqe.experiments.sweeper import SWEEP_FILE as SWEEP_FILE
from stqe.experiments.sweeper import SWEEP_FORMAT as SWEEP_FORMAT
from stqe.experiments.sweeper import SWEEP_LOCK as SWEEP_LOCK
from stqe.experiments.sweeper import Backend as Backend
from stqe.experiments.sweeper import Sweep
from stqe.experiments.sweeper import threads_label as threads_label


# ===================================================================================== the CLI
def add_parser(sub: argparse._SubParsersAction) -> None:
    """Add ``stqe sweep`` to the CLI's subparsers."""
    from stqe.cliflags import add_field as _add_field

    p = sub.add_parser(
        "sweep",
        help="run a grid of runs (algorithms x environments x seeds), idempotently",
        description="Run every algo x env x seed of a TOML file or of flags as ordinary run "
        "directories OUT/<label>/<env>/s<seed>; re-running the same command skips finished "
        "runs and resumes interrupted ones (docs/sweep.md).",
    )
    p.add_argument("spec", nargs="?", default=None, help="TOML sweep file (docs/sweep.md)")
    p.add_argument(
        "--algos",
        nargs="+",
        default=None,
        help="presets (or, with a TOML file, its algorithm and variant labels) to run",
    )
    p.add_argument("--envs", nargs="+", default=None, help="Gymnasium ids (default Pendulum-v1)")
    p.add_argument("--seeds", default=None, help="'0-4', '0,2,5' or '3' (default 0)")
    p.add_argument("--out", default=None, help="sweep directory (a TOML file's `out`)")
    p.add_argument(
        "--jobs",
        type=int,
        default=None,
        help="local: runs at once (default: the number of cores; torch threads per run = "
        "cores // jobs); ray: cap on runs in flight (default: none)",
    )
    p.add_argument("--backend", choices=("local", "ray"), default=None, help="default: local")
    p.add_argument(
        "--address",
        default=None,
        help="ray: 'auto' or HOST:PORT of a running cluster (default: start a local runtime)",
    )
    p.add_argument("--no-tensorboard", action="store_true", help="write no TensorBoard events")
    p.add_argument("--dry-run", action="store_true", help="list the runs and their state only")
    for sec, typ in SECTIONS.items():
        g = p.add_argument_group(f"{sec} options, for every run (defaults: each preset's)")
        for f in dataclasses.fields(typ):
            if f.name not in ("env", "seed"):  # the grid: --envs, --seeds
                _add_field(g, f, "the preset's")
    p.set_defaults(func=run_cli)


def config_flags(args: argparse.Namespace) -> dict[str, Any]:
    """The config flags given on the command line, by field name."""
    fields = field_sections()
    return {k: v for k, v in vars(args).items() if k in fields}


def spec_from_args(args: argparse.Namespace) -> SweepSpec:
    """The sweep of ``stqe sweep`` arguments (a TOML file and/or flags)."""
    kw = dict(
        algos=args.algos,
        envs=args.envs,
        seeds=args.seeds,
        out=args.out,
        jobs=args.jobs,
        backend=args.backend,
        address=args.address,
    )
    if args.spec is not None:
        return load_toml(args.spec, flags=config_flags(args), **kw)
    return from_flags(overrides=config_flags(args), **kw)


def command_line(args: argparse.Namespace) -> str:
    """The ``stqe sweep`` command that continues this sweep (its arguments, normalised)."""
    parts = ["stqe", "sweep"]
    if args.spec is not None:
        parts.append(str(args.spec))
    for name in ("algos", "envs"):
        if getattr(args, name):
            parts += [f"--{name}", *map(str, getattr(args, name))]
    for name in ("seeds", "out", "jobs", "backend", "address"):
        if getattr(args, name) is not None:
            parts += [f"--{name}", str(getattr(args, name))]
    if args.no_tensorboard:
        parts.append("--no-tensorboard")
    for name, value in config_flags(args).items():
        flag = "--" + name.replace("_", "-")
        if isinstance(value, bool):
            parts.append(flag if value else "--no-" + name.replace("_", "-"))
        elif isinstance(value, list):
            parts += [flag, *map(str, value)]
        else:
            parts += [flag, "none" if value is None else str(value)]
    return shlex.join(parts)


def run_cli(args: argparse.Namespace) -> int:
    """``stqe sweep``: 0 when all runs finished, 1 when any failed, 130 on Ctrl-C."""
    spec = spec_from_args(args)
    sweep = Sweep(spec, command=command_line(args), tensorboard=not args.no_tensorboard)
    if args.dry_run:
        states = sweep.plan()
        todo = sweep.todo()
        rest = [i for i in range(len(states)) if i not in set(todo)]
        for k, phase in enumerate(spec.phases):
            print(f"phase {k + 1}: {phase.describe()}")
        for k, i in enumerate([*todo, *rest]):  # in the order the runs would be handed out
            s = states[i]
            note = f" ({s.reason})" if s.reason else ""
            if spec.phases:
                n = spec.phase_of(s.spec)
                note += f" [phase {n + 1}]" if n < len(spec.phases) else " [after the phases]"
            what = (
                f"{k + 1:>3d}."
                if k < len(todo)
                else ("skip" if s.action == "skipped" else "fail" if s.refused else "busy")
            )
            print(f"{what:4s} {s.status:11s} {s.env_step:>8d}  {s.path}{note}")
        return 0
    return sweep.run()


def main(argv: list[str] | None = None) -> int:
    """``python -m stqe.experiments.sweep ARGS`` = ``stqe sweep ARGS`` (errors as the CLI's)."""
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = argparse.ArgumentParser(prog="stqe")
    add_parser(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(["sweep", *argv])
    try:
        return int(args.func(args))
    except StqeError as exc:
        print(f"stqe: error: {' '.join(str(exc).split())}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("stqe: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
