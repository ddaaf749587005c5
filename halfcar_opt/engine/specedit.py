"""Spec augmentation as data: read a spec's TOML into dicts, edit, write it (:mod:`derive.spec_writer`), derive it.

Augmented specs go through the same reader, Lagrange derivation and code generation as any
user spec (:func:`halfcar_opt.engine.model.load_model` on a written file); nothing is patched by hand.
Used by ``diagnose`` (candidate effects) and ``optimize suspension`` (a parameter per element).
"""

from __future__ import annotations

import copy
import hashlib
import tomllib
from pathlib import Path
from typing import Any

from derive.spec import resolve_spec_path
from derive.spec_writer import spec_to_toml
from halfcar_opt.engine.model import Model, load_model
from halfcar_opt.errors import UserError
from halfcar_opt.outputs import cache_dir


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


def write_spec(data: dict[str, Any], header: str = "", folder: Path | None = None) -> Path:
    """Write spec data to a content-addressed file in the cache (or ``folder``); returns the path."""
    text = spec_to_toml(data, header)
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


def add_parameter(
    data: dict[str, Any],
    name: str,
    value: float,
    unit: str,
    description: str,
    bounds: tuple[float, float] | None = None,
) -> None:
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
