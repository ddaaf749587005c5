"""Optimal damper forces on a time grid (``optimize force``): IPOPT, multiple shooting, exact derivatives.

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

Structure: the NLP is stagewise (one column of variables per node; every term of objective,
defects and limits involves one node or two neighbours), so its Jacobian and Lagrangian Hessian
are sums of small per-stage blocks. Each block is one SX Function differentiated once and mapped
over the horizon; :func:`_place` puts the blocks into the sparse pattern IPOPT gets. CasADi's own
derivatives of the mapped NLP cost one horizon-long sweep per colour (48 ms for the Hessian at
1000 intervals) and ``expand=True`` builds a 430 000-node expression whose Hessian takes seconds
to form; the blocks cost 5 ms per Hessian and no build time to speak of.

The NLP is built once per grid and mode; :meth:`ForceOptimizer.solve` passes the road (stage
inputs, start state) as parameters and re-solves, warm-started from a passive damper's run.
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
from halfcar_opt.engine.integrators import SimResult, compile_function
from halfcar_opt.engine.model import Model
from halfcar_opt.errors import UserError
from halfcar_opt.optimize.ride_problem import (
    RideChannels,
    RideScenario,
    RideSpec,
    ScenarioData,
    damper_mask,
    keep_freed_memory,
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
}
#: IPOPT Hessian: ``exact`` (assembled from per-stage blocks, the default) or ``limited-memory``.
HESSIANS = ("exact", "limited-memory")


class OptimizationFailed(UserError):
    """IPOPT stopped without a solution: status, iterations and the best point reached."""

    def __init__(self, message: str, status: str, best: dict[str, Any] | None = None):
        super().__init__(message)
        self.status, self.best = status, best or {}

    def __reduce__(self) -> tuple[Any, ...]:  # back from a worker process in one piece
        return type(self), (str(self), self.status, self.best)


class InfeasibleProblem(UserError):
    """The limits cannot all be met: which ones and by how much (from a relaxed problem)."""

    def __init__(self, message: str, shortfalls: dict[str, float]):
        super().__init__(message)
        self.shortfalls = shortfalls

    def __reduce__(self) -> tuple[Any, ...]:
        return type(self), (str(self), self.shortfalls)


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
        hessian: str = "exact",
    ):
        if mode not in MODES:
            raise UserError(f"mode must be one of {', '.join(MODES)}, got {mode!r}")
        if hessian not in HESSIANS:
            raise UserError(f"hessian must be one of {', '.join(HESSIANS)}, got {hessian!r}")
        self.hessian = hessian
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
        keep_freed_memory()
        self.step = foh_step(model)
        self.replay = self.step.mapaccum("force_replay", n_steps, [0], [0])
        nq = model.nq
        self.x_scale = np.concatenate([np.full(nq, Q_REF), np.full(model.nx - nq, QD_REF)])
        self.solver, self.bounds = self._build()

    # -- NLP -------------------------------------------------------------------------------------
    @property
    def nw(self) -> int:
        """Decision variables per node: scaled state, control, Wk filter states."""
        return self.model.nx + self.model.nf + self.n_wk * len(self.ch.rows)

    @cached_property
    def n_wk(self) -> int:
        """Wk filter states per comfort row (0 without weighting)."""
        return wk_step(1.0 / self.dt).size1_in(0) if self.spec.weighting == "wk" else 0

    def _split(self, w: Any) -> tuple[Any, Any, list[Any]]:
        nx, nf, nz = self.model.nx, self.model.nf, self.n_wk
        zs = [w[nx + nf + r * nz : nx + nf + (r + 1) * nz] for r in range(len(self.ch.rows))]
        return w[:nx], w[nx : nx + nf], zs

    @cached_property
    def stage_functions(self) -> tuple[ca.Function, ca.Function]:
        """``node(w, x0, u) -> (obj, c, F)`` and ``pair(wa, wb, x0, ua, ub, u0, um, u1) -> (obj, d)`` (SX).

        w: one node's variables (scaled state, control, Wk states); obj: its share of the
        objective; c: limits (travel in [-1, 1], tyre >= -1, force / F_REF in the bound); d: the
        continuity defects of one step (state, Wk filter) and obj the force-change penalty.
        """
        m, ch, N = self.model, self.ch, self.N
        x0 = ca.SX.sym("x0", m.nx)
        ws = [ca.SX.sym(n, self.nw) for n in ("w", "wb")]
        us = [ca.SX.sym(n, m.nu) for n in ("u", "ub")]
        node_out = []
        for w, u in zip(ws, us, strict=True):
            xs, ctrl, _ = self._split(w)
            node_out.append(self.node_function(xs, x0, u, ctrl))
        (fa, rows_a, travel, tyre), (fb, _, _, _) = node_out
        xs_a, ctrl_a, z_a = self._split(ws[0])
        xs_b, ctrl_b, z_b = self._split(ws[1])
        wk = wk_step(1.0 / self.dt) if self.n_wk else None
        weighted, z_next = [], []
        for r in range(len(ch.rows)):
            if wk is None:
                weighted.append(rows_a[r])
            else:
                zn, a_w = wk(z_a[r], rows_a[r])
                weighted.append(a_w)
                z_next.append(z_b[r] - zn)
        obj = ch.weighted_sum(weighted, N + 1)
        limits = [travel, tyre] + ([fa / F_REF] if self.spec.force_max is not None else [])
        node = ca.Function(
            "force_node_stage",
            [ws[0], x0, us[0]],
            [obj, ca.vertcat(*limits), fa],
            ["w", "x0", "u"],
            ["obj", "c", "F"],
        )
        u0, um, u1 = (ca.SX.sym(n, m.nu) for n in ("u0", "um", "u1"))
        scale = ca.DM(self.x_scale)
        xn = self.step(x0 + scale * xs_a, u0, um, u1, fa, fb, self.p, self.dt)
        defect = ca.vertcat(xs_b - (xn - x0) / scale, *z_next)
        penalty = REGULARISATION * (ca.sumsqr((fb - fa) / F_REF) + ca.sumsqr(ctrl_b - ctrl_a)) / N
        pair = ca.Function(
            "force_pair_stage",
            [ws[0], ws[1], x0, us[0], us[1], u0, um, u1],
            [penalty, defect],
            ["wa", "wb", "x0", "ua", "ub", "u0", "um", "u1"],
            ["obj", "d"],
        )
        return node, pair

    def _build(self, relaxed: bool = False) -> tuple[ca.Function, dict[str, Any]]:
        """IPOPT on the stagewise NLP; exact derivatives assembled from per-stage blocks.

        Variables ``x = vec(W)``, W (nw, N+1) one column per node; parameters ``[x0, vec(U),
        vec(U0), vec(Um), vec(U1)]``; constraints ``[vec(D), vec(C)]``: the step defects, then
        the node limits. The Jacobian and the Lagrangian Hessian are the per-stage blocks
        (one small SX Function each, mapped over the horizon) placed into their sparse pattern:
        no derivative of the whole horizon is ever formed (``relaxed``: the limit slacks couple
        every node, so that problem keeps CasADi's own derivatives).
        """
        m, N, nw = self.model, self.N, self.nw
        node, pair = self.stage_functions
        x = ca.MX.sym("x", nw * (N + 1))
        p = ca.MX.sym("p", m.nx + m.nu * (N + 1) + 3 * m.nu * N)
        W = ca.reshape(x, nw, N + 1)
        x0 = p[: m.nx]
        U = ca.reshape(p[m.nx : m.nx + m.nu * (N + 1)], m.nu, N + 1)
        U0, Um, U1 = (
            ca.reshape(
                p[m.nx + m.nu * (N + 1 + i * N) : m.nx + m.nu * (N + 1 + (i + 1) * N)], m.nu, N
            )
            for i in range(3)
        )
        node_map, pair_map = node.map(N + 1), pair.map(N)
        pair_args = (W[:, :-1], W[:, 1:], x0, U[:, :-1], U[:, 1:], U0, Um, U1)
        _, C, _ = node_map(W, x0, U)
        _, D = pair_map(*pair_args)
        # the objective from functions of it alone: IPOPT's f evaluations skip the RK4 steps
        obj_n = node.slice("force_node_objective", range(node.n_in()), [0]).map(N + 1)
        obj_p = pair.slice("force_pair_objective", range(pair.n_in()), [0]).map(N)
        f = ca.sum2(obj_n(W, x0, U)) + ca.sum2(obj_p(*pair_args))
        nc, nd = node.size1_out(1), pair.size1_out(1)
        ch = self.ch
        n_tr, n_ty = len(ch.travel), len(ch.tyre)
        lbx = np.full((nw, N + 1), -np.inf)
        ubx = np.full((nw, N + 1), np.inf)
        lbx[:, 0] = ubx[:, 0] = 0.0  # start at the equilibrium, filters at rest
        lbx[m.nx : m.nx + m.nf, 0], ubx[m.nx : m.nx + m.nf, 0] = -np.inf, np.inf
        if self.mode == "semi-active":
            lbx[m.nx : m.nx + m.nf, :] = 0.0
            ubx[m.nx : m.nx + m.nf, :] = self.spec.c_max / C_REF
        c_lo = np.concatenate(
            [np.full(n_tr, -1.0), np.full(n_ty, -1.0)]
            + ([np.full(m.nf, -self.spec.force_max / F_REF)] if self.spec.force_max else [])
        )
        c_hi = np.concatenate(
            [np.full(n_tr, 1.0), np.full(n_ty, np.inf)]
            + ([np.full(m.nf, self.spec.force_max / F_REF)] if self.spec.force_max else [])
        )
        options: dict[str, Any] = {"print_time": False, "error_on_fail": False}
        ipopt = IPOPT_OPTIONS | (SEMI_ACTIVE_OPTIONS if self.mode == "semi-active" else {})
        ipopt |= {"hessian_approximation": self.hessian}
        info: dict[str, Any] = {"lbx": lbx.ravel(order="F"), "ubx": ubx.ravel(order="F")}
        if relaxed:
            s = ca.MX.sym("s", n_tr + n_ty)
            s_tr, s_ty = ca.repmat(s[:n_tr], 1, N + 1), ca.repmat(s[n_tr:], 1, N + 1)
            travel, tyre, rest = C[:n_tr, :], C[n_tr : n_tr + n_ty, :], C[n_tr + n_ty :, :]
            g = ca.vertcat(
                ca.vec(D),
                ca.vec(travel + 1 + s_tr),
                ca.vec(1 + s_tr - travel),
                ca.vec(tyre + 1 + s_ty),
                ca.vec(rest),
            )
            n_rest = nc - n_tr - n_ty
            info["lbg"] = np.concatenate(
                [
                    np.zeros(nd * N + (2 * n_tr + n_ty) * (N + 1)),
                    np.tile(c_lo[n_tr + n_ty :], N + 1),
                ]
            )
            info["ubg"] = np.concatenate(
                [
                    np.zeros(nd * N),
                    np.full((2 * n_tr + n_ty) * (N + 1), np.inf),
                    np.tile(c_hi[n_tr + n_ty :], N + 1),
                ]
            )
            assert n_rest == len(c_lo) - n_tr - n_ty
            info["lbx"] = np.concatenate([info["lbx"], np.zeros(n_tr + n_ty)])
            info["ubx"] = np.concatenate([info["ubx"], np.full(n_tr + n_ty, np.inf)])
            nlp = {"x": ca.vertcat(x, s), "p": p, "f": ca.sum1(s) + 1e-6 * f, "g": g}
            return ca.nlpsol("force_relaxed", "ipopt", nlp, options | {"ipopt": ipopt}), info
        g = ca.vertcat(ca.vec(D), ca.vec(C))
        info["lbg"] = np.concatenate([np.zeros(nd * N), np.tile(c_lo, N + 1)])
        info["ubg"] = np.concatenate([np.zeros(nd * N), np.tile(c_hi, N + 1)])
        ng = g.numel()
        # derivatives: per-stage blocks, mapped, placed by their (row, column) in x and g
        zn, zp = ca.SX.sym("wn", nw), ca.SX.sym("wp", 2 * nw)
        sym_n = [zn, *[ca.SX.sym(f"n{i}", s.sparsity()) for i, s in enumerate(node.sx_in()[1:])]]
        sym_p = [
            zp[:nw],
            zp[nw:],
            *[ca.SX.sym(f"a{i}", s.sparsity()) for i, s in enumerate(pair.sx_in()[2:])],
        ]
        obj_sn, c_sn, _ = node(*sym_n)
        obj_sp, d_sp = pair(*sym_p)
        sigma = ca.SX.sym("sigma")
        lam_c, lam_d = ca.SX.sym("lam_c", nc), ca.SX.sym("lam_d", nd)
        node_args, pair_in = sym_n[1:], [zp, *sym_p[2:]]
        # gradient and Jacobian blocks apart: the gradient callback (twice as many calls as
        # the Jacobian's) then evaluates no Jacobian
        node_g, node_j = (
            _compiled(ca.Function(f"force_node_{name}", [zn, *node_args], [expr])).map(N + 1)
            for name, expr in (
                ("gradient", ca.gradient(obj_sn, zn)),
                ("jacobian", ca.jacobian(c_sn, zn)),
            )
        )
        node_h = _compiled(
            ca.Function(
                "force_node_hessian",
                [zn, *node_args, sigma, lam_c],
                [ca.hessian(sigma * obj_sn + ca.dot(lam_c, c_sn), zn)[0]],
            )
        ).map(N + 1)
        pair_g, pair_j = (
            _compiled(ca.Function(f"force_pair_{name}", pair_in, [expr])).map(N)
            for name, expr in (
                ("gradient", ca.gradient(obj_sp, zp)),
                ("jacobian", ca.jacobian(d_sp, zp)),
            )
        )
        pair_h = _compiled(
            ca.Function(
                "force_pair_hessian",
                [*pair_in, sigma, lam_d],
                [ca.hessian(sigma * obj_sp + ca.dot(lam_d, d_sp), zp)[0]],
            )
        ).map(N)
        lam_f, lam_g = ca.MX.sym("lam_f"), ca.MX.sym("lam_g", ng)
        Lam_d = ca.reshape(lam_g[: nd * N], nd, N)
        Lam_c = ca.reshape(lam_g[nd * N :], nc, N + 1)
        pair_w = ca.vertcat(W[:, :-1], W[:, 1:])
        gn, jn = node_g(W, x0, U), node_j(W, x0, U)
        gp, jp = pair_g(pair_w, *pair_args[2:]), pair_j(pair_w, *pair_args[2:])
        hn = node_h(W, x0, U, lam_f, Lam_c)
        hp = pair_h(pair_w, *pair_args[2:], lam_f, Lam_d)
        grad = (
            ca.vec(gn)
            + ca.vec(ca.horzcat(gp[:nw, :], ca.MX.zeros(nw, 1)))
            + ca.vec(ca.horzcat(ca.MX.zeros(nw, 1), gp[nw:, :]))
        )
        ks_n, ks_p = np.arange(N + 1), np.arange(N)
        jac = _place(
            (ng, nw * (N + 1)),
            [(jp, ks_p * nd, ks_p * nw), (jn, nd * N + ks_n * nc, ks_n * nw)],
        )
        hess = _place(
            (nw * (N + 1), nw * (N + 1)),
            [(hp, ks_p * nw, ks_p * nw), (hn, ks_n * nw, ks_n * nw)],
            upper=True,
        )
        #: the NLP ``(x, p) -> (f, g)`` and its assembled derivatives (tested against CasADi's own)
        self.nlp_functions = {
            "nlp": ca.Function("force_f_g", [x, p], [f, g]),
            "grad_f": ca.Function("force_grad_f", [x, p], [f, grad]),
            "jac_g": ca.Function("force_jac_g", [x, p], [g, jac]),
            "hess_lag": ca.Function("force_hess_lag", [x, p, lam_f, lam_g], [hess]),
        }
        options |= {k: self.nlp_functions[k] for k in ("grad_f", "jac_g")}
        if self.hessian == "exact":
            options["hess_lag"] = self.nlp_functions["hess_lag"]
        nlp = {"x": x, "p": p, "f": f, "g": g}
        return ca.nlpsol("force_nlp", "ipopt", nlp, options | {"ipopt": ipopt}), info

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
    def _inputs(self, d: ScenarioData, warm: WarmStart) -> tuple[np.ndarray, np.ndarray]:
        """The NLP's start point (from ``warm``) and parameter vector (road inputs, x0)."""
        sc, m = d.scenario, self.model
        if sc.n_steps != self.N or abs(sc.dt - self.dt) > 1e-12 * self.dt:
            raise UserError(
                f"scenario {sc.label} has {sc.n_steps} steps of {sc.dt} s; this "
                f"problem was built for {self.N} of {self.dt} s"
            )
        p = np.concatenate(
            [d.x0, *(np.ravel(getattr(d, n), order="F") for n in ("U", "U0", "Um", "U1"))]
        )
        W = np.zeros((self.nw, self.N + 1))
        W[: m.nx] = (warm.X - d.x0[:, None]) / self.x_scale[:, None]
        if self.mode == "semi-active":
            c = warm.damping
            if c is None:
                rates = m.port_kinematics(warm.X, d.U, self.p)[1::2]
                small = np.abs(rates) < V_SMALL
                c = np.where(small, 0.0, warm.F / np.where(small, 1.0, rates))
            W[m.nx : m.nx + m.nf] = np.clip(c, 0.0, self.spec.c_max) / C_REF
        else:
            W[m.nx : m.nx + m.nf] = warm.F / F_REF
        if self.n_wk:
            Y = m.output_values(warm.X, d.U, warm.F, self.p)
            wk = wk_step(1.0 / self.dt).mapaccum(self.N + 1)
            for r, i in enumerate(self.ch.row_indices):
                z_traj = np.array(wk(np.zeros(self.n_wk), Y[i])[0])
                rows = slice(m.nx + m.nf + r * self.n_wk, m.nx + m.nf + (r + 1) * self.n_wk)
                W[rows, 1:] = z_traj[:, :-1]
        W[: m.nx, 0] = 0.0
        return W.ravel(order="F"), p

    def _forces(self, x: np.ndarray, d: ScenarioData) -> np.ndarray:
        """Node forces (nf, N+1) [N] of the NLP point x."""
        W = np.reshape(x, (self.nw, self.N + 1), order="F")
        return np.array(self.stage_functions[0].map(self.N + 1)(W, d.x0, d.U)[2])

    def solve(self, d: ScenarioData, warm: WarmStart) -> ForceSolution:
        """Optimal node forces for the scenario, from ``warm``."""
        x_init, p = self._inputs(d, warm)
        t0 = time.perf_counter()
        sol = self.solver(x0=x_init, p=p, **self.bounds)
        elapsed = time.perf_counter() - t0
        stats = self.solver.stats()
        status = str(stats.get("return_status", "unknown"))
        F = self._forces(np.array(sol["x"]).ravel(), d)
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
            f"IPOPT did not solve the {self.mode} force problem on {d.scenario.title}: status "
            f"{status} after {result.iterations} iterations; best point: J = {J:.6g} m/s^2, "
            f"peak force {np.max(np.abs(F)):.4g} N"
            + (f", limits broken there: {'; '.join(viol)}" if viol else ", limits met there")
            + ". Try a coarser grid (--dt), a force bound, or the other mode.",
            status,
            {"objective": J, "iterations": result.iterations, "violations": viol},
        )

    @cached_property
    def _relaxed(self) -> tuple[ca.Function, dict[str, Any]]:
        return self._build(relaxed=True)

    def diagnose(self, d: ScenarioData, warm: WarmStart) -> InfeasibleProblem:
        """Solve with the limits relaxed by slacks; name the limits that cannot be met, by how much."""
        solver, bounds = self._relaxed
        x_init, p = self._inputs(d, warm)
        n_tr, n_ty = len(self.ch.travel), len(self.ch.tyre)
        sol = solver(x0=np.concatenate([x_init, np.ones(n_tr + n_ty)]), p=p, **bounds)
        s = np.array(sol["x"]).ravel()[len(x_init) :]
        s_tr, s_ty = s[:n_tr], s[n_tr:]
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
            f"the {self.mode} force problem on {d.scenario.title} is infeasible: "
            + "; ".join(parts),
            shortfalls,
        )


def _compiled(fun: ca.Function) -> ca.Function:
    """``fun`` (a per-stage derivative block, SX) compiled with gcc through the cross-process
    cache, or ``fun`` itself without a compiler: IPOPT's derivative callbacks cost 1.0 of 7.3 s
    CPU in the SX virtual machine on the 10 s bump (docs/optimize_force.md)."""
    return compile_function(fun) or fun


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
    hessian: str = "exact",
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
        model, p, scenario.n_steps, scenario.dt, spec, mode, ports, load_law(start), hessian
    )
    return ForceProblem(optimizer, data, passive, optimizer.warm_start(data, load_law(start)))


def _place(
    shape: tuple[int, int], blocks: list[tuple[Any, np.ndarray, np.ndarray]], upper: bool = False
) -> Any:
    """A sparse MX matrix from mapped blocks: each ``(B, row0, col0)`` has K blocks side by side
    in B (r x c K, one pattern), block k at rows ``row0[k] + i`` and columns ``col0[k] + j``.

    Overlapping entries add up; ``upper``: only the upper triangle (a Hessian for IPOPT).
    """
    rows, cols, values = [], [], []
    for B, row0, col0 in blocks:
        c_blk = B.shape[1] // len(row0)
        ri, ci = B.sparsity().get_triplet()
        ri, ci = np.asarray(ri), np.asarray(ci)
        k = ci // c_blk
        rows.append(row0[k] + ri)
        cols.append(col0[k] + ci % c_blk)
        values.append(ca.sparsity_cast(B, ca.Sparsity.dense(B.nnz(), 1)))
    r, c, v = np.concatenate(rows), np.concatenate(cols), ca.vertcat(*values)
    if upper:
        keep = np.flatnonzero(r <= c)
        r, c, v = r[keep], c[keep], v[keep.tolist()]
    key = c.astype(np.int64) * shape[0] + r
    unique, inverse = np.unique(key, return_inverse=True)
    sp = ca.Sparsity.triplet(
        shape[0], shape[1], (unique % shape[0]).tolist(), (unique // shape[0]).tolist()
    )
    adder = ca.DM(
        ca.Sparsity.triplet(len(unique), len(key), inverse.tolist(), list(range(len(key)))), 1.0
    )
    return ca.MX(sp, ca.mtimes(adder, v))
