"""A run as a user describes it: spec, road, speed, damper, duration, output step, integrator.

:func:`build_simulator` validates those choices (clear errors for bad values) and builds
the :class:`~halfcar_opt.engine.integrators.Simulator` once; :func:`simulate` runs it to a
DataFrame and :func:`sensitivity` differentiates a metric of it with respect to spec parameters
and damper-law coefficients. The defaults are those of ``simulate`` (``docs/simulate.md``);
the speed has none: it is required.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from halfcar_opt.engine.dampers import DamperLaw, is_passive, load_law
from halfcar_opt.engine.excitation import (
    RoadExcitation,
    SampledExcitation,
    recorded_excitation,
    road_roles,
    wheelbase,
)
from halfcar_opt.engine.integrators import Simulator, rms_metric
from halfcar_opt.engine.model import Model, load_model
from halfcar_opt.engine.roads import BumpRoad, Road, parse_road
from halfcar_opt.engine.sensitivity import Metric
from halfcar_opt.engine.sensitivity import sensitivity as run_sensitivity
from halfcar_opt.engine.system import ClosedLoop
from halfcar_opt.errors import UserError
from halfcar_opt.limits import check_magnitude, check_samples

if TYPE_CHECKING:
    import pandas as pd

DEFAULT_DT = 1e-3
DEFAULT_DURATION = 10.0
SETTLE_AFTER_BUMP = 3.0
# The seed study's RMS-against-speed sweep: speeds [m/s] and run length [s] on the irregular
# road.  Here, not in halfcar_opt.paper, because the paper study and the engine benchmark share it.
SWEEP_SPEEDS = tuple(float(v) for v in np.arange(5.0, 30.0 + 1e-9, 1.0))
IRREGULAR_DURATION = 13.0


@dataclass(kw_only=True)
class Scenario:
    """What to simulate; units SI.

    ``speed`` [m/s] forward speed (required: no default for a physical quantity); ``spec`` a
    shipped spec name or a ``.toml`` path; ``road`` as ``--road`` (``bump``, ``sine``,
    ``iso8608:C``, a CSV path) with ``road_options`` (``bump_height``, ``bump_width``,
    ``bump_position`` [m], ``phases``, ``seed``); ``damper`` a preset (``paper``, ``linear``, ``none``;
    None: :func:`damper_for`'s rule, ``paper`` on a car) or a
    law TOML path; ``duration`` [s] (None: bump until the rear wheel has passed it + 3 s, other
    roads 10 s); ``dt`` output step [s]; ``integrator`` ``cvodes`` | ``rk4`` | ``dp5`` | ``rk45`` | ``rk``;
    ``params`` spec-parameter overrides by name.
    """

    speed: float
    spec: str = "halfcar"
    road: str = "bump"
    damper: str | None = None
    duration: float | None = None
    dt: float = DEFAULT_DT
    integrator: str = "cvodes"
    road_options: dict = field(default_factory=dict)
    params: dict[str, float] = field(default_factory=dict)
    #: a recording (CSV) of the model's inputs to run on instead of a road: its time base is the run's
    inputs: str | None = None
    #: state entries by name (a free coordinate's start, an internal state) over the rest state
    initial: dict[str, float] = field(default_factory=dict)


#: A scenario item ``inputs:FILE`` takes the model's inputs from a recording instead of a road.
RECORDING_PREFIX = "inputs:"


def parse_source(model: Model, text: str, rename: str | None = None) -> Road | SampledExcitation:
    """A scenario's inputs from its text: ``inputs:FILE`` (a recording of the model's inputs, as
    ``simulate --inputs FILE``; ``rename`` as ``--map``) or a road text (:func:`parse_road`)."""
    if text.strip().startswith(RECORDING_PREFIX):
        path = text.strip()[len(RECORDING_PREFIX) :]
        if not path:
            raise UserError(f"scenario '{text}': expected inputs:FILE, a recording of the inputs")
        return recorded_excitation(model, path, rename)
    return parse_road(text)


def default_duration(road: Road, speed: float, model: Model, p: np.ndarray) -> float:
    """Bump: until the rear wheel has passed it plus 3 s to settle; other roads: 10 s."""
    if isinstance(road, BumpRoad):
        far_edge = road.bump_position + road.bump_width * 2
        return (far_edge + float(wheelbase(model, p))) / speed + SETTLE_AFTER_BUMP
    return DEFAULT_DURATION


def check_numbers(speed: float, dt: float, duration: float | None) -> None:
    """Speed [m/s], output step [s] and duration [s] must be positive, dt < duration."""
    if not (math.isfinite(speed) and speed > 0):
        raise UserError(f"--speed must be a positive number of m/s, got {speed}")
    check_magnitude(speed, "--speed", "m/s")
    if not (math.isfinite(dt) and dt > 0):
        raise UserError(f"--dt must be a positive number of seconds, got {dt}")
    if duration is not None:
        if not (math.isfinite(duration) and duration > 0):
            raise UserError(f"--duration must be a positive number of seconds, got {duration}")
        if dt >= duration:
            raise UserError(f"--dt ({dt} s) must be smaller than the duration ({duration} s)")


def check_bounds(model: Model, overrides: dict[str, float]) -> None:
    """Overridden parameters must lie inside the spec's bounds (where it gives them)."""
    for name, value in overrides.items():
        bounds = model.param_bounds[model.index("params", name)]
        if bounds is not None and not bounds[0] <= value <= bounds[1]:
            unit = model.param_units[model.index("params", name)]
            raise UserError(
                f"--param {name}={value:g}: outside the spec's bounds [{bounds[0]:g}, {bounds[1]:g}] "
                f"{unit} ({model.spec_path.name})"
            )


def damper_for(model: Model, damper: str | None, car_default: str = "paper") -> str:
    """The damper law of a run (docs/dampers.md, *No silent default*): ``damper`` when given,
    else ``car_default`` (a car's damper) on a road vehicle (a spec with road inputs) or a spec
    without damper ports; any other spec with damper ports (a seat, a rig) is a UserError naming
    them: a car's damper there would be a silent physical choice."""
    if damper is not None:
        return damper
    ports = [n for n, kind in zip(model.ports, model.port_types, strict=True) if kind == "damper"]
    if not ports or any(road_roles(model)):
        return car_default
    raise UserError(
        f"spec '{model.name}' has damper port(s) {', '.join(ports)} and is not a road vehicle, "
        "so no damper law is assumed: give --damper none (zero force), linear, paper (the seed's "
        "car damper) or a damper-law TOML file"
    )


def build_simulator(sc: Scenario) -> tuple[Simulator, np.ndarray, DamperLaw]:
    """Validate ``sc`` and build its simulator; returns (simulator, parameters, damper law).

    With ``sc.inputs`` the recording (any format of :mod:`.formats`; ``road_options["rename"]``, the
    ``--map``, renames its channels) drives the model instead of the road."""
    check_numbers(sc.speed, sc.dt, sc.duration)
    model = load_model(sc.spec)
    p = model.params(sc.params)
    check_bounds(model, sc.params)
    if sc.road_options.get("phases") is not None and sc.road.strip().lower() != "sine":
        raise UserError(f"--phases applies to the sine road only, not to '{sc.road}'")
    road_options = dict(sc.road_options)
    rename = road_options.pop("rename", None) if sc.inputs is not None else None
    road = parse_road(sc.road, **road_options)
    law = load_law(damper_for(model, sc.damper))
    lo, hi = law.velocity_range
    v = np.linspace(max(lo, -2.0), min(hi, 2.0), 401)
    if not is_passive(law, v):
        warnings.warn(
            f"damper law '{law.name}' is not passive inside its valid range: F v < 0 at "
            f"{np.sum(law.force(v) * v < 0)} of {v.size} velocities in [{v[0]:g}, {v[-1]:g}] m/s "
            "(it injects energy)",
            stacklevel=2,
        )
    system = ClosedLoop(model, law)
    if sc.inputs is not None:
        exc = recorded_excitation(model, sc.inputs, rename)
        return Simulator(system, exc, exc.t, sc.integrator), p, law
    duration = (
        sc.duration if sc.duration is not None else default_duration(road, sc.speed, model, p)
    )
    check_numbers(sc.speed, sc.dt, duration)
    what = (
        f"--duration {duration:g} s"
        if sc.duration is not None
        else f"the default duration {duration:g} s (for road '{sc.road}' at {sc.speed:g} m/s)"
    )
    check_samples(
        duration / sc.dt + 1,
        1 + model.nx + model.nu + 2 * model.nf + len(model.outputs),
        f"{what} at --dt {sc.dt:g} s",
    )
    n = round(duration / sc.dt)
    t = np.arange(n + 1) * sc.dt
    sim = Simulator(system, RoadExcitation(model, road, p), t, sc.integrator)
    return sim, p, law


def start_state(sim: Simulator, p: np.ndarray, sc: Scenario) -> np.ndarray:
    """The run's initial state: at rest (static equilibrium; under the first input sample for a
    recording of inputs), with the entries ``sc.initial`` names set (a free coordinate, a rate,
    an internal state) [SI]."""
    m = sim.model
    if sc.inputs is not None:
        x0 = m.rest_state(p, sim.excitation.values(sim.t[:1], sc.speed, p)[:, 0])
    else:
        x0 = m.x_equilibrium(p)
    for name, value in sc.initial.items():
        x0[m.index("states", name)] = value
    return x0


def simulate(sc: Scenario) -> pd.DataFrame:
    """Run ``sc``: column ``t`` [s] then every output channel; ``attrs["units"]`` maps column -> unit.

    The same run (and numbers) as ``python -m halfcar_opt simulate`` with the same options.
    """
    sim, p, _ = build_simulator(sc)
    return sim.run(p, speed=sc.speed, x0=start_state(sim, p, sc)).frame()


def sensitivity(
    sc: Scenario, wrt: Sequence[str], metric: str | Metric = "body_acc", mode: str = "forward"
) -> tuple[float, dict[str, float]]:
    """``metric`` of the run and its exact gradient: {name: d metric / d name} over ``wrt``.

    ``metric``: a channel name (its RMS over the run, in the channel's unit) or a function of the
    channels Y (CasADi MX, ny x N+1) to a scalar. ``wrt``: spec parameters (``M``, ``k_t``, ...)
    and/or coefficients of the damper law (``a_1`` ... ``a_8`` of a polynomial, ``c`` of a linear
    law; see :mod:`halfcar_opt.engine.sensitivity`). ``mode``: ``forward`` or ``adjoint``.
    """
    sim, p, _ = build_simulator(sc)
    fun = rms_metric(sim.model, metric) if isinstance(metric, str) else metric
    value, grad = run_sensitivity(sim, fun, p, list(wrt), sc.speed, mode)
    return value, dict(zip(wrt, (float(g) for g in grad), strict=True))
