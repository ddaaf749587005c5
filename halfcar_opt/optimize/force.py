"""Optimal damper forces on a time grid (``optimize force``): CasADi Opti + IPOPT, multiple shooting.

The controls are the forces of the generated model's ports at the grid nodes, linear in time
between nodes (first-order hold; the RK4 midpoint stages take the mean of the two ends), the
states at the nodes are decision variables (multiple shooting), and the RK4 step is one SX
Function mapped over the horizon. Objective and limits: :mod:`halfcar_opt.optimize.ride_problem`. Modes:

- ``active``: any force;
- ``semi-active``: the damper absorbs power at every node, ``F v >= 0``, as ``F = c(t) v``
  with a damping ``c >= 0`` per node (smooth, unlike the complementarity form ``F v >= 0``).

Every force port of the spec is a control by default; with ``ports`` only the named ones are,
and the other damper ports keep a given passive law ``F(v)`` at the nodes (``fixed_law``).

The objective gets a tiny penalty on node-to-node force changes (:data:`REGULARISATION`);
reported objectives exclude it.

A force on the stage velocities of RK4 could exploit the non-physical stage states (a large
stage-1 force flips the sign of the stage-2 velocity); forces on the nodes, held linearly,
cannot. A passive law run by the engine's RK4 differs from its node forces replayed with the
hold by the discretisation error only; :meth:`ForceOptimizer.warm_start` reports that gap.

The NLP is built once per grid and mode; :meth:`ForceOptimizer.solve` sets the road (stage
inputs, start state) as Opti parameters and re-solves, warm-started from a passive damper's run.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import casadi as ca
import numpy as np

from halfcar_opt.engine.dampers import DamperLaw
from halfcar_opt.engine.integrators import SimResult
from halfcar_opt.engine.model import Model
from halfcar_opt.errors import UserError
from halfcar_opt.optimize.ride_problem import (
    RideChannels,
    RideScenario,
    RideSpec,
    ScenarioData,
    damper_mask,
    rk4_with_stage_forces,
    scenario_data,
    simulate_law,
    wk_step,
)

MODES = ("active", "semi-active")
#: Scales of the decision variables: force [N], damping [N s/m], position [m], rate [m/s].
F_REF, C_REF, Q_REF, QD_REF = 1000.0, 2000.0, 0.01, 0.1
#: Deflection rate [m/s] below which a warm start's damping F / v is not formed.
V_SMALL = 1e-6
#: Weight of the mean squared node-to-node force change [(m/s^2)^2 per (1000 N)^2]: keeps the
#: forces between samples from oscillating where the objective does not see them.
REGULARISATION = 1e-6
IPOPT_OPTIONS = {
    "print_level": 0,
    "tol": 1e-8,
    "acceptable_tol": 1e-6,
    "max_iter": 1000,
    "mu_strategy": "adaptive",
    "sb": "yes",
}
#: The semi-active problem is nonconvex with a flat valley at its end. Measured on the 10 s bump
#: at 1000 intervals from the paper law (docs/optimize_force.md): exact Hessian, tol 1e-6: 218
#: iterations, 30 s, J 0.12535; exact, tol 1e-5: 83 iterations, 14 s, J 0.12540; L-BFGS, tol
#: 1e-5: 84 iterations, 7.5 s, J 0.12984 (iterations half the cost; below every passive law).
SEMI_ACTIVE_OPTIONS = {
    "tol": 1e-5,
    "acceptable_tol": 1e-3,
    "acceptable_iter": 3,
    "hessian_approximation": "limited-memory",
}


class OptimizationFailed(UserError):
    """IPOPT stopped without a solution: status, iterations and the best point reached."""

    def __init__(self, message: str, status: str, best: dict[str, Any] | None = None):
        super().__init__(message)
        self.status, self.best = status, best or {}


class InfeasibleProblem(UserError):
    """The limits cannot all be met: which ones and by how much (from a relaxed problem)."""

    def __init__(self, message: str, shortfalls: dict[str, float]):
        super().__init__(message)
        self.shortfalls = shortfalls


@dataclass
class ForceSolution:
    """An optimal (or replayed passive) run on the grid: states, node forces, channels."""

    mode: str
    status: str
    objective: float
    t: np.ndarray
    X: np.ndarray
    F: np.ndarray
    Y: np.ndarray
    iterations: int = 0
    solve_time: float = 0.0
    extra: dict[str, Any] = field(default_factory=dict)


def foh_step(model: Model) -> ca.Function:
    """RK4 step with port forces linear in time over the step: ``(x, u0, um, u1, Fa, Fb, p, h) -> x+``.

    Fa, Fb are the forces at the step's start and end [N]; the midpoint stages take their mean.
    """
    x, p, h = ca.SX.sym("x", model.nx), ca.SX.sym("p", model.np), ca.SX.sym("h")
    u0, um, u1 = (ca.SX.sym(n, model.nu) for n in ("u0", "um", "u1"))
    fa, fb = ca.SX.sym("Fa", model.nf), ca.SX.sym("Fb", model.nf)
    stage_forces = (fa, (fa + fb) / 2, (fa + fb) / 2, fb)
    xn, _, _ = rk4_with_stage_forces(model, x, u0, um, u1, p, h, lambda s, v: stage_forces[s])
    return ca.Function(
        "force_rk4_step",
        [x, u0, um, u1, fa, fb, p, h],
        [xn],
        ["x", "u0", "um", "u1", "Fa", "Fb", "p", "h"],
        ["xnext"],
    )


@dataclass
class WarmStart:
    """Node states (nx, N+1) and forces (nf, N+1) to start from, and where they came from."""

    X: np.ndarray
    F: np.ndarray
    source: str
    objective: float
    law_objective: float
    #: damping c = F / v [N s/m] at the nodes for the semi-active start (None: from X and F)
    damping: np.ndarray | None = None


class ForceOptimizer:
    """The optimal-force NLP for one model, parameters, N-step grid of step dt [s], spec and mode."""

    def __init__(
        self,
        model: Model,
        p: np.ndarray,
        n_steps: int,
        dt: float,
        spec: RideSpec,
        mode: str = "active",
        ports: Sequence[str] | None = None,
        fixed_law: DamperLaw | None = None,
    ):
        if mode not in MODES:
            raise UserError(f"mode must be one of {', '.join(MODES)}, got {mode!r}")
        if n_steps < 2:
            raise UserError(f"the force grid needs at least 2 intervals, got {n_steps}")
        self.model, self.p, self.N, self.dt, self.spec, self.mode = (
            model,
            p,
            n_steps,
            dt,
            spec,
            mode,
        )
        #: 1 for a port whose force is optimised, 0 for one held by ``fixed_law`` (or zero)
        self.free = free_ports(model, ports)
        if fixed_law is None and not self.free.all():
            raise UserError("ports outside --ports need a passive law to follow")
        self.fixed_law = fixed_law
        self.ch = RideChannels(model, p, spec)
        self.step = foh_step(model)
        self.replay = self.step.mapaccum("force_replay", n_steps, [0], [0])
        nq = model.nq
        self.x_scale = np.concatenate([np.full(nq, Q_REF), np.full(model.nx - nq, QD_REF)])
        self.opti, self.v = self._build()

    # -- NLP -------------------------------------------------------------------------------------
    def _build(self, relaxed: bool = False) -> tuple[ca.Opti, dict[str, Any]]:
        m, N, spec, ch = self.model, self.N, self.spec, self.ch
        opti = ca.Opti()
        v: dict[str, Any] = {
            "Xs": opti.variable(m.nx, N + 1),
            "ctrl": opti.variable(m.nf, N + 1),
            "x0": opti.parameter(m.nx),
            "U": opti.parameter(m.nu, N + 1),
        }
        for name in ("U0", "Um", "U1"):
            v[name] = opti.parameter(m.nu, N)
        if self.mode == "semi-active":
            opti.subject_to(opti.bounded(0, ca.vec(v["ctrl"]), spec.c_max / C_REF))
        F, rows, travel, tyre = self.node_function.map(N + 1)(v["Xs"], v["x0"], v["U"], v["ctrl"])
        defect = self.interval_function.map(N)(
            v["Xs"][:, :-1], v["Xs"][:, 1:], v["x0"], v["U0"], v["Um"], v["U1"], F[:, :-1], F[:, 1:]
        )
        opti.subject_to(v["Xs"][:, 0] == 0)
        opti.subject_to(ca.vec(defect) == 0)
        v["X"] = ca.repmat(v["x0"], 1, N + 1) + ca.repmat(ca.DM(self.x_scale), 1, N + 1) * v["Xs"]
        v["F"] = F
        objective = self._objective(opti, v, rows)
        if relaxed:
            v["s_travel"], v["s_tyre"] = opti.variable(len(ch.travel)), opti.variable(len(ch.tyre))
            opti.subject_to(ca.vertcat(v["s_travel"], v["s_tyre"]) >= 0)
            s_tr = ca.repmat(v["s_travel"], 1, N + 1)
            opti.subject_to(ca.vec(travel + 1 + s_tr) >= 0)
            opti.subject_to(ca.vec(1 + s_tr - travel) >= 0)
            if ch.tyre:
                opti.subject_to(ca.vec(tyre + 1 + ca.repmat(v["s_tyre"], 1, N + 1)) >= 0)
        else:
            opti.subject_to(opti.bounded(-1, ca.vec(travel), 1))
            if ch.tyre:
                opti.subject_to(ca.vec(tyre) >= -1)
        if spec.force_max is not None:
            opti.subject_to(
                opti.bounded(-spec.force_max / F_REF, ca.vec(F) / F_REF, spec.force_max / F_REF)
            )
        v["J2"] = objective
        objective = (
            objective
            + REGULARISATION
            * (ca.sumsqr(ca.diff(F, 1, 1) / F_REF) + ca.sumsqr(ca.diff(v["ctrl"], 1, 1)))
            / N
        )
        if relaxed:
            opti.minimize(ca.sum1(ca.vertcat(v["s_travel"], v["s_tyre"])) + 1e-6 * objective)
        else:
            opti.minimize(objective)
        options = IPOPT_OPTIONS | (SEMI_ACTIVE_OPTIONS if self.mode == "semi-active" else {})
        opti.solver("ipopt", {"print_time": False, "error_on_fail": False}, options)
        return opti, v

    @cached_property
    def node_function(self) -> ca.Function:
        """``(xs, x0, u, ctrl) -> (F, rows, travel, tyre)`` at a node (SX).

        xs: scaled state (x = x0 + scale xs); ctrl: force / F_REF (active) or damping / C_REF
        (semi-active); rows: body (and pitch) acceleration; travel / rattle; tyre / static load.
        """
        m, ch = self.model, self.ch
        xs, x0 = ca.SX.sym("xs", m.nx), ca.SX.sym("x0", m.nx)
        u, ctrl = ca.SX.sym("u", m.nu), ca.SX.sym("ctrl", m.nf)
        x = x0 + ca.DM(self.x_scale) * xs
        rates = m.casadi["ports"](x, u, self.p)[1::2]
        if self.mode == "semi-active":
            F = C_REF * ca.DM(damper_mask(m)) * ctrl * rates
        else:
            F = F_REF * ctrl
        if not self.free.all():
            mask = damper_mask(m)
            held = ca.vertcat(*[mask[i] * self.fixed_law.casadi(rates[i]) for i in range(m.nf)])
            F = ca.DM(self.free) * F + ca.DM(1 - self.free) * held
        Y = m.casadi["outputs"](x, u, F, self.p) - ca.DM(ch.offset)
        rows = ca.vertcat(*[Y[i] for i in ch.row_indices])
        travel, tyre = ch.limit_rows(Y)
        return ca.Function(
            "force_node",
            [xs, x0, u, ctrl],
            [F, rows, travel, tyre],
            ["xs", "x0", "u", "ctrl"],
            ["F", "rows", "travel", "tyre"],
        )

    @cached_property
    def interval_function(self) -> ca.Function:
        """``(xs_a, xs_b, x0, u0, um, u1, Fa, Fb) -> defect`` of one step, scaled (SX)."""
        m = self.model
        xa, xb, x0 = ca.SX.sym("xs_a", m.nx), ca.SX.sym("xs_b", m.nx), ca.SX.sym("x0", m.nx)
        u0, um, u1 = (ca.SX.sym(n, m.nu) for n in ("u0", "um", "u1"))
        fa, fb = ca.SX.sym("Fa", m.nf), ca.SX.sym("Fb", m.nf)
        scale = ca.DM(self.x_scale)
        xn = self.step(x0 + scale * xa, u0, um, u1, fa, fb, self.p, self.dt)
        return ca.Function(
            "force_interval", [xa, xb, x0, u0, um, u1, fa, fb], [xb - (xn - x0) / scale]
        )

    def _objective(self, opti: ca.Opti, v: dict[str, Any], node_rows: Any) -> Any:
        """J^2; with Wk weighting the filter states are decision variables (sparse)."""
        ch, N = self.ch, self.N
        rows = [node_rows[i, :] for i in range(node_rows.shape[0])]
        if self.spec.weighting == "wk":
            wk = wk_step(1.0 / self.dt)
            v["Z"], weighted = [], []
            for r in rows:
                Z = opti.variable(wk.size1_in(0), N + 1)
                z_next, a_w = wk.map(N + 1)(Z, r)
                opti.subject_to(ca.vec(Z[:, 0]) == 0)
                opti.subject_to(ca.vec(Z[:, 1:] - z_next[:, :-1]) == 0)
                v["Z"].append(Z)
                weighted.append(a_w)
            rows = weighted
        return ch.weighted_sum(rows, N + 1)

    @cached_property
    def _relaxed(self) -> tuple[ca.Opti, dict[str, Any]]:
        return self._build(relaxed=True)

    # -- warm start ------------------------------------------------------------------------------
    def replay_forces(self, d: ScenarioData, F: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
        """States, channels and J of node forces F (nf, N+1) held linearly between nodes."""
        X = np.array(self.replay(d.x0, d.U0, d.Um, d.U1, F[:, :-1], F[:, 1:], self.p, d.h))
        X = np.column_stack([d.x0, X])
        Y = self.model.output_values(X, d.U, F, self.p)
        return X, Y, self.ch.objective_numpy(Y, 1.0 / self.dt)

    def warm_start(self, d: ScenarioData, law: Any) -> WarmStart:
        """A passive law's node forces (engine RK4 run), replayed with the hold: a feasible start."""
        run = simulate_law(self.model, self.p, law, d.scenario)
        X, _, J = self.replay_forces(d, run.F)
        # the law's own secant F(v) / v on its own run (on the replayed states, v near a zero
        # crossing differs and the ratio explodes); its slope at 0 where v ~ 0
        rates = self.model.port_kinematics(run.X, run.U, self.p)[1::2]
        small = np.abs(rates) < V_SMALL
        laws = law if isinstance(law, dict) else dict.fromkeys(self.model.ports, law)
        c_small = np.array(
            [
                [laws[n].linear_equivalent() if laws.get(n) is not None else 0.0]
                for n in self.model.ports
            ]
        )
        c = np.where(small, c_small, run.F / np.where(small, 1.0, rates))
        name = law.name if not isinstance(law, dict) else "per-port laws"
        return WarmStart(X, run.F, name, J, self.ch.objective_numpy(run.Y, 1.0 / self.dt), c)

    # -- solving ---------------------------------------------------------------------------------
    def _set(self, opti: ca.Opti, v: dict[str, Any], d: ScenarioData, warm: WarmStart) -> None:
        sc = d.scenario
        if sc.n_steps != self.N or abs(sc.dt - self.dt) > 1e-12 * self.dt:
            raise UserError(
                f"scenario {sc.label} has {sc.n_steps} steps of {sc.dt} s; this "
                f"problem was built for {self.N} of {self.dt} s"
            )
        for name in ("U0", "Um", "U1", "U"):
            opti.set_value(v[name], getattr(d, name))
        opti.set_value(v["x0"], d.x0)
        opti.set_initial(v["Xs"], (warm.X - d.x0[:, None]) / self.x_scale[:, None])
        if self.mode == "semi-active":
            c = warm.damping
            if c is None:
                rates = self.model.port_kinematics(warm.X, d.U, self.p)[1::2]
                small = np.abs(rates) < V_SMALL
                c = np.where(small, 0.0, warm.F / np.where(small, 1.0, rates))
            opti.set_initial(v["ctrl"], np.clip(c, 0.0, self.spec.c_max) / C_REF)
        else:
            opti.set_initial(v["ctrl"], warm.F / F_REF)
        if "Z" in v:
            Y = self.model.output_values(warm.X, d.U, warm.F, self.p)
            rows = [Y[i] for i in self.ch.row_indices]
            wk = wk_step(1.0 / self.dt).mapaccum(self.N + 1)
            nz = wk.size1_in(0)
            for Z, r in zip(v["Z"], rows, strict=True):
                z_traj = np.array(wk(np.zeros(nz), r)[0])
                opti.set_initial(Z, np.column_stack([np.zeros(nz), z_traj[:, :-1]]))

    def solve(self, d: ScenarioData, warm: WarmStart) -> ForceSolution:
        """Optimal node forces for the scenario, from ``warm``."""
        self._set(self.opti, self.v, d, warm)
        t0 = time.perf_counter()
        sol, stats = _solve(self.opti)
        elapsed = time.perf_counter() - t0
        status = str(stats.get("return_status", "unknown"))
        F = np.array(sol.value(self.v["F"])).reshape(self.model.nf, self.N + 1)
        X, Y, J = self.replay_forces(d, F)
        result = ForceSolution(
            self.mode,
            status,
            J,
            d.scenario.t,
            X,
            F,
            Y,
            int(stats.get("iter_count", 0)),
            elapsed,
            {"warm_start": warm.source, "warm_objective": warm.objective},
        )
        if status in ("Solve_Succeeded", "Solved_To_Acceptable_Level"):
            return result
        if status == "Infeasible_Problem_Detected":
            raise self.diagnose(d, warm)
        viol = self.ch.violations(d.scenario.t, Y)
        raise OptimizationFailed(
            f"IPOPT did not solve the {self.mode} force problem on {d.scenario.label} m/s: status "
            f"{status} after {result.iterations} iterations; best point: J = {J:.6g} m/s^2, "
            f"peak force {np.max(np.abs(F)):.4g} N"
            + (f", limits broken there: {'; '.join(viol)}" if viol else ", limits met there")
            + ". Try a coarser grid (--dt), a force bound, or the other mode.",
            status,
            {"objective": J, "iterations": result.iterations, "violations": viol},
        )

    def diagnose(self, d: ScenarioData, warm: WarmStart) -> InfeasibleProblem:
        """Solve with the limits relaxed by slacks; name the limits that cannot be met, by how much."""
        opti, v = self._relaxed
        self._set(opti, v, d, warm)
        opti.set_initial(v["s_travel"], 1.0)
        opti.set_initial(v["s_tyre"], 1.0)
        sol, _ = _solve(opti)
        s_tr = np.atleast_1d(np.array(sol.value(v["s_travel"]), dtype=float))
        s_ty = (
            np.atleast_1d(np.array(sol.value(v["s_tyre"]), dtype=float))
            if self.ch.tyre
            else np.zeros(0)
        )
        names, rattle = self.model.outputs, self.spec.rattle
        shortfalls: dict[str, float] = {}
        parts = []
        for i, s in zip(self.ch.travel, s_tr, strict=True):
            if s > 1e-6:
                shortfalls[f"rattle:{names[i]}"] = float(s * rattle)
                parts.append(
                    f"rattle space on {names[i]}: the least achievable peak is "
                    f"{(1 + s) * rattle:.4g} m > {rattle:g} m (short by {s * rattle:.3g} m)"
                )
        for i, load, s in zip(self.ch.tyre, self.ch.static_load, s_ty, strict=True):
            if s > 1e-6:
                shortfalls[f"tyre:{names[i]}"] = float(s * load)
                parts.append(
                    f"tyre contact on {names[i]}: the dynamic force must fall to "
                    f"{-(1 + s) * load:.4g} N < -{load:.4g} N (lift-off by {s * load:.3g} N)"
                )
        if not parts:
            parts.append(
                "no single limit is short with the others relaxed; the combination "
                f"({self.mode}{', force bound' if self.spec.force_max else ''}) is infeasible"
            )
        return InfeasibleProblem(
            f"the {self.mode} force problem on {d.scenario.road_text} at "
            f"{d.scenario.speed:g} m/s is infeasible: " + "; ".join(parts),
            shortfalls,
        )


def free_ports(model: Model, ports: Sequence[str] | None) -> np.ndarray:
    """1.0 for each port named in ``ports`` (None: every port), 0.0 for the others."""
    if ports is None:
        return np.ones(model.nf)
    unknown = [n for n in ports if n not in model.ports]
    if unknown or not ports:
        raise UserError(
            f"--ports {','.join(ports)}: model '{model.name}' has the force ports "
            f"{', '.join(model.ports)}" + (f" (no {', '.join(unknown)})" if unknown else "")
        )
    return np.array([1.0 if n in ports else 0.0 for n in model.ports])


def _solve(opti: ca.Opti) -> tuple[Any, dict[str, Any]]:
    """IPOPT's answer and stats; on a failed solve the last iterate (``opti.debug``)."""
    try:
        sol = opti.solve_limited()
        return sol, sol.stats()
    except RuntimeError:
        return opti.debug, opti.stats()


@dataclass
class ForceProblem:
    """``optimize force`` on one scenario: the optimizer, its inputs, the passive references
    (``linear`` and ``paper``: their engine RK4 run and objective J [m/s^2]) and the warm start
    from the better of them."""

    optimizer: ForceOptimizer
    data: ScenarioData
    passive: dict[str, tuple[SimResult, float]]
    warm: WarmStart

    def solve(self) -> ForceSolution:
        """The optimal forces (raises :class:`OptimizationFailed` with the best iterate)."""
        return self.optimizer.solve(self.data, self.warm)


def force_problem(
    model: Model,
    p: np.ndarray,
    scenario: RideScenario,
    spec: RideSpec,
    mode: str = "active",
    ports: Sequence[str] | None = None,
) -> ForceProblem:
    """Build the optimal-force problem of ``scenario`` and warm-start it from a passive law.

    ``ports``: only these are controls; the other damper ports keep the warm-start law.
    """
    from halfcar_opt.engine.dampers import load_law

    data = scenario_data(model, p, scenario)
    channels = RideChannels(model, p, spec)
    passive = {}
    for name in ("linear", "paper"):
        run = simulate_law(model, p, load_law(name), scenario)
        passive[name] = (run, channels.objective_numpy(run.Y, 1.0 / scenario.dt))
    start = min(passive, key=lambda n: passive[n][1])
    optimizer = ForceOptimizer(
        model, p, scenario.n_steps, scenario.dt, spec, mode, ports, load_law(start)
    )
    return ForceProblem(optimizer, data, passive, optimizer.warm_start(data, load_law(start)))
