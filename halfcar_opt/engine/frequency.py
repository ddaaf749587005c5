"""Frequency response of any output to any input, from the linearisation at static equilibrium.

The spec's linearisation ``x' = A x + B_u u + B_F F``, ``y = C x + D_u u + D_F F`` is closed
with each damper port's law linearised at v = 0 (its slope, ``F = c_i v_i``, ``v = P_v x + P_uv
u``), so

    H(s) = C_cl (s I - A_cl)^-1 b + d,   A_cl = A + B_F K P_v,  C_cl = C + D_F K P_v

for the input column b of ``B_u + B_F K P_uv`` (and the same for d).  An input with a rate
partner ``<name>_dot`` among the spec's inputs (tyre damping) is driven as ``(u, s u)``.
``H`` of a displacement output against a displacement input is the transmissibility.
:func:`road_response` drives every road input with one profile, the rear wheels a wheelbase / speed
later (``exp(-s L / V)``): the transmissibility from the road a half or full car sees; with
``side`` one track only.  :func:`two_track_psd` combines both tracks' responses with the
left/right coherence of a random road: the output PSD of a full car on two correlated tracks.  A
nonlinear law (the seed's polynomial) enters with its slope at 0: small-amplitude behaviour.

:class:`SineExcitation` drives one input with a sinusoid for the time-domain check
(:func:`steady_state_ratio`): the complex amplitude ratio fitted over whole periods after the
transient.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import casadi as ca
import numpy as np

from halfcar_opt.engine.dampers import DamperLaw
from halfcar_opt.engine.excitation import (
    Excitation,
    RoadExcitation,
    road_roles,
    track_width,
    wheelbase,
)
from halfcar_opt.engine.integrators import Simulator
from halfcar_opt.engine.model import Model
from halfcar_opt.engine.roads import HarmonicRoad, ISO8608Road
from halfcar_opt.engine.system import ClosedLoop
from halfcar_opt.engine.tracks import isotropic_coherence
from halfcar_opt.errors import UserError


def _port_gains(
    model: Model, laws: DamperLaw | Mapping[str, DamperLaw | None] | None
) -> np.ndarray:
    """Linear damping c_i = dF/dv at v = 0 [N s/m] per port (0 for ports without a law)."""
    loop = ClosedLoop(model, laws)
    return np.array(
        [float(law.slope(0.0)) if law is not None else 0.0 for law in loop.laws.values()]
    )


def closed_loop_matrices(
    model: Model, p: np.ndarray, laws: DamperLaw | Mapping[str, DamperLaw | None] | None
) -> dict[str, np.ndarray]:
    """A, B, C, D of the model closed with the laws' slopes at v = 0, at static equilibrium."""
    lin = model.linearize(p)
    K = np.diag(_port_gains(model, laws)) if model.nf else np.zeros((0, 0))
    Pv, Puv = lin["P"][1::2], lin["P_u"][1::2]
    return {
        "A": lin["A"] + lin["B_F"] @ K @ Pv,
        "B": lin["B_u"] + lin["B_F"] @ K @ Puv,
        "C": lin["C"] + lin["D_F"] @ K @ Pv,
        "D": lin["D_u"] + lin["D_F"] @ K @ Puv,
    }


def frequency_response(
    model: Model, p: np.ndarray, laws: Any, input_name: str, outputs: Sequence[str], f: np.ndarray
) -> np.ndarray:
    """H (len(outputs), len(f)) complex, output unit per input unit, at frequencies f [Hz]."""
    if input_name not in model.inputs:
        raise UserError(
            f"model '{model.name}' has no input '{input_name}' (inputs: {', '.join(model.inputs)})"
        )
    j = model.index("inputs", input_name)
    rate = f"{input_name}_dot"
    jr = model.index("inputs", rate) if rate in model.inputs else None

    def drive(s: complex) -> np.ndarray:
        u = np.zeros(model.nu, dtype=complex)
        u[j] = 1.0
        if jr is not None:
            u[jr] = s
        return u

    return _response(model, p, laws, drive, outputs, f)


def road_response(
    model: Model,
    p: np.ndarray,
    laws: Any,
    outputs: Sequence[str],
    f: np.ndarray,
    speed: float,
    side: str | None = None,
) -> np.ndarray:
    """H (len(outputs), len(f)) to one road profile w(x) driven at ``speed`` [m/s], per m of w.

    Every road input of the spec (:func:`~halfcar_opt.engine.excitation.road_roles`) sees w: the
    front ones w(V t), the rear ones w(V t - L), L the wheelbase, so their phasor is
    ``exp(-s L / V)``; a rate input ``_dot`` is ``s`` times its partner's.  ``side`` None: left
    and right wheels see the same profile (a single track); ``"left"`` / ``"right"``: only that
    track's wheels do, the other track is flat (inputs without a side, a half car's, are on the
    left track, as :class:`~halfcar_opt.engine.roads.TwoTrackRoad` drives them).
    """
    if side not in (None, "left", "right"):
        raise ValueError(f"side must be None, 'left' or 'right', got {side!r}")
    if not (math.isfinite(speed) and speed > 0):
        raise UserError(f"--speed must be a positive number of m/s, got {speed}")
    roles = road_roles(model)
    if not any(roles):
        raise UserError(f"model '{model.name}' has no road input (inputs: {model.inputs})")
    delay = float(wheelbase(model, p)) / speed

    def drive(s: complex) -> np.ndarray:
        u = np.zeros(model.nu, dtype=complex)
        for i, role in enumerate(roles):
            if role is not None and side in (None, role[2] or "left"):
                where, rate, _ = role
                u[i] = (s if rate else 1.0) * (np.exp(-s * delay) if where == "rear" else 1.0)
        return u

    return _response(model, p, laws, drive, outputs, f)


def two_track_psd(
    model: Model,
    p: np.ndarray,
    laws: Any,
    outputs: Sequence[str],
    f: np.ndarray,
    speed: float,
    road: ISO8608Road,
) -> np.ndarray:
    """One-sided PSD (len(outputs), len(f)) [output unit^2/Hz] of each output driven at ``speed``
    [m/s] over two random tracks of ``road``'s displacement PSD Gd(n) [m^3] with the coherence
    of :mod:`~halfcar_opt.engine.tracks` (the tracks the road's :func:`track_of` builds, a
    track width apart: ``road.track_width`` or the spec's ``track_width`` / ``b``):

        S_y(f) = G(f) (|H_L|^2 + |H_R|^2 + 2 rho(n) Re(H_L conj(H_R))),  n = f / V,  G = Gd(n) / V

    with H_L, H_R the responses to each track alone (:func:`road_response` with ``side``).  A
    single-track model (a half car) has H_R = 0: ``S_y = G |H|^2``.  The integral of S_y over a
    band is the expected output variance there (over the right track's random phases); the
    integral over the road's sub-bands is what its harmonic realisations give on average."""
    f = np.asarray(f, dtype=float)
    HL = road_response(model, p, laws, outputs, f, speed, side="left")
    HR = road_response(model, p, laws, outputs, f, speed, side="right")
    n = f / speed
    sides = {role[2] for role in road_roles(model) if role is not None}
    rho = np.zeros_like(n)  # one track (no right wheels): H_R = 0, the coherence is moot
    if "right" in sides:
        width = road.track_width or track_width(model, p)
        if width is None:
            raise UserError(
                f"model '{model.name}' has right wheels but no parameter track_width or b: give "
                "the road a track width (iso8608:CLASS:track=M)"
            )
        rho = isotropic_coherence(n, width)
    cross = 2.0 * rho * np.real(HL * np.conj(HR))
    return road.psd(n) / speed * (np.abs(HL) ** 2 + np.abs(HR) ** 2 + cross)


def _response(
    model: Model, p: np.ndarray, laws: Any, drive: Any, outputs: Sequence[str], f: np.ndarray
) -> np.ndarray:
    """C_cl (s I - A_cl)^-1 B_cl u(s) + D_cl u(s) for the input phasors ``drive(s)`` (nu,)."""
    missing = [o for o in outputs if o not in model.outputs]
    if missing:
        raise UserError(
            f"model '{model.name}' has no output(s) {missing} (outputs: {', '.join(model.outputs)})"
        )
    f = np.asarray(f, dtype=float)
    if not np.all(np.isfinite(f) & (f > 0)):
        raise UserError("frequencies must be finite numbers > 0 Hz")
    m = closed_loop_matrices(model, p, laws)
    rows = [model.index("outputs", o) for o in outputs]
    C, D = m["C"][rows], m["D"][rows]
    out = np.empty((len(rows), f.size), dtype=complex)
    eye = np.eye(model.nx)
    for k, fk in enumerate(f):
        s = 2j * math.pi * fk
        u = drive(s)
        out[:, k] = C @ np.linalg.solve(s * eye - m["A"], m["B"] @ u) + D @ u
    return out


class SineExcitation(Excitation):
    """One input ``amplitude sin(2 pi f t)`` (and its ``_dot`` partner the derivative), others 0."""

    def __init__(self, model: Model, input_name: str, frequency: float, amplitude: float):
        super().__init__(model)
        self.j = model.index("inputs", input_name)
        rate = f"{input_name}_dot"
        self.jr = model.index("inputs", rate) if rate in model.inputs else None
        self.w, self.a = 2 * math.pi * frequency, amplitude

    def _rows(self, t: Any, lib: Any) -> list:
        rows = [0 * t for _ in self.model.inputs]
        rows[self.j] = self.a * lib.sin(self.w * t)
        if self.jr is not None:
            rows[self.jr] = self.a * self.w * lib.cos(self.w * t)
        return rows

    def values(self, t: np.ndarray, speed: float, p: np.ndarray) -> np.ndarray:
        t = np.asarray(t, dtype=float)
        return np.stack(self._rows(t, np))

    def casadi(self, t: Any, speed: Any, p: Any) -> Any:
        return ca.vertcat(*self._rows(t, ca))


def steady_state_ratio(
    model: Model,
    p: np.ndarray,
    laws: Any,
    input_name: str,
    outputs: Sequence[str],
    frequency: float,
    amplitude: float = 1e-3,
    settle: float = 10.0,
    periods: int = 10,
    dt: float = 2e-4,
    speed: float | None = None,
) -> np.ndarray:
    """Complex output / input amplitude ratios (one per output) from an RK4 run in steady state.

    The run lasts ``settle`` s plus ``periods`` whole periods; each output over those periods is
    fitted by least squares with ``a sin + b cos + offset``: ratio = (a + i b) / amplitude.
    With ``speed`` [m/s] (``input_name`` ignored) the run drives the road inputs with one
    sinusoidal road profile ``amplitude sin(2 pi (f / V) x)`` (the check of :func:`road_response`).
    """
    period = 1.0 / frequency
    t_end = settle + periods * period
    t = np.arange(round(t_end / dt) + 1) * dt
    if speed is None:
        exc: Excitation = SineExcitation(model, input_name, frequency, amplitude)
    else:
        exc = RoadExcitation(model, HarmonicRoad([amplitude], [frequency / speed], [0.0]), p)
    sim = Simulator(ClosedLoop(model, laws), exc, t, "rk4")
    run = sim.run(p, speed, check_range=False)
    window = t >= t[-1] - periods * period - 1e-12
    w = 2 * math.pi * frequency
    basis = np.column_stack(
        [np.sin(w * t[window]), np.cos(w * t[window]), np.ones(int(window.sum()))]
    )
    Y = np.column_stack([run.channel(o)[window] for o in outputs])
    coef = np.linalg.lstsq(basis, Y, rcond=None)[0]
    return (coef[0] + 1j * coef[1]) / amplitude
