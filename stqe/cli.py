"""The ``stqe`` command: ``train`` (and ``--resume``), ``eval``, ``plot``, ``sweep``, ``report``.

Every config field is a flag of ``stqe train`` (generated from the dataclasses in config.py, so
``--help`` documents each one); flags left out keep the preset's value. Bad input ends with one
line ``stqe: error: ...`` and exit status 2, before anything is created on disk; any other
exception ends with one line and the path of a log file that holds its traceback (status 1).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
from pathlib import Path
from typing import Any

from stqe.cliflags import add_field as _add_field
from stqe.config import SECTIONS
from stqe.errors import StqeError
from stqe.fsio import NAME_MAX
from stqe.presets import PRESETS


def _peek(argv: list[str], flag: str, default: str) -> str:
    """A flag's value on the command line (so --help can show that preset's values on that
    env before the full parse)."""
    for i, tok in enumerate(argv):
        if tok == flag and i + 1 < len(argv):
            return argv[i + 1]
        if tok.startswith(flag + "="):
            return tok.split("=", 1)[1]
    return default


def build_parser(algo: str = "stqe", env: str = "Pendulum-v1") -> argparse.ArgumentParser:
    """The CLI; ``train --help`` shows the values of the preset ``algo`` on ``env`` (its
    per-environment hyperparameters included, stqe/hyperparams/)."""
    from stqe.presets import make_config

    try:
        shown = make_config(algo, env)
    except StqeError:  # an unknown --algo (or a bad value) is reported by cmd_train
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
    t.add_argument(
        "--seeds",
        default=None,
        help="train several seeds in one process, e.g. 0-4 or 0,2,5: one run directory per "
        "seed (ALGO_ENV_sSEED, or NAME_sSEED with --name), the updates of all seeds batched",
    )
    t.add_argument(
        "--resume",
        metavar="RUN_DIR",
        nargs="+",
        default=None,
        help="continue RUN_DIR from its checkpoint.pt to its configured --steps (or a larger "
        "--steps N); several RUN_DIRs (the seeds of one --seeds run) continue together; only "
        "--steps, --device, --threads, --no-progress, --restart (and --env, to confirm a "
        "module:Name env id) may be given with it; a finished run is never changed",
    )
    t.add_argument(
        "--restart",
        action="store_true",
        help="with --resume RUN_DIR: delete the run's logs, model.pt and checkpoint.pt and train "
        "it again from step 0 with its config.json (the only way to retrain a finished run)",
    )
    for sec, typ in SECTIONS.items():
        g = t.add_argument_group(
            f"{sec} options (defaults: the {shown.algo} preset on {shown.run.env})"
        )
        for f in dataclasses.fields(typ):
            _add_field(g, f, getattr(getattr(shown, sec), f.name))

    e = sub.add_parser("eval", help="evaluate a trained run with deterministic episodes")
    e.add_argument("run_dir", help="run directory (or a model / checkpoint .pt file)")
    e.add_argument("--episodes", type=int, default=10)
    e.add_argument(
        "--video",
        metavar="DIR",
        default=None,
        help="also record the episodes as MP4 files in DIR (Gymnasium RecordVideo; needs "
        "pip install 'stqe[video]')",
    )
    e.add_argument("--device", default="auto")
    e.add_argument(
        "--env",
        default=None,
        help="Gymnasium id to evaluate on (needed for a model trained on a user env; "
        "'module:Name-v0' ids import their module)",
    )
    e.add_argument(
        "--seed",
        type=int,
        default=None,
        help="evaluation stream seed (default: the run's, i.e. eval.csv's start states)",
    )

    pl = sub.add_parser("plot", help="draw learning curves, drop count and bias figures")
    pl.add_argument("run_dirs", nargs="+", help="run directories (several seeds/algorithms)")
    pl.add_argument(
        "--out",
        default=None,
        help="output directory (default: RUN_DIR/plots for one run, ./plots for several)",
    )

    from stqe.experiments.report import add_parser as add_report
    from stqe.experiments.sweep import add_parser as add_sweep

    add_sweep(sub)
    add_report(sub)
    return p


def _unique_dir(parent: Path, name: str) -> Path:
    path, i = parent / name, 1
    while path.exists() and any(path.iterdir()):
        path, i = parent / f"{name}_{i}", i + 1
    return path


def _check_name(name: str) -> str:
    """A run directory name is one path component: it cannot leave --out."""
    if not name or name in (".", "..") or "/" in name or "\\" in name or name != name.strip():
        raise StqeError(
            f"--name '{name}' must be a plain directory name (no '/', not '.' or '..'); "
            "use --out to choose where run directories go"
        )
    if len(name.encode()) > NAME_MAX - 12:  # room for _sSEED and _N suffixes
        raise StqeError(
            f"--name '{name[:40]}...' is {len(name.encode())} bytes; a run directory name must "
            f"stay under the file system's {NAME_MAX} (at most {NAME_MAX - 12} for --name); "
            "choose a shorter --name"
        )
    return name


#: Flags that may accompany --resume (everything else is fixed by the run's config).
RESUME_FLAGS = {"steps", "device", "threads", "env"}


def cmd_train(args: argparse.Namespace) -> int:
    from stqe.presets import canonical, make_config
    from stqe.rundir import run_name
    from stqe.trainer import Trainer

    fields = {f.name for typ in SECTIONS.values() for f in dataclasses.fields(typ)}
    overrides = {k: v for k, v in vars(args).items() if k in fields}
    if args.restart and args.resume is None:
        raise StqeError("--restart goes with --resume RUN_DIR (it retrains that run from step 0)")
    if args.resume is not None:
        if args.seeds is not None:
            raise StqeError("--seeds cannot be given with --resume: list the run directories")
        if len(args.resume) > 1:
            return _resume_group(args, overrides)
        args.resume = args.resume[0]
        return _resume(args, overrides)
    algo = canonical(args.algo)
    if args.seeds is not None:
        return _train_seeds(args, algo, overrides)
    cfg = make_config(algo, overrides.pop("env", "Pendulum-v1"), **overrides)
    name = _check_name(args.name) if args.name is not None else None
    name = name or run_name(algo, cfg.run.env, cfg.run.seed)
    run_dir = _unique_dir(Path(args.out), name)
    trainer = Trainer(cfg, run_dir=run_dir, check_length=True)
    print(
        f"stqe: training {algo} on {cfg.run.env} for {cfg.run.steps} steps -> {run_dir}",
        file=sys.stderr,
    )
    return _run(trainer, cfg.run.steps, args.no_progress)


def _train_seeds(args: argparse.Namespace, algo: str, overrides: dict[str, Any]) -> int:
    """--seeds: one trainer and run directory per seed, stepped as one group."""
    from stqe.experiments.spec import parse_seeds
    from stqe.multiseed import seed_group

    if "seed" in overrides:
        raise StqeError("give either --seed or --seeds, not both")
    seeds = parse_seeds(args.seeds, "--seeds")
    prefix = _check_name(args.name) if args.name is not None else None
    env = overrides.pop("env", "Pendulum-v1")
    group = seed_group(
        algo,
        env,
        seeds,
        lambda name, seed: _unique_dir(Path(args.out), f"{prefix}_s{seed}" if prefix else name),
        overrides,
    )
    trainers = group.trainers
    print(
        f"stqe: training {algo} on {trainers[0].cfg.run.env} for {trainers[0].cfg.run.steps} "
        f"steps, seeds {','.join(map(str, seeds))} in one process -> "
        + ", ".join(str(t.run_dir) for t in trainers),
        file=sys.stderr,
    )
    return _run(group, trainers[0].cfg.run.steps, args.no_progress)


def _resume_group(args: argparse.Namespace, overrides: dict[str, Any]) -> int:
    """--resume DIR DIR ...: the seeds of one group continue together from their checkpoints.
    Every run is checked (and every checkpoint loaded) before any file is written."""
    from stqe.multiseed import SeedGroupTrainer

    _check_resume_flags(args, overrides)
    if args.restart:
        raise StqeError("--restart takes one run directory: restart the runs one by one")
    dirs = [Path(d) for d in args.resume]
    seen: set[Path] = set()
    for d in dirs:
        key = d.resolve()
        if key in seen:
            raise StqeError(f"'{d}' is listed twice in --resume; list each run directory once")
        seen.add(key)
    decisions = [_decide(d, overrides) for d in dirs]
    for d, dec in zip(dirs, decisions, strict=True):
        if dec.action in ("restart", "skip") and not dec.facts.checkpoint:
            raise StqeError(
                f"'{d}' has no checkpoint.pt; resume it alone with `stqe train --resume {d}`"
            )
    if all(dec.action == "skip" for dec in decisions):
        step = min(dec.facts.env_step for dec in decisions)
        print(f"stqe: the runs are at env step {step} already; nothing to do")
        return 0
    trainers = []
    try:
        for d in dirs:
            trainers.append(_resumed(d, overrides))
        steps = overrides.get("steps")
        for t in trainers:  # in memory only: checked as a group before anything is written
            t.continue_to(steps, write=False)
        group = SeedGroupTrainer(trainers)
        for t in trainers:
            t.continue_to(steps)
    except BaseException:
        for t in trainers:
            t.close()
        raise
    steps = trainers[0].cfg.run.steps
    print(
        f"stqe: resuming {len(trainers)} seeds at env step {group.env_step} -> {steps} steps",
        file=sys.stderr,
    )
    return _run(group, steps, args.no_progress)


def _check_resume_flags(args: argparse.Namespace, overrides: dict[str, Any]) -> None:
    extra = sorted(set(overrides) - RESUME_FLAGS)
    if extra or args.name is not None:
        bad = ", ".join("--" + k.replace("_", "-") for k in extra or ["name"])
        raise StqeError(
            f"{bad} cannot be given with --resume: a run's config is fixed (only --steps, "
            "--device, --threads); start a new run to change it"
        )


def _decide(run_dir: Path, overrides: dict[str, Any], restart: bool = False) -> Any:
    """The run-directory decision for ``--resume run_dir`` (stqe/rundir.py), reading only;
    a busy or refused run is a StqeError here."""
    from stqe.rundir import CONFIG_FILE, decide, gather, read_config

    if not (run_dir / CONFIG_FILE).is_file():
        raise StqeError(f"'{run_dir}' is not a run directory (no config.json) to resume")
    dec = decide(gather(run_dir, overrides.get("steps"), restart=restart))
    if dec.action == "busy":
        raise StqeError(f"'{run_dir}' is still running in another process (status.json)")
    if dec.action == "refuse":
        raise StqeError(dec.reason)
    env = overrides.get("env")
    run_env = read_config(run_dir / CONFIG_FILE).get("run", {}).get("env")
    if env is not None and env != run_env:
        raise StqeError(
            f"--env {env} is not the env of {run_dir} ({run_env}); with --resume, --env only "
            "confirms the run's own module:Name id"
        )
    return dec


def _resumed(run_dir: Path, overrides: dict[str, Any]) -> Any:
    """``Trainer.resume`` of ``run_dir`` with the command's --device and --threads (checked
    against config.json; nothing written yet: ``continue_to`` records a new --steps)."""
    from stqe.trainer import Trainer

    return Trainer.resume(
        run_dir,
        env=overrides.get("env"),
        device=overrides.get("device"),
        threads=overrides.get("threads"),
    )


def _resume(args: argparse.Namespace, overrides: dict[str, Any]) -> int:
    run_dir = Path(args.resume)
    _check_resume_flags(args, overrides)
    dec = _decide(run_dir, overrides, args.restart)
    if dec.action == "skip":
        print(f"stqe: {run_dir} already finished at env step {dec.facts.env_step}; nothing to do")
        return 0
    if dec.action == "restart":
        why = dec.reason if dec.reason.startswith("'") else f"{run_dir} {dec.reason}"
        return _restart(args, run_dir, overrides, why)
    trainer = _resumed(run_dir, overrides)
    try:
        steps = trainer.continue_to(overrides.get("steps"))
    except BaseException:
        trainer.close()
        raise
    cfg = trainer.cfg
    print(
        f"stqe: resuming {cfg.algo} on {cfg.run.env} at env step {trainer.env_step} (checkpoint) "
        f"-> {steps} steps in {run_dir}",
        file=sys.stderr,
    )
    return _run(trainer, steps, args.no_progress)


def _restart(args: argparse.Namespace, run_dir: Path, overrides: dict[str, Any], why: str) -> int:
    """Start ``run_dir`` again from step 0 with its config.json (and --steps, --device,
    --threads): everything is checked before its old outputs are deleted."""
    from stqe.config import Config, apply_overrides
    from stqe.rundir import CONFIG_FILE, check_file_env, read_config
    from stqe.trainer import Trainer

    cfg = Config.from_dict(read_config(run_dir / CONFIG_FILE))
    apply_overrides(cfg, {k: v for k, v in overrides.items() if k != "env"})
    if "env" not in overrides:
        check_file_env(cfg.run.env, run_dir / CONFIG_FILE)
    trainer = Trainer(cfg, run_dir=run_dir, check_length=True, replace=True)
    print(f"stqe: {why}", file=sys.stderr)
    return _run(trainer, cfg.run.steps, args.no_progress)


def _run(runner: Any, end: int, no_progress: bool) -> int:
    """Train to env step ``end`` (one trainer, or a seed group), then report; SIGINT/SIGTERM
    end with a checkpoint and the command that resumes the run(s)."""
    from stqe.errors import RunInterrupted

    trainers = getattr(runner, "trainers", [runner])
    dirs = " ".join(str(t.run_dir) for t in trainers)
    try:
        runner.run_until(end, progress_bar=not no_progress)
    except RunInterrupted as exc:
        runner.close()
        print(
            f"stqe: stopped by {signal_name(exc.signum)} at env step {exc.env_step}; checkpoint at "
            f"env step {exc.checkpoint_step}; continue with: stqe train --resume {dirs}",
            file=sys.stderr,
        )
        return 128 + exc.signum
    except BaseException:
        runner.close()
        raise
    for t in trainers:
        t.finish()
        t.close()
        last = t.logger.latest.get("eval", {})
        files = "logs, model.pt and plots" if t.cfg.run.plots else "logs and model.pt"
        print(
            f"stqe: done; final evaluation return {last.get('return_mean', float('nan')):.1f} "
            f"± {last.get('return_std', float('nan')):.1f}; {files} in {t.run_dir}"
        )
    return 0


def signal_name(signum: int) -> str:
    import signal

    return signal.Signals(signum).name


def cmd_eval(args: argparse.Namespace) -> int:
    from stqe.api import load
    from stqe.status import read_status

    if args.episodes < 1:
        raise StqeError(f"--episodes must be >= 1, got {args.episodes}")
    if args.video is not None:  # a file in the way or an unwritable folder: before evaluating
        from stqe.fsio import check_output_dir

        args.video = check_output_dir(args.video, "--video")
    run = Path(args.run_dir)
    st = read_status(run if run.is_dir() else run.parent)
    target = run
    if run.is_dir() and (run / "model.pt").is_file() and (st or {}).get("status") == "finished":
        target = run / "model.pt"  # the final weights (checkpoint.pt: the last episode end)
    model = load(target, env=args.env, device=args.device)
    videos: list[Path] = []
    try:
        mean, std = model.evaluate(args.episodes, seed=args.seed)
        if args.video is not None:
            videos, _ = model.record_video(args.video, args.episodes, seed=args.seed)
    finally:
        model.close()
    for v in videos:
        print(v)
    state = ""
    if st is not None and st.get("status") != "finished":
        state = (
            f" [run {st['status']} at env step {st.get('env_step')}"
            f"{': ' + st['reason'] if st.get('reason') else ''}; not a final result]"
        )
    print(
        f"{model.config.algo} on {model.config.run.env} (env step {model.num_timesteps}): "
        f"return {mean:.2f} ± {std:.2f} over {args.episodes} deterministic episodes{state}"
    )
    return 0


def cmd_plot(args: argparse.Namespace) -> int:
    from stqe.plotting import plot_runs

    out = args.out or (Path(args.run_dirs[0]) / "plots" if len(args.run_dirs) == 1 else "plots")
    for path in plot_runs(args.run_dirs, out):
        print(path)
    return 0


def _crash_log(argv: list[str], exc: BaseException) -> Path | None:
    """Write the command line ``argv`` and the traceback of an unexpected error to a log file;
    returns its path."""
    import tempfile
    import time
    import traceback

    text = "".join(traceback.format_exception(type(exc), exc, exc.__traceback__))
    name = f"stqe-error-{time.strftime('%Y%m%d-%H%M%S')}-{os.getpid()}.log"
    for folder in (Path(tempfile.gettempdir()), Path.cwd()):
        try:
            path = folder / name
            path.write_text(f"stqe {' '.join(argv)}\n\n{text}")
            return path
        except OSError:
            continue
    return None


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] in (["train"], ["sweep"]):
        from stqe.runtime import flush_denormals

        flush_denormals()  # before anything starts torch's thread pool (runtime.py)
    parser = build_parser(_peek(argv, "--algo", "stqe"), _peek(argv, "--env", "Pendulum-v1"))
    args = parser.parse_args(argv)
    try:
        commands = {"train": cmd_train, "eval": cmd_eval, "plot": cmd_plot}
        return commands[args.command](args) if args.command in commands else args.func(args)
    except StqeError as exc:
        print(f"stqe: error: {' '.join(str(exc).split())}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("stqe: interrupted; logs written so far are kept", file=sys.stderr)
        return 130
    except Exception as exc:
        log = _crash_log(argv, exc)
        where = f" (traceback in {log})" if log else ""
        first = " ".join(str(exc).split())[:300]
        print(f"stqe: error: {type(exc).__name__}: {first}{where}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    raise SystemExit(main())
