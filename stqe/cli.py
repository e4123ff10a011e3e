"""The ``stqe`` command: ``train``, ``eval`` and ``plot``.

Every config field is a flag of ``stqe train`` (generated from the dataclasses in config.py, so
``--help`` documents each one); flags left out keep the preset's value.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path
from typing import Any

from stqe.config import SECTIONS
from stqe.errors import StqeError
from stqe.presets import PRESETS


def _none_or(conv: Any) -> Any:
    def parse(text: str) -> Any:
        return None if text.lower() in ("none", "auto") else conv(text)

    parse.__name__ = conv.__name__
    return parse


def _add_field(group: argparse._ArgumentGroup, f: dataclasses.Field[Any], default: Any) -> None:
    ann = str(f.type)
    help_ = f.metadata.get("help", "")
    kw: dict[str, Any] = {
        "dest": f.name,
        "default": argparse.SUPPRESS,
        "help": f"{help_} (default: {default})",
    }
    if "choices" in f.metadata:
        kw["choices"] = f.metadata["choices"]
    flag = "--" + f.name.replace("_", "-")
    if ann == "bool":
        group.add_argument(flag, action=argparse.BooleanOptionalAction, **kw)
        return
    if ann.startswith("list"):
        group.add_argument(flag, type=int, nargs="+", metavar="N", **kw)
        return
    base = {"int": int, "float": float, "str": str}[ann.split(" ")[0]]
    group.add_argument(flag, type=_none_or(base) if "None" in ann else base, **kw)


def _peek_algo(argv: list[str]) -> str:
    """The --algo value on the command line (so --help can show that preset's defaults)."""
    for i, tok in enumerate(argv):
        if tok == "--algo" and i + 1 < len(argv):
            return argv[i + 1]
        if tok.startswith("--algo="):
            return tok.split("=", 1)[1]
    return "stqe"


def build_parser(algo: str = "stqe") -> argparse.ArgumentParser:
    """The CLI; ``train --help`` shows the defaults of the preset ``algo`` on Pendulum-v1."""
    from stqe.presets import make_config

    try:
        shown = make_config(algo)
    except StqeError:  # an unknown --algo is reported by cmd_train
        shown = make_config("stqe")
    p = argparse.ArgumentParser(
        prog="stqe",
        description="Self-tuning Q-ensembles and the SAC/REDQ/AQE/TQC/ACC-TQC family on Gymnasium.",
    )
    sub = p.add_subparsers(dest="command", required=True)

    t = sub.add_parser(
        "train",
        help="train one run and write its run directory",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    t.add_argument("--algo", default="stqe", help=f"preset: {', '.join(PRESETS)}")
    t.add_argument("--out", default="runs", help="parent directory of the run directory")
    t.add_argument("--name", default=None, help="run directory name (default ALGO_ENV_sSEED)")
    t.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    for sec, typ in SECTIONS.items():
        g = t.add_argument_group(f"{sec} options (defaults: the {shown.algo} preset)")
        for f in dataclasses.fields(typ):
            _add_field(g, f, getattr(getattr(shown, sec), f.name))

    e = sub.add_parser("eval", help="evaluate a trained run with deterministic episodes")
    e.add_argument("run_dir", help="run directory (or a model .pt file)")
    e.add_argument("--episodes", type=int, default=10)
    e.add_argument("--device", default="auto")

    pl = sub.add_parser("plot", help="draw learning curves, drop count and bias figures")
    pl.add_argument("run_dirs", nargs="+", help="run directories (several seeds/algorithms)")
    pl.add_argument(
        "--out",
        default=None,
        help="output directory (default: RUN_DIR/plots for one run, ./plots for several)",
    )
    return p


def _unique_dir(parent: Path, name: str) -> Path:
    path, i = parent / name, 1
    while path.exists() and any(path.iterdir()):
        path, i = parent / f"{name}_{i}", i + 1
    return path


def cmd_train(args: argparse.Namespace) -> int:
    from stqe.presets import canonical, make_config
    from stqe.trainer import Trainer

    fields = {f.name for typ in SECTIONS.values() for f in dataclasses.fields(typ)}
    overrides = {k: v for k, v in vars(args).items() if k in fields}
    algo = canonical(args.algo)
    cfg = make_config(algo, overrides.pop("env", "Pendulum-v1"), **overrides)
    name = args.name or f"{algo}_{cfg.run.env.replace('/', '-')}_s{cfg.run.seed}"
    run_dir = _unique_dir(Path(args.out), name)
    trainer = Trainer(cfg, run_dir=run_dir)
    print(
        f"stqe: training {algo} on {cfg.run.env} for {cfg.run.steps} steps -> {run_dir}",
        file=sys.stderr,
    )
    try:
        trainer.learn(cfg.run.steps, progress_bar=not args.no_progress)
    finally:
        trainer.finish()
    last = trainer.logger.latest.get("eval", {})
    print(
        f"stqe: done; final evaluation return {last.get('return_mean', float('nan')):.1f} "
        f"± {last.get('return_std', float('nan')):.1f}; logs, model.pt and plots in {run_dir}"
    )
    return 0


def cmd_eval(args: argparse.Namespace) -> int:
    from stqe.api import load

    if args.episodes < 1:
        raise StqeError(f"--episodes must be >= 1, got {args.episodes}")
    model = load(args.run_dir, device=args.device)
    mean, std = model.evaluate(args.episodes)
    print(
        f"{model.config.algo} on {model.config.run.env}: return {mean:.2f} ± {std:.2f} over "
        f"{args.episodes} deterministic episodes"
    )
    return 0


def cmd_plot(args: argparse.Namespace) -> int:
    from stqe.plotting import plot_runs

    out = args.out or (Path(args.run_dirs[0]) / "plots" if len(args.run_dirs) == 1 else "plots")
    for path in plot_runs(args.run_dirs, out):
        print(path)
    return 0


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    args = build_parser(_peek_algo(argv)).parse_args(argv)
    try:
        return {"train": cmd_train, "eval": cmd_eval, "plot": cmd_plot}[args.command](args)
    except StqeError as exc:
        print(f"stqe: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("stqe: interrupted; logs written so far are kept", file=sys.stderr)
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
