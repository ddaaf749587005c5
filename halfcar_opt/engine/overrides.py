"""A spec and its parameter overrides as the command line gives them (``--spec``, ``--param``).

Shared by every command that takes a spec other than ``simulate``'s run description, so a
quarter car, the full car or a user's spec is loaded, overridden and bounds-checked one way.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from halfcar_opt.engine.model import Model, load_model
from halfcar_opt.engine.scenario import check_bounds
from halfcar_opt.errors import UserError


def parse_param_items(items: Sequence[str]) -> dict[str, float]:
    """``NAME=VALUE`` strings to a dict; a clear UserError naming the bad item."""
    out: dict[str, float] = {}
    for item in items:
        name, eq, value = item.partition("=")
        if not eq:
            raise UserError(f"--param expects NAME=VALUE, got '{item}'")
        try:
            out[name.strip()] = float(value)
        except ValueError:
            raise UserError(f"--param expects NAME=VALUE with a number, got '{item}'") from None
    return out


def model_and_params(spec: str, items: Sequence[str] = ()) -> tuple[Model, np.ndarray]:
    """The model of ``spec`` (shipped name or path) and its parameter vector with overrides."""
    model = load_model(spec)
    overrides = parse_param_items(items)
    p = model.params(overrides)
    check_bounds(model, overrides)
    return model, p
