"""Result files people and programs can parse: one JSON writer and one CSV writer for every command.

* JSON (:func:`write_json`): every document carries ``schema_version`` (:data:`SCHEMA_VERSION`) and
  ``command``, and validates against ``halfcar_opt/schemas/<command>.schema.json`` (shipped with the
  package, :func:`schema`).  NaN and infinities are written as ``null`` (JSON has no NaN); NumPy
  scalars and arrays, tuples and paths become plain JSON values.
* CSV (:func:`write_csv`): headers carry units as ``name [unit]`` (``[-]`` for dimensionless
  numbers, no brackets for text columns); the readers accept headers with or without ``[unit]``
  (:func:`halfcar_opt.engine.formats.split_unit`; :func:`join_unit` writes them).  See docs/results.md.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from halfcar_opt.errors import UserError
from halfcar_opt.outputs import atomic_file, write_text

if TYPE_CHECKING:
    import pandas as pd

#: Version of the JSON result documents; raised when a field changes meaning or is removed.
SCHEMA_VERSION = 1


def jsonable(obj: Any) -> Any:
    """``obj`` as plain JSON values: non-finite floats -> None, NumPy -> Python, tuples -> lists."""
    if isinstance(obj, bool | str) or obj is None:
        return obj
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, int | np.integer):
        return int(obj)
    if isinstance(obj, float | np.floating):
        value = float(obj)
        return value if math.isfinite(value) else None
    if isinstance(obj, Mapping):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, np.ndarray):
        return jsonable(obj.tolist())
    if isinstance(obj, list | tuple | set):
        return [jsonable(v) for v in obj]
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"cannot write {type(obj).__name__} to a JSON result")


def document(command: str, data: Mapping[str, Any]) -> dict[str, Any]:
    """The JSON result of ``command`` (e.g. ``"fit model"``): version and command first, then ``data``."""
    return {
        "schema_version": SCHEMA_VERSION,
        "command": command,
        **jsonable({k: v for k, v in data.items() if k not in ("schema_version", "command")}),
    }


def dumps(command: str, data: Mapping[str, Any]) -> str:
    """:func:`document` as indented JSON text (strict: no NaN)."""
    return json.dumps(document(command, data), indent=2, allow_nan=False) + "\n"


def write_json(path: str | Path, command: str, data: Mapping[str, Any]) -> Path:
    """Write the JSON result of ``command`` to ``path`` atomically (:func:`halfcar_opt.outputs.write_text`);
    UserError if it cannot be written."""
    text = dumps(command, data)
    try:
        return write_text(path, text)
    except OSError as exc:
        raise UserError(f"{path}: cannot write the JSON file ({exc.strerror})") from None


def schema_name(command: str) -> str:
    """The schema file of ``command``: ``"fit model"`` -> ``fit_model.schema.json``."""
    return command.replace(" ", "_").replace("-", "_") + ".schema.json"


def schema(command: str) -> dict[str, Any]:
    """The JSON Schema (draft 2020-12) of ``command``'s result, from the package data."""
    text = (
        resources.files("halfcar_opt")
        .joinpath("schemas", schema_name(command))
        .read_text(encoding="utf-8")
    )
    return json.loads(text)


def validate(doc: Mapping[str, Any]) -> None:
    """Check a result document against its command's schema (needs ``jsonschema``, the ``test`` extra);
    raises ``jsonschema.ValidationError`` naming the offending field."""
    import jsonschema

    jsonschema.validate(doc, schema(str(doc["command"])), cls=jsonschema.Draft202012Validator)


def join_unit(name: str, unit: str | None) -> str:
    """``name [unit]``; ``unit=""`` is dimensionless (``[-]``), ``None`` a text or boolean column (no brackets)."""
    if unit is None:
        return name
    return f"{name} [{unit or '-'}]"


def write_csv(
    path: str | Path,
    frame: pd.DataFrame,
    units: Mapping[str, str | None],
    float_format: str = "%.10g",
) -> Path:
    """Write ``frame`` with ``name [unit]`` headers, atomically; every column needs an entry in ``units``."""
    missing = [c for c in frame.columns if c not in units]
    if missing:
        raise KeyError(
            f"no unit for CSV column(s) {missing}"
        )  # a bug in the caller, not user input
    path = Path(path)
    out = frame.rename(columns={c: join_unit(str(c), units[c]) for c in frame.columns})
    try:
        with atomic_file(path) as tmp:
            out.to_csv(tmp, index=False, float_format=float_format)
    except OSError as exc:
        raise UserError(f"{path}: cannot write the CSV file ({exc.strerror})") from None
    return path
