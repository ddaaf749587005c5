"""Inputs of a model along time: a road driven at a speed, or sampled signals (a recording).

Both give NumPy values on any time grid and CasADi expressions of a symbolic time, so the
adaptive integrator sees the road as a smooth function of time.  Road inputs are matched to
the model's input names: ``road``/``road_front``/``road_f*`` take w(V t), ``road_rear``/
``road_r*`` take w(V t - wheelbase) with wheelbase ``l_1 + l_2`` (or a parameter ``wheelbase``);
a name ending in ``_dot`` takes the time derivative.  Other inputs are zero.  Corner names
``road_<f|r><l|r>`` (the full car's ``road_fl`` ... ``road_rr``) also say the side: the right
wheels run the road's right track (:func:`~halfcar_opt.engine.tracks.track_of`: a second,
coherent profile for ISO 8608 roads, the same profile for the others) a track width away
(parameter ``track_width`` or ``b``, default values).  A time-based profile (a CSV of ``t, w``)
is the height under the front wheel at time t whatever the speed.
A recording that
lacks an input's rate ``<input>_dot`` (a driven point's velocity) gets it by differentiation.
"""

from __future__ import annotations

import re
from abc import ABC, abstractmethod
from typing import Any

import casadi as ca
import numpy as np

from halfcar_opt.engine.model import Model
from halfcar_opt.engine.roads import Road
from halfcar_opt.engine.tracks import track_of
from halfcar_opt.errors import UserError


class Excitation(ABC):
    """The model's input vector as a function of time [s] (and of forward speed, for roads)."""

    #: True when the inputs depend on the forward speed (a road): a run must be given one.
    needs_speed: bool = False

    def __init__(self, model: Model):
        self.model = model

    @abstractmethod
    def values(self, t: np.ndarray, speed: float, p: np.ndarray) -> np.ndarray:
        """Inputs (nu, len(t)) at times t."""

    @abstractmethod
    def casadi(self, t: Any, speed: Any, p: Any) -> Any:
        """Inputs as a CasADi column of a symbolic time, speed and parameter vector."""

    def symbolic_values(self, t: np.ndarray, speed: float, p: Any, p_value: np.ndarray) -> Any:
        """Inputs (nu, len(t)) on a grid as an expression of symbolic parameters ``p``.

        By default the inputs do not depend on the parameters: their values at ``p_value``.
        """
        return ca.DM(self.values(t, speed, p_value))


def wheelbase(model: Model, p: Any) -> Any:
    """Distance front to rear axle [m] from the parameters (``wheelbase`` or ``l_1 + l_2``), else 0."""
    names = model.param_names
    if "wheelbase" in names:
        return p[names.index("wheelbase")]
    if "l_1" in names and "l_2" in names:
        return p[names.index("l_1")] + p[names.index("l_2")]
    return 0


def track_width(model: Model, p: Any) -> float | None:
    """Distance between the left and right wheels [m] (parameter ``track_width`` or ``b``), else None."""
    for name in ("track_width", "b"):
        if name in model.param_names:
            return float(p[model.param_names.index(name)])
    return None


def _road_role(name: str) -> tuple[str, bool, str] | None:
    """('front'|'rear', is_rate, 'left'|'right'|'') for a road input name, None for other inputs."""
    rate = name.endswith("_dot")
    base = name[:-4] if rate else name
    corner = re.fullmatch(r"road_([fr])([lr])", base)
    side = ("left" if corner.group(2) == "l" else "right") if corner else ""
    if base == "road" or base.startswith("road_f"):
        return "front", rate, side
    if base.startswith("road_r"):
        return "rear", rate, side
    return None


def road_roles(model: Model) -> list[tuple[str, bool, str] | None]:
    """Per input: ('front'|'rear', is_rate, 'left'|'right'|'') for road inputs, None for others."""
    return [_road_role(n) for n in model.inputs]


class RoadExcitation(Excitation):
    """A road profile driven over at constant forward speed [m/s], starting at x = 0 at t = 0."""

    needs_speed = True

    def __init__(self, model: Model, road: Road, p: np.ndarray | None = None):
        """``p``: the run's parameters, whose track width (``track_width`` or ``b``) sets the
        coherence of a second ISO track (None: the spec's defaults)."""
        super().__init__(model)
        self.road = road
        self.roles = road_roles(model)
        if not any(self.roles):
            raise UserError(
                f"model '{model.name}' has no road input (inputs: {model.inputs}); "
                "give a recording of its inputs instead"
            )
        width = track_width(model, model.param_defaults if p is None else p)
        sides = {role[2] for role in self.roles if role is not None and role[2]}
        if (
            "right" in sides
            and width is None
            and getattr(road, "track_width", None) is None
            and road is not track_of(road, "right", 1.0)
        ):
            raise UserError(
                f"model '{model.name}' has right wheels but no parameter track_width "
                "or b: give the track width in the road text, e.g. iso8608:C:track=1.5"
            )
        self.tracks = {side: track_of(road, side, width or 0.0) for side in sides | {"left"}}
        self.tracks[""] = road
        self.time_based = bool(getattr(road, "time_based", False))

    def _signal(self, t: Any, speed: Any, p: Any, lib: Any) -> list:
        out = []
        for role in self.roles:
            if role is None:
                out.append(0 * t)
                continue
            where, rate, side = role
            road = self.tracks[side]
            x = speed * t - (wheelbase(self.model, p) if where == "rear" else 0)
            if self.time_based:  # the profile is w(t) under the front wheel: d/dt needs no V
                out.append(road.slope(x / speed, lib) if rate else road.height(x / speed, lib))
            else:
                out.append(speed * road.slope(x, lib) if rate else road.height(x, lib))
        return out

    def values(self, t: np.ndarray, speed: float, p: np.ndarray) -> np.ndarray:
        if not speed > 0:
            raise UserError(f"speed must be > 0 m/s, got {speed}")
        t = np.asarray(t, dtype=float)
        return np.stack(
            [
                np.broadcast_to(np.asarray(v, dtype=float), t.shape)
                for v in self._signal(t, speed, p, np)
            ]
        )

    def casadi(self, t: Any, speed: Any, p: Any) -> Any:
        return ca.vertcat(*self._signal(t, speed, p, ca))

    def symbolic_values(self, t: np.ndarray, speed: float, p: Any, p_value: np.ndarray) -> Any:
        row = ca.DM(np.asarray(t, dtype=float)[None, :])
        return ca.vertcat(*(v + ca.DM.zeros(*row.shape) for v in self._signal(row, speed, p, ca)))


def _rates(model: Model, t: np.ndarray, signals: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Rates ``<input>_dot`` the model needs and the record lacks, differentiated from ``<input>``
    (central differences, one-sided at the ends) [unit/s]."""
    return {
        n: np.gradient(np.asarray(signals[n[:-4]], dtype=float), np.asarray(t, dtype=float))
        for n in model.inputs
        if n.endswith("_dot") and n not in signals and n[:-4] in signals
    }


class SampledExcitation(Excitation):
    """Inputs given as samples (a recording), linearly interpolated, held beyond the ends."""

    #: the recording's file, when the samples came from one (a scenario's source)
    path: str | None = None

    def __init__(self, model: Model, t: np.ndarray, signals: dict[str, np.ndarray]):
        super().__init__(model)
        signals = {**_rates(model, t, signals), **signals}
        missing = [n for n in model.inputs if n not in signals]
        if missing:
            raise UserError(
                f"model '{model.name}' needs input(s) {missing}; the recording has "
                f"{sorted(signals)}"
            )
        self.t = np.asarray(t, dtype=float)
        self.U = np.stack([np.asarray(signals[n], dtype=float) for n in model.inputs])
        self._interp = [
            ca.interpolant(f"u_{n}", "linear", [self.t], self.U[i])
            for i, n in enumerate(model.inputs)
        ]

    def values(self, t: np.ndarray, speed: float, p: np.ndarray) -> np.ndarray:
        t = np.asarray(t, dtype=float)
        return np.stack([np.interp(t, self.t, row) for row in self.U])

    def casadi(self, t: Any, speed: Any, p: Any) -> Any:
        tc = ca.fmin(ca.fmax(t, self.t[0]), self.t[-1])
        return ca.vertcat(*(f(tc) for f in self._interp))


def recorded_excitation(
    model: Model, path: str, rename: str | None = None, warn: bool = True
) -> SampledExcitation:
    """The model's inputs from a recording file (any format of :mod:`.formats`, ``rename`` as
    ``--map``), as ``simulate --inputs`` reads it; ``warn``: pass on the reader's notes."""
    import warnings

    from halfcar_opt.engine.recording import parse_map, read_recording

    rec = read_recording(path, rename=parse_map(rename) if rename else None)
    if warn:
        for note in rec.notes:  # e.g. how a multi-rate MDF4 file was resampled
            warnings.warn(note, stacklevel=3)
    exc = SampledExcitation(
        model, rec.t, {n: rec.channels[n] for n in model.inputs if n in rec.channels}
    )
    exc.path = str(path)
    return exc


def source_excitation(
    model: Model, source: Road | SampledExcitation, p: np.ndarray | None = None
) -> Excitation:
    """The excitation of a scenario's source: a road driven over (track width from ``p``), or a
    recording's inputs as they are."""
    return source if isinstance(source, Excitation) else RoadExcitation(model, source, p)
