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
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, cast

import casadi as ca
import numpy as np
from scipy.linalg import solve_triangular
from scipy.optimize import lsq_linear

from halfcar_opt.engine.excitation import SampledExcitation
from halfcar_opt.engine.integrators import Simulator, rk4_step
from halfcar_opt.engine.metrics import rms
from halfcar_opt.engine.model import Sym
from halfcar_opt.engine.recording import Recording, quantisation_step
from halfcar_opt.engine.system import ClosedLoop
from halfcar_opt.errors import UserError

#: Residuals needed per unknown (parameters + initial states) in the training window.
MIN_RESIDUALS_PER_UNKNOWN = 5
#: Largest scaled continuity defect accepted at convergence.
DEFECT_TOL = 1e-6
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


class _ShootingProblem:
    """CasADi Functions of one interval of ``K`` samples (built once) and the condensed LM."""

    def __init__(
        self, system: ClosedLoop, channels: list[int], free: list[int], K: int, substeps: int
    ):
        m = system.model
        self.model, self.channels, self.free = m, channels, free
        self.K, self.S = K, substeps
        self.nx, self.npf, self.ny = m.nx, len(free), len(channels)
        self.nz = self.nx + self.npf
        step = rk4_step(system.functions["rhs"])
        out = system.functions["outputs"]
        n = K * substeps
        s, theta, pfix = ca.SX.sym("s", m.nx), ca.SX.sym("theta", self.npf), ca.SX.sym("p", m.np)
        U0, Um, U1 = (ca.SX.sym(name, m.nu, n) for name in ("U0", "Um", "U1"))
        H = ca.SX.sym("H", 1, n)
        p = _full_parameters(pfix, theta, free)
        x, ys = s, []
        for j in range(n):
            x = step(x, U0[:, j], Um[:, j], U1[:, j], p, H[0, j])
            if (j + 1) % substeps == 0:
                ys.append(out(x, U1[:, j], p)[channels])
        Y = ca.horzcat(*ys)
        z = ca.vertcat(s, theta)
        jac = ca.jacobian(ca.vertcat(x, ca.vec(Y)), z)
        self.interval = ca.Function("ms_interval", [s, U0, Um, U1, H, theta, pfix], [x, Y, jac])
        u = ca.SX.sym("u", m.nu)
        y0 = out(s, u, p)[channels]
        self.node_output = ca.Function(
            "ms_node_output", [s, u, theta, pfix], [y0, ca.jacobian(y0, z)]
        )
        self.offset = _offset_function(m, channels, free)

    # -- evaluation ------------------------------------------------------------------------
    def evaluate(
        self, data: _Segments, nodes: np.ndarray, theta: np.ndarray, pfix: np.ndarray
    ) -> dict[str, np.ndarray]:
        """Weighted residuals, defects and Jacobian blocks at ``(nodes, theta)``."""
        nx, ny, K, M = self.nx, self.ny, self.K, data.M
        xend, Y, jac = data.mapped(nodes, data.U0, data.Um, data.U1, data.H, theta, pfix)
        y0, j0 = self.node_output(nodes[:, 0], data.u_first, theta, pfix)
        off, doff = self.offset(theta, pfix)
        off, doff = np.array(off).ravel(), np.array(doff).reshape(ny, self.npf)
        jac = np.array(jac).reshape(nx + ny * K, M, self.nz).transpose(1, 0, 2)
        Ymod = np.array(Y).T.reshape(M, K * ny) - np.tile(off, K)
        w_rows = np.tile(data.weights, K)
        e_int = w_rows * (data.Y_int - Ymod)
        e0 = data.weights * (data.y_first - (np.array(y0).ravel() - off))
        JYs = jac[:, nx:, :nx]
        JYt = jac[:, nx:, nx:] - np.tile(doff, (K, 1))[None]
        J0 = np.array(j0).reshape(ny, self.nz)
        J0[:, nx:] -= doff
        xend = np.array(xend)
        return {
            "e_int": e_int,
            "e0": e0,
            "c": xend[:, :-1] - nodes[:, 1:],
            "G": jac[:, :nx, :nx],
            "P": jac[:, :nx, nx:],
            "JYs": JYs,
            "JYt": JYt,
            "J0": J0,
            "w_rows": w_rows,
            "w0": data.weights,
        }

    def condense(
        self, ev: dict[str, np.ndarray]
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Condensed weighted Jacobian ``J`` and residual ``b`` (``e_lin = b + J dz``), and the
        node-step maps ``A`` (M, nx, nz), ``a`` (M, nx) with ``ds_i = A_i dz + a_i``."""
        nx, nz = self.nx, self.nz
        G, P, c = ev["G"], ev["P"], ev["c"]
        M = G.shape[0]
        A = np.zeros((M, nx, nz))
        a = np.zeros((M, nx))
        A[0, :, :nx] = np.eye(nx)
        for i in range(M - 1):
            A[i + 1] = G[i] @ A[i]
            A[i + 1, :, nx:] += P[i]
            a[i + 1] = G[i] @ a[i] + c[:, i]
        Jint = ev["JYs"] @ A
        Jint[:, :, nx:] += ev["JYt"]
        Jint *= -ev["w_rows"][None, :, None]
        bint = ev["e_int"] - ev["w_rows"][None, :] * (ev["JYs"] @ a[:, :, None])[:, :, 0]
        J0 = -ev["w0"][:, None] * ev["J0"]
        J = np.vstack([J0, Jint.reshape(-1, nz)])
        b = np.concatenate([ev["e0"], bint.ravel()])
        return J, b, A, a

    # -- the Levenberg-Marquardt iteration on the condensed problem -------------------------
    def solve(
        self,
        data: _Segments,
        nodes: np.ndarray,
        theta: np.ndarray,
        pfix: np.ndarray,
        bounds: list[tuple[float, float]],
        options: FitOptions,
        names: list[str],
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, int, str | None]:
        """Minimise from ``(nodes, theta)``; returns nodes, theta, J, e (at the optimum or the
        best point), iterations, and None when converged or else why it stopped (with the best
        point and what to try).  A simulation that diverges raises :class:`FitNotConverged`."""
        lo = np.array([b[0] for b in bounds], dtype=float)
        hi = np.array([b[1] for b in bounds], dtype=float)
        x_scale = np.maximum(np.std(nodes, axis=1), 1e-9 * (1 + np.max(np.abs(nodes))))
        x_scale = np.maximum(x_scale, 1e-12)[:, None]
        rho, mu, nu = 0.0, 1e-3, 2.0

        def merit(ev: dict[str, np.ndarray], rho: float) -> tuple[float, float, float]:
            sse = 0.5 * (np.sum(ev["e_int"] ** 2) + np.sum(ev["e0"] ** 2))
            viol = np.abs(ev["c"] / x_scale)
            return (
                sse + rho * float(np.sum(viol)),
                float(np.sum(viol)),
                float(np.max(viol)) if viol.size else 0.0,
            )

        ev = self.evaluate(data, nodes, theta, pfix)
        for iteration in range(1, options.max_iter + 1):
            J, b, A, a = self.condense(ev)
            if not (np.all(np.isfinite(J)) and np.all(np.isfinite(b))):
                raise self._failure(
                    names,
                    theta,
                    iteration,
                    "the model or its Jacobian became non-finite (the simulation diverged)",
                )
            d = np.linalg.norm(J, axis=0)
            d[d == 0] = 1.0
            Q, R = np.linalg.qr(J / d)
            qb = Q.T @ b
            rest = max(float(b @ b - qb @ qb), 0.0)
            phi, l1, vmax = merit(ev, rho)
            sse = phi - rho * l1
            while True:
                y = self._lm_step(R, qb, mu, d, theta, lo, hi)
                dz = y / d
                model_val = 0.5 * (float(np.sum((R @ y + qb) ** 2)) + rest)
                if l1 > 0:
                    lam = self._multipliers(ev, b + J @ dz) * x_scale.T
                    rho = max(rho, 1.1 * float(np.max(np.abs(lam))), (model_val - sse) / (0.5 * l1))
                phi, l1, vmax = merit(ev, rho)
                pred = phi - model_val
                if pred <= options.tol * max(phi, 1e-300) and vmax < DEFECT_TOL:
                    return nodes, theta, J, b, iteration, None
                dnodes = (A @ dz + a).T
                trial_nodes, trial_theta = nodes + dnodes, np.clip(theta + dz[self.nx :], lo, hi)
                trial = self.evaluate(data, trial_nodes, trial_theta, pfix)
                phi_new = merit(trial, rho)[0]
                ratio = (phi - phi_new) / pred if np.isfinite(phi_new) and pred > 0 else -1.0
                pass
                if ratio > 1e-4:
                    mu = max(mu * (0.1 if ratio > 0.75 else 0.3 if ratio > 0.25 else 2.0), MU_MIN)
                    nu = 2.0
                    nodes, theta, ev = trial_nodes, trial_theta, trial
                    break
                mu *= nu
                nu *= 2.0
                if mu > 1e16:
                    return (
                        nodes,
                        theta,
                        J,
                        b,
                        iteration,
                        str(
                            self._failure(
                                names,
                                theta,
                                iteration,
                                "no step reduces the cost any "
                                "more (Levenberg-Marquardt damping exhausted)",
                            )
                        ),
                    )
        J, b, _, _ = self.condense(ev)
        return (
            nodes,
            theta,
            J,
            b,
            options.max_iter,
            str(
                self._failure(
                    names,
                    theta,
                    options.max_iter,
                    f"the iteration limit ({options.max_iter}) was reached",
                )
            ),
        )

    def _multipliers(self, ev: dict[str, np.ndarray], e_lin: np.ndarray) -> np.ndarray:
        """Multipliers (M-1, nx) of the linearised continuity constraints at the step whose
        linearised weighted residuals are ``e_lin`` (backward adjoint recursion)."""
        G = ev["G"]
        M = G.shape[0]
        e_int = e_lin[self.ny :].reshape(M, -1) * ev["w_rows"][None, :]
        g = -np.einsum("mrk,mr->mk", ev["JYs"], e_int)
        lam = np.zeros((M - 1, self.nx))
        if M > 1:
            lam[M - 2] = g[M - 1]
            for i in range(M - 3, -1, -1):
                lam[i] = g[i + 1] + G[i + 1].T @ lam[i + 1]
        return lam

    @staticmethod
    def _lm_step(
        R: np.ndarray,
        qb: np.ndarray,
        mu: float,
        d: np.ndarray,
        theta: np.ndarray,
        lo: np.ndarray,
        hi: np.ndarray,
    ) -> np.ndarray:
        """Scaled step ``y = d * dz`` minimising ``|R y + qb|^2 + mu |y|^2`` within the bounds."""
        nz = R.shape[1]
        npf = theta.size
        y = np.linalg.solve(R.T @ R + mu * np.eye(nz), -R.T @ qb)
        ylo = np.full(nz, -np.inf)
        yhi = np.full(nz, np.inf)
        if npf:
            ylo[nz - npf :] = (lo - theta) * d[nz - npf :]
            yhi[nz - npf :] = (hi - theta) * d[nz - npf :]
        if np.all(y >= ylo) and np.all(y <= yhi):
            return y
        A = np.vstack([R, math.sqrt(mu) * np.eye(nz)])
        rhs = -np.concatenate([qb, np.zeros(nz)])
        return lsq_linear(A, rhs, bounds=(ylo, np.maximum(yhi, ylo))).x

    def _failure(
        self, names: list[str], theta: np.ndarray, iteration: int, reason: str
    ) -> FitNotConverged:
        point = (
            ", ".join(f"{n}={v:.6g}" for n, v in zip(names, theta, strict=True))
            or "(no parameters)"
        )
        return FitNotConverged(
            f"fit did not converge after {iteration} iteration(s): {reason}. Best point found "
            f"(lowest merit): {point}. Try: starting values closer to the truth (--start NAME=VALUE, e.g. from a "
            "fit with fewer free parameters), fewer free parameters, bounds (--bounds NAME=LO:HI), "
            "a shorter --shooting-interval, more --substeps, or a larger --max-iter"
        )


@dataclass
class _Segments:
    """Window data cut into ``M`` intervals: RK4 inputs per step, measurements, weights."""

    M: int
    U0: np.ndarray
    Um: np.ndarray
    U1: np.ndarray
    H: np.ndarray
    u_first: np.ndarray
    y_first: np.ndarray
    Y_int: np.ndarray
    weights: np.ndarray
    mapped: ca.Function


def _full_parameters(pfix: Sym, theta: Sym, free: list[int]) -> Sym:
    """The parameter vector with the free entries taken from ``theta``."""
    entries = [theta[free.index(j)] if j in free else pfix[j] for j in range(pfix.shape[0])]
    return ca.vertcat(*entries)


def _offset_function(model, channels: list[int], free: list[int]) -> ca.Function:
    """``(theta, p) -> (offset, d offset / d theta)`` of the chosen channels (static equilibrium
    value of the ``from_equilibrium`` ones; the static equilibrium by closed form or Newton)."""
    theta, pfix = ca.MX.sym("theta", len(free)), ca.MX.sym("p", model.np)
    p = _full_parameters(pfix, theta, free)
    mask = model.from_equilibrium[channels].astype(float)
    if not mask.any():
        off = ca.MX.zeros(len(channels))
    else:
        if model.module.EQUILIBRIUM_CLOSED_FORM:
            q = ca.vertcat(*model.module.equilibrium(p, ca))
        else:
            qs, ps = ca.MX.sym("q", model.nq), ca.MX.sym("p", model.np)
            g = ca.Function(
                "static", [qs, ps], [ca.vertcat(*model.module.static_residual(qs, ps, ca))]
            )
            q = ca.rootfinder("equilibrium", "newton", g)(ca.DM.zeros(model.nq), p)
        x_eq = model.state_at_rest(q, p)
        F0, u0 = ca.MX.zeros(model.nf), ca.MX.zeros(model.nu)
        y_eq = model.casadi_expressions(x_eq, u0, F0, p)["outputs"][channels]
        off = y_eq * ca.DM(mask)
    return ca.Function("ms_offset", [theta, pfix], [off, ca.jacobian(off, theta)])


def _segments(
    problem: _ShootingProblem, sim: Simulator, Y: np.ndarray, weights: np.ndarray, pfix: np.ndarray
) -> _Segments:
    """Cut a window (simulator grid ``sim.t``, measurements ``Y``) into whole intervals."""
    K, S = problem.K, problem.S
    M = (Y.shape[1] - 1) // K
    U0, Um, U1, H = sim.rk4_inputs(1.0, pfix)
    n = M * K * S
    U_first = sim.excitation.values(sim.t[:1], 1.0, pfix)[:, 0]
    return _Segments(
        M=M,
        U0=U0[:, :n],
        Um=Um[:, :n],
        U1=U1[:, :n],
        H=H[:, :n],
        u_first=U_first,
        y_first=Y[:, 0],
        Y_int=Y[:, 1 : M * K + 1].T.reshape(M, K * Y.shape[0]),
        weights=weights,
        mapped=problem.interval.map(M),
    )


def _simulate_channels(
    sim: Simulator, channels: list[str], p: np.ndarray, x0: np.ndarray
) -> np.ndarray:
    """Free-run simulation of the reported ``channels`` (ny, N) from ``x0``."""
    run = sim.run(p, x0=x0)
    return np.stack([run.channel(c) for c in channels])


def _statistics(J: np.ndarray, e: np.ndarray, nx: int) -> tuple[np.ndarray, float, bool]:
    """Covariance of the unknowns ``(x0, theta)``, the residual scale ``s`` and a rank flag."""
    n_res, nz = J.shape
    d = np.linalg.norm(J, axis=0)
    d[d == 0] = 1.0
    R = cast(
        np.ndarray, np.linalg.qr(J / d, mode="r")
    )  # mode "r": R alone (numpy's stubs say a tuple)
    sv = np.linalg.svd(R, compute_uv=False)
    full_rank = bool(sv.size and sv[-1] > 1e-10 * sv[0])
    s2 = float(e @ e) / max(n_res - nz, 1)
    if full_rank:
        Rinv = solve_triangular(R, np.eye(nz))
        cov_n = Rinv @ Rinv.T
    else:
        cov_n = np.linalg.pinv(R.T @ R)
    return s2 * cov_n / np.outer(d, d), math.sqrt(s2), full_rank


class Estimator:
    """Output-error fit of parameters ``free`` of ``system`` to the outputs ``channels``."""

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
        self.fit_problem = _ShootingProblem(
            system, self.ich, self.ifree, options.interval, options.substeps
        )
        self.init_problem = _ShootingProblem(
            system, self.ich, [], options.init_samples - 1, options.substeps
        )

    # -- windows ---------------------------------------------------------------------------
    def _window(self, rec: Recording, start: int, stop: int) -> tuple[Simulator, np.ndarray]:
        t = rec.t[start:stop]
        signals = {n: rec.channels[n][start:stop] for n in self.model.inputs if n in rec.channels}
        sim = Simulator(
            self.system,
            SampledExcitation(self.model, t, signals),
            t,
            "rk4",
            substeps=self.options.substeps,
            compile_c=False,
        )
        Y = np.stack([rec.channels[c][start:stop] for c in self.channels])
        return sim, Y

    def _initial_state(
        self, sim: Simulator, Y: np.ndarray, p: np.ndarray, weights: np.ndarray
    ) -> np.ndarray:
        """State at the window start from its first ``init_samples`` samples, ``p`` fixed."""
        n = self.options.init_samples
        sim_init = Simulator(
            self.system, sim.excitation, sim.t[:n], "rk45", substeps=self.options.substeps
        )
        data = _segments(self.init_problem, sim_init, Y[:, :n], weights, p)
        nodes = self.model.x_equilibrium(p)[:, None]
        nodes, *_ = self.init_problem.solve(data, nodes, np.zeros(0), p, [], self.options, [])
        return nodes[:, 0]  # converged or not: the best fit of the first samples

    def score(
        self,
        rec: Recording,
        name: str,
        start: int,
        stop: int,
        p: np.ndarray,
        weights: np.ndarray,
        x0: np.ndarray | None = None,
    ) -> WindowScore:
        """Free-run simulation over ``[start, stop)`` from ``x0`` (estimated when None)."""
        sim, Y = self._window(rec, start, stop)
        scored_from = 0
        if x0 is None:
            if stop - start <= self.options.init_samples:
                raise UserError(
                    f"{rec.source}: the {name} window has {stop - start} samples; it "
                    f"needs more than --init-samples ({self.options.init_samples})"
                )
            x0 = self._initial_state(sim, Y, p, weights)
            scored_from = self.options.init_samples
        Ysim = _simulate_channels(sim, self.channels, p, x0)
        err = (Y - Ysim)[:, scored_from:]
        rmse = {c: rms(err[i]) for i, c in enumerate(self.channels)}
        nrmse = {
            c: rmse[c] / max(float(np.std(Y[i, scored_from:])), 1e-300)
            for i, c in enumerate(self.channels)
        }
        return WindowScore(
            name, start, stop, sim.t, Y, Ysim, scored_from, np.asarray(x0), rmse, nrmse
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
    ) -> FitResult:
        """Fit on samples ``train = (start, stop)`` of ``rec`` and score ``train`` and ``test``.

        ``p``: starting parameter vector (free entries) and fixed values (others); default the
        spec defaults.  ``bounds``: name -> (lo, hi) for free parameters (default: the spec's
        bounds, else unbounded).  ``noise``: channel -> noise standard deviation (default:
        :func:`noise_level` of the training window).
        """
        t_start = time.perf_counter()
        m, opts = self.model, self.options
        self._check_record(rec, train, test)
        p = m.param_defaults.copy() if p is None else np.asarray(p, dtype=float).copy()
        box = self._bounds(bounds or {}, p)
        sim, Y = self._window(rec, *train)
        noise = dict(noise or {})
        sigma = self._noise(noise, Y, rec.source)
        theta0 = p[self.ifree].copy()
        guess = sim.run(p, x0=m.x_equilibrium(p), check_range=False)
        nodes = guess.X[:, : (Y.shape[1] - 1) // opts.interval * opts.interval : opts.interval]
        theta, iterations, p_hat = theta0, 0, p.copy()
        # pass 1 weights by the differencing noise levels; with several channels whose noise is
        # not given, pass 2 re-weights by each channel's residual RMS (maximum likelihood for
        # unknown per-channel variances), warm-started
        reweight = len(self.channels) > 1 and any(c not in noise for c in self.channels)
        for pass_ in range(2 if reweight else 1):
            if pass_:
                res = Y - _simulate_channels(sim, self.channels, p_hat, nodes[:, 0])
                sigma = {
                    c: (sigma[c] if c in noise else max(rms(res[i]), 1e-300))
                    for i, c in enumerate(self.channels)
                }
            weights = 1.0 / np.array([sigma[c] for c in self.channels])
            data = _segments(self.fit_problem, sim, Y, weights, p)
            nodes, theta, J, e, its, stop = self.fit_problem.solve(
                data, nodes.copy(), theta, p, box, opts, self.free
            )
            iterations += its
            p_hat = p.copy()
            p_hat[self.ifree] = theta
            if stop is not None:  # report the best point with its scores, flagged
                break
        cov, scale, full_rank = _statistics(J, e, m.nx)
        warns = self._warnings(
            theta, box, full_rank, data.M * opts.interval + 1, train[1] - train[0]
        )
        cov_t = cov[m.nx :, m.nx :]
        stderr = np.sqrt(np.maximum(np.diag(cov_t), 0.0))
        names_all = [f"x0_{x}" for x in m.states] + self.free
        values_all = np.concatenate([nodes[:, 0], theta])
        scale_all = np.concatenate(
            [np.maximum(np.abs(nodes[:, 0]), 1e-300), np.maximum(np.abs(theta0), 1e-300)]
        )
        reasons = stderr_validity(
            J, names_all, values_all, scale_all, [(-math.inf, math.inf)] * m.nx + box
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
        train_score = self.score(rec, "train", *train, p_hat, weights, x0=nodes[:, 0])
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
        test_score = self.score(rec, "test", *test, p_hat, weights) if test else None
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
            converged=stop is None,
            stop_reason=stop or "",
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
