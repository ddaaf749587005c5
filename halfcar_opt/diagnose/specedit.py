"""Spec augmentation as data: read a spec's TOML into dicts, edit, write TOML text, derive it.

Augmented specs go through the same reader, Lagrange derivation and code generation as any
user spec (:func:`halfcar_opt.engine.model.load_model` on a written file); nothing is patched by hand.
"""

from __future__ import annotations

import copy
import hashlib
import json
import math
import tomllib
from pathlib import Path
from typing import Any

from derive.spec import resolve_spec_path
from halfcar_opt.engine.model import Model, cache_dir, load_model
from halfcar_opt.errors import UserError

#: Tables whose entries are written as ``[table.entry]`` sections (the rest as inline tables).
_SECTION_TABLES = ("bodies", "elements")
_ORDER = ("model", "parameters", "coordinates", "inputs", "points", "bodies", "gravity",
          "elements", "outputs")


def read_spec_data(spec: str | Path) -> tuple[dict[str, Any], Path]:
    """The spec's TOML as nested dicts, and its path."""
    from derive.errors import SpecError

    try:
        path = resolve_spec_path(spec)
    except SpecError as exc:
        raise UserError(str(exc)) from None
    try:
        return tomllib.loads(path.read_text(encoding="utf-8")), path
    except tomllib.TOMLDecodeError as exc:
        raise UserError(f"{path}: TOML syntax error: {exc}") from None


def _value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            raise ValueError(f"cannot write non-finite number {v} to a spec")
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=False)
    if isinstance(v, list):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{k} = {_value(x)}" for k, x in v.items()) + " }"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def to_toml(data: dict[str, Any], header: str = "") -> str:
    """TOML text for spec data (the subset the spec format uses)."""
    lines = [f"# {h}" for h in header.splitlines()] if header else []
    keys = [k for k in _ORDER if k in data] + [k for k in data if k not in _ORDER]
    for key in keys:
        table = data[key]
        if key in _SECTION_TABLES:
            for name, entry in table.items():
                lines += ["", f"[{key}.{name}]"]
                lines += [f"{k} = {_value(v)}" for k, v in entry.items()]
        else:
            lines += ["", f"[{key}]"]
            lines += [f"{k} = {_value(v)}" for k, v in table.items()]
    return "\n".join(lines) + "\n"


def write_spec(data: dict[str, Any], header: str = "", folder: Path | None = None) -> Path:
    """Write spec data to a content-addressed file in the cache (or ``folder``); returns the path."""
    text = to_toml(data, header)
    digest = hashlib.sha256(text.encode()).hexdigest()[:16]
    out = folder or cache_dir() / "diagnose_specs"
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"{data['model']['name']}_{digest}.toml"
    if not path.exists():
        path.write_text(text, encoding="utf-8")
    return path


def model_of(data: dict[str, Any], header: str = "") -> tuple[Model, Path]:
    """Derive (cached) and load the model of spec data."""
    path = write_spec(data, header)
    return load_model(path), path


def clone(data: dict[str, Any]) -> dict[str, Any]:
    """A deep copy to edit."""
    return copy.deepcopy(data)


def add_parameter(data: dict[str, Any], name: str, value: float, unit: str, description: str,
                  bounds: tuple[float, float] | None = None) -> None:
    """Add a parameter (UserError if the name is taken)."""
    params = data.setdefault("parameters", {})
    if name in params:
        raise UserError(f"spec already has a parameter '{name}'")
    entry: dict[str, Any] = {"value": float(value), "unit": unit, "description": description}
    if bounds is not None:
        entry["bounds"] = [float(bounds[0]), float(bounds[1])]
    params[name] = entry


def two_point_elements(data: dict[str, Any], etype: str) -> list[str]:
    """Names of the spec's elements of type ``etype`` (spring, damper, tyre), in order."""
    return [n for n, e in data.get("elements", {}).items() if e.get("type") == etype]
