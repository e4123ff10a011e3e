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

The grid and its checks are :mod:`stqe.experiments.grid`, the TOML tables
:mod:`stqe.experiments.spec_toml`; their public names are importable from here too.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

from stqe.config import field_sections
from stqe.errors import StqeError
from stqe.experiments.grid import BACKENDS as BACKENDS
from stqe.experiments.grid import GRID_FIELDS as GRID_FIELDS
from stqe.experiments.grid import MAX_RUNS as MAX_RUNS
from stqe.experiments.grid import Phase as Phase
from stqe.experiments.grid import RunSpec as RunSpec
from stqe.experiments.grid import SweepSpec, build
from stqe.experiments.grid import check_overrides as check_overrides
from stqe.experiments.grid import parse_seeds as parse_seeds
from stqe.experiments.grid import run_dir_name as run_dir_name
from stqe.experiments.spec_toml import PHASE_KEYS as PHASE_KEYS
from stqe.experiments.spec_toml import TOML_KEYS, read_toml, toml_entries, toml_phases, toml_reuse
from stqe.presets import canonical
from stqe.rundir import env_component as sanitize  # noqa: F401  (a sweep's name for it)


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
    data = read_toml(path)
    where = str(path)
    fields = field_sections()
    for key in data:
        if key not in TOML_KEYS:
            hint = " (config fields go under [overrides])" if key in fields else ""
            raise StqeError(f"{where}: unknown key '{key}'{hint}; allowed: {', '.join(TOML_KEYS)}")
    entries = toml_entries(data, where)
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
    phases = toml_phases(data, where)
    reuse = toml_reuse(data, where)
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
