"""The run-directory decision: what a run directory needs, from what is on disk.

:func:`gather` reads a run directory (config.json, status.json, whether checkpoint.pt exists,
whether a live process holds its lock) into :class:`Facts`; it never writes. :func:`decide`
turns the facts into one :class:`Decision` (pure, no I/O):

======== ================================================================================
action   when
======== ================================================================================
refuse   a run file is unreadable, mistyped or not a regular file; the config
         asked for differs from config.json (``steps`` may grow; device/threads may change);
         outputs without config.json; ``steps`` below the env step the run reached
         (status.json); a finished run without checkpoint.pt asked to go further; model.pt
         (a finished segment) without checkpoint.pt or a finished status
busy     a live process holds the run's lock (status.json says running)
start    no config.json and no outputs (a new or empty directory)
restart  asked for by name (``--restart``); or config.json, not finished, no checkpoint.pt
         and no model.pt (killed before its first checkpoint, or the checkpoint was lost)
skip     finished at env step >= the steps asked for: nothing to do (with or without a
         checkpoint.pt)
resume   checkpoint.pt present and more steps to go
======== ================================================================================

``stqe train --resume``, the sweep's plan and :func:`stqe.experiments.runner.run_one` all call
:func:`decide` and only carry out its answer (docs/checkpoints.md, docs/sweep.md). This module
imports no training code.

A run directory's name takes its env id through :func:`env_component`, the one rule for
``stqe train`` (:func:`run_name`), seed groups, the API's video names and ``stqe sweep``.
"""

from __future__ import annotations

import errno
import json
import re
import shutil
from contextlib import suppress
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from stqe.config import SECTIONS, Config
from stqe.errors import StqeError
from stqe.fsio import NAME_MAX, disk_error
from stqe.segments import SEGMENTS_FILE
from stqe.status import STATUS_FILE, is_locked, read_status

CONFIG_FILE, CHECKPOINT_FILE, MODEL_FILE = "config.json", "checkpoint.pt", "model.pt"
ERROR_LOG = "error.log"  # a failed run's traceback
#: Files a run writes (outputs); each must be a regular file if it exists.
OUTPUT_FILES = (
    STATUS_FILE,
    CHECKPOINT_FILE,
    MODEL_FILE,
    "train.csv",
    "eval.csv",
    "calibration.csv",
)
#: Fields that may differ from an existing run's config.json (``steps`` may also grow).
RUNTIME_FIELDS = ("device", "threads")
ACTIONS = ("skip", "resume", "restart", "start", "busy", "refuse")
#: What an env id may keep in a path component; any other character becomes '-'.
_UNSAFE = re.compile(r"[^A-Za-z0-9_.+-]")


def env_component(env: str) -> str:
    """A path component for an env id (``ALE/Pong-v5`` → ``ALE-Pong-v5``, ``mod:Env-v0`` →
    ``mod-Env-v0``; ``Pendulum-v1`` stays as it is)."""
    out = _UNSAFE.sub("-", env).strip(".")
    return out or "env"


def run_name(algo: str, env: str, seed: int) -> str:
    """The default name of a run directory, ``ALGO_ENV_sSEED`` (``stqe train``, seed groups)."""
    return f"{algo}_{env_component(env)}_s{seed}"


@dataclass(frozen=True)
class Facts:
    """What is on disk for one run directory, and what was asked of it."""

    steps: int  # the total asked for
    config: dict[str, Any] | None = None  # config.json (None: absent)
    status: str | None = None  # status.json's state (a dead "running" reads "interrupted")
    env_step: int = 0  # status.json's env_step: the step the run reached
    checkpoint: bool = False  # checkpoint.pt is a file
    model: bool = False  # model.pt is a file (written only when a run finishes)
    outputs: bool = False  # status, checkpoint, model or a non-empty log exists
    locked: bool = False  # a live process holds RUN_DIR/.lock
    conflicts: tuple[str, ...] = ()  # the config asked for vs config.json
    restart: bool = False  # the user asked for a restart by name
    problem: str = ""  # an unreadable or mistyped file (one line)
    name: str = ""  # how messages name the run
    path: str = "RUN"  # the run directory, for the commands messages suggest


@dataclass(frozen=True)
class Decision:
    """``action`` (one of :data:`ACTIONS`) and the one-line reason."""

    action: str
    reason: str = ""
    facts: Facts = field(default_factory=lambda: Facts(steps=0), repr=False)


def decide(f: Facts) -> Decision:
    """The one run-directory decision (the table in the module docstring)."""
    run = f.name or "the run"

    def out(action: str, reason: str = "") -> Decision:
        return Decision(action, reason, f)

    if f.problem:
        return out("refuse", f.problem)
    if f.locked or f.status == "running":
        return out("busy", f"{run} is running in another process")
    if f.conflicts:
        return out("refuse", f"{run} already exists with another config: {', '.join(f.conflicts)}")
    if f.config is None:
        if f.outputs:
            return out(
                "refuse",
                f"{run} holds files of a run but no {CONFIG_FILE}; move them away or choose "
                "another directory",
            )
        return out("start")
    if f.restart:
        return out("restart", f"{run}: starting again from step 0, as asked (--restart)")
    if f.steps < f.env_step:
        return out(
            "refuse",
            f"steps={f.steps} is below env step {f.env_step}, which {run} reached "
            f"({STATUS_FILE}); a run cannot shrink: give steps >= {f.env_step}",
        )
    if f.status == "finished":
        if f.env_step >= f.steps:
            return out("skip", f"{run} already finished at env step {f.env_step}; nothing to do")
        if not f.checkpoint:
            return out(
                "refuse",
                f"{run} finished at env step {f.env_step} and has no {CHECKPOINT_FILE} "
                f"(checkpoints are not in git), so it cannot continue to {f.steps} steps; "
                f"restore its {CHECKPOINT_FILE}, or retrain it from step 0 with "
                f"`stqe train --resume {f.path} --restart` (deletes its logs and model.pt)",
            )
        return out("resume")
    if f.checkpoint:
        return out("resume")
    if f.model:
        return out(
            "refuse",
            f"{run} holds the {MODEL_FILE} of a finished segment but no {CHECKPOINT_FILE} "
            f"(status: {f.status or 'none'}), so it cannot continue; restore its "
            f"{CHECKPOINT_FILE}, or retrain it from step 0 with `stqe train --resume {f.path} "
            "--restart` (deletes its logs and model.pt)",
        )
    if f.env_step > 0:
        return out(
            "restart",
            f"interrupted at env step {f.env_step}, but its {CHECKPOINT_FILE} is missing "
            "(checkpoints are not in git: a fresh clone has none), so it starts again from "
            "step 0",
        )
    return out("restart", f"{run} has no checkpoint yet; starting it again from step 0")


# ================================================================== facts from the directory
def read_config(path: Path) -> dict[str, Any]:
    """config.json as a dict, checked through :class:`Config`; one-line StqeError naming it."""
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise StqeError(f"'{path}' is not a readable config ({_short(exc)})") from None
    try:
        Config.from_dict(data)
    except StqeError as exc:
        raise StqeError(f"'{path}' is not a valid config: {exc}") from None
    return data


def gather(
    run_dir: str | Path,
    steps: int | None = None,
    requested: dict[str, Any] | None = None,
    restart: bool = False,
    name: str = "",
) -> Facts:
    """The :class:`Facts` of ``run_dir``, read only. ``steps``: the total asked for (default:
    config.json's); ``requested``: a config that must match config.json (a sweep's)."""
    path = Path(run_dir)
    name = name or f"'{path}'"
    cfg, problem = None, ""
    conflicts: tuple[str, ...] = ()
    st: dict[str, Any] | None = None
    env_step, status = 0, None
    try:
        bad = [n for n in (CONFIG_FILE, *OUTPUT_FILES) if _exists_not_file(path / n)]
        if bad:
            raise StqeError(
                f"'{path / bad[0]}' is not a regular file; move it away so the run can write it"
            )
        if (path / CONFIG_FILE).exists():
            cfg = read_config(path / CONFIG_FILE)
        st = read_status(path)
        if st is not None:
            status = st.get("status")
            env_step = status_int(st, "env_step", path)
        if requested is not None and cfg is not None:
            conflicts = tuple(config_conflicts(cfg, requested))
    except StqeError as exc:
        problem = str(exc)
    want = steps
    if want is None:
        want = int(cfg["run"]["steps"]) if cfg is not None and not problem else 0
    return Facts(
        steps=want,
        config=cfg,
        status=status,
        env_step=env_step,
        checkpoint=(path / CHECKPOINT_FILE).is_file(),
        model=(path / MODEL_FILE).is_file(),
        outputs=holds_outputs(path),
        locked=status == "running" or is_locked(path),
        conflicts=conflicts,
        restart=restart,
        problem=problem,
        name=name,
        path=str(path),
    )


def status_int(st: dict[str, Any], key: str, run_dir: Path) -> int:
    """An integer field of status.json (absent or null: 0); else a StqeError naming the file."""
    value = st.get(key)
    if value is None:
        return 0
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise StqeError(
            f"'{Path(run_dir) / STATUS_FILE}': {key} must be a non-negative integer, got "
            f"{value!r} ({type(value).__name__})"
        )
    return value


def holds_outputs(path: Path) -> bool:
    """Whether ``path`` holds (part of) a run: status, checkpoint, model or log rows."""
    if not path.is_dir():
        return False
    if any((path / f).exists() for f in (STATUS_FILE, CHECKPOINT_FILE, MODEL_FILE)):
        return True
    return any(
        (path / f"{n}.csv").is_file() and (path / f"{n}.csv").stat().st_size > 0
        for n in ("train", "eval", "calibration")
    )


def prepare_run_dir(path: Path, resumed: bool = False) -> Path:
    """Create the run directory and check it is writable. On failure the directories it made
    are removed again and the hint fits the case: ``resumed`` runs are written in place (their
    command takes no --out), a name too long is the --name's."""
    made = [p for p in (path, *path.parents) if not p.exists()]
    try:
        path.mkdir(parents=True, exist_ok=True)
        probe = path / ".write-test"
        probe.write_text("ok")
        probe.unlink()
    except OSError as exc:
        _remove_empty(made)
        if exc.errno in (errno.ENOSPC, errno.EDQUOT, errno.EIO):  # another --out won't help
            raise disk_error(exc, path) from None
        raise StqeError(_not_writable(path, exc, resumed)) from None
    return path


def _remove_empty(dirs: list[Path]) -> None:
    """Remove the directories of ``dirs`` (deepest first) that exist and are empty."""
    for p in dirs:
        with suppress(OSError):
            p.rmdir()


def _not_writable(path: Path, exc: OSError, resumed: bool) -> str:
    """Why ``path`` cannot be a run directory, with the one fix that can help."""
    if exc.errno == errno.ENAMETOOLONG and len(path.name.encode()) > NAME_MAX:
        return (
            f"run directory name '{path.name[:40]}...' is {len(path.name.encode())} bytes, "
            f"longer than the file system allows ({NAME_MAX}); choose a shorter --name"
        )
    if resumed:
        return (
            f"run directory '{path}' is not writable ({exc.strerror}); a resumed run is written "
            "in place: make it writable, or copy the run directory elsewhere and resume the copy"
        )
    return f"output directory '{path}' is not writable ({exc.strerror}); choose another with --out"


def clear_run_dir(run_dir: Path, checkpoint: bool = False) -> None:
    """Remove a run's outputs but its config.json (and its checkpoint.pt unless
    ``checkpoint``): a restart from step 0."""
    names = ["train.csv", "eval.csv", "calibration.csv", STATUS_FILE, MODEL_FILE, ERROR_LOG]
    names.append(SEGMENTS_FILE)  # a restart's own segment is written as it begins
    for name in names + ([CHECKPOINT_FILE] if checkpoint else []):
        (run_dir / name).unlink(missing_ok=True)
    for name in ("tb", "plots"):
        shutil.rmtree(run_dir / name, ignore_errors=True)


def _exists_not_file(p: Path) -> bool:
    return p.exists() and not p.is_file()


def _short(exc: BaseException) -> str:
    return " ".join(str(exc).split())[:200]


# ============================================================================ config checks
def _flat(cfg: dict[str, Any]) -> dict[str, Any]:
    """A config dict as ``{field: value}`` (algo included), normalised through :class:`Config`."""
    norm = Config.from_dict(cfg).to_dict()
    out: dict[str, Any] = {"algo": norm["algo"]}
    for sec in SECTIONS:
        out.update(norm[sec])
    return out


def config_conflicts(old: dict[str, Any], new: dict[str, Any]) -> list[str]:
    """Why a run directory made with config ``old`` cannot continue as config ``new``: one
    phrase per differing field; ``steps`` may grow, the runtime fields may change."""
    a, b = _flat(old), _flat(new)
    out = []
    for name in a:
        if name in RUNTIME_FIELDS or a[name] == b[name]:
            continue
        if name == "precision" and b[name] == "auto":  # the run keeps the precision it ran in
            continue
        if name == "steps":
            if b[name] < a[name]:
                out.append(f"steps={b[name]} (the run has steps={a[name]}; steps may only grow)")
            continue
        out.append(f"{name}={b[name]!r} (the run has {name}={a[name]!r})")
    return out


def checkpoint_conflicts(config: dict[str, Any], checkpoint: dict[str, Any]) -> list[str]:
    """Fields in which config.json differs from the checkpoint's config, but ``steps`` and the
    runtime fields (what a resume may change): one ``name: config.json X, checkpoint Y`` each."""
    a, b = _flat(config), _flat(checkpoint)
    return [
        f"{k} (config.json {a[k]!r}, checkpoint.pt {b[k]!r})"
        for k in a
        if k not in (*RUNTIME_FIELDS, "steps") and a[k] != b[k]
    ]


def check_existing(run_dir: Path, cfg: Config, name: str | None = None) -> None:
    """Refuse to reuse a run directory whose config.json differs from ``cfg`` (but steps)."""
    path = Path(run_dir) / CONFIG_FILE
    if not path.is_file():
        return
    problems = config_conflicts(read_config(path), cfg.to_dict())
    if problems:
        raise StqeError(
            f"run {name or run_dir} already exists with another config: the sweep gives "
            f"{', '.join(problems[:3])}; a run's config is fixed but for a larger steps: "
            "restore the setting, or give the sweep another --out"
        )


def check_file_env(env_id: Any, file: str | Path) -> None:
    """Files are data: an env id read from ``file`` must be a plain Gymnasium id, never a
    ``module:Name`` id (whose module Gymnasium would import)."""
    if not isinstance(env_id, str) or not env_id:
        raise StqeError(f"'{file}': run.env must be a non-empty string, got {env_id!r}")
    if ":" in env_id:
        raise StqeError(
            f"'{file}' names the environment '{env_id}', a module:Name id whose module would be "
            "imported; ids read from files never import code: pass the id yourself if you trust "
            "it (--env ID, or env= in Python)"
        )


def resume_config(
    file: str | Path,
    checkpoint_config: dict[str, Any],
    device: str | None = None,
    threads: int | None = None,
    user_env: bool = False,
) -> Config:
    """The config a checkpoint ``file`` resumes with. config.json beside it is the truth: it
    must equal the checkpoint's config but for ``steps``, ``device`` and ``threads``, which come
    from config.json (then from ``device`` / ``threads`` when given). Without ``user_env`` the
    env id must be a plain id (:func:`check_file_env`)."""
    file = Path(file)
    cfg_path = file.parent / CONFIG_FILE
    disk = read_config(cfg_path) if cfg_path.is_file() else None
    cfg = Config.from_dict(checkpoint_config)
    if disk is not None:
        mine, theirs = _flat(disk)["algo"], cfg.algo
        if mine != theirs:
            raise StqeError(
                f"'{file}' holds a {theirs} run, but '{cfg_path}' is a {mine} run: the "
                "checkpoint is not this run's; move it away, or restore the run's own "
                f"{CHECKPOINT_FILE}"
            )
        diffs = checkpoint_conflicts(disk, checkpoint_config)
        if diffs:
            raise StqeError(
                f"'{cfg_path}' differs from its {CHECKPOINT_FILE} in {', '.join(diffs[:4])}; "
                "only steps, device and threads may change on resume: restore config.json to "
                f"continue from the checkpoint, or train the edited config from step 0 with "
                f"`stqe train --resume {file.parent} --restart` (deletes its logs)"
            )
        own = Config.from_dict(disk).run
        cfg.run.steps, cfg.run.device, cfg.run.threads = own.steps, own.device, own.threads
    if device is not None:
        cfg.run.device = device
    if threads is not None:
        cfg.run.threads = threads
    if not user_env:
        check_file_env(cfg.run.env, cfg_path if disk is not None else file)
    return cfg
