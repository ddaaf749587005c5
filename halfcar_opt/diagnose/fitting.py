"""Output-error fits of a spec (and its augmentations) to a recording, built for many fast refits.

A :class:`Plant` is a derived model (internal states of elements included: they are spec
``states``) plus a *measurement model* (per-channel bias, gain and delay).  Its
simulation is one CasADi Function (classic RK4, inputs linearly interpolated between samples,
``mapaccum`` over the record) mapped over several parameter sets at once, so a finite-difference
Jacobian costs one call.  :func:`fit` is a bounded Levenberg-Marquardt on channel residuals
scaled by each channel's measured standard deviation, over the *estimation* samples only.

The simulation starts at the static equilibrium of the current parameters plus an initial-state
offset: the trailing parameters ``x0_<state>`` (0 by default; internal states start at their
``initial``), which
:func:`fit` can estimate like any parameter, so records that do not start at rest (Silverbox) need
no burn-in.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from halfcar_opt.engine.estimation import SE_FLOOR, autocorrelation_time, stderr_validity
from halfcar_opt.engine.integrators import compile_function, rk4_step
from halfcar_opt.engine.model import Model
from halfcar_opt.errors import UserError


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
    """A fitted parameter: start value, scale (typical size), bounds (SI)."""

    name: str
    init: float
    scale: float
    lower: float = -np.inf
    upper: float = np.inf


@dataclass
class FitData:
    """A recording prepared for fitting: inputs by name, measured channels, sample masks."""

    t: np.ndarray
    inputs: dict[str, np.ndarray]
    channels: list[str]
    Y: np.ndarray
    est: np.ndarray
    val: np.ndarray
    scale: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        self.scale = np.maximum(self.Y[:, self.est | self.val].std(axis=1), 1e-300)

    @property
    def dt(self) -> float:
        return float(self.t[1] - self.t[0])


class Plant:
    """``model`` + measurement terms, simulated on ``data``'s time grid (``compiled=False``:
    CasADi's virtual machine instead of gcc, for one-off replays such as a step check)."""

    def __init__(
        self,
        model: Model,
        data: FitData,
        *,
        measurement: Sequence[MeasurementTerm] = (),
        substeps: int = 2,
        inputs: dict[str, np.ndarray] | None = None,
        compiled: bool = True,
    ):
        self.model, self.data = model, data
        self.measurement = list(measurement)
        self.substeps = int(substeps)
        missing = [c for c in data.channels if c not in model.outputs]
        if missing:
            raise UserError(
                f"the spec '{model.name}' cannot predict channel(s) {missing} "
                f"(its outputs: {', '.join(model.outputs)})"
            )
        self.out_idx = [model.outputs.index(c) for c in data.channels]
        self.x0_names = [f"x0_{s}" for s in model.states]
        self.param_names = [*model.param_names, *(m.name for m in self.measurement), *self.x0_names]
        self.defaults = np.array(
            [*model.param_defaults, *(m.default for m in self.measurement), *np.zeros(model.nx)]
        )
        self.n_dyn = model.np
        self.i_x0 = self.n_dyn + len(self.measurement)
        self.U = self._inputs(inputs or data.inputs)
        self._build(compiled)

    # -- construction ----------------------------------------------------------------
    def _inputs(self, signals: dict[str, np.ndarray]) -> np.ndarray:
        missing = [n for n in self.model.inputs if n not in signals]
        if missing:
            raise UserError(
                f"the spec '{self.model.name}' needs input(s) {missing}; the recording "
                f"gives {sorted(signals)}"
            )
        return np.stack([np.asarray(signals[n], dtype=float) for n in self.model.inputs])

    def _symbolic(self, x: ca.SX, u: ca.SX, p: ca.SX) -> tuple[ca.SX, ca.SX]:
        m = self.model
        if m.nf:
            raise UserError(
                f"the spec '{m.name}' has open force ports {m.ports}: diagnose needs "
                "every force in the spec (give a damper law)"
            )
        e = m.casadi_expressions(x, u, ca.SX(0, 1), p)
        return e["rhs"], e["outputs"][self.out_idx]

    def _build(self, compiled: bool = True) -> None:
        m = self.model
        nx = m.nx
        x, u, p = ca.SX.sym("x", nx), ca.SX.sym("u", m.nu), ca.SX.sym("p", self.n_dyn)
        rhs, out = self._symbolic(x, u, p)
        f = ca.Function("f", [x, u, p], [rhs])
        self.out_fun = ca.Function("y", [x, u, p], [out])
        step = rk4_step(f, "rk4")
        n = self.data.t.size
        s = self.substeps
        acc = step.mapaccum("roll", (n - 1) * s, [0], [0])
        x0s = ca.MX.sym("x0", nx)
        ps = ca.MX.sym("p", self.n_dyn)
        U0, Um, U1 = (ca.MX.sym(k, m.nu, (n - 1) * s) for k in ("U0", "Um", "U1"))
        H = ca.MX.sym("H", 1, (n - 1) * s)
        Xs = acc(x0s, U0, Um, U1, ps, H)
        X = ca.horzcat(x0s, Xs[:, s - 1 :: s])
        Us = ca.MX.sym("Us", m.nu, n)
        Y = self.out_fun.map(n)(X, Us, ps)
        sim = ca.Function("diagnose_sim", [x0s, U0, Um, U1, H, Us, ps], [Y, X])
        self.sim = (compile_function(sim) if compiled else None) or sim
        self._maps: dict[int, ca.Function] = {}
        # per-step inputs: linear interpolation of the samples
        frac = np.arange(s) / s
        t = self.data.t
        fine = np.append((t[:-1, None] + np.diff(t)[:, None] * frac).ravel(), t[-1])
        mid = (fine[:-1] + fine[1:]) / 2
        uf = np.stack([np.interp(fine, t, r) for r in self.U])
        self.step_inputs = (
            uf[:, :-1],
            np.stack([np.interp(mid, t, r) for r in self.U]),
            uf[:, 1:],
            np.diff(fine)[None, :],
        )

    def _batch(self, k: int) -> ca.Function:
        if k not in self._maps:
            self._maps[k] = self.sim.map(k) if k > 1 else self.sim
        return self._maps[k]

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

    def x_start(self, p: np.ndarray) -> np.ndarray:
        """Initial state: the equilibrium plus the offsets ``x0_<state>`` of full parameters ``p``."""
        x0 = self.x_equilibrium(p)
        x0[: self.model.nx] += p[self.i_x0 : self.i_x0 + self.model.nx]
        return x0

    def simulate_many(self, P: np.ndarray) -> list[np.ndarray]:
        """Reported channels (measurement model applied) for each column of ``P`` (full params)."""
        P = np.atleast_2d(np.asarray(P, dtype=float).T).T
        k = P.shape[1]
        x0 = np.column_stack([self.x_start(P[:, j]) for j in range(k)])
        U0, Um, U1, H = self.step_inputs
        Yabs, _ = self._batch(k)(x0, U0, Um, U1, H, self.U, P[: self.n_dyn])
        Yabs = np.array(Yabs)
        ny, n = len(self.out_idx), self.data.t.size
        out = []
        feq = self.model.from_equilibrium[self.out_idx]
        for j in range(k):
            y = Yabs[:, j * n : (j + 1) * n]
            x_eq = self.x_equilibrium(P[:, j])
            off = np.array(self.out_fun(x_eq, np.zeros(self.model.nu), P[: self.n_dyn, j])).ravel()
            y = y - np.where(feq, off, 0.0)[:, None]
            out.append(self._measure(y.reshape(ny, n), P[:, j]))
        return out

    def simulate(self, p: np.ndarray) -> np.ndarray:
        """Reported channels (ny, N) for full parameters ``p``."""
        return self.simulate_many(np.asarray(p, dtype=float)[:, None])[0]

    def states(self, p: np.ndarray) -> np.ndarray:
        """State trajectory (nx, N) for full parameters ``p``."""
        x0 = self.x_start(p)
        U0, Um, U1, H = self.step_inputs
        return np.array(self.sim(x0, U0, Um, U1, H, self.U, p[: self.n_dyn])[1])

    def _measure(self, y: np.ndarray, p: np.ndarray) -> np.ndarray:
        if not self.measurement:
            return y
        y = y.copy()
        t = self.data.t
        base = self.n_dyn
        # delay first, then gain and bias
        for order in ("delay", "gain", "bias"):
            for j, term in enumerate(self.measurement):
                if term.kind != order:
                    continue
                i = self.data.channels.index(term.channel)
                val = p[base + j]
                if order == "delay":
                    y[i] = np.interp(t - val, t, y[i])
                elif order == "gain":
                    y[i] = val * y[i]
                else:
                    y[i] = y[i] + val
        return y


@dataclass
class PlantFit:
    """A fit: full parameter vector, the fitted ones with standard errors, prediction and scores.

    ``stderr``: by fitted name, ``inf`` where not valid; ``stderr_reasons`` says why.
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

    @property
    def residual(self) -> np.ndarray:
        """Measured minus predicted, (ny, N), SI."""
        return self.plant.data.Y - self.Y

    def nrmse(self, mask: np.ndarray) -> np.ndarray:
        """Per channel RMSE / standard deviation of the measurement on ``mask``."""
        return channel_nrmse(self.plant.data.Y, self.Y, mask)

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
    mask: np.ndarray,
    *,
    max_iter: int = 25,
    tol: float = 1e-7,
) -> PlantFit:
    """Bounded Levenberg-Marquardt on the scaled residuals over ``mask``; FD Jacobian in one call."""
    data = plant.data
    idx = [plant.param_names.index(f.name) for f in free]
    init = np.array([f.init for f in free])
    scale = np.array([f.scale for f in free])
    lo = (np.array([f.lower for f in free]) - init) / scale
    hi = (np.array([f.upper for f in free]) - init) / scale
    w = 1.0 / data.scale[:, None]

    def full(z: np.ndarray) -> np.ndarray:
        p = np.asarray(p_start, dtype=float).copy()
        p[idx] = init + scale * z
        return p

    def resid(Y: np.ndarray) -> np.ndarray:
        return ((data.Y - Y) * w)[:, mask].ravel()

    def evaluate(z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        Y = _safe_sim(plant, full(z))
        return Y, resid(Y)

    z = np.zeros(len(free))
    Y, r = evaluate(z)
    cost = float(r @ r)
    lam = 1e-3
    it = 0
    converged = not free
    J = np.zeros((r.size, len(free)))
    for it in range(1, max_iter + 1):  # noqa: B007 - the count is returned
        if not free:
            break
        J = _jacobian(plant, free, full(z), z, Y, mask, w)
        g = J.T @ r
        A = J.T @ J
        improved = False
        for _ in range(12):
            step = np.linalg.solve(A + lam * (np.diag(np.diag(A)) + 1e-12 * np.eye(len(z))), -g)
            z_new = np.clip(z + step, lo, hi)
            Y_new, r_new = evaluate(z_new)
            c_new = float(r_new @ r_new)
            if np.isfinite(c_new) and c_new < cost:
                rel = (cost - c_new) / max(cost, 1e-300)
                z, Y, r, cost = z_new, Y_new, r_new, c_new
                lam = max(lam / 5, 1e-9)
                improved = True
                break
            lam *= 8
        if not improved or rel < tol:
            converged = True
            break
    if free:
        J = _jacobian(plant, free, full(z), z, Y, mask, w)
    values = dict(zip([f.name for f in free], (init + scale * z).tolist(), strict=True))
    stderr, reasons, cov = _stderr(J, r, free, init + scale * z, data, Y, mask)
    return PlantFit(
        plant, full(z), list(free), values, stderr, Y, cost, it, converged, reasons, cov
    )


def _safe_sim(plant: Plant, p: np.ndarray) -> np.ndarray:
    try:
        Y = plant.simulate(p)
    except (RuntimeError, UserError):
        return np.full_like(plant.data.Y, np.nan)
    return Y


def sensitivities(
    plant: Plant, p: np.ndarray, names: Sequence[str], steps: np.ndarray, Y0: np.ndarray
) -> np.ndarray:
    """Forward differences dY/dp_j (k, ny, N) of the reported channels at full parameters ``p``
    (prediction ``Y0``), steps ``steps`` in the parameters' units, in one batched simulation."""
    idx = [plant.param_names.index(n) for n in names]
    steps = np.asarray(steps, dtype=float)
    P = np.repeat(np.asarray(p, dtype=float)[:, None], len(idx), axis=1)
    P[idx, np.arange(len(idx))] += steps
    try:
        Ys = np.stack(plant.simulate_many(P))
    except (RuntimeError, UserError):
        Ys = np.full((len(idx), *Y0.shape), np.nan)
    return (Ys - Y0[None]) / steps[:, None, None]


def _jacobian(
    plant: Plant,
    free: Sequence[FreeParam],
    p: np.ndarray,
    z: np.ndarray,
    Y: np.ndarray,
    mask: np.ndarray,
    w: np.ndarray,
) -> np.ndarray:
    """Jacobian of the scaled residuals over ``mask`` in the scaled variables ``z``."""
    scale = np.array([f.scale for f in free])
    S = sensitivities(
        plant, p, [f.name for f in free], 1e-6 * np.maximum(1.0, np.abs(z)) * scale, Y
    )
    cols = -(S * w[None])[:, :, mask].reshape(len(free), -1).T * scale
    return np.nan_to_num(cols)


def _stderr(
    J: np.ndarray,
    r: np.ndarray,
    free: Sequence[FreeParam],
    values: np.ndarray,
    data: FitData,
    Y: np.ndarray,
    mask: np.ndarray,
) -> tuple[dict[str, float], dict[str, str], np.ndarray | None]:
    """Gauss-Newton standard errors, inflated by the residual's autocorrelation time, the
    reasons of those that are not valid (their error is ``inf``; see :func:`stderr_validity`),
    and the covariance of the fitted parameters in their units (None without a pseudo-inverse)."""
    if not free:
        return {}, {}, None
    names = [f.name for f in free]
    scale = np.array([f.scale for f in free])
    n, k = J.shape
    s2 = float(r @ r) / max(n - k, 1)
    tau = np.mean([autocorrelation_time(row[mask]) for row in (data.Y - Y)])
    reasons = stderr_validity(J, names, values, scale, [(f.lower, f.upper) for f in free])
    d = np.linalg.norm(J, axis=0)
    d[~(d > 0)] = 1.0
    try:  # in column-normalised variables: the parameters' scales do not limit the precision
        Jn = J / d
        cov = np.linalg.pinv(Jn.T @ Jn) / np.outer(d, d) * s2 * tau * np.outer(scale, scale)
        se = np.sqrt(np.maximum(np.diag(cov), 0))
    except np.linalg.LinAlgError:
        cov, se = None, np.full(k, np.inf)
        for nm in names:
            reasons.setdefault(nm, "not identifiable: the Jacobian has no pseudo-inverse")
    for nm, e, v, sc in zip(names, se, values, scale, strict=True):
        if nm not in reasons and not (np.isfinite(e) and e > SE_FLOOR * max(abs(v), sc)):
            reasons[nm] = (
                f"not identifiable: a standard error of {e:.1e} is below the numerical "
                f"resolution of the fit ({SE_FLOOR:g} relative)"
            )
    return (
        {nm: (np.inf if nm in reasons else float(e)) for nm, e in zip(names, se, strict=True)},
        reasons,
        cov,
    )


def estimate_entry(value: float, stderr: float | None, reason: str | None = None) -> dict:
    """A fitted value for a report: ``value``, ``stderr`` (None when not valid) and
    ``stderr_status`` ("ok" or why the standard error is not given)."""
    ok = reason is None and stderr is not None and bool(np.isfinite(stderr))
    return {
        "value": float(value),
        "stderr": float(stderr) if ok else None,
        "stderr_status": "ok" if ok else (reason or "not available"),
    }


def format_estimate(entry: dict, digits: int = 4) -> str:
    """``3.79 ± 0.003`` or ``3.79 (standard error: at bound ...)`` for an :func:`estimate_entry`."""
    if entry.get("stderr") is not None:
        return f"{entry['value']:.{digits}g} ± {entry['stderr']:.2g}"
    return f"{entry['value']:.{digits}g} (no standard error: {entry['stderr_status']})"
