"""TOML text for spec data and other flat tables: the writer next to the reader :mod:`derive.spec`.

``spec_to_toml(data)`` of the nested dicts ``tomllib`` reads from a spec gives a file that
:func:`derive.spec.load_spec` reads back as the same spec.  Only the TOML subset the project's
files use is written: booleans, integers, floats, strings, arrays and inline tables, with the
spec's ``bodies`` and ``elements`` entries as ``[table.entry]`` sections.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from typing import Any

#: Tables whose entries are written as ``[table.entry]`` sections (the rest as inline tables).
SECTION_TABLES = ("bodies", "elements")
#: Top-level tables of the spec format, in order; the reader (``derive.spec``) accepts exactly these.
TABLES = (
    "model",
    "parameters",
    "coordinates",
    "inputs",
    "points",
    "bodies",
    "gravity",
    "elements",
    "outputs",
)


def toml_value(value: Any, *, finite: bool = False) -> str:
    """One TOML value; ``finite``: refuse NaN and infinities (ValueError) instead of writing them."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if not math.isfinite(value):
            if finite:
                raise ValueError(f"cannot write non-finite number {value} to a spec")
            return "nan" if math.isnan(value) else ("inf" if value > 0 else "-inf")
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value, ensure_ascii=False)  # a JSON string is a TOML basic string
    if isinstance(value, list | tuple):
        return "[" + ", ".join(toml_value(x, finite=finite) for x in value) + "]"
    if isinstance(value, Mapping):
        return (
            "{ "
            + ", ".join(f"{k} = {toml_value(x, finite=finite)}" for k, x in value.items())
            + " }"
        )
    raise TypeError(f"cannot write {type(value).__name__} to TOML: {value!r}")


def toml_table(table: Mapping[str, Any], *, finite: bool = False) -> str:
    """The ``key = value`` lines of one table (no header), each ending in a newline."""
    return "".join(f"{key} = {toml_value(value, finite=finite)}\n" for key, value in table.items())


def spec_to_toml(data: Mapping[str, Any], header: str = "") -> str:
    """TOML text of spec data (numbers must be finite); ``header`` becomes ``#`` comment lines."""
    lines = [f"# {h}" for h in header.splitlines()] if header else []
    keys = [k for k in TABLES if k in data] + [k for k in data if k not in TABLES]
    for key in keys:
        table = data[key]
        if key in SECTION_TABLES:
            for name, entry in table.items():
                lines += ["", f"[{key}.{name}]", toml_table(entry, finite=True).rstrip("\n")]
        else:
            lines += ["", f"[{key}]", toml_table(table, finite=True).rstrip("\n")]
    return "\n".join(lines) + "\n"
