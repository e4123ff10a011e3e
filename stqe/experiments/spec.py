"""What a sweep runs: a grid of ordinary run configs (algorithms × environments × seeds).

A sweep is given as a TOML file (docs/sweep.md) or as flags of ``stqe sweep``; both build a
:class:`SweepSpec`, a list of :class:`RunSpec`. Each run lives in ``OUT/<label>/<env>/s<seed>``,
where the label is the algorithm's name or a variant's name (a preset plus overrides under a
label of its own). Overrides are applied in this order, later ones winning: the preset (and its
per-environment overrides), the TOML's ``[overrides]``, the TOML's ``[algos.NAME]`` or
``[variants.NAME]`` table, then the config flags given on the command line.

Everything is validated up front — unknown algorithms, fields, environments, bad seeds, bad TOML
and field values that fail :func:`stqe.config.resolve` — with one line naming the file and the
table or run; nothing is created on disk for a bad spec. This module imports no training code.
"""

from __future__ import annotations

import re
import sys
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from stqe.config import SEED_MAX, Config, apply_overrides, check_run_length, field_sections, resolve
from stqe.envs import spaces_of
from stqe.errors import StqeError
from stqe.fsio import directory_path
from stqe.presets import ALIASES, PRESETS, canonical, make_config

#: Backends a sweep can run on.
BACKENDS = ("local", "ray")
#: Config fields a sweep sets itself from its grid (``envs``, ``seeds``), never by override.
GRID_FIELDS = {"env": "envs", "seed": "seeds"}
#: Top-level keys of a TOML sweep file.
TOML_KEYS = (
    "out",
    "envs",
    "seeds",
    "algos",
    "variants",
    "overrides",
    "jobs",
    "backend",
    "address",
    "phases",
    "reuse",
)
#: Keys of one ``[[phases]]`` table.
PHASE_KEYS = ("envs", "seeds")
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


def sanitize(name: str) -> str:
    """A path component for an env id (``ALE/Pong-v5`` → ``ALE-Pong-v5``, ``mod:Env-v0`` →
    ``mod-Env-v0``)."""
    out = re.sub(r"[^A-Za-z0-9_.+-]", "-", name).strip(".")
    return out or "env"


def run_dir_name(label: str, env: str, seed: int) -> str:
    """The layout ``<label>/<env>/s<seed>`` (relative to the sweep's out directory)."""
    return f"{label}/{sanitize(env)}/s{seed}"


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


def _check_label(label: str, where: str) -> str:
    if not isinstance(label, str) or not _LABEL.match(label):
        raise StqeError(
            f"{where}: '{label}' is not a usable name (letters, digits, '_', '.', '+', '-'; "
            "it names the runs' directory)"
        )
    return label


def _str_list(value: Any, key: str, where: str) -> list[str]:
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
    envs = _str_list(list(envs), "envs", where)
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


def from_flags(
    algos: Iterable[str] | None,
    envs: Iterable[str] | None = None,
    seeds: Any = None,
    out: str | Path | None = None,
    overrides: Mapping[str, Any] | None = None,
    jobs: int | None = None,
    backend: str | None = None,
    address: str | None = None,
) -> SweepSpec:
    """The spec of ``stqe sweep --algos ... --envs ... --seeds ... --out ...`` (overrides: the
    config flags, applied to every run). envs default to Pendulum-v1, seeds to 0."""
    if not algos:
        raise StqeError("give --algos (e.g. --algos sac aqe) or a TOML sweep file")
    if out is None:
        raise StqeError("give --out DIR: the directory that holds the sweep's run directories")
    names = [canonical(a) for a in algos]
    dup = sorted({a for a in names if names.count(a) > 1})
    if dup:
        raise StqeError(f"--algos lists '{dup[0]}' twice")
    entries: list[tuple[str, str, dict[str, Any], str]] = [
        (a, a, {}, "command line") for a in names
    ]
    return build(
        entries,
        list(envs) if envs else ["Pendulum-v1"],
        "0" if seeds is None else seeds,
        out,
        flags=overrides,
        jobs=jobs,
        backend=backend,
        address=address,
    )


def _read_toml(path: Path) -> dict[str, Any]:
    if sys.version_info >= (3, 11):
        import tomllib
    else:  # pragma: no cover - Python 3.10
        try:
            import tomli as tomllib
        except ImportError:
            raise StqeError(
                "reading a TOML sweep file needs Python >= 3.11 or `pip install tomli`"
            ) from None
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise StqeError(f"cannot read sweep file '{path}': {exc.strerror or exc}") from None
    except UnicodeDecodeError as exc:
        raise StqeError(
            f"{path}: not valid TOML (not UTF-8 text: byte {exc.start} is "
            f"{exc.object[exc.start]:#x}); save it as UTF-8"
        ) from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise StqeError(f"{path}: not valid TOML ({exc})") from None


def load_toml(
    path: str | Path,
    flags: Mapping[str, Any] | None = None,
    algos: Iterable[str] | None = None,
    envs: Iterable[str] | None = None,
    seeds: Any = None,
    out: str | Path | None = None,
    jobs: int | None = None,
    backend: str | None = None,
    address: str | None = None,
) -> SweepSpec:
    """The spec of a TOML sweep file (schema: docs/sweep.md). The other arguments are the
    command line's and replace the file's values; ``algos`` selects labels (algorithms or
    variants of the file; another preset name runs with no table of its own)."""
    path = Path(path)
    data = _read_toml(path)
    where = str(path)
    fields = field_sections()
    for key in data:
        if key not in TOML_KEYS:
            hint = " (config fields go under [overrides])" if key in fields else ""
            raise StqeError(f"{where}: unknown key '{key}'{hint}; allowed: {', '.join(TOML_KEYS)}")
    entries = _toml_entries(data, where)
    if algos:
        known = {e[0]: e for e in entries}
        chosen = []
        for name in algos:
            if name in known:
                chosen.append(known[name])
            else:
                algo = canonical(name)
                chosen.append(known.get(algo, (algo, algo, {}, "command line")))
        labels = [e[0] for e in chosen]
        dup = sorted({a for a in labels if labels.count(a) > 1})
        if dup:
            raise StqeError(f"--algos lists '{dup[0]}' twice")
        entries = chosen
    if envs:
        env_list: Any = list(envs)
    elif "envs" in data:
        env_list = data["envs"]
    else:
        env_list = ["Pendulum-v1"]
    if not isinstance(env_list, (list, str)):
        raise StqeError(f"{where}: `envs` must be a list of Gymnasium ids, got {env_list!r}")
    file_jobs = data.get("jobs")
    file_backend = data.get("backend")
    file_address = data.get("address")
    for key, val in (("backend", file_backend), ("address", file_address)):
        if val is not None and not isinstance(val, str):
            raise StqeError(f"{where}: `{key}` must be a string, got {val!r}")
    overrides = data.get("overrides", {})
    if not isinstance(overrides, dict):
        raise StqeError(f"{where}: [overrides] must be a table of config fields")
    out_dir = out if out is not None else data.get("out", f"sweeps/{path.stem}")
    phases = _toml_phases(data, where)
    reuse = _toml_reuse(data, where)
    spec = build(
        entries,
        [env_list] if isinstance(env_list, str) else env_list,
        seeds if seeds is not None else data.get("seeds", "0"),
        out_dir,
        overrides=overrides,
        flags=flags,
        jobs=jobs if jobs is not None else file_jobs,
        backend=backend if backend is not None else file_backend,
        address=address if address is not None else file_address,
        source=where,
    )
    spec.phases, spec.reuse = phases, reuse
    if any(r.resolve() == spec.out.resolve() for r in reuse):
        raise StqeError(f"{where}: `reuse` lists the sweep's own `out` '{spec.out}'")
    return spec


def _toml_phases(data: dict[str, Any], where: str) -> list[Phase]:
    """``[[phases]]``: parts of the grid run one after the other (docs/sweep.md, Order)."""
    tables = data.get("phases", [])
    if not isinstance(tables, list) or not all(isinstance(t, dict) for t in tables):
        raise StqeError(f"{where}: `phases` must be [[phases]] tables with `envs` and/or `seeds`")
    grid_envs = data.get("envs")
    phases = []
    for k, table in enumerate(tables):
        at = f"{where} [[phases]] #{k + 1}"
        unknown = [key for key in table if key not in PHASE_KEYS]
        if unknown or not table:
            raise StqeError(
                f"{at}: {'unknown key ' + repr(unknown[0]) if unknown else 'empty table'}; a "
                f"phase names {' and/or '.join(PHASE_KEYS)}"
            )
        envs = None
        if "envs" in table:
            envs = frozenset(_str_list(table["envs"], "envs", at))
            if isinstance(grid_envs, list):
                extra = sorted(envs - set(grid_envs))
                if extra:
                    raise StqeError(f"{at}: env '{extra[0]}' is not in the file's `envs`")
        seeds = frozenset(parse_seeds(table["seeds"], f"{at}: seeds")) if "seeds" in table else None
        phases.append(Phase(envs, seeds))
    return phases


def _toml_reuse(data: dict[str, Any], where: str) -> list[Path]:
    """``reuse``: other sweep directories whose finished runs of the same config count as
    this sweep's (they are skipped, not run again)."""
    value = data.get("reuse", [])
    if isinstance(value, str):
        value = [value]
    if not isinstance(value, list) or not all(isinstance(v, str) and v for v in value):
        raise StqeError(f"{where}: `reuse` must be a list of sweep directories, got {value!r}")
    dirs = [Path(v).expanduser() for v in value]
    for d in dirs:
        if not d.is_dir():
            raise StqeError(
                f"{where}: `reuse` directory '{d}' does not exist (paths are relative to the "
                "current directory, like `out`)"
            )
    return dirs


def _toml_entries(data: dict[str, Any], where: str) -> list[tuple[str, str, dict[str, Any], str]]:
    """(label, preset, overrides, where) of ``algos`` (a list or tables) and ``[variants]``."""
    entries: list[tuple[str, str, dict[str, Any], str]] = []
    algos = data.get("algos", {})
    if isinstance(algos, list):
        if not all(isinstance(a, str) for a in algos):
            raise StqeError(f"{where}: `algos` must list preset names, got {algos!r}")
        algos = {a: {} for a in algos}
    if not isinstance(algos, dict):
        raise StqeError(f"{where}: `algos` must be a list of presets or [algos.NAME] tables")
    for name, table in algos.items():
        at = f"{where} [algos.{name}]"
        try:
            algo = canonical(name)
        except StqeError as exc:
            raise StqeError(f"{at}: {exc}") from None
        if not isinstance(table, dict):
            raise StqeError(f"{at}: must be a table of config fields, got {table!r}")
        if "algo" in table:
            raise StqeError(f"{at}: `algo` belongs in a [variants.NAME] table")
        if any(e[0] == algo for e in entries):
            raise StqeError(f"{at}: '{algo}' is given twice")
        entries.append((algo, algo, check_overrides(table, at), at))
    variants = data.get("variants", {})
    if not isinstance(variants, dict):
        raise StqeError(f"{where}: `variants` must be [variants.NAME] tables")
    for name, table in variants.items():
        at = f"{where} [variants.{name}]"
        _check_label(name, at)
        if name.lower() in PRESETS or name.lower() in ALIASES:
            raise StqeError(f"{at}: a variant needs a name of its own, not the preset '{name}'")
        if not isinstance(table, dict) or not isinstance(table.get("algo"), str):
            raise StqeError(f'{at}: needs `algo = "PRESET"` (and any config fields)')
        try:
            algo = canonical(table["algo"])
        except StqeError as exc:
            raise StqeError(f"{at}: {exc}") from None
        if any(e[0] == name for e in entries):
            raise StqeError(f"{at}: the name '{name}' is already an algorithm's label")
        own = {k: v for k, v in table.items() if k != "algo"}
        entries.append((name, algo, check_overrides(own, at), at))
    return entries
