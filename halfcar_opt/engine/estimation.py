"""Grey-box output-error estimation of spec parameters from a recording (``fit model``).

The model is simulated with the recording's inputs (:class:`SampledExcitation`, linear
interpolation) by classical RK4 at the sampling interval (``substeps`` steps per sample), and
the chosen parameters ``theta`` and the unknown initial state are estimated by minimising the
weighted output error ``sum_j sum_ch ((y_meas - y_model) / sigma_ch)^2`` over the training window.

Numerics (multiple shooting, Bock's condensed Gauss-Newton):

* the window is cut into ``M`` intervals of ``K`` samples; each interval starts from its own
  node state ``s_i`` and is integrated by one CasADi SX Function (``K * substeps`` RK4 steps),
  evaluated for all intervals at once with ``map``, returning the interval end state, the
  outputs at its samples and their exact Jacobians with respect to ``(s_i, theta)``;
* continuity ``x_end(s_i, theta) = s_{i+1}`` is linearised and eliminated (condensing), leaving
  a dense linear least-squares problem in ``(ds_0, dtheta)`` only, solved with Levenberg-
  Marquardt damping in Jacobian-column-normalised variables (the parameters' scale does not
  matter) and box bounds on ``theta``;
* a step is judged on the exact-penalty merit ``1/2 |e|^2 + rho sum |c_i / x_scale|`` (``c`` the
  continuity defects); at convergence the defects vanish and the result is the output-error
  (simulation) fit from the estimated initial state.

Statistics: with ``J`` the weighted residual Jacobian in ``(x0, theta)`` at the optimum and
``s^2 = |e|^2 / (n_residuals - n_unknowns)``, ``Cov = s^2 (J^T J)^-1``; standard errors and
correlations are the ``theta`` block.  Noise levels per channel (the weights) are given, or
come from the differencing estimator :func:`noise_level` (at least q/sqrt(12) for a channel quantised
with step q, see :func:`~halfcar_opt.engine.recording.quantisation_step`); with several channels a second pass
re-weights each channel by its residual RMS of the first (maximum likelihood for unknown
per-channel noise variances).  Only the relative weights change the estimate.

Scoring a window: the initial state is estimated from the first ``init_samples`` samples with the
parameters fixed (the Silverbox benchmark's rule: the first 50 samples of a test segment may be
used to initialise the state), then the model runs free over the window; RMSE and NRMSE
(RMSE / standard deviation of the measured channel) are taken over the samples after them.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any, cast

import casadi as ca
import numpy as np
from scipy.linalg import solve_triangular
from scipy.optimize import lsq_linear

from halfcar_opt.engine.excitation import SampledExcitation
from halfcar_opt.engine.integrators import NativeFunction, rk4_step
from halfcar_opt.engine.metrics import rms
from halfcar_opt.engine.model import Model
from halfcar_opt.engine.native import compile_cached
from halfcar_opt.engine.recording import Recording, quantisation_step
from halfcar_opt.engine.system import ClosedLoop
from halfcar_opt.errors import UserError

#: Residuals needed per unknown (parameters + initial states) in the training window.
MIN_RESIDUALS_PER_UNKNOWN = 5
#: Largest scaled continuity defect accepted at convergence.
DEFECT_TOL = 1e-6
#: Compiler flags of the estimator's functions (compiled once per model and record lengths).
OE_CFLAGS = ("-O1", "-fPIC", "-shared")
#: Smallest Levenberg-Marquardt damping (relative to unit-norm Jacobian columns): Gauss-Newton.
MU_MIN = 1e-12


class FitNotConverged(UserError):
    """The fit stopped without converging; the message gives the best point and what to try."""


@dataclass(frozen=True)
class FitOptions:
    """Numerical settings: shooting ``interval`` [samples], RK4 ``substeps`` per sample,
    iteration limit, relative merit tolerance, and ``init_samples`` for scoring windows."""

    interval: int = 20
    substeps: int = 1
    max_iter: int = 100
    tol: float = 1e-10
    init_samples: int = 50


@dataclass
class WindowScore:
    """A free-run simulation over one window ``[start, stop)`` (sample indices of the record)."""

    name: str
    start: int
    stop: int
    t: np.ndarray
    measured: np.ndarray
    simulated: np.ndarray
    scored_from: int
    x0: np.ndarray
    rmse: dict[str, float]
    nrmse: dict[str, float]


@dataclass
class FitResult:
    """Estimated parameters (SI or the data's units), their statistics, and window scores."""

    model: str
    channels: list[str]
    channel_units: list[str]
    free: list[str]
    free_units: list[str]
    values: np.ndarray
    stderr: np.ndarray
    correlation: np.ndarray
    start_values: np.ndarray
    bounds: list[tuple[float, float]]
    p: np.ndarray
    param_names: list[str]
    noise: dict[str, float]
    residual_scale: float
    train: WindowScore
    test: WindowScore | None
    iterations: int
    seconds: float
    options: FitOptions
    warnings: list[str] = field(default_factory=list)
    stderr_reasons: dict[str, str] = field(default_factory=dict)
    converged: bool = True
    stop_reason: str = ""
    residual_tau: dict[str, float] = field(default_factory=dict)

    def parameters(self) -> dict[str, dict[str, Any]]:
        """Free parameters: name -> value, stderr (None where not valid), stderr_status ("ok" or
        why not), start, unit."""
        out = {}
        for n, v, s, s0, u in zip(
            self.free, self.values, self.stderr, self.start_values, self.free_units, strict=True
        ):
            why = self.stderr_reasons.get(n)
            out[n] = {
                "value": float(v),
                "stderr": None if why else float(s),
                "stderr_status": why or "ok",
                "start": float(s0),
                "unit": u,
            }
        return out


#: Largest condition number of a column-normalised Jacobian whose directions still give a
#: standard error (finite-difference or exact columns alike).
COND_SE = 1e6
#: A standard error below this fraction of the parameter's size is numerical noise, not an error.
SE_FLOOR = 1e-12
#: Integrated autocorrelation time [samples] of a residual above which it is called not white.
WHITE_TAU_MAX = 3.0


def stderr_validity(
    J: np.ndarray,
    names: Sequence[str],
    values: np.ndarray,
    scales: np.ndarray,
    bounds: Sequence[tuple[float, float]],
) -> dict[str, str]:
    """Why a parameter's Gauss-Newton standard error is not valid, by name (valid ones absent).

    ``J``: residual Jacobian (rows: residuals, columns: ``names``); a parameter is *at bound*
    when its value sits on ``bounds``, *not identifiable* when its column is zero or it takes
    part in a direction of the column-normalised ``J`` whose singular value is below
    ``1/COND_SE`` of the largest (the data fix only a combination of the parameters named).
    """
    reasons: dict[str, str] = {}
    for n, v, sc, (lo, hi) in zip(names, values, scales, bounds, strict=True):
        tol = 1e-9 * max(abs(v), sc, 1e-300)
        if (np.isfinite(lo) and v <= lo + tol) or (np.isfinite(hi) and v >= hi - tol):
            reasons[n] = (
                f"at bound ({lo:g}, {hi:g}): the error of an unconstrained optimum does not apply"
            )
    norms = np.linalg.norm(J, axis=0) if J.size else np.zeros(len(names))
    dead = ~np.isfinite(norms) | (
        norms <= 1e-12 * max(float(np.nanmax(norms, initial=0.0)), 1e-300)
    )
    for n in np.array(names)[dead]:
        reasons.setdefault(str(n), "not identifiable: no effect on the fitted channels")
    live = np.flatnonzero(~dead)
    if live.size > 1:
        _, sv, Vt = np.linalg.svd(J[:, live] / norms[live], full_matrices=False)
        for k in np.flatnonzero(sv < sv[0] / COND_SE):
            group = [names[live[j]] for j in np.flatnonzero(np.abs(Vt[k]) > 0.2)]
            cond = sv[0] / max(sv[k], 1e-300)
            for n in group:
                reasons.setdefault(
                    n,
                    f"not identifiable: the data fix only a combination of "
                    f"{', '.join(group)} (condition number {cond:.1e})",
                )
    return reasons


def autocorrelation_time(r: np.ndarray, max_lag: int = 400) -> float:
    """Integrated autocorrelation time [samples] of a residual (Sokal's window), >= 1."""
    r = r - r.mean()
    n = r.size
    if n < 8 or not np.any(r):
        return 1.0
    f = np.fft.rfft(r, 2 * n)
    acf = np.fft.irfft(f * np.conj(f))[: min(max_lag, n - 1)]
    acf = acf / acf[0]
    tau = 1.0
    for lag in range(1, acf.size):
        tau += 2 * acf[lag]
        if lag >= 5 * tau:
            break
    return float(np.clip(tau, 1.0, max_lag))


def noise_level(y: np.ndarray, max_order: int = 4) -> float:
    """Noise standard deviation of a sampled signal by differencing (same unit as ``y``).

    White noise of variance s^2 gives ``var(diff(y, k)) = C(2k, k) s^2``; a smooth signal adds
    less and less to higher differences, so the smallest ``sqrt(mean(diff(y, k)^2) / C(2k, k))``
    over ``k = 1..max_order`` is an upper bound of the noise level that is tight for signals
    well below the Nyquist frequency.
    """
    y = np.asarray(y, dtype=float)
    levels = [
        math.sqrt(np.mean(np.diff(y, k) ** 2) / math.comb(2 * k, k))
        for k in range(1, max_order + 1)
        if y.size > k + 1
    ]
    return float(min(levels)) if levels else 0.0


@dataclass(frozen=True)
class MeasurementTerm:
    """Per-channel sensor error: ``y_meas(t) = gain * y(t - delay) + bias`` (SI)."""

    kind: str  # "bias" | "gain" | "delay"
    channel: str

    @property
    def name(self) -> str:
        return f"{self.kind}_{self.channel}"

    @property
    def default(self) -> float:
        return 1.0 if self.kind == "gain" else 0.0


@dataclass(frozen=True)
class FreeParam:
    """A fitted parameter: start value, scale (typical size), bounds (units of the parameter)."""

    name: str
    init: float
    scale: float
    lower: float = -np.inf
    upper: float = np.inf


@dataclass
class FitData:
    """A record prepared for fitting: inputs by name at the samples, measured channels ``Y``
    (ny, N), the estimation and validation sample masks, and a label for reports."""

    t: np.ndarray
    inputs: dict[str, np.ndarray]
    channels: list[str]
    Y: np.ndarray
    est: np.ndarray
    val: np.ndarray
    source: str = ""
    scale: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        self.scale = np.maximum(self.Y[:, self.est | self.val].std(axis=1), 1e-300)

    @property
    def dt(self) -> float:
        return float(self.t[1] - self.t[0])


def _interp_weights(t: np.ndarray, delay: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``y(t - delay)`` by linear interpolation held at the ends (as ``np.interp``): indices
    ``i0`` and weight ``a`` with value ``(1 - a) y[i0] + a y[i0 + 1]``, and ``dvalue/ddelay``
    weights ``g`` (``g * (y[i0 + 1] - y[i0])``)."""
    n = t.size
    dt = (t[-1] - t[0]) / (n - 1)
    s = np.clip((t - delay - t[0]) / dt, 0.0, n - 1)
    i0 = np.minimum(np.floor(s).astype(int), n - 2)
    a = s - i0
    inside = (t - delay > t[0]) & (t - delay < t[-1])
    return i0, a, np.where(inside, -1.0 / dt, 0.0)


class _Compiled:
    """CasADi functions of one model on given record lengths, in groups each built (and
    compiled together) on its first call: the free runs ``run<n>`` per record length, and, per
    set of fitted model parameters ``sel`` (indices), the fit's ``node`` outputs and
    multiple-shooting intervals ``int<M>`` (names ``node/<sel>``, ``int<M>/<sel>``, ``sel``
    comma-separated) with exact forward sensitivities of the states and reported channels with
    respect to the interval's start state and the parameters ``sel`` only (a candidate's first
    stage fits two to six of the model's parameters).  A plant that only simulates (a replay, a
    fit's result in another process) never builds the sensitivities."""

    def __init__(
        self,
        system: ClosedLoop,
        out_idx: list[int],
        substeps: int,
        K: int,
        lengths: list[int],
        native: bool = True,
    ):
        m = system.model
        self.system, self.out_idx, self.lengths, self.use_native = system, out_idx, lengths, native
        self.nx, self.ny, self.npar, self.K, self.S = m.nx, len(out_idx), m.np, K, substeps
        #: the functions built so far by name, and their compiled forms
        self.funs: dict[str, ca.Function] = {}
        self.native: dict[str, NativeFunction] = {}

    @cached_property
    def _step(self) -> ca.Function:
        """One RK4 step of the closed loop."""
        return rk4_step(self.system.functions["rhs"], "oe_rk4")

    def _runs(self) -> dict[str, ca.Function]:
        """``run<n>``: the free run from a start state on ``n`` samples (outputs and states), on
        the inputs padded to whole shooting intervals (the intervals' own inputs).  Built as a
        loop over the intervals of a loop over one interval's steps: CasADi unrolls a
        ``mapaccum``, and one over all ``(n - 1) * substeps`` steps took seconds to build."""
        nx, nu, npar, K, substeps = self.nx, self.system.model.nu, self.npar, self.K, self.S
        x, p, h = ca.SX.sym("x", nx), ca.SX.sym("p", npar), ca.SX.sym("h")
        u0, um, u1, u = (ca.SX.sym(n, nu) for n in ("u0", "um", "u1", "u"))
        plain = ca.Function("oe_plain", [x, u0, um, u1, p, h], [self._step(x, u0, um, u1, p, h)])
        yf = ca.Function(
            "oe_y", [x, u, p], [self.system.functions["outputs"](x, u, p)[self.out_idx]]
        )
        L = K * substeps
        xb, pb = ca.MX.sym("x", nx), ca.MX.sym("p", npar)
        B0, Bm, B1 = (ca.MX.sym(k, nu, L) for k in ("B0", "Bm", "B1"))
        Hb = ca.MX.sym("H", 1, L)
        Xb = plain.mapaccum("oe_roll", L)(xb, B0, Bm, B1, pb, Hb)
        block = ca.Function(
            "oe_block",
            [xb, B0, Bm, B1, Hb, pb],
            [Xb[:, -1], Xb[:, substeps - 1 :: substeps]],
        )
        pm = ca.MX.sym("p", npar)
        funs: dict[str, ca.Function] = {}
        for n in sorted(set(self.lengths)):
            M = -(-(n - 1) // K)
            x0 = ca.MX.sym("x0", nx)
            V0, Vm, V1 = (ca.MX.sym(k, nu, M * L) for k in ("V0", "Vm", "V1"))
            Hn, Un = ca.MX.sym("H", 1, M * L), ca.MX.sym("U", nu, n)
            roll = block.mapaccum("oe_blocks", M, [0], [0], {})
            X = ca.horzcat(x0, roll(x0, V0, Vm, V1, Hn, pm)[1][:, : n - 1])
            funs[f"run{n}"] = ca.Function(
                f"oe_run_{n}", [x0, V0, Vm, V1, Hn, Un, pm], [yf.map(n)(X, Un, pm), X]
            )
        return funs

    def _sensitivities(self, sel: str) -> dict[str, ca.Function]:
        """``node/<sel>`` (outputs and their Jacobian at a node) and ``int<M>/<sel>`` (M shooting
        intervals), the parameter columns those of the model parameters ``sel`` (indices,
        comma-separated)."""
        nx, nu, npar, ny, K, substeps = (
            self.nx,
            self.system.model.nu,
            self.npar,
            self.ny,
            self.K,
            self.S,
        )
        cols = [int(i) for i in sel.split(",")] if sel else []
        nz = nx + len(cols)
        x, p, h = ca.SX.sym("x", nx), ca.SX.sym("p", npar), ca.SX.sym("h")
        ps = ca.vertcat(*(p[i] for i in cols)) if cols else ca.SX(0, 1)
        u0, um, u1, u = (ca.SX.sym(n, nu) for n in ("u0", "um", "u1", "u"))
        S = ca.SX.sym("S", nx, nz)
        xn = self._step(x, u0, um, u1, p, h)
        Sn = ca.jacobian(xn, x) @ S + ca.horzcat(ca.SX.zeros(nx, nx), ca.jacobian(xn, ps))
        sens_step = ca.Function(
            "oe_sens_step",
            [ca.vertcat(x, ca.vec(S)), u0, um, u1, p, h],
            [ca.vertcat(xn, ca.vec(Sn))],
        )
        y = self.system.functions["outputs"](x, u, p)[self.out_idx]
        Jy = ca.jacobian(y, x) @ S + ca.horzcat(ca.SX.zeros(ny, nx), ca.jacobian(y, ps))
        out_sens = ca.Function(
            "oe_out_sens", [ca.vertcat(x, ca.vec(S)), u, p], [ca.vertcat(y, ca.vec(Jy))]
        )
        L = K * substeps
        s, pm = ca.MX.sym("s", nx), ca.MX.sym("p", npar)
        U0, Um, U1 = (ca.MX.sym(n, nu, L) for n in ("U0", "Um", "U1"))
        H, Us = ca.MX.sym("H", 1, L), ca.MX.sym("Us", nu, K)
        xs0 = ca.vertcat(s, ca.vec(ca.DM.eye(nx)), ca.MX.zeros(nx * len(cols)))
        XS = sens_step.mapaccum("oe_acc", L)(xs0, U0, Um, U1, pm, H)
        Yk = out_sens.map(K)(XS[:, substeps - 1 :: substeps], Us, pm)
        interval = ca.Function("oe_interval", [s, U0, Um, U1, H, Us, pm], [XS[:, -1], Yk])
        ss, us = ca.SX.sym("s", nx), ca.SX.sym("u", nu)
        xs_node = ca.vertcat(ss, ca.vec(ca.DM.eye(nx)), ca.SX.zeros(nx * len(cols)))
        funs: dict[str, ca.Function] = {
            f"node/{sel}": ca.Function("oe_node", [ss, us, p], [out_sens(xs_node, us, p)])
        }
        for n in sorted(set(self.lengths)):
            M = -(-(n - 1) // K)
            funs[f"int{M}/{sel}"] = interval.map(f"oe_interval_{M}", "serial", M, [6], [])
        return funs

    def _build(self, name: str) -> None:
        """Build (and compile, when native) the group of function ``name``."""
        runs = name.startswith("run")
        funs = self._runs() if runs else self._sensitivities(name.partition("/")[2])
        self.funs.update(funs)
        if not self.use_native:
            return
        gen = ca.CodeGenerator("oe_functions.c", {"with_header": False})
        for f in funs.values():
            gen.add(f)
        stem = f"oe_{self.system.model.name}" + ("_run" if runs else "_sens")
        lib = compile_cached(gen.dump(), stem, OE_CFLAGS)
        if lib is not None:
            self.native.update({k: NativeFunction(f, lib) for k, f in funs.items()})

    def call(self, name: str, *args: np.ndarray) -> list[np.ndarray]:
        """Evaluate function ``name`` on NumPy arrays (compiled when a C compiler was found)."""
        if name not in self.funs:
            self._build(name)
        if name in self.native:
            return self.native[name](*(np.asarray(a, dtype=float) for a in args))
        return [np.array(r) for r in self.funs[name](*args)]


class _Equilibrium:
    """Static equilibrium state and equilibrium output offsets with their exact parameter
    derivatives (implicit function theorem on the rest accelerations)."""

    def __init__(self, model: Model, out_idx: list[int]):
        self.model = model
        q, p = ca.SX.sym("q", model.nq), ca.SX.sym("p", model.np)
        x = model.state_at_rest(q, p)
        e = model.casadi_expressions(x, ca.SX.zeros(model.nu), ca.SX.zeros(model.nf), p)
        acc = e["rhs"][model.nq :]
        acc = ca.vertcat(
            *(q[i] if n in model.free else acc[i] for i, n in enumerate(model.coordinates))
        )
        mask = ca.DM(model.from_equilibrium[out_idx].astype(float))
        y = e["outputs"][out_idx] * mask
        self.fun = ca.Function(
            "oe_equilibrium",
            [q, p],
            [
                x,
                ca.jacobian(x, q),
                ca.jacobian(x, p),
                ca.jacobian(acc, q),
                ca.jacobian(acc, p),
                y,
                ca.jacobian(y, q),
                ca.jacobian(y, p),
            ],
        )

    def __call__(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``x_eq``, ``d x_eq / dp``, output offsets ``y_eq`` and ``d y_eq / dp``."""
        q = self.model.equilibrium(p)
        x, xq, xp, aq, ap, y, yq, yp = (np.array(v) for v in self.fun(q, p))
        dq = -np.linalg.lstsq(aq, ap, rcond=None)[0] if self.model.nq else np.zeros((0, p.size))
        return x.ravel(), xq @ dq + xp, y.ravel(), yq @ dq + yp


class Plant:
    """A model with a measurement model (per-channel bias, gain and delay), simulated by RK4 on
    the time grids of one or several records: the one output-error estimator of ``fit model``
    and ``diagnose``.

    Full parameter vector (``param_names``): the model's parameters, the measurement terms
    (per record when ``per_record_measurement``), then the initial-state offsets ``x0_<state>``
    of each record from the static equilibrium of the current parameters.  With several records
    the per-record names end in ``__rec<k>`` (``k`` from 0).  ``compiled=False``: CasADi's
    virtual machine instead of gcc, for one-off replays such as diagnose's step check.
    """

    def __init__(
        self,
        model: Model | ClosedLoop,
        data: FitData | Sequence[FitData],
        *,
        measurement: Sequence[MeasurementTerm] = (),
        substeps: int = 2,
        interval: int = 20,
        per_record_measurement: bool = False,
        compiled: bool = True,
    ):
        system = model if isinstance(model, ClosedLoop) else ClosedLoop(model, None)
        m = system.model
        if not isinstance(model, ClosedLoop) and m.nf:
            raise UserError(
                f"the spec '{m.name}' has open force ports {m.ports}: diagnose needs "
                "every force in the spec (give a damper law)"
            )
        self.system, self.model = system, m
        self.records = [data] if isinstance(data, FitData) else list(data)
        self.data = self.records[0]
        channels = self.data.channels
        if any(r.channels != channels for r in self.records):
            raise UserError("records fitted together must have the same channels")
        missing = [c for c in channels if c not in m.outputs]
        if missing:
            raise UserError(
                f"the spec '{m.name}' cannot predict channel(s) {missing} "
                f"(its outputs: {', '.join(m.outputs)})"
            )
        self.measurement = list(measurement)
        self.substeps, self.K = int(substeps), int(interval)
        self.per_record_measurement = per_record_measurement
        self._native = compiled
        self._closed = isinstance(model, ClosedLoop)
        self.out_idx = [m.outputs.index(c) for c in channels]
        R = len(self.records)
        sfx = [f"__rec{k}" if R > 1 else "" for k in range(R)]
        self.suffixes = sfx
        meas_sfx = sfx if per_record_measurement else [""]
        #: (record or None for all, term) per measurement parameter
        self.meas = [
            (k if per_record_measurement else None, t)
            for k in range(len(meas_sfx))
            for t in self.measurement
        ]
        meas_names = [f"{t.name}{meas_sfx[k or 0]}" for k, t in self.meas]
        self.x0_names_by_record = [[f"x0_{s}{sfx[k]}" for s in m.states] for k in range(R)]
        self.x0_names = [n for names in self.x0_names_by_record for n in names]
        self.param_names = [*m.param_names, *meas_names, *self.x0_names]
        self.defaults = np.array(
            [*m.param_defaults, *(t.default for _, t in self.meas), *np.zeros(m.nx * R)]
        )
        self.n_dyn = m.np
        self.i_meas = m.np
        self.i_x0 = m.np + len(self.meas)
        #: inputs (nu, N) at the samples of each record, and of the first
        self.U_all = [self._inputs(r) for r in self.records]
        self.U = self.U_all[0]
        self.step_inputs = [
            self._step_inputs(r.t, U) for r, U in zip(self.records, self.U_all, strict=True)
        ]

    def __reduce__(self) -> tuple[Any, tuple[Any, ...]]:
        """Pickled as its spec path and records (rebuilt, and compiled on first use, where it
        is loaded: another process's results carry their plant)."""
        if self._closed:
            raise TypeError("a Plant of a ClosedLoop (damper laws) is not picklable")
        return (
            _plant_of_spec,
            (
                str(self.model.spec_path),
                self.records,
                self.measurement,
                self.substeps,
                self.K,
                self.per_record_measurement,
            ),
        )

    # -- construction ----------------------------------------------------------------
    @cached_property
    def compiled(self) -> _Compiled:
        """The model's functions on these records, built (and compiled) on first use."""
        return _Compiled(
            self.system,
            self.out_idx,
            self.substeps,
            self.K,
            [r.t.size for r in self.records],
            self._native,
        )

    @cached_property
    def equilibrium(self) -> _Equilibrium:
        """Equilibrium state and output offsets with their parameter derivatives."""
        return _Equilibrium(self.model, self.out_idx)

    def _inputs(self, rec: FitData) -> np.ndarray:
        missing = [n for n in self.model.inputs if n not in rec.inputs]
        if missing:
            raise UserError(
                f"the spec '{self.model.name}' needs input(s) {missing}; the recording "
                f"gives {sorted(rec.inputs)}"
            )
        return np.stack([np.asarray(rec.inputs[n], dtype=float) for n in self.model.inputs])

    def _step_inputs(self, t: np.ndarray, U: np.ndarray) -> dict[str, Any]:
        """RK4 inputs (linear interpolation of the samples) for the free run and, padded to
        whole shooting intervals (inputs held), for the intervals."""
        s, K, n = self.substeps, self.K, t.size
        frac = np.arange(s) / s
        fine = np.append((t[:-1, None] + np.diff(t)[:, None] * frac).ravel(), t[-1])
        mid = (fine[:-1] + fine[1:]) / 2
        uf = np.stack([np.interp(fine, t, r) for r in U])
        um = np.stack([np.interp(mid, t, r) for r in U])
        run = (uf[:, :-1], um, uf[:, 1:], np.diff(fine)[None, :])
        M = -(-(n - 1) // K)
        pad = M * K * s - (n - 1) * s
        padded = [np.concatenate([a, np.repeat(a[:, -1:], pad, axis=1)], axis=1) for a in run]
        Us = np.concatenate([U[:, 1:], np.repeat(U[:, -1:], M * K - (n - 1), axis=1)], axis=1)
        return {"run": run, "int": padded, "Us": Us, "M": M}

    def parameters(self, values: dict[str, float]) -> np.ndarray:
        """The full parameter vector: defaults, overridden by the ``values`` this plant has."""
        p = self.defaults.copy()
        for n, v in values.items():
            if n in self.param_names:
                p[self.param_names.index(n)] = v
        return p

    # -- evaluation --------------------------------------------------------------------
    def x_equilibrium(self, p: np.ndarray) -> np.ndarray:
        """Static equilibrium of the model (internal states at their ``initial``) for full parameters ``p``."""
        return self.model.x_equilibrium(p[: self.model.np])

    def x_start(self, p: np.ndarray, record: int = 0) -> np.ndarray:
        """Initial state of ``record``: the equilibrium plus its offsets ``x0_<state>``."""
        nx = self.model.nx
        i = self.i_x0 + record * nx
        return self.x_equilibrium(p) + p[i : i + nx]

    def _run(self, p: np.ndarray, record: int) -> tuple[np.ndarray, np.ndarray]:
        n = self.records[record].t.size
        Y, X = self.compiled.call(
            f"run{n}",
            self.x_start(p, record),
            *self.step_inputs[record]["int"],
            self.U_all[record],
            p[: self.n_dyn],
        )
        return Y, X

    def simulate_many(self, P: np.ndarray, record: int = 0) -> list[np.ndarray]:
        """Reported channels (measurement model applied) of ``record`` for each column of ``P``
        (full parameter vectors)."""
        P = np.atleast_2d(np.asarray(P, dtype=float).T).T
        return [self.simulate(P[:, j], record) for j in range(P.shape[1])]

    def simulate(self, p: np.ndarray, record: int = 0) -> np.ndarray:
        """Reported channels (ny, N) of ``record`` for full parameters ``p``."""
        p = np.asarray(p, dtype=float)
        Y, _ = self._run(p, record)
        _, _, yoff, _ = self.equilibrium(p[: self.n_dyn])
        return self._measure(Y - yoff[:, None], p, record)

    def states(self, p: np.ndarray, record: int = 0) -> np.ndarray:
        """State trajectory (nx, N) of ``record`` for full parameters ``p``."""
        return self._run(np.asarray(p, dtype=float), record)[1]

    def _terms(self, p: np.ndarray, record: int) -> list[tuple[int, int, str, float]]:
        """(parameter index, channel index, kind, value) of the measurement terms of ``record``."""
        channels = self.data.channels
        return [
            (self.i_meas + j, channels.index(t.channel), t.kind, float(p[self.i_meas + j]))
            for j, (k, t) in enumerate(self.meas)
            if k is None or k == record
        ]

    def _measure(self, y: np.ndarray, p: np.ndarray, record: int) -> np.ndarray:
        """Apply delay, then gain, then bias (ny, N)."""
        terms = self._terms(p, record)
        if not terms:
            return y
        y = y.copy()
        t = self.records[record].t
        for order in ("delay", "gain", "bias"):
            for _, i, kind, val in terms:
                if kind != order:
                    continue
                if kind == "delay":
                    y[i] = np.interp(t - val, t, y[i])
                elif kind == "gain":
                    y[i] = val * y[i]
                else:
                    y[i] = y[i] + val
        return y

    def linearise(
        self, p: np.ndarray, nodes: np.ndarray, record: int, columns: Sequence[int] | None = None
    ) -> dict[str, np.ndarray]:
        """Multiple-shooting evaluation of ``record`` from node states ``nodes`` (nx, M) at full
        parameters ``p``, condensed: reported channels ``Y`` (N, ny), their Jacobian ``J``
        (N, ny, nc) with respect to the full parameter vector's entries ``columns`` (all when
        None; node 0 is the start state of the parameters; the other nodes follow the linearised
        continuity), the constant ``Yc`` (N, ny) of the linearised prediction ``Y + Yc + J dP``
        (``dP`` on ``columns``), the continuity defects ``c`` (nx, M-1), the node-step maps ``A``
        (M, nx, nc) and ``a`` (M, nx) with ``ds_i = A_i dP + a_i``, and ``JYs`` (M, K, ny, nx)
        for the multipliers."""
        cp, nx, ny, K = self.compiled, self.model.nx, len(self.out_idx), self.K
        npar = self.n_dyn
        cols = np.arange(len(self.param_names)) if columns is None else np.asarray(columns, int)
        nc = cols.size
        si = self.step_inputs[record]
        M, n = si["M"], self.records[record].t.size
        pd = p[:npar]
        # the chosen columns: model parameters (their place among the columns, in p, and among
        # the sensitivities' columns ``sel``) and this record's start-state offsets (the other
        # records' columns stay zero)
        pos = np.flatnonzero(cols < npar)
        dyn_p = cols[pos]
        dyn: np.ndarray | slice = pos
        if pos.size and pos[-1] - pos[0] == pos.size - 1:  # adjacent: a slice, the same numbers
            dyn = slice(int(pos[0]), int(pos[-1]) + 1)
        sel = np.unique(dyn_p)
        at = np.searchsorted(sel, dyn_p)
        nz = nx + sel.size
        key = ",".join(str(i) for i in sel)
        xend, Yk = cp.call(f"int{M}/{key}", nodes, *si["int"], si["Us"], pd)
        node = cp.call(f"node/{key}", nodes[:, 0], self.U_all[record][:, 0], pd)[0].ravel()
        _, dxeq, yoff, dyoff = self.equilibrium(pd)
        Send = xend[nx:].reshape(nz, nx, M).transpose(2, 1, 0)  # (M, nx, nz)
        Jk = Yk[ny:].reshape(nz, ny, M, K).transpose(2, 3, 1, 0)  # (M, K, ny, nz)
        ix0 = self.i_x0 + record * nx
        own = np.flatnonzero((cols >= ix0) & (cols < ix0 + nx))
        G, P = Send[:, :, :nx], Send[:, :, nx:][:, :, at]
        JYs, JYp = Jk[..., :nx], Jk[..., nx:][..., at]
        A = np.zeros((M, nx, nc))
        a = np.zeros((M, nx))
        A[0][:, dyn] = dxeq[:, dyn_p]
        A[0][cols[own] - ix0, own] = 1.0
        c = xend[:nx, :-1] - nodes[:, 1:]
        for i in range(M - 1):
            A[i + 1] = G[i] @ A[i]
            A[i + 1][:, dyn] += P[i]
            a[i + 1] = G[i] @ a[i] + c[:, i]
        J = JYs @ A[:, None]  # (M, K, ny, nc)
        J[..., dyn] += JYp
        Yc = (JYs @ a[:, None, :, None])[..., 0]
        Jnode = node[ny:].reshape(nz, ny).T  # (ny, nz): start state, then model parameters
        J0 = (Jnode[:, :nx] @ A[0])[None]
        J0[0][:, dyn] += Jnode[:, nx:][:, at]
        Y = np.concatenate([node[None, :ny], Yk[:ny].T[: n - 1]]) - yoff
        J = np.concatenate([J0, J.reshape(M * K, ny, nc)[: n - 1]])
        J[..., dyn] -= dyoff[:, dyn_p]
        Yc = np.concatenate([np.zeros((1, ny)), Yc.reshape(M * K, ny)[: n - 1]])
        Y, J, Yc = self._measure_linear(Y, J, Yc, p, record, cols)
        return {"Y": Y, "J": J, "Yc": Yc, "c": c, "A": A, "a": a, "JYs": JYs, "G": G}

    def _measure_linear(
        self,
        Y: np.ndarray,
        J: np.ndarray,
        Yc: np.ndarray,
        p: np.ndarray,
        record: int,
        cols: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The measurement model applied to a linearised prediction (rows: samples; the
        Jacobian's columns are the parameter vector's entries ``cols``)."""
        terms = self._terms(p, record)
        if not terms:
            return Y, J, Yc
        Y, J, Yc = Y.copy(), J.copy(), Yc.copy()
        t = self.records[record].t
        place = {int(j): k for k, j in enumerate(cols)}
        for order in ("delay", "gain", "bias"):
            for j, i, kind, val in terms:
                if kind != order:
                    continue
                k = place.get(j)
                if kind == "delay":
                    i0, w, g = _interp_weights(t, val)
                    slope = g * (Y[i0 + 1, i] - Y[i0, i])
                    Y[:, i] = (1 - w) * Y[i0, i] + w * Y[i0 + 1, i]
                    J[:, i] = (1 - w)[:, None] * J[i0, i] + w[:, None] * J[i0 + 1, i]
                    Yc[:, i] = (1 - w) * Yc[i0, i] + w * Yc[i0 + 1, i]
                    if k is not None:
                        J[:, i, k] = slope
                elif kind == "gain":
                    J[:, i] *= val
                    if k is not None:
                        J[:, i, k] = Y[:, i]
                    Y[:, i] *= val
                    Yc[:, i] *= val
                else:
                    Y[:, i] += val
                    if k is not None:
                        J[:, i, k] = 1.0
        return Y, J, Yc

    def _measure_transpose(self, v: np.ndarray, p: np.ndarray, record: int) -> np.ndarray:
        """``(d Y_reported / d Y_model)^T v`` for sample-by-channel ``v`` (the adjoint of the
        measurement model at fixed terms)."""
        terms = self._terms(p, record)
        if not terms:
            return v
        v = v.copy()
        t = self.records[record].t
        for order in ("bias", "gain", "delay"):
            for _, i, kind, val in terms:
                if kind != order:
                    continue
                if kind == "gain":
                    v[:, i] *= val
                elif kind == "delay":
                    i0, w, _ = _interp_weights(t, val)
                    out = np.zeros(t.size)
                    np.add.at(out, i0, (1 - w) * v[:, i])
                    np.add.at(out, i0 + 1, w * v[:, i])
                    v[:, i] = out
        return v

    def initial_nodes(self, p: np.ndarray, record: int) -> np.ndarray:
        """Node states (nx, M) from the free run at ``p`` (the equilibrium where it diverges)."""
        X = self.states(p, record)
        nodes = X[:, :: self.K][:, : self.step_inputs[record]["M"]]
        M = self.step_inputs[record]["M"]
        if nodes.shape[1] < M:
            nodes = np.column_stack([nodes, np.repeat(nodes[:, -1:], M - nodes.shape[1], axis=1)])
        bad = ~np.all(np.isfinite(nodes), axis=0)
        nodes[:, bad] = self.x_equilibrium(p)[:, None]
        nodes[:, 0] = self.x_start(p, record)
        return nodes


def _plant_of_spec(
    spec: str,
    records: list[FitData],
    measurement: list[MeasurementTerm],
    substeps: int,
    interval: int,
    per_record: bool,
) -> Plant:
    """Unpickle a :class:`Plant` (see ``Plant.__reduce__``)."""
    from halfcar_opt.engine.model import load_model

    return Plant(
        load_model(spec),
        records,
        measurement=measurement,
        substeps=substeps,
        interval=interval,
        per_record_measurement=per_record,
    )


@dataclass
class Solution:
    """The optimum (or best point) of :func:`solve`: full parameters, node states per record,
    weighted residual Jacobian (rows: the masked samples x channels of every record, columns:
    the fitted names) and residuals there, iterations, and why it stopped (None: converged)."""

    p: np.ndarray
    nodes: list[np.ndarray]
    J: np.ndarray
    e: np.ndarray
    iterations: int
    stop: str | None


def _evaluate(
    plant: Plant,
    p: np.ndarray,
    nodes: list[np.ndarray],
    masks: list[np.ndarray],
    weights: list[np.ndarray],
    idx: list[int],
) -> dict[str, Any]:
    """Residuals, condensed Jacobian (free columns) and defects of every record with data."""
    parts: dict[str, Any] = {"e": [], "b": [], "J": [], "c": [], "lin": {}}
    for r, (mask, w) in enumerate(zip(masks, weights, strict=True)):
        if not mask.any():
            continue
        lin = plant.linearise(p, nodes[r], r, idx)
        Yd = plant.records[r].Y.T
        rows = w[None, :] * mask[:, None]
        e = (rows * (Yd - lin["Y"]))[mask]
        parts["e"].append(e.ravel())
        parts["b"].append((e - (rows * lin["Yc"])[mask]).ravel())
        parts["J"].append(-(rows[:, :, None] * lin["J"])[mask].reshape(-1, len(idx)))
        parts["c"].append(lin["c"])
        parts["lin"][r] = lin
    return {
        "e": np.concatenate(parts["e"]),
        "b": np.concatenate(parts["b"]),
        "J": np.vstack(parts["J"]),
        "c": parts["c"],
        "lin": parts["lin"],
    }


def _multipliers(
    plant: Plant,
    ev: dict[str, Any],
    e_lin: np.ndarray,
    p: np.ndarray,
    masks: list[np.ndarray],
    weights: list[np.ndarray],
) -> list[np.ndarray]:
    """Multipliers (M-1, nx) per record of the linearised continuity constraints at the step whose
    linearised weighted residuals are ``e_lin`` (backward adjoint recursion)."""
    out, start, ny, K = [], 0, len(plant.out_idx), plant.K
    for r, lin in ev["lin"].items():
        mask, w = masks[r], weights[r]
        n_rows = int(mask.sum()) * ny
        v = np.zeros((mask.size, ny))
        v[mask] = -(e_lin[start : start + n_rows].reshape(-1, ny) * w[None, :])
        start += n_rows
        v = plant._measure_transpose(v, p, r)
        JYs, G = lin["JYs"], lin["G"]
        M = G.shape[0]
        vk = np.zeros((M * K, ny))
        vk[: mask.size - 1] = v[1:]
        g = np.einsum("mkyx,mky->mx", JYs, vk.reshape(M, K, ny))
        lam = np.zeros((M - 1, plant.model.nx))
        if M > 1:
            lam[M - 2] = g[M - 1]
            for i in range(M - 3, -1, -1):
                lam[i] = g[i + 1] + G[i + 1].T @ lam[i + 1]
        out.append(lam)
    return out


def _lm_step(
    R: np.ndarray, qb: np.ndarray, mu: float, d: np.ndarray, ylo: np.ndarray, yhi: np.ndarray
) -> np.ndarray:
    """Scaled step ``y = d * dz`` minimising ``|R y + qb|^2 + mu |y|^2`` within ``[ylo, yhi]``."""
    nz = R.shape[1]
    y = np.linalg.solve(R.T @ R + mu * np.eye(nz), -R.T @ qb)
    if np.all(y >= ylo) and np.all(y <= yhi):
        return y
    A = np.vstack([R, math.sqrt(mu) * np.eye(nz)])
    rhs = -np.concatenate([qb, np.zeros(nz)])
    return lsq_linear(A, rhs, bounds=(ylo, np.maximum(yhi, ylo))).x


def solve(
    plant: Plant,
    p_start: np.ndarray,
    free: Sequence[FreeParam],
    masks: np.ndarray | Sequence[np.ndarray],
    *,
    weights: Sequence[np.ndarray] | None = None,
    max_iter: int = 25,
    tol: float = 1e-7,
    on_iteration: Callable[[], None] | None = None,
) -> Solution:
    """Minimise the weighted output error over the ``masks`` (one boolean array per record, or
    one array for a single record) with respect to the ``free`` parameters (names of
    :attr:`Plant.param_names`, started at their ``init``, kept within their bounds).

    Multiple shooting with Bock's condensing: every record is cut into intervals of
    ``plant.K`` samples, each integrated from its own node state with exact forward
    sensitivities; the linearised continuity is eliminated, leaving a dense least-squares
    problem in the free parameters, solved by Levenberg-Marquardt in column-normalised
    variables and judged on the merit ``1/2 |e|^2 + rho sum |c / x_scale|`` (``c`` the defects),
    so that at convergence the defects vanish and the result is the free-run (simulation) fit.
    ``weights``: per record, per channel (default: 1 / the record's channel standard deviation).
    ``on_iteration``: called after each iteration (a progress bar).
    """
    R = len(plant.records)
    masks = (
        [np.asarray(masks, bool)]
        if isinstance(masks, np.ndarray)
        else [np.asarray(m, bool) for m in masks]
    )
    if len(masks) != R:
        raise ValueError(f"{len(masks)} masks for {R} records")
    weights = (
        [1.0 / r.scale for r in plant.records]
        if weights is None
        else [np.asarray(w, float) for w in weights]
    )
    names = [f.name for f in free]
    idx = [plant.param_names.index(n) for n in names]
    p = np.asarray(p_start, dtype=float).copy()
    p[idx] = [f.init for f in free]
    lo = np.array([f.lower for f in free], dtype=float)
    hi = np.array([f.upper for f in free], dtype=float)
    nodes = [plant.initial_nodes(p, r) for r in range(R)]
    if not free:
        return Solution(p, nodes, np.zeros((0, 0)), np.zeros(0), 0, None)
    allx = np.concatenate([n for n, m in zip(nodes, masks, strict=True) if m.any()], axis=1)
    x_scale = np.maximum(np.std(allx, axis=1), 1e-9 * (1 + np.max(np.abs(allx))))
    x_scale = np.maximum(x_scale, 1e-12)[:, None]
    rho, mu, nu = 0.0, 1e-3, 2.0

    def merit(ev: dict[str, Any], rho: float) -> tuple[float, float, float]:
        sse = 0.5 * float(ev["e"] @ ev["e"])
        viol = np.concatenate([np.abs(c / x_scale).ravel() for c in ev["c"]])
        return (
            sse + rho * float(np.sum(viol)),
            float(np.sum(viol)),
            float(np.max(viol)) if viol.size else 0.0,
        )

    def step_to(dzv: np.ndarray, ev: dict[str, Any]) -> tuple[np.ndarray, list[np.ndarray]]:
        p_new = p.copy()
        p_new[idx] = np.clip(p[idx] + dzv, lo, hi)
        dP = p_new[idx] - p[idx]
        new_nodes = [n.copy() for n in nodes]
        for r, lin in ev["lin"].items():
            new_nodes[r] = nodes[r] + (lin["A"] @ dP + lin["a"]).T
            new_nodes[r][:, 0] = plant.x_start(p_new, r)
        return p_new, new_nodes

    def failure(reason: str, iteration: int) -> FitNotConverged:
        point = ", ".join(
            f"{n}={v:.6g}" for n, v in zip(names, p[idx], strict=True) if not n.startswith("x0_")
        )
        return FitNotConverged(
            f"fit did not converge after {iteration} iteration(s): {reason}. Best point found "
            f"(lowest merit): {point}. Try: starting values closer to the truth (--start NAME=VALUE, "
            "e.g. from a fit with fewer free parameters), fewer free parameters, bounds "
            "(--bounds NAME=LO:HI), a shorter --shooting-interval, more --substeps, or a larger "
            "--max-iter"
        )

    ev = _evaluate(plant, p, nodes, masks, weights, idx)
    for iteration in range(1, max_iter + 1):
        if on_iteration and iteration > 1:
            on_iteration()
        J, b = ev["J"], ev["b"]
        if not (np.all(np.isfinite(J)) and np.all(np.isfinite(b))):
            raise failure(
                "the model or its Jacobian became non-finite (the simulation diverged)", iteration
            )
        d = np.linalg.norm(J, axis=0)
        d[d == 0] = 1.0
        Jn = J / d
        Rm = cast(np.ndarray, np.linalg.qr(Jn, mode="r"))
        diag = np.abs(np.diag(Rm))
        if diag.size and diag.min() > 1e-8 * diag.max():  # R^T qb = Jn^T b, without forming Q
            qb = solve_triangular(Rm, Jn.T @ b, trans="T")
        else:
            Q, Rm = np.linalg.qr(Jn)
            qb = Q.T @ b
        rest = max(float(b @ b - qb @ qb), 0.0)
        phi, l1, vmax = merit(ev, rho)
        sse = phi - rho * l1
        ylo, yhi = (lo - p[idx]) * d, (hi - p[idx]) * d
        while True:
            y = _lm_step(Rm, qb, mu, d, ylo, yhi)
            dz = y / d
            model_val = 0.5 * (float(np.sum((Rm @ y + qb) ** 2)) + rest)
            if l1 > 0:
                lam = _multipliers(plant, ev, b + J @ dz, p, masks, weights)
                big = max(
                    (float(np.max(np.abs(m * x_scale.T))) for m in lam if m.size), default=0.0
                )
                rho = max(rho, 1.1 * big, (model_val - sse) / (0.5 * l1))
            phi, l1, vmax = merit(ev, rho)
            pred = phi - model_val
            if pred <= tol * max(phi, 1e-300) and vmax < DEFECT_TOL:
                return Solution(p, nodes, J, ev["e"], iteration, None)
            trial_p, trial_nodes = step_to(dz, ev)
            try:
                trial = _evaluate(plant, trial_p, trial_nodes, masks, weights, idx)
                phi_new = merit(trial, rho)[0]
            except (RuntimeError, UserError, ValueError, np.linalg.LinAlgError):
                phi_new = math.nan
            ratio = (phi - phi_new) / pred if np.isfinite(phi_new) and pred > 0 else -1.0
            if ratio > 1e-4:
                mu = max(mu * (0.1 if ratio > 0.75 else 0.3 if ratio > 0.25 else 2.0), MU_MIN)
                nu = 2.0
                p, nodes, ev = trial_p, trial_nodes, trial
                break
            mu *= nu
            nu *= 2.0
            if mu > 1e16:
                reason = "no step reduces the cost any more (Levenberg-Marquardt damping exhausted)"
                return Solution(p, nodes, J, ev["e"], iteration, str(failure(reason, iteration)))
    reason = f"the iteration limit ({max_iter}) was reached"
    return Solution(p, nodes, ev["J"], ev["e"], max_iter, str(failure(reason, max_iter)))


def covariance(J: np.ndarray, e: np.ndarray) -> tuple[np.ndarray, float, bool]:
    """Gauss-Newton covariance ``s^2 (J^T J)^-1`` of the unknowns (pseudo-inverse when rank
    deficient), the residual scale ``s`` and a full-rank flag; column-normalised, so the
    unknowns' scales do not limit the precision."""
    n_res, nz = J.shape
    d = np.linalg.norm(J, axis=0)
    d[~(d > 0)] = 1.0
    Rm = cast(np.ndarray, np.linalg.qr(J / d, mode="r"))  # mode "r": R alone
    sv = np.linalg.svd(Rm, compute_uv=False)
    full_rank = bool(sv.size and sv[-1] > 1e-10 * sv[0])
    s2 = float(e @ e) / max(n_res - nz, 1)
    if full_rank:
        Rinv = solve_triangular(Rm, np.eye(nz))
        cov_n = Rinv @ Rinv.T
    else:
        cov_n = np.linalg.pinv(Rm.T @ Rm)
    return s2 * cov_n / np.outer(d, d), math.sqrt(s2), full_rank


@dataclass
class PlantFit:
    """A fit: full parameter vector, the fitted ones with standard errors, prediction and scores.

    ``stderr``: by fitted name, ``inf`` where not valid; ``stderr_reasons`` says why.  ``Y`` is
    the free-run prediction of the first record, ``Ys`` of every record.
    """

    plant: Plant
    p: np.ndarray
    free: list[FreeParam]
    values: dict[str, float]
    stderr: dict[str, float]
    Y: np.ndarray
    cost: float
    iterations: int
    converged: bool
    stderr_reasons: dict[str, str] = field(default_factory=dict)
    covariance: np.ndarray | None = None
    Ys: list[np.ndarray] = field(default_factory=list)

    @property
    def residual(self) -> np.ndarray:
        """Measured minus predicted of the first record, (ny, N), SI."""
        return self.plant.data.Y - self.Y

    def nrmse(self, mask: np.ndarray) -> np.ndarray:
        """Per channel RMSE / standard deviation of the measurement on ``mask`` (first record)."""
        return channel_nrmse(self.plant.data.Y, self.Y, mask)

    def per_record(self) -> list[dict[str, Any]]:
        """Per record: its label, estimation and validation NRMSE per channel and the fitted
        initial-state offsets."""
        out = []
        for k, (rec, Y) in enumerate(zip(self.plant.records, self.Ys, strict=True)):
            names = self.plant.x0_names_by_record[k]
            out.append(
                {
                    "source": rec.source,
                    "est_nrmse": channel_nrmse(rec.Y, Y, rec.est) if rec.est.any() else None,
                    "val_nrmse": channel_nrmse(rec.Y, Y, rec.val) if rec.val.any() else None,
                    "x0": {n: self.value(n) for n in names},
                }
            )
        return out

    def value(self, name: str) -> float:
        return float(self.p[self.plant.param_names.index(name)])

    def estimate(self, name: str) -> dict:
        """The fitted parameter ``name`` as an :func:`estimate_entry` (standard error checked)."""
        return estimate_entry(
            self.values[name], self.stderr.get(name), self.stderr_reasons.get(name)
        )

    def derived_estimates(
        self, fn: Callable[[dict[str, float]], dict[str, float]]
    ) -> dict[str, dict]:
        """Quantities ``fn(values)`` derived from the fitted parameters (a mount stiffness c/tau)
        as :func:`estimate_entry` with a first-order (delta-method) standard error; none when a
        parameter they depend on has no valid standard error."""
        base = fn(self.values)
        names = [f.name for f in self.free]
        grads = {n: np.zeros(len(names)) for n in base}
        for j, name in enumerate(names):
            h = 1e-6 * max(abs(self.values[name]), self.free[j].scale)
            bumped = fn({**self.values, name: self.values[name] + h})
            for n in base:
                grads[n][j] = (bumped.get(n, base[n]) - base[n]) / h
        out = {}
        for n, v in base.items():
            used = [names[j] for j in np.flatnonzero(grads[n])]
            bad = [u for u in used if u in self.stderr_reasons]
            if self.covariance is None or bad or not used:
                why = f"derived from {', '.join(bad or used) or 'no fitted parameter'}, " + (
                    "which has no standard error" if bad else "no covariance"
                )
                out[n] = {**estimate_entry(v, None, why), "derived": True}
                continue
            se = float(np.sqrt(max(grads[n] @ self.covariance @ grads[n], 0.0)))
            out[n] = {
                **estimate_entry(
                    v,
                    se,
                    None if se > SE_FLOOR * abs(v) else "below the numerical resolution of the fit",
                ),
                "derived": True,
            }
        return out


def channel_nrmse(Y: np.ndarray, Yhat: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Per channel RMSE divided by the measured standard deviation, on the samples in ``mask``."""
    r = (Y - Yhat)[:, mask]
    return np.sqrt(np.mean(r**2, axis=1)) / np.maximum(Y[:, mask].std(axis=1), 1e-300)


def fit(
    plant: Plant,
    p_start: np.ndarray,
    free: Sequence[FreeParam],
    mask: np.ndarray | Sequence[np.ndarray],
    *,
    max_iter: int = 25,
    tol: float = 1e-7,
) -> PlantFit:
    """Output-error fit of ``free`` over ``mask`` (one per record for several records), residuals
    scaled by each record's channel standard deviations (:func:`solve`), scored by the free run.

    Standard errors: Gauss-Newton, inflated by the residual's mean autocorrelation time; not
    given (``inf``, with the reason) where :func:`stderr_validity` says they do not apply.  A
    simulation that diverges gives a fit whose prediction is not finite (``converged`` False).
    """
    masks = (
        [np.asarray(mask, bool)]
        if isinstance(mask, np.ndarray)
        else [np.asarray(m, bool) for m in mask]
    )
    try:
        sol = solve(plant, p_start, free, masks, max_iter=max_iter, tol=tol)
    except FitNotConverged:
        p = np.asarray(p_start, dtype=float).copy()
        p[[plant.param_names.index(f.name) for f in free]] = [f.init for f in free]
        nan = [np.full_like(r.Y, np.nan) for r in plant.records]
        values = {f.name: float(f.init) for f in free}
        return PlantFit(
            plant,
            p,
            list(free),
            values,
            {n: np.inf for n in values},
            nan[0],
            math.inf,
            0,
            False,
            {},
            None,
            nan,
        )
    Ys = [_safe_sim(plant, sol.p, r) for r in range(len(plant.records))]
    w = [1.0 / r.scale[:, None] for r in plant.records]
    res = [((r.Y - Y) * wr)[:, m] for r, Y, wr, m in zip(plant.records, Ys, w, masks, strict=True)]
    cost = float(sum(np.sum(x**2) for x in res))
    values = {f.name: float(sol.p[plant.param_names.index(f.name)]) for f in free}
    stderr, reasons, cov = standard_errors(sol.J, free, values, res)
    return PlantFit(
        plant,
        sol.p,
        list(free),
        values,
        stderr,
        Ys[0],
        cost,
        sol.iterations,
        sol.stop is None,
        reasons,
        cov,
        Ys,
    )


def _safe_sim(plant: Plant, p: np.ndarray, record: int) -> np.ndarray:
    try:
        return plant.simulate(p, record)
    except (RuntimeError, UserError):
        return np.full_like(plant.records[record].Y, np.nan)


def sensitivities(
    plant: Plant, p: np.ndarray, names: Sequence[str], steps: np.ndarray, Y0: np.ndarray
) -> np.ndarray:
    """Forward differences dY/dp_j (k, ny, N) of the reported channels of the first record at full
    parameters ``p`` (prediction ``Y0``), steps ``steps`` in the parameters' units."""
    idx = [plant.param_names.index(n) for n in names]
    steps = np.asarray(steps, dtype=float)
    P = np.repeat(np.asarray(p, dtype=float)[:, None], len(idx), axis=1)
    P[idx, np.arange(len(idx))] += steps
    try:
        Ys = np.stack(plant.simulate_many(P))
    except (RuntimeError, UserError):
        Ys = np.full((len(idx), *Y0.shape), np.nan)
    return (Ys - Y0[None]) / steps[:, None, None]


def standard_errors(
    J: np.ndarray, free: Sequence[FreeParam], values: dict[str, float], res: list[np.ndarray]
) -> tuple[dict[str, float], dict[str, str], np.ndarray | None]:
    """Gauss-Newton standard errors from the Jacobian ``J`` of the scaled residuals ``res``
    (channels x samples per record) with respect to ``free``, inflated by the residuals' mean
    autocorrelation time; the reasons of those that are not valid (``inf``; see
    :func:`stderr_validity`), and the covariance of the fitted parameters in their units."""
    if not free:
        return {}, {}, None
    names = [f.name for f in free]
    scale = np.array([f.scale for f in free])
    vals = np.array([values[n] for n in names])
    J = np.nan_to_num(J)
    e = np.concatenate([x.ravel() for x in res])
    tau = float(np.mean([autocorrelation_time(row) for x in res for row in x]))
    reasons = stderr_validity(J * scale, names, vals, scale, [(f.lower, f.upper) for f in free])
    try:
        cov, _, _ = covariance(J, e)
        cov = cov * tau
        se = np.sqrt(np.maximum(np.diag(cov), 0))
    except np.linalg.LinAlgError:
        cov, se = None, np.full(len(names), np.inf)
        for nm in names:
            reasons.setdefault(nm, "not identifiable: the Jacobian has no pseudo-inverse")
    for nm, s, v, sc in zip(names, se, vals, scale, strict=True):
        if nm not in reasons and not (np.isfinite(s) and s > SE_FLOOR * max(abs(v), sc)):
            reasons[nm] = (
                f"not identifiable: a standard error of {s:.1e} is below the numerical "
                f"resolution of the fit ({SE_FLOOR:g} relative)"
            )
    return (
        {nm: (np.inf if nm in reasons else float(s)) for nm, s in zip(names, se, strict=True)},
        reasons,
        cov,
    )


def estimate_entry(value: float, stderr: float | None, reason: str | None = None) -> dict:
    """A fitted value for a report: ``value``, ``stderr`` (None when not valid) and
    ``stderr_status`` ("ok" or why the standard error is not given)."""
    ok = reason is None and stderr is not None and bool(np.isfinite(stderr))
    return {
        "value": float(value),
        "stderr": float(stderr) if ok and stderr is not None else None,
        "stderr_status": "ok" if ok else (reason or "not available"),
    }


def format_estimate(entry: dict, digits: int = 4) -> str:
    """``3.79 ± 0.003`` or ``3.79 (standard error: at bound ...)`` for an :func:`estimate_entry`."""
    if entry.get("stderr") is not None:
        return f"{entry['value']:.{digits}g} ± {entry['stderr']:.2g}"
    return f"{entry['value']:.{digits}g} (no standard error: {entry['stderr_status']})"


class Estimator:
    """``fit model``: output-error fit of parameters ``free`` of ``system`` to the outputs
    ``channels`` on a training window (with the initial state), scored on the training and a
    test window; one :class:`Plant` holds both windows, :func:`solve` does the numerics."""

    def __init__(
        self,
        system: ClosedLoop,
        channels: Sequence[str],
        free: Sequence[str],
        options: FitOptions = FitOptions(),
    ):
        m = system.model
        self.system, self.model, self.options = system, m, options
        self.channels = list(channels)
        self.free = list(free)
        if options.interval < 1 or options.substeps < 1:
            raise UserError("--shooting-interval and --substeps must be at least 1")
        if options.init_samples < 2:
            raise UserError("--init-samples must be at least 2")
        self.ich = [m.index("outputs", c) for c in self.channels]
        self.ifree = [m.index("params", n) for n in self.free]
        if len(set(self.free)) != len(self.free):
            raise UserError(f"--free lists a parameter twice: {', '.join(self.free)}")

    def _data(self, rec: Recording, start: int, stop: int, name: str) -> FitData:
        t = rec.t[start:stop]
        signals = {n: rec.channels[n][start:stop] for n in self.model.inputs if n in rec.channels}
        U = SampledExcitation(self.model, t, signals).U
        Y = np.stack([rec.channels[c][start:stop] for c in self.channels])
        everything = np.ones(t.size, bool)
        return FitData(
            t,
            dict(zip(self.model.inputs, U, strict=True)),
            self.channels,
            Y,
            everything,
            np.zeros(t.size, bool),
            source=f"{rec.source} ({name})",
        )

    def _score(
        self,
        plant: Plant,
        record: int,
        name: str,
        start: int,
        stop: int,
        p: np.ndarray,
        scored_from: int,
    ) -> WindowScore:
        Y = plant.records[record].Y
        Ysim = plant.simulate(p, record)
        err = (Y - Ysim)[:, scored_from:]
        rmse = {c: rms(err[i]) for i, c in enumerate(self.channels)}
        nrmse = {
            c: rmse[c] / max(float(np.std(Y[i, scored_from:])), 1e-300)
            for i, c in enumerate(self.channels)
        }
        return WindowScore(
            name,
            start,
            stop,
            plant.records[record].t,
            Y,
            Ysim,
            scored_from,
            plant.x_start(p, record),
            rmse,
            nrmse,
        )

    # -- the fit ---------------------------------------------------------------------------
    def fit(
        self,
        rec: Recording,
        train: tuple[int, int],
        test: tuple[int, int] | None = None,
        *,
        p: np.ndarray | None = None,
        bounds: Mapping[str, tuple[float, float]] | None = None,
        noise: Mapping[str, float] | None = None,
        progress: Any = None,
    ) -> FitResult:
        """Fit on samples ``train = (start, stop)`` of ``rec`` and score ``train`` and ``test``.

        ``p``: starting parameter vector (free entries) and fixed values (others); default the
        spec defaults.  ``bounds``: name -> (lo, hi) for free parameters (default: the spec's
        bounds, else unbounded).  ``noise``: channel -> noise standard deviation (default:
        :func:`noise_level` of the training window).  ``progress``: a tqdm-like bar (``total``,
        ``update``, ``set_description``) advanced per iteration; its total is the iteration limit
        of every pass, so its remaining time is an upper bound.
        """
        t_start = time.perf_counter()

        def say(stage: str) -> None:
            if progress is not None:
                progress.set_description(f"fit model: {stage}")

        def tick() -> None:
            if progress is not None:
                progress.update(1)

        m, opts = self.model, self.options
        self._check_record(rec, train, test)
        p = m.param_defaults.copy() if p is None else np.asarray(p, dtype=float).copy()
        box = self._bounds(bounds or {}, p)
        windows = [("train", train)] + ([("test", test)] if test else [])
        say("building the model's functions")
        plant = Plant(
            self.system,
            [self._data(rec, *w, name) for name, w in windows],
            substeps=opts.substeps,
            interval=opts.interval,
        )
        Y = plant.records[0].Y
        noise = dict(noise or {})
        sigma = self._noise(noise, Y, rec.source)
        pf = plant.parameters(dict(zip(m.param_names, p.tolist(), strict=True)))
        theta0 = p[self.ifree].copy()
        x0_names = plant.x0_names_by_record[0]
        nodes0 = plant.initial_nodes(pf, 0)
        pf[plant.i_x0 : plant.i_x0 + m.nx] = 0.0
        # whole shooting intervals only (as fit model always did; the tail is scored, not fitted)
        used = (Y.shape[1] - 1) // opts.interval * opts.interval + 1
        masks = [np.arange(Y.shape[1]) < used] + [
            np.zeros(r.t.size, bool) for r in plant.records[1:]
        ]
        # pass 1 weights by the differencing noise levels; with several channels whose noise is
        # not given, pass 2 re-weights by each channel's residual RMS (maximum likelihood for
        # unknown per-channel variances), warm-started
        reweight = len(self.channels) > 1 and any(c not in noise for c in self.channels)
        if progress is not None:
            progress.total = opts.max_iter * (2 if reweight else 1) + (opts.max_iter if test else 0)
            progress.refresh()
        iterations, x_guess, sol = 0, nodes0[:, 0] - plant.x_equilibrium(pf), None
        for pass_ in range(2 if reweight else 1):
            if pass_:
                res = Y - plant.simulate(pf, 0)
                sigma = {
                    c: (sigma[c] if c in noise else max(rms(res[i]), 1e-300))
                    for i, c in enumerate(self.channels)
                }
                x_guess = pf[plant.i_x0 : plant.i_x0 + m.nx]
            weights = [1.0 / np.array([sigma[c] for c in self.channels])] * len(plant.records)
            free = [FreeParam(n, float(v), 1.0) for n, v in zip(x0_names, x_guess, strict=True)]
            free += [
                FreeParam(n, float(pf[j]), max(abs(float(pf[j])), 1e-300), lo, hi)
                for n, j, (lo, hi) in zip(self.free, self.ifree, box, strict=True)
            ]
            say(f"fit, pass {pass_ + 1}")
            sol = solve(
                plant,
                pf,
                free,
                masks,
                weights=weights,
                max_iter=opts.max_iter,
                tol=opts.tol,
                on_iteration=tick,
            )
            iterations += sol.iterations
            pf = sol.p
            if progress is not None:  # the pass is over: its unused iterations are not waited for
                progress.n = (pass_ + 1) * opts.max_iter
                progress.refresh()
            if sol.stop is not None:  # report the best point with its scores, flagged
                break
        assert sol is not None
        theta = pf[self.ifree]
        p_hat = pf[: m.np].copy()
        cov, scale, full_rank = covariance(sol.J, sol.e)
        warns = self._warnings(theta, box, full_rank, used, Y.shape[1])
        cov_t = cov[m.nx :, m.nx :]
        stderr = np.sqrt(np.maximum(np.diag(cov_t), 0.0))
        x0 = plant.x_start(pf, 0)
        names_all = [f"x0_{x}" for x in m.states] + self.free
        values_all = np.concatenate([x0, theta])
        scale_all = np.concatenate(
            [np.maximum(np.abs(x0), 1e-300), np.maximum(np.abs(theta0), 1e-300)]
        )
        reasons = stderr_validity(
            sol.J, names_all, values_all, scale_all, [(-math.inf, math.inf)] * m.nx + box
        )
        for name, se, v in zip(self.free, stderr, theta, strict=True):
            if name not in reasons and not se > SE_FLOOR * abs(v):
                reasons[name] = (
                    f"not identifiable: a standard error of {se:.1e} is below the "
                    f"numerical resolution of the fit ({SE_FLOOR:g} relative)"
                )
        reasons = {n: r for n, r in reasons.items() if n in self.free}
        with np.errstate(invalid="ignore", divide="ignore"):
            corr = cov_t / np.outer(stderr, stderr)
        train_score = self._score(plant, 0, "train", *train, pf, 0)
        tau = {
            c: autocorrelation_time(train_score.measured[i] - train_score.simulated[i])
            for i, c in enumerate(self.channels)
        }
        worst = max(tau, key=lambda c: tau[c])
        if tau[worst] > WHITE_TAU_MAX:
            warns.append(
                f"the training residual is not white (integrated autocorrelation time "
                f"{tau[worst]:.1f} samples on {worst}): the standard errors assume white noise "
                f"and are too small by about sqrt(tau) = {math.sqrt(tau[worst]):.1f}x"
            )
        test_score = None
        if test:
            # the test window's initial state from its first init_samples, parameters fixed
            say("initial state of the test window")
            n_init = opts.init_samples
            init_mask = np.zeros(plant.records[1].t.size, bool)
            init_mask[:n_init] = True
            free_x0 = [FreeParam(n, 0.0, 1.0) for n in plant.x0_names_by_record[1]]
            init = solve(
                plant,
                pf,
                free_x0,
                [np.zeros(Y.shape[1], bool), init_mask],
                weights=weights,
                max_iter=opts.max_iter,
                tol=opts.tol,
                on_iteration=tick,
            )
            test_score = self._score(plant, 1, "test", *test, init.p, n_init)
        if progress is not None:
            progress.n = progress.total
            progress.refresh()
        return FitResult(
            model=m.name,
            channels=self.channels,
            channel_units=[m.output_units[i] for i in self.ich],
            free=self.free,
            free_units=[m.param_units[i] for i in self.ifree],
            values=theta,
            stderr=stderr,
            correlation=corr,
            start_values=theta0,
            bounds=box,
            p=p_hat,
            param_names=list(m.param_names),
            noise=sigma,
            residual_scale=scale,
            train=train_score,
            test=test_score,
            iterations=iterations,
            seconds=time.perf_counter() - t_start,
            options=opts,
            warnings=warns,
            stderr_reasons=reasons,
            converged=sol.stop is None,
            stop_reason=sol.stop or "",
            residual_tau=tau,
        )

    def _check_record(
        self, rec: Recording, train: tuple[int, int], test: tuple[int, int] | None
    ) -> None:
        n = rec.t.size
        # a driven point's rate is differentiated from its motion when the record lacks it
        needed = [
            n for n in self.model.inputs if not (n.endswith("_dot") and n[:-4] in rec.channels)
        ]
        for name in [*needed, *self.channels]:
            if name not in rec.channels:
                raise UserError(
                    f"{rec.source}: no channel {name!r} (channels: "
                    f"{', '.join(rec.channels)}); rename columns with --map OLD=NEW"
                )
            bad = np.flatnonzero(~np.isfinite(rec.channels[name]))
            if bad.size:
                raise UserError(
                    f"{rec.source}: channel {name!r} has {bad.size} missing or "
                    f"non-finite samples (first at sample {bad[0]})"
                )
        steps = np.diff(rec.t)
        if not np.all(steps > 0) or np.ptp(steps) > 1e-6 * np.mean(steps):
            raise UserError(
                f"{rec.source}: time must increase uniformly (steps from "
                f"{steps.min():.6g} to {steps.max():.6g} s)"
            )
        for label, win in (("train", train), ("test", test)):
            if win is not None and not (0 <= win[0] < win[1] <= n):
                raise UserError(
                    f"{rec.source}: {label} window samples {win[0]}:{win[1]} are "
                    f"outside the record (0:{n})"
                )
        if test is not None and test[1] - test[0] <= self.options.init_samples:
            raise UserError(
                f"{rec.source}: the test window has {test[1] - test[0]} samples; it "
                f"needs more than --init-samples ({self.options.init_samples})"
            )
        n_unknown = self.model.nx + len(self.free)
        need = MIN_RESIDUALS_PER_UNKNOWN * n_unknown
        have = (train[1] - train[0]) * len(self.channels)
        if train[1] - train[0] < self.options.interval + 1 or have < need:
            raise UserError(
                f"{rec.source}: the training window is too short: {train[1] - train[0]} samples x "
                f"{len(self.channels)} channel(s) = {have} residuals for {n_unknown} unknowns "
                f"({len(self.free)} parameters + {self.model.nx} initial states); need at least "
                f"{need} residuals and one shooting interval ({self.options.interval + 1} samples)"
            )

    def _bounds(
        self, given: Mapping[str, tuple[float, float]], p: np.ndarray
    ) -> list[tuple[float, float]]:
        unknown = sorted(set(given) - set(self.free))
        if unknown:
            raise UserError(
                f"--bounds names {unknown}, which are not free parameters "
                f"(--free {','.join(self.free)})"
            )
        box = []
        for name, j in zip(self.free, self.ifree, strict=True):
            lo, hi = given.get(name) or self.model.param_bounds[j] or (-math.inf, math.inf)
            if not lo < hi:
                raise UserError(f"bounds of {name}: need LO < HI, got {lo}:{hi}")
            if not lo <= p[j] <= hi:
                raise UserError(
                    f"the starting value {name} = {p[j]:g} is outside its bounds "
                    f"{lo:g}:{hi:g}; give --start {name}=VALUE inside them"
                )
            box.append((float(lo), float(hi)))
        return box

    def _noise(self, given: Mapping[str, float], Y: np.ndarray, source: str) -> dict[str, float]:
        unknown = sorted(set(given) - set(self.channels))
        if unknown:
            raise UserError(
                f"--noise names {unknown}, which are not fitted channels "
                f"({', '.join(self.channels)})"
            )
        sigma = {}
        for i, c in enumerate(self.channels):
            s = (
                float(given[c])
                if c in given
                else max(noise_level(Y[i]), quantisation_step(Y[i]) / math.sqrt(12))
            )
            if not (s > 0 and math.isfinite(s)):
                raise UserError(
                    f"{source}: channel {c!r} has noise level {s:g} (a constant or "
                    f"noise-free channel?); give --noise {c}=SIGMA"
                )
            sigma[c] = s
        return sigma

    def _warnings(
        self, theta: np.ndarray, box: list[tuple[float, float]], full_rank: bool, used: int, n: int
    ) -> list[str]:
        warns = []
        for name, v, (lo, hi) in zip(self.free, theta, box, strict=True):
            if v <= lo or v >= hi:
                warns.append(
                    f"{name} = {v:g} is at its bound {lo:g}:{hi:g}; its standard error "
                    "assumes an unconstrained optimum"
                )
        if not full_rank:
            warns.append(
                "the Jacobian is rank deficient: some parameters (or initial states) "
                "are not identifiable from these channels; standard errors are unreliable"
            )
        if used < n:
            warns.append(
                f"the parameters were fitted on the first {used} of {n} training samples (whole "
                f"shooting intervals of {self.options.interval}); the training score covers all {n}"
            )
        return warns
