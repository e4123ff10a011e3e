"""A TOML sweep file (schema: docs/sweep.md): reading it, and checking its tables.

:func:`stqe.experiments.spec.load_toml` puts the pieces together into a sweep spec.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

from stqe.errors import StqeError
from stqe.experiments.grid import Phase, check_label, check_overrides, parse_seeds, str_list
from stqe.presets import ALIASES, PRESETS, canonical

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


def read_toml(path: Path) -> dict[str, Any]:
    """The file's tables; one line naming the file if it is unreadable, not UTF-8 or not TOML."""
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


def toml_phases(data: dict[str, Any], where: str) -> list[Phase]:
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
            envs = frozenset(str_list(table["envs"], "envs", at))
            if isinstance(grid_envs, list):
                extra = sorted(envs - set(grid_envs))
                if extra:
                    raise StqeError(f"{at}: env '{extra[0]}' is not in the file's `envs`")
        seeds = frozenset(parse_seeds(table["seeds"], f"{at}: seeds")) if "seeds" in table else None
        phases.append(Phase(envs, seeds))
    return phases


def toml_reuse(data: dict[str, Any], where: str) -> list[Path]:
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


def toml_entries(data: dict[str, Any], where: str) -> list[tuple[str, str, dict[str, Any], str]]:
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
        check_label(name, at)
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
