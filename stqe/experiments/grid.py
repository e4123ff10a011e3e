"""The grid of a sweep: its runs (:class:`RunSpec`), the sweep (:class:`SweepSpec`, its
:class:`Phase` s), seed lists (:func:`parse_seeds`) and :func:`build`, which checks every run's
config up front (``make_config``, ``check_run_length`` and ``resolve`` against its env's spaces).

The front ends that fill it, flags and TOML files, are :mod:`stqe.experiments.spec` and
:mod:`stqe.experiments.spec_toml`. This module imports no training code.
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from stqe.config import SEED_MAX, Config, apply_overrides, check_run_length, field_sections, resolve
from stqe.envs import spaces_of
from stqe.errors import StqeError
from stqe.fsio import directory_path
from stqe.presets import make_config
from stqe.rundir import env_component

#: Backends a sweep can run on.
BACKENDS = ("local", "ray")
#: Config fields a sweep sets itself from its grid (``envs``, ``seeds``), never by override.
GRID_FIELDS = {"env": "envs", "seed": "seeds"}
_LABEL = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.+-]*$")


@dataclass(frozen=True)
class RunSpec:
    """One run of a sweep: a preset plus overrides on one env and seed, in its own directory."""

    label: str  # the algorithm's name, or the variant's name (the run directory's first part)
    algo: str  # the preset (config.json's "algo")
    env: str
    seed: int
    overrides: dict[str, Any] = field(default_factory=dict, hash=False)  # by field name
    run_dir: str = ""  # relative to the sweep's out directory: <label>/<env>/s<seed>

    def config(self) -> Config:
        """The run's full config (the preset, its env overrides, then ``overrides``); a variant's
        label is recorded as ``run.label``, under which ``stqe report`` groups its runs."""
        cfg = make_config(self.algo, self.env, seed=self.seed, **self.overrides)
        if self.label != cfg.algo:
            cfg.run.label = self.label
        return cfg


@dataclass
class SweepSpec:
    """A list of runs, where they go and where they run."""

    runs: list[RunSpec]
    out: Path
    steps: int | None = None  # the sweep-wide ``steps`` override (None: each run's own)
    jobs: int | None = None  # local: processes at once (None: cores); ray: runs in flight cap
    backend: str = "local"
    address: str | None = None  # ray only: None/"local" starts a runtime, "auto" or HOST:PORT
    source: str = "flags"  # the TOML file, or "flags"
    phases: list[Phase] = field(default_factory=list)  # the order of the grid's parts
    reuse: list[Path] = field(default_factory=list)  # other sweep dirs whose finished runs count

    def phase_of(self, run: RunSpec) -> int:
        """The index of the first phase that holds ``run`` (``len(phases)`` for none): the
        sweep hands out phase 0's runs first, then phase 1's, ..."""
        for k, phase in enumerate(self.phases):
            if phase.holds(run):
                return k
        return len(self.phases)


@dataclass(frozen=True)
class Phase:
    """A part of the grid (``[[phases]]`` of a TOML file): its envs and seeds (None: all)."""

    envs: frozenset[str] | None = None
    seeds: frozenset[int] | None = None

    def holds(self, run: RunSpec) -> bool:
        return (self.envs is None or run.env in self.envs) and (
            self.seeds is None or run.seed in self.seeds
        )

    def describe(self) -> str:
        envs = "every env" if self.envs is None else ", ".join(sorted(self.envs))
        seeds = "every seed" if self.seeds is None else _seed_text(sorted(self.seeds))
        return f"{envs}; seeds {seeds}"


def _seed_text(seeds: list[int]) -> str:
    """``[0, 1, 2, 5]`` → ``"0-2,5"``."""
    runs: list[list[int]] = []
    for s in seeds:
        if runs and runs[-1][1] == s - 1:
            runs[-1][1] = s
        else:
            runs.append([s, s])
    return ",".join(str(a) if a == b else f"{a}-{b}" for a, b in runs)


def run_dir_name(label: str, env: str, seed: int) -> str:
    """The layout ``<label>/<env>/s<seed>`` (relative to the sweep's out directory)."""
    return f"{label}/{env_component(env)}/s{seed}"


#: The most runs one sweep, or one ``--seeds`` group, may hold (seeds are counted before a range
#: is expanded, so ``0-4294967295`` is refused at once).
MAX_RUNS = 10_000


def _too_many(count: int, where: str, what: str) -> StqeError:
    return StqeError(
        f"{where}: {what} gives {count} runs, more than the limit of {MAX_RUNS} "
        "(stqe.experiments.spec.MAX_RUNS); split them over several commands"
    )


def parse_seeds(value: Any, where: str = "seeds") -> list[int]:
    """Seeds from ``"0-4"``, ``"0,2,5"``, ``"3"``, ``"0-2,7"``, an int or a list of ints; at
    most :data:`MAX_RUNS` of them, counted before any range is expanded."""
    if isinstance(value, bool):
        raise StqeError(f"{where}: seeds must be like '0-4', '0,2,5' or '3', got {value!r}")
    if isinstance(value, int):
        items: list[Any] = [value]
    elif isinstance(value, str):
        items = [p.strip() for p in value.split(",")]
    elif isinstance(value, (list, tuple)):
        items = list(value)
    else:
        raise StqeError(f"{where}: seeds must be like '0-4', '0,2,5' or '3', got {value!r}")
    if len(items) > MAX_RUNS:
        raise _too_many(len(items), where, "the seed list")
    bounds = [_seed_item(item, value, where) for item in items]
    count = sum(hi - lo + 1 for lo, hi in bounds)
    if count > MAX_RUNS:
        raise _too_many(count, where, f"seeds {value!r:.60}")
    seeds = [s for lo, hi in bounds for s in range(lo, hi + 1)]
    if not seeds:
        raise StqeError(f"{where}: no seeds given (e.g. '0-4')")
    seen: set[int] = set()
    for s in seeds:
        if s in seen:
            raise StqeError(f"{where}: seed {s} is listed twice in {value!r:.200}")
        seen.add(s)
    return seeds


def _seed_item(item: Any, whole: Any, where: str) -> tuple[int, int]:
    """The bounds (first, last) of one seed or range, checked against the seed range."""
    bad = StqeError(
        f"{where}: bad seeds {whole!r}; use a range '0-4', a list '0,2,5' or one seed '3' "
        f"(integers in [0, {SEED_MAX}])"
    )
    if isinstance(item, bool):
        raise bad
    if isinstance(item, int):
        lo = hi = item
    elif isinstance(item, str) and re.fullmatch(r"\d+", item):
        lo = hi = int(item)
    elif isinstance(item, str) and re.fullmatch(r"\d+\s*-\s*\d+", item):
        a, b = item.split("-")
        lo, hi = int(a), int(b)
        if lo > hi:
            raise StqeError(f"{where}: seed range '{item}' is empty (start > end)")
    else:
        raise bad
    if lo < 0 or hi > SEED_MAX:
        raise bad
    return lo, hi


def check_overrides(overrides: Mapping[str, Any], where: str) -> dict[str, Any]:
    """Override keys must be config fields (not ``env``/``seed``) with values of their type."""
    if not isinstance(overrides, Mapping):
        raise StqeError(f"{where}: must be a table of config fields, got {overrides!r}")
    sections = field_sections()
    out: dict[str, Any] = {}
    for key, value in overrides.items():
        name = key.split(".", 1)[-1]
        if name in GRID_FIELDS and sections.get(name) is not None:
            raise StqeError(
                f"{where}: '{key}' is set by the sweep's grid; use `{GRID_FIELDS[name]}` instead"
            )
        try:
            apply_overrides(Config(), {key: value})
        except StqeError as exc:
            raise StqeError(f"{where}: {exc}") from None
        out[name] = value
    return out


def check_label(label: str, where: str) -> str:
    if not isinstance(label, str) or not _LABEL.match(label):
        raise StqeError(
            f"{where}: '{label}' is not a usable name (letters, digits, '_', '.', '+', '-'; "
            "it names the runs' directory)"
        )
    return label


def str_list(value: Any, key: str, where: str) -> list[str]:
    if isinstance(value, str):
        value = [value]
    if not isinstance(value, list) or not value or not all(isinstance(v, str) for v in value):
        raise StqeError(f"{where}: `{key}` must be a non-empty list of strings, got {value!r}")
    dup = sorted({v for v in value if value.count(v) > 1})
    if dup:
        raise StqeError(f"{where}: `{key}` lists '{dup[0]}' twice")
    return list(value)


def build(
    entries: Sequence[tuple[str, str, dict[str, Any], str]],
    envs: Sequence[str],
    seeds: Any,
    out: str | Path,
    overrides: Mapping[str, Any] | None = None,
    flags: Mapping[str, Any] | None = None,
    jobs: int | None = None,
    backend: str | None = None,
    address: str | None = None,
    source: str = "flags",
) -> SweepSpec:
    """The spec of ``entries`` (label, preset, label overrides, where they were given) on every
    env and seed; ``overrides`` apply to every run, ``flags`` (the command line's) win over all.
    Every run's config is built and checked here."""
    from stqe.envs import is_registered

    where = source
    envs = str_list(list(envs), "envs", where)
    for env in envs:
        if not is_registered(env):
            raise StqeError(
                f"{where}: unknown environment id '{env}' (not registered with Gymnasium; "
                "'module:Name-v0' ids import their module)"
            )
    seed_list = parse_seeds(seeds, f"{where}: seeds" if source != "flags" else "--seeds")
    common = check_overrides(dict(overrides or {}), f"{where} [overrides]")
    cli = check_overrides(dict(flags or {}), "command line")
    if not entries:
        raise StqeError(f"{where}: no algorithms given (--algos, or [algos.NAME] in a TOML file)")
    if backend is None:
        backend = "local"
    if backend not in BACKENDS:
        raise StqeError(f"{where}: backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
    if jobs is not None and (isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1):
        raise StqeError(f"{where}: jobs must be a positive integer, got {jobs!r}")
    if address is not None and backend != "ray":
        raise StqeError(f"{where}: --address is for the ray backend; add --backend ray")
    if not isinstance(out, (str, Path)) or not str(out):
        raise StqeError(f"{where}: `out` must be a directory path, got {out!r}")
    out = directory_path(
        out,
        "--out" if source == "flags" else f"{where}: `out`",
        "give a directory for the sweep's runs",
    )
    count = len(entries) * len(envs) * len(seed_list)
    if count > MAX_RUNS:
        what = f"{len(entries)} algorithms x {len(envs)} envs x {len(seed_list)} seeds"
        raise _too_many(count, where, what)
    runs: list[RunSpec] = []
    seen: dict[str, str] = {}
    for label, algo, own, own_where in entries:
        merged = {**common, **own, **cli}
        for env in envs:
            for seed in seed_list:
                rel = run_dir_name(label, env, seed)
                if rel in seen:
                    raise StqeError(f"{where}: runs '{seen[rel]}' and '{label}' share {rel}")
                seen[rel] = label
                run = RunSpec(label, algo, env, seed, dict(merged), rel)
                _check_run(run, own_where)
                runs.append(run)
    steps = cli.get("steps", common.get("steps"))
    return SweepSpec(runs, Path(out), steps, jobs, backend, address, source)


def _check_run(run: RunSpec, where: str) -> None:
    """``make_config`` and the checks of ``resolve`` for one run, against its env's spaces."""
    try:
        cfg = run.config()
        check_run_length(cfg)
        resolve(cfg, *_spaces(cfg.run.env))
    except StqeError as exc:
        raise StqeError(f"{where}, run {run.run_dir}: {exc}") from None


def _spaces(env_id: str) -> tuple[int, bool]:
    """(action dims or n, discrete) of ``env_id``, so that e.g. TQC on a Discrete env fails
    when the spec is read; an env this process cannot make (a cluster-only dependency) is
    checked as a 1-d Box here and reports its own error when its run starts."""
    try:
        spaces = spaces_of(env_id)
    except StqeError:
        return 1, False
    return spaces.act_dim, spaces.discrete
