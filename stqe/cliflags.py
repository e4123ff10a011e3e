"""Config fields as command-line flags: one ``--name`` per field of the config dataclasses
(stqe/config.py), typed from the field's annotation, documented from its ``help`` metadata.
Used by ``stqe train`` (cli.py) and ``stqe sweep`` (experiments/sweep.py); torch-free.
"""

from __future__ import annotations

import argparse
import dataclasses
from typing import Any


def _none_or(conv: Any) -> Any:
    """``conv``, but "none" and "auto" read as None (fields typed ``X | None``)."""

    def parse(text: str) -> Any:
        return None if text.lower() in ("none", "auto") else conv(text)

    parse.__name__ = conv.__name__
    return parse


def add_field(group: argparse._ArgumentGroup, f: dataclasses.Field[Any], default: Any) -> None:
    """Add the flag of config field ``f`` to ``group``; ``default`` is shown in ``--help``
    (the flag's own default is "not given", so the preset's value stays)."""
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
