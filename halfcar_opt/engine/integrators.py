"""Integrators for a closed-loop system: CasADi CVODES (adaptive), fixed-step RK4, SciPy RK45.

A :class:`Simulator` is built once for a system, an excitation, an output grid and a method,
then run for any parameters, speed and initial state: the CasADi integrator (or the RK4
``mapaccum``) is constructed in ``__init__`` and reused by every :meth:`Simulator.run`.

- ``cvodes``: SUNDIALS CVODES through ``casadi.integrator`` (3.6+ signature: ``t0`` and an output
  grid), BDF with Newton, the road a smooth function of time, forward speed a parameter.
- ``rk4``: classical Runge-Kutta, ``substeps`` steps per output interval, inputs evaluated at the
  stage times.  With a C compiler: the engine kernel of :mod:`halfcar_opt.engine.native` (the
  derived C, road and channels in C, many runs in one call, cached across processes); where a
  law has no C form, the CasADi step rolled out with ``mapaccum`` and compiled; without a
  compiler, that rollout on CasADi's virtual machine.
- ``dp5``: the Dormand-Prince 5th-order formula (the seed's RK45 pair) at a fixed step,
  ``substeps`` steps per output interval, six right-hand sides per step: in the engine kernel
  only (a C compiler and damper laws with a C form are needed).  At 1 ms it is about 20x more
  accurate than ``rk4`` at 0.5 ms for the bench problem, with 25 % fewer right-hand sides.
- ``rk45``: ``scipy.integrate.solve_ivp`` Dormand-Prince on the NumPy right-hand side, the
  seed's method, for comparison.
- ``rk``: CasADi's own ``rk`` integrator plugin (fixed-step RK4, ``substeps`` per output
  interval), an independent reference for CVODES sensitivities.
"""

from __future__ import annotations

import ctypes
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import TYPE_CHECKING, Any

import casadi as ca
import numpy as np

from halfcar_opt.engine.dampers import RangeReport
from halfcar_opt.engine.excitation import Excitation
from halfcar_opt.engine.model import Model
from halfcar_opt.engine.native import (
    TABLEAUS,
    NativeRollout,
    RunSums,
    compile_cached,
    in_threads,
)
from halfcar_opt.engine.system import ClosedLoop
from halfcar_opt.errors import UserError

if TYPE_CHECKING:
    import pandas as pd

METHODS = ("cvodes", "rk4", "dp5", "rk45", "rk")


class IntegrationError(UserError):
    """An integrator failed; the message says when, in which state, and what to try."""


@dataclass
class SimResult:
    """A simulated run on the output grid: states, inputs, port forces and output channels (SI)."""

    t: np.ndarray
    X: np.ndarray
    U: np.ndarray
    F: np.ndarray
    Y: np.ndarray
    outputs: list[str]
    units: list[str]
    method: str
    range_reports: list[RangeReport] = field(default_factory=list)

    def until(self, t_end: float) -> SimResult:
        """The run cut at ``t_end`` [s]."""
        keep = self.t <= t_end + 1e-12
        return SimResult(
            self.t[keep],
            self.X[:, keep],
            self.U[:, keep],
            self.F[:, keep],
            self.Y[:, keep],
            self.outputs,
            self.units,
            self.method,
            self.range_reports,
        )

    def channel(self, name: str) -> np.ndarray:
        """One output channel by name."""
        if name not in self.outputs:
            raise UserError(f"no channel '{name}' (channels: {', '.join(self.outputs)})")
        return self.Y[self.outputs.index(name)]

    def frame(self) -> pd.DataFrame:
        """Column ``t`` [s] then every channel (docs/conventions.md §2); ``attrs["units"]``: column -> unit."""
        import pandas as pd  # lazy: about 0.4 s of every command's start-up

        df = pd.DataFrame({"t": self.t, **{n: self.Y[i] for i, n in enumerate(self.outputs)}})
        df.attrs["units"] = {"t": "s", **dict(zip(self.outputs, self.units, strict=True))}
        return df


def _check_grid(t: np.ndarray) -> np.ndarray:
    t = np.asarray(t, dtype=float)
    if t.ndim != 1 or t.size < 2 or not np.all(np.diff(t) > 0):
        raise UserError("the output time grid must be increasing with at least two points")
    return t


class Simulator:
    """Simulate ``system`` under ``excitation`` on the output grid ``t`` [s] with one method."""

    def __init__(
        self,
        system: ClosedLoop,
        excitation: Excitation,
        t: np.ndarray,
        method: str = "cvodes",
        *,
        rtol: float = 1e-8,
        atol: float = 1e-10,
        substeps: int = 1,
        compile_c: bool = True,
        max_step: float | None = None,
    ):
        if method not in METHODS:
            raise UserError(f"unknown integrator '{method}': expected one of {', '.join(METHODS)}")
        self.system, self.excitation, self.method = system, excitation, method
        self.model = system.model
        self.t = _check_grid(t)
        self.rtol, self.atol = rtol, atol
        self.substeps = int(substeps)
        self._batched: dict[int, ca.Function] = {}
        self._rk4_native: NativeFunction | None = None
        self._native: NativeRollout | None = None
        #: options of the CasADi integrator plugin (``cvodes`` and ``rk`` only)
        self.integrator_options: dict[str, Any] = {}
        if method in ("cvodes", "rk"):
            self._cvodes = self._build_casadi_integrator(method, max_step)
        elif method == "rk4":
            if compile_c:
                self._native = NativeRollout.create(system, excitation, self.t, self.substeps)
            if self._native is None:
                self._rk4 = self._build_rk4(compile_c)
        elif method == "dp5":
            self._native = NativeRollout.create(
                system, excitation, self.t, self.substeps, TABLEAUS["dp5"]
            )
            if self._native is None:
                raise UserError(
                    "integrator dp5 runs in the compiled engine kernel only: it needs a C compiler "
                    "and damper laws with a C form; use rk4 or cvodes"
                )

    # -- builders (once) ---------------------------------------------------------------
    def _build_casadi_integrator(self, plugin: str, max_step: float | None) -> ca.Function:
        m = self.model
        x, p, speed, tt = ca.SX.sym("x", m.nx), ca.SX.sym("p", m.np), ca.SX.sym("V"), ca.SX.sym("t")
        u = self.excitation.casadi(tt, speed, p)
        ode = self.system.expressions(x, u, p)["rhs"]
        if plugin == "cvodes":
            self.integrator_options = {
                "abstol": self.atol,
                "reltol": self.rtol,
                "max_num_steps": 200000,
                "fsens_err_con": True,
                "quad_err_con": True,
                "max_step_size": float(max_step)
                if max_step
                else float(np.median(np.diff(self.t))) * 20,
            }
        else:
            self.integrator_options = {"number_of_finite_elements": self.substeps}
        dae = {"x": x, "p": ca.vertcat(p, speed), "t": tt, "ode": ode}
        return ca.integrator(
            f"{plugin}_sim",
            plugin,
            dae,
            float(self.t[0]),
            self.t[1:].tolist(),
            self.integrator_options,
        )

    @cached_property
    def step_function(self) -> ca.Function:
        """One RK4 step ``(x, u0, um, u1, p, h) -> x+`` (SX) of the closed-loop system."""
        return rk4_step(self.system.functions["rhs"])

    @cached_property
    def block_function(self) -> ca.Function:
        """``substeps`` RK4 steps over one output interval: inputs (nu, substeps) per stage kind."""
        m, s = self.model, self.substeps
        if s == 1:
            return self.step_function
        x, p, h = ca.SX.sym("x", m.nx), ca.SX.sym("p", m.np), ca.SX.sym("h", 1, s)
        u0, um, u1 = (ca.SX.sym(n, m.nu, s) for n in ("u0", "um", "u1"))
        xk = x
        for k in range(s):
            xk = self.step_function(xk, u0[:, k], um[:, k], u1[:, k], p, h[k])
        return ca.Function(
            "halfcar_rk4_block",
            [x, u0, um, u1, p, h],
            [xk],
            ["x", "u0", "um", "u1", "p", "h"],
            ["xnext"],
        )

    def _build_rk4(self, compile_c: bool) -> ca.Function:
        # one call per output interval: x accumulates, inputs and step sizes are split by columns
        rollout = self.block_function.mapaccum("halfcar_rk4_sim", self.t.size - 1, [0], [0])
        lib = compiled_library(rollout) if compile_c else None
        if lib is None:
            return rollout
        self._rk4_native = NativeFunction(rollout, lib)
        return ca.external(rollout.name(), str(lib))

    # -- running -----------------------------------------------------------------------
    def forward_speed(self, speed: float | None) -> float:
        """``speed`` [m/s] checked: required (> 0) when the excitation is a road; else unused (0)."""
        if speed is None:
            if self.excitation.needs_speed:
                raise UserError(
                    "this run drives over a road: give its forward speed in m/s "
                    "(for example run(p, speed=10.0)); there is no default speed"
                )
            return 0.0
        speed = float(speed)
        if self.excitation.needs_speed and not (np.isfinite(speed) and speed > 0):
            raise UserError(f"speed must be a positive number of m/s, got {speed}")
        return speed

    def run(
        self,
        p: np.ndarray | None = None,
        speed: float | None = None,
        x0: np.ndarray | None = None,
        *,
        check_range: bool = True,
    ) -> SimResult:
        """Simulate from ``x0`` (default: static equilibrium) with parameters ``p`` at ``speed`` [m/s].

        A road needs ``speed``; a recording (sampled inputs) does not use it.
        """
        m = self.model
        speed = self.forward_speed(speed)
        p = m.param_defaults.copy() if p is None else np.asarray(p, dtype=float)
        x0 = m.x_equilibrium(p) if x0 is None else np.asarray(x0, dtype=float)
        if self._native is not None:
            return self._run_native(p[None, :], [speed], x0[None, :], [check_range])[0]
        if self.method in ("cvodes", "rk"):
            X = self._run_cvodes(x0, p, speed)
        elif self.method == "rk4":
            X = self._run_rk4(x0, p, speed)
        else:
            X = self._run_rk45(x0, p, speed)
        U = self.excitation.values(self.t, speed, p)
        with np.errstate(all="ignore"):
            F, Y = self.system.trajectory(X, U, p)
        self._check_finite(X, F, Y, speed)
        reports = (
            self.system.range_reports(X, U, p, where=f"{self.method} run") if check_range else []
        )
        return SimResult(
            self.t, X, U, F, Y, list(m.outputs), list(m.output_units), self.method, reports
        )

    def run_many(
        self,
        p: np.ndarray | None,
        speeds: list[float],
        threads: int = 2,
        x0: np.ndarray | None = None,
    ) -> list[SimResult]:
        """Runs at several speeds from one initial state (default: static equilibrium).

        The engine kernel runs all speeds in C, split over ``threads`` calls that run in parallel
        (``ctypes`` releases the GIL); ``rk4`` on CasADi's virtual machine runs all speeds in one
        multi-threaded ``map`` call; the other methods run one speed after another.
        """
        speeds = [self.forward_speed(v) for v in speeds]
        m = self.model
        p = m.param_defaults.copy() if p is None else np.asarray(p, dtype=float)
        x0 = m.x_equilibrium(p) if x0 is None else np.asarray(x0, dtype=float)
        if self._native is not None:
            return self.run_batch(
                np.tile(p, (len(speeds), 1)), speeds, np.tile(x0, (len(speeds), 1)), threads
            )
        if self.method != "rk4" or self._rk4_native is not None:
            return [self.run(p, speed=v, x0=x0) for v in speeds]
        n = len(speeds)
        if n not in self._batched:
            self._batched[n] = self._rk4.map(n, "thread", threads)
        parts = [self.rk4_inputs(v, p) for v in speeds]
        args = [np.hstack([part[k] for part in parts]) for k in range(4)]
        X_all = np.array(
            self._batched[n](np.tile(x0[:, None], n), *args[:3], np.tile(p[:, None], n), args[3])
        )
        steps = self.t.size - 1
        results = []
        for j, v in enumerate(speeds):
            X = np.column_stack([x0, X_all[:, j * steps : (j + 1) * steps]])
            if not np.all(np.isfinite(X)):
                raise self._failure(x0, p, v, "the state became non-finite", X)
            U = self.excitation.values(self.t, v, p)
            with np.errstate(all="ignore"):
                F, Y = self.system.trajectory(X, U, p)
            self._check_finite(X, F, Y, v)
            reports = self.system.range_reports(X, U, p, where=f"rk4 run at {v:g} m/s")
            results.append(
                SimResult(self.t, X, U, F, Y, list(m.outputs), list(m.output_units), "rk4", reports)
            )
        return results

    def run_batch(
        self,
        P: np.ndarray,
        speeds: list[float] | np.ndarray,
        X0: np.ndarray | None = None,
        threads: int = 1,
        *,
        check_range: bool = True,
    ) -> list[SimResult]:
        """Runs with parameter rows ``P`` (n, np) at ``speeds`` [m/s] from ``X0`` (n, nx; default rest).

        The compiled ``rk4`` kernel does all runs in C (``threads`` parallel calls); other methods
        run one after another.
        """
        P, speeds, X0 = self._batch_arrays(P, speeds, X0)
        if not (P.shape[0] == speeds.size == X0.shape[0]):
            raise UserError(
                f"run_batch: {P.shape[0]} parameter rows, {speeds.size} speeds and "
                f"{X0.shape[0]} initial states must match"
            )
        if self._native is None:
            return [
                self.run(p, float(v), x0, check_range=check_range)
                for p, v, x0 in zip(P, speeds, X0, strict=True)
            ]
        chunks = in_threads(
            lambda idx: self._run_native(P[idx], speeds[idx], X0[idx], [check_range] * idx.size),
            speeds.size,
            threads,
        )
        return [r for chunk in chunks for r in chunk]

    def _batch_arrays(
        self, P: np.ndarray, speeds: list[float] | np.ndarray, X0: np.ndarray | None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Parameter rows (n, np), forward speeds [m/s] (n,) and start states (n, nx; default
        each row's rest state) of a batch of runs, as float arrays."""
        P = np.atleast_2d(np.asarray(P, dtype=float))
        speeds = np.array([self.forward_speed(v) for v in np.ravel(speeds)])
        X0 = (
            np.stack([self.model.x_equilibrium(p) for p in P])
            if X0 is None
            else np.atleast_2d(np.asarray(X0, float))
        )
        return P, speeds, X0

    def run_sums(
        self,
        P: np.ndarray,
        speeds: list[float] | np.ndarray,
        X0: np.ndarray | None = None,
        threads: int = 1,
        weighted: Sequence[int] = (),
        sos: np.ndarray | None = None,
    ) -> RunSums:
        """The runs of :meth:`run_batch` reduced inside the compiled kernel (no time series):
        per-run sums of squares, max, min of the channels and F v of the ports, and of the
        channels ``weighted`` filtered by the sections ``sos`` (:meth:`NativeRollout.sums`,
        :class:`~halfcar_opt.engine.native.RunSums`; metrics by
        :func:`halfcar_opt.engine.run_metrics.headline_from_sums`).  ``rk4``/``dp5`` with the
        compiled kernel only; a run whose state became non-finite has NaN sums."""
        if self._native is None:
            raise UserError(
                f"run_sums needs the compiled engine kernel (rk4 or dp5 with a C compiler and "
                f"laws with a C form); this simulator runs {self.method} without it"
            )
        P, speeds, X0 = self._batch_arrays(P, speeds, X0)
        return self._native.sums(P, speeds, X0, threads=threads, weighted=weighted, sos=sos)

    def _run_native(
        self, P: np.ndarray, speeds, X0: np.ndarray, check: list[bool]
    ) -> list[SimResult]:
        """Runs of the compiled kernel as results (failure located and explained, ranges checked)."""
        m = self.model
        assert self._native is not None, "the compiled kernel is not available"
        X, U, F, R, Y, status = self._native.run(P, np.asarray(speeds, dtype=float), X0)
        results = []
        for j, v in enumerate(speeds):
            if status[j] >= 0:
                raise self._failure(X0[j], P[j], float(v), "the state became non-finite", X[j].T)
            where = f"{self.method} run" + (f" at {v:g} m/s" if len(speeds) > 1 else "")
            reports = (
                self.system.range_reports(X[j].T, U[j].T, P[j], where=where, rates=R[j].T)
                if check[j]
                else []
            )
            results.append(
                SimResult(
                    self.t,
                    X[j].T,
                    U[j].T,
                    F[j].T,
                    Y[j].T,
                    list(m.outputs),
                    list(m.output_units),
                    self.method,
                    reports,
                )
            )
        return results

    def _run_cvodes(self, x0: np.ndarray, p: np.ndarray, speed: float) -> np.ndarray:
        try:
            xf = np.array(self._cvodes(x0=x0, p=np.append(p, speed))["xf"])
        except RuntimeError as exc:
            raise self._failure(x0, p, speed, str(exc).strip().splitlines()[-1]) from None
        return np.column_stack([x0, xf])

    def stage_times(self) -> tuple[np.ndarray, np.ndarray]:
        """RK4 step boundaries (``substeps`` per output interval) and step midpoints [s]."""
        frac = np.arange(self.substeps) / self.substeps
        fine = np.append((self.t[:-1, None] + np.diff(self.t)[:, None] * frac).ravel(), self.t[-1])
        return fine, (fine[:-1] + fine[1:]) / 2

    def rk4_inputs(
        self, speed: float | None, p: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Per-step inputs at step start, midpoint and end, and the step sizes [s]."""
        speed = self.forward_speed(speed)
        fine, mid = self.stage_times()
        u_fine = self.excitation.values(fine, speed, p)
        u_mid = self.excitation.values(mid, speed, p)
        return u_fine[:, :-1], u_mid, u_fine[:, 1:], np.diff(fine)[None, :]

    def _run_rk4(self, x0: np.ndarray, p: np.ndarray, speed: float) -> np.ndarray:
        u0, um, u1, h = self.rk4_inputs(speed, p)
        if self._rk4_native is not None:
            X = np.column_stack([x0, self._rk4_native(x0, u0, um, u1, p, h)[0]])
        else:
            X = np.column_stack([x0, np.array(self._rk4(x0, u0, um, u1, p, h))])
        if not np.all(np.isfinite(X)):
            raise self._failure(x0, p, speed, "the state became non-finite", X)
        return X

    def _run_rk45(self, x0: np.ndarray, p: np.ndarray, speed: float) -> np.ndarray:
        from scipy.integrate import solve_ivp

        def fun(t: float, x: np.ndarray) -> np.ndarray:
            u = self.excitation.values(np.array([t]), speed, p)[:, 0]
            return self.system.rhs_numpy(x, u, p)

        sol = solve_ivp(
            fun,
            (self.t[0], self.t[-1]),
            x0,
            method="RK45",
            t_eval=self.t,
            rtol=self.rtol,
            atol=self.atol,
        )
        if sol.status != 0:
            raise self._failure(x0, p, speed, sol.message)
        return sol.y

    def _check_finite(self, X: np.ndarray, F: np.ndarray, Y: np.ndarray, speed: float) -> None:
        """IntegrationError at the first sample where a state, port force or channel is not finite."""
        names = (
            [f"state {s}" for s in self.model.states]
            + [f"force of port {n}" for n in self.model.ports]
            + [f"channel {n}" for n in self.model.outputs]
        )
        rows = np.vstack([X, F, Y])
        bad = ~np.isfinite(rows)
        if not bad.any():
            return
        k = int(np.argmax(bad.any(axis=0)))
        first = [names[i] for i in np.flatnonzero(bad[:, k])]
        state = ", ".join(
            f"{n}={v:.4g}" for n, v in zip(self.model.states, X[:, max(k - 1, 0)], strict=True)
        )
        raise IntegrationError(
            f"{self.method} run at {speed:g} m/s blew up: {', '.join(first[:4])}"
            f"{' and more' if len(first) > 4 else ''} not finite at t = {self.t[k]:.4g} s; "
            f"state one step before: {state}. Check the excitation's size and the damper law's "
            "valid range"
        )

    def _failure(
        self, x0: np.ndarray, p: np.ndarray, speed: float, reason: str, X: np.ndarray | None = None
    ) -> IntegrationError:
        """Locate a failure with a fixed-step rerun and say when, where and what to try."""
        if X is None:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                rerun = Simulator(
                    self.system, self.excitation, self.t, "rk4", substeps=4, compile_c=False
                )
                u0, um, u1, h = rerun.rk4_inputs(speed, p)
                X = np.column_stack([x0, np.array(rerun._rk4(x0, u0, um, u1, p, h))])
        big = ~np.isfinite(X).all(axis=0) | (np.abs(X) > 1e3).any(axis=0)
        k = int(np.argmax(big)) if big.any() else X.shape[1] - 1
        k_state = max(k - 1, 0)
        state = ", ".join(
            f"{n}={v:.4g}" for n, v in zip(self.model.states, X[:, k_state], strict=True)
        )
        dv = self.model.port_kinematics(
            X[:, k_state : k_state + 1],
            self.excitation.values(self.t[k_state : k_state + 1], speed, p),
            p,
        )[1::2, 0]
        hint = (
            "check the damper law's valid range (a polynomial used far outside its data can damp "
            "negatively), reduce the excitation, or try --integrator rk4 with a smaller --dt"
        )
        return IntegrationError(
            f"{self.method} integration failed ({reason}) near t = {self.t[k]:.4g} s; state there: {state}; "
            f"port velocities {np.round(dv, 4).tolist()} m/s. Try: {hint}"
        )

    # -- sensitivities -------------------------------------------------------------------
    def initial_state(self, p: ca.MX, p_value: np.ndarray) -> ca.MX | ca.DM:
        """Static equilibrium as an expression of ``p`` (closed form), else its value at ``p_value``."""
        m = self.model
        if m.module.EQUILIBRIUM_CLOSED_FORM:
            return m.state_at_rest(ca.vertcat(*m.module.equilibrium(p, ca)), p)
        return ca.DM(m.x_equilibrium(p_value))

    def symbolic_channels(self, p: ca.MX, speed: float | None, p_value: np.ndarray) -> ca.MX:
        """Reported channels (ny, N) on the output grid as an MX expression of parameters ``p``.

        ``p_value`` is where the expression will be evaluated: it fixes what is not a function of
        ``p`` here (the initial state when the equilibrium has no closed form, sampled inputs).
        Road inputs are expressions of ``p`` (the wheelbase moves the rear road).
        """
        m = self.model
        speed = self.forward_speed(speed)
        x0 = self.initial_state(p, p_value)
        if self.method in ("cvodes", "rk"):
            X = ca.horzcat(x0, self._cvodes(x0=x0, p=ca.vertcat(p, speed))["xf"])
        elif self.method == "rk4":
            fine, mid = self.stage_times()
            u_fine = self.excitation.symbolic_values(fine, speed, p, p_value)
            u_mid = self.excitation.symbolic_values(mid, speed, p, p_value)
            X = ca.horzcat(
                x0,
                self.block_function.mapaccum(self.t.size - 1)(
                    x0, u_fine[:, :-1], u_mid, u_fine[:, 1:], p, np.diff(fine)[None, :]
                ),
            )
        else:
            raise UserError("sensitivities need the cvodes, rk4 or rk integrator")
        U = self.excitation.symbolic_values(self.t, speed, p, p_value)
        out = self.system.functions["outputs"]
        Y = out.map(self.t.size)(X, U, p)
        u_zero = np.zeros(m.nu)
        offset = out(x0, u_zero, p) * ca.DM(m.from_equilibrium.astype(float))
        return Y - ca.repmat(offset, 1, self.t.size)

    def sensitivity(
        self,
        metric: Callable[[ca.MX], ca.MX],
        p: np.ndarray,
        wrt: list[str],
        speed: float | None = None,
        mode: str = "forward",
    ) -> tuple[float, np.ndarray]:
        """Value of ``metric(Y)`` (Y: MX channels) and its gradient w.r.t. parameters ``wrt``.

        ``mode="forward"`` propagates one parameter direction at a time (CVODES forward
        sensitivities of three or more joint directions are wrong, casadi issue 4383);
        ``mode="adjoint"`` uses reverse mode (CVODES backward integration for ``cvodes``).
        Road inputs depend on the parameters (wheelbase); a numerically solved equilibrium does not.
        """
        m = self.model
        idx = [m.index("params", n) for n in wrt]
        psym = ca.MX.sym("p", m.np)
        p = np.asarray(p, dtype=float)
        J = metric(self.symbolic_channels(psym, speed, p))
        f = ca.Function("sens", [psym], [J, gradient_expression(J, psym, idx, mode)])
        value, grad = f(p)
        return float(value), np.array(grad).ravel()


def rk4(x: Any, u0: Any, um: Any, u1: Any, h: Any, slope: Callable[[int, Any, Any], Any]) -> Any:
    """One classical RK4 step from ``x`` over ``h`` [s]: the one Runge-Kutta of the runtime.

    ``slope(stage, x_stage, u_stage)`` gives the state derivative at stage 0..3 (inputs ``u0``,
    ``um``, ``um``, ``u1``: start, midpoint, midpoint, end of the step); the stage index lets a
    caller close the model with stage-dependent forces (the ride problem's damper laws).
    """
    ks: list[Any] = []
    for stage, (a, u) in enumerate(((0.0, u0), (0.5, um), (0.5, um), (1.0, u1))):
        ks.append(slope(stage, x if stage == 0 else x + a * h * ks[-1], u))
    return x + h / 6 * (ks[0] + 2 * ks[1] + 2 * ks[2] + ks[3])


def gradient_expression(J: ca.MX, z: ca.MX, idx: list[int], mode: str) -> ca.MX:
    """Row of dJ/dz[i] for i in ``idx``: forward (one direction at a time) or adjoint mode."""
    if mode == "forward":
        return ca.horzcat(*[ca.jtimes(J, z, ca.DM(np.eye(z.numel())[:, [i]])) for i in idx])
    if mode == "adjoint":
        return ca.gradient(J, z)[idx].T
    raise UserError(f"unknown sensitivity mode '{mode}': expected forward or adjoint")


def rk4_step(f: ca.Function, name: str = "halfcar_rk4_step") -> ca.Function:
    """Classical RK4 step ``(x, u0, um, u1, p, h) -> x+`` of ``f(x, u, p) -> x'`` (SX).

    ``u0``, ``um``, ``u1``: inputs at the start, midpoint and end of the step; ``h`` [s].
    """
    x, p, h = ca.SX.sym("x", f.size1_in(0)), ca.SX.sym("p", f.size1_in(2)), ca.SX.sym("h")
    u0, um, u1 = (ca.SX.sym(n, f.size1_in(1)) for n in ("u0", "um", "u1"))
    xnext = rk4(x, u0, um, u1, h, lambda _, xs, u: f(xs, u, p))
    return ca.Function(
        name, [x, u0, um, u1, p, h], [xnext], ["x", "u0", "um", "u1", "p", "h"], ["xnext"]
    )


def rms_metric(model: Model, channel: str) -> Callable[[ca.MX], ca.MX]:
    """Metric ``Y -> RMS of one channel`` for :meth:`Simulator.sensitivity`."""
    i = model.index("outputs", channel)
    return lambda Y: ca.sqrt(ca.sumsqr(Y[i, :]) / Y.shape[1])


def compiled_library(fun: ca.Function) -> Path | None:
    """Shared library of ``fun``'s generated C from the cross-process cache (gcc ``-O3``), or None."""
    gen = ca.CodeGenerator(f"{fun.name()}.c", {"with_header": False})
    gen.add(fun)
    return compile_cached(gen.dump(), fun.name(), ("-O3", "-fPIC", "-shared"))


def compile_function(fun: ca.Function) -> ca.Function | None:
    """``fun`` compiled to a shared library and loaded as a CasADi external (cached), or None."""
    lib = compiled_library(fun)
    return None if lib is None else ca.external(fun.name(), str(lib))


class NativeFunction:
    """A compiled CasADi function called directly on NumPy arrays (no DM conversions).

    Dense inputs and outputs only; arrays are passed column-major as CasADi stores them.
    """

    def __init__(self, fun: ca.Function, lib: Path):
        self.n_out = fun.n_out()
        self.in_shapes = [fun.sparsity_in(i).shape for i in range(fun.n_in())]
        self.out_shapes = [fun.sparsity_out(i).shape for i in range(fun.n_out())]
        if not all(fun.sparsity_in(i).is_dense() for i in range(fun.n_in())) or not all(
            fun.sparsity_out(i).is_dense() for i in range(fun.n_out())
        ):
            raise ValueError("NativeFunction needs dense inputs and outputs")
        self._lib = ctypes.CDLL(str(lib))
        self._eval = getattr(self._lib, fun.name())
        dptr = ctypes.POINTER(ctypes.c_double)
        self._eval.argtypes = [
            ctypes.POINTER(dptr),
            ctypes.POINTER(dptr),
            ctypes.POINTER(ctypes.c_longlong),
            dptr,
            ctypes.c_int,
        ]
        self._eval.restype = ctypes.c_int
        sizes = [ctypes.c_longlong() for _ in range(4)]
        getattr(self._lib, f"{fun.name()}_work")(*(ctypes.byref(v) for v in sizes))
        n_arg, n_res, n_iw, n_w = (max(int(v.value), 1) for v in sizes)
        self._args = (dptr * n_arg)()
        self._res = (dptr * n_res)()
        self._iw = np.zeros(n_iw, dtype=np.int64)
        self._w = np.zeros(n_w)

    def __call__(self, *inputs: np.ndarray) -> list[np.ndarray]:
        """Evaluate; returns the outputs as NumPy arrays of their CasADi shapes."""
        held = []
        for i, (value, shape) in enumerate(zip(inputs, self.in_shapes, strict=True)):
            arr = np.asarray(value, dtype=float)
            arr = (
                arr.reshape(shape) if arr.size == shape[0] * shape[1] else arr.reshape(shape[0], -1)
            )
            arr = np.asfortranarray(np.broadcast_to(arr, shape))  # columns repeat, as CasADi does
            held.append(arr)
            self._args[i] = arr.ctypes.data_as(ctypes.POINTER(ctypes.c_double))
        outs = [np.zeros(shape, order="F") for shape in self.out_shapes]
        for i, out in enumerate(outs):
            self._res[i] = out.ctypes.data_as(ctypes.POINTER(ctypes.c_double))
        status = self._eval(
            self._args,
            self._res,
            self._iw.ctypes.data_as(ctypes.POINTER(ctypes.c_longlong)),
            self._w.ctypes.data_as(ctypes.POINTER(ctypes.c_double)),
            0,
        )
        if status != 0:
            raise RuntimeError(f"compiled function returned status {status}")
        return outs
