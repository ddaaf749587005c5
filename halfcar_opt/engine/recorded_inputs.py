"""A run driven by a recording of the spec's inputs (``simulate --inputs REC``).

Any input of the spec — a road height, a floor motion, a force, a signal — is taken from the
recording's column of the same name (rename columns with ``--inputs-map OLD=NEW``), linearly
interpolated between samples and held beyond the ends as ``fit model`` does
(:class:`~halfcar_opt.engine.excitation.SampledExcitation`).  A rate input ``NAME_dot`` (an
element's velocity across an input, e.g. a damped cushion to a moving floor) that the recording
lacks is the central-difference derivative of ``NAME`` at the samples (``numpy.gradient``, second
order inside, first order at the ends).  The run's time starts at 0 at the recording's first
sample; it starts at rest in static equilibrium under the inputs at that sample
(:meth:`~halfcar_opt.engine.model.Model.rest_state`), so a floor or road not at zero gives no step.
"""

from __future__ import annotations

import math

import numpy as np

from halfcar_opt.engine.dampers import DamperLaw
from halfcar_opt.engine.excitation import SampledExcitation
from halfcar_opt.engine.integrators import Simulator
from halfcar_opt.engine.model import Model
from halfcar_opt.engine.recording import Recording
from halfcar_opt.engine.system import ClosedLoop
from halfcar_opt.errors import UserError


def recorded_signals(model: Model, rec: Recording) -> dict[str, np.ndarray]:
    """Every input of ``model`` from the recording (rates by differentiation where missing)."""
    signals, missing = {}, []
    for name in model.inputs:
        base = name.removesuffix("_dot")
        if name in rec.channels:
            signals[name] = rec.channels[name]
        elif name.endswith("_dot") and base in rec.channels:
            signals[name] = np.gradient(rec.channels[base], rec.t)
        else:
            missing.append(name)
    if missing:
        raise UserError(f"{rec.source}: model '{model.name}' needs input(s) {missing}; the recording "
                        f"has {', '.join(rec.channels)} (rename columns with --inputs-map OLD=NEW)")
    return signals


def recorded_simulator(model: Model, p: np.ndarray, law: DamperLaw | None, rec: Recording,
                       dt: float, duration: float | None, integrator: str
                       ) -> tuple[Simulator, np.ndarray]:
    """The simulator of ``model`` driven by ``rec`` on a grid of step dt [s]; and its start state."""
    t_rec = rec.t - rec.t[0]
    span = float(t_rec[-1])
    duration = span if duration is None else duration
    if duration > span * (1 + 1e-9):
        raise UserError(f"{rec.source}: --duration {duration:g} s is longer than the recording "
                        f"({span:g} s)")
    if not (math.isfinite(dt) and 0 < dt < duration):
        raise UserError(f"--dt {dt:g} s must be > 0 and below the duration {duration:g} s")
    excitation = SampledExcitation(model, t_rec, recorded_signals(model, rec))
    t = np.arange(math.floor(duration / dt * (1 + 1e-12)) + 1) * dt
    x0 = model.rest_state(p, excitation.values(np.zeros(1), 0.0, p)[:, 0])
    return Simulator(ClosedLoop(model, law), excitation, t, integrator), x0
