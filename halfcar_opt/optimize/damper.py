"""The optimal passive damper law over a set of scenarios (``optimize damper``).

Design variables: the parameters of a :class:`~halfcar_opt.engine.law_families.LawFamily` (a polynomial
of chosen order over a valid velocity range, continued linearly outside it, or a monotone table
law through (0, 0) whose segment slopes are bounded below by 0). Objective: the sum
over scenarios of the ride objective J (:mod:`halfcar_opt.optimize.ride_problem`) of the law simulated by
RK4 on each scenario's grid (single shooting through a ``mapaccum`` rollout whose compiled step
carries the state's forward sensitivities to the law parameters: exact gradients in one sweep). Constraints: rattle space and tyre contact at every
sample of every scenario, as one Kreisselmeier-Steinhauser aggregate, which bounds the maximum
from above (so a law that meets it meets every sample-wise limit); passivity ``F(v) v >= 0`` on a velocity grid over
the range and non-negative end slopes (so the linear extension is passive too).

The best linear damper is the same problem over ``F = c v``; the optimum starts from it, from
the seed polynomial and from seeded random laws (multi-start) and keeps the best feasible point.
"""

from __future__ import annotations

import math
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cached_property, partial
from typing import Any

import casadi as ca
import numpy as np

from halfcar_opt.engine.dampers import DamperLaw, PolynomialDamper, is_passive
from halfcar_opt.engine.integrators import compile_function
from halfcar_opt.engine.law_families import (
    LawFamily,
    LinearFamily,
    PerPortFamily,
    PolynomialFamily,
    TableFamily,
)
from halfcar_opt.engine.model import Model
from halfcar_opt.engine.parallel import map_jobs
from halfcar_opt.engine.progress import bar
from halfcar_opt.errors import UserError
from halfcar_opt.optimize.force import OptimizationFailed
from halfcar_opt.optimize.ride_problem import (
    LawSensitivityRollout,
    RideChannels,
    RideScenario,
    RideSpec,
    ScenarioData,
    keep_freed_memory,
    law_sensitivity_outputs,
    law_sensitivity_step,
    scenario_data,
    simulate_law,
)

#: KS aggregation sharpness on limits scaled to 1: the aggregate exceeds the max by <= ln(n)/KS_RHO.
KS_RHO = 400.0
#: Compile the RK4 step of the law and its derivatives with the C compiler (when there is one).
JIT = shutil.which("gcc") is not None or shutil.which("cc") is not None
IPOPT_OPTIONS = {
    "print_level": 0,
    "tol": 1e-8,
    "acceptable_tol": 1e-5,
    "acceptable_iter": 5,
    "acceptable_obj_change_tol": 1e-7,
    "max_iter": 150,
    "hessian_approximation": "limited-memory",
    # a full-rank quasi-Newton model of the few law parameters (IPOPT's default keeps 6 pairs):
    # from the paper start on the 8 default scenarios 132 iterations to J 3.85655 against 150
    # (the limit) to 3.86056
    "limited_memory_max_history": 30,
    "sb": "yes",
}
#: Default bound on |F(v)| over the valid range [N] for a designed law: without it the
#: polynomial is free wherever no scenario reaches and its coefficients run away.
DEFAULT_LAW_FORCE_MAX = 3000.0


#: IPOPT's derivative callbacks and which outputs of :attr:`DamperProblem.joint` each returns.
ROLES = (("grad_f", (0, 1)), ("jac_g", (2, 3)))


class _JointPart(ca.Callback):
    """``(x, p) -> two outputs of a joint Function``, evaluated once per point for all parts."""

    def __init__(self, name: str, joint: ca.Function, part: tuple[int, int], cache: dict):
        ca.Callback.__init__(self)
        self.joint, self.part, self.cache = joint, part, cache
        self.construct(name, {})

    def get_n_in(self) -> int:
        return 2

    def get_n_out(self) -> int:
        return 2

    def get_sparsity_in(self, i: int) -> ca.Sparsity:
        return self.joint.sparsity_in(0) if i == 0 else ca.Sparsity(0, 1)

    def get_sparsity_out(self, i: int) -> ca.Sparsity:
        return self.joint.sparsity_out(self.part[i])

    def eval(self, args: list[Any]) -> list[Any]:
        key = np.array(args[0]).tobytes()
        if self.cache.get("key") != key:
            self.cache["key"], self.cache["out"] = key, self.joint(args[0])
        return [self.cache["out"][i] for i in self.part]


class _LastPoint(ca.Callback):
    """``theta_s -> (J, limit, dJ/dtheta_s, dlimit/dtheta_s)`` that keeps its last point's
    outputs: IPOPT asks for f, g, their gradients and Jacobian at one point (nearly every trial
    point is accepted here), and they cost one sweep of the rollouts with sensitivities.

    ``derivatives()`` gives the Function (made on first use). The adjoint of J and limit is
    their gradient; the gradient outputs have no derivatives of their own (their adjoint is not
    formed: nothing differentiates them, the Hessian is L-BFGS).
    """

    def __init__(self, name: str, derivatives: Callable[[], ca.Function], n: int):
        ca.Callback.__init__(self)
        self.derivatives, self.n, self.key, self.out = derivatives, n, b"", []
        self.construct(name, {})

    def get_n_in(self) -> int:
        return 1

    def get_n_out(self) -> int:
        return 4

    def get_sparsity_in(self, i: int) -> ca.Sparsity:
        return ca.Sparsity.dense(self.n, 1)

    def get_sparsity_out(self, i: int) -> ca.Sparsity:
        return ca.Sparsity.dense(1, 1) if i < 2 else ca.Sparsity.dense(self.n, 1)

    def eval(self, args: list[Any]) -> list[Any]:
        key = np.array(args[0]).tobytes()
        if self.key != key:
            self.key, self.out = key, self.derivatives()(args[0])
        return list(self.out)

    def has_reverse(self, nadj: int) -> bool:
        return True

    def get_reverse(self, nadj: int, name: str, inames: Any, onames: Any, opts: dict) -> Any:
        x = ca.MX.sym("x", self.n)
        nominal = [ca.MX.sym(f"out{i}", self.get_sparsity_out(i)) for i in range(4)]
        seeds = [ca.MX.sym(f"adj{i}", self.get_sparsity_out(i).size1(), nadj) for i in range(4)]
        _, _, d_total, d_limit = self.derivatives()(x)
        adj = ca.mtimes(d_total, seeds[0]) + ca.mtimes(d_limit, seeds[1])
        return ca.Function(name, [x, *nominal, *seeds], [adj], inames, onames, opts)


def ks_max(g: Any, rho: float = KS_RHO) -> Any:
    """Smooth upper bound of max(g) (Kreisselmeier-Steinhauser), CasADi."""
    g = ca.vec(g)
    gmax = ca.mmax(g)
    return gmax + ca.log(ca.sum1(ca.exp(rho * (g - gmax)))) / rho


@dataclass
class ScenarioScore:
    """A law's objective J [m/s^2] on one scenario by simulation, and the limits it breaks."""

    scenario: RideScenario
    objective: float
    violations: list[str]
    summary: dict[str, float]


@dataclass
class LawScore:
    """A law's summed objective over scenarios (by simulation) and per-scenario scores."""

    law: DamperLaw
    total: float
    scenarios: list[ScenarioScore]

    @property
    def feasible(self) -> bool:
        """True when no scenario breaks a limit."""
        return not any(s.violations for s in self.scenarios)


def score_law(
    model: Model, p: np.ndarray, law: DamperLaw, scenarios: list[RideScenario], spec: RideSpec
) -> LawScore:
    """Objective of ``law`` on every scenario by the engine's RK4 simulator (as ``simulate``)."""
    ch = RideChannels(model, p, spec)
    scores = []
    for sc in scenarios:
        run = simulate_law(model, p, law, sc)
        scores.append(
            ScenarioScore(
                sc,
                ch.objective_numpy(run.Y, 1.0 / sc.dt),
                ch.violations(sc.t, run.Y),
                ch.summary(sc.t, run.Y),
            )
        )
    return LawScore(law, float(sum(s.objective for s in scores)), scores)


@dataclass
class FamilyOptimum:
    """IPOPT's answer for one family: parameters, objective, status, starts tried."""

    family: LawFamily
    theta: np.ndarray
    objective: float
    status: str
    starts: list[dict[str, Any]] = field(default_factory=list)
    solve_time: float = 0.0

    @property
    def law(self) -> DamperLaw:
        """The law of the optimal parameters."""
        return self.family.law(self.theta)


class DamperProblem:
    """Summed ride objective of a law family over scenarios, with limits and passivity (built once)."""

    def __init__(
        self,
        model: Model,
        p: np.ndarray,
        scenarios: list[RideScenario],
        spec: RideSpec,
        family: LawFamily,
        n_passivity: int = 801,
    ):
        if not scenarios:
            raise UserError("no scenarios: give at least one road@speed")
        self.model, self.p, self.scenarios, self.spec, self.family = (
            model,
            p,
            scenarios,
            spec,
            family,
        )
        self.ch = RideChannels(model, p, spec)
        keep_freed_memory()
        self.data: list[ScenarioData] = [scenario_data(model, p, sc) for sc in scenarios]
        self.n_passivity = n_passivity
        self.theta_s = ca.MX.sym("theta_s", family.n)
        self._last = _LastPoint("damper_point", lambda: self.sensitivities, family.n)
        # limits: <= 1
        self.total, self.limits, self._d_total, self._d_limit = self._last(self.theta_s)
        theta = self.theta_s * ca.DM(family.scale)
        if isinstance(family, PerPortFamily):  # each port's law passive on its own
            self.passivity = ca.vertcat(
                *[
                    self._passivity(family.base, family.part(j, theta))
                    for j in range(len(family.ports))
                ]
            )
        else:
            self.passivity = self._passivity(family, theta)  # each >= 0

    def _passivity(self, family: LawFamily, theta: Any) -> Any:
        """F(v) v / (F_ref v_ref) on a grid, end slopes / (F_ref / v_ref) (and the force bound)."""
        if isinstance(family, LinearFamily):
            return theta[0] / family.c_ref
        if isinstance(family, TableFamily):
            # passive and monotone by the slope bounds; |F| <= F_max is met at the range ends
            if self.spec.force_max is None:
                return ca.MX(0, 1)
            forces = family.knot_forces(theta)
            return ca.vertcat(
                1 - forces[family.n] / self.spec.force_max, 1 + forces[0] / self.spec.force_max
            )
        if not isinstance(family, PolynomialFamily):
            return ca.MX(0, 1)
        lo, hi = family.velocity_range
        v = np.linspace(lo, hi, self.n_passivity)
        v = v[np.abs(v) > 1e-12]
        f_ref, v_ref = family.force_ref, max(-lo, hi)
        power = ca.vertcat(*[family.raw(float(vi), theta) * vi for vi in v]) / (f_ref * v_ref)
        slopes = ca.vertcat(family.raw_slope(lo, theta), family.raw_slope(hi, theta))
        # F(0) = 0 (a continuous passive law), then F v >= 0 on the grid and end slopes >= 0
        rows = [
            theta[family.n - 1] / f_ref,
            -theta[family.n - 1] / f_ref,
            power,
            slopes * v_ref / f_ref,
        ]
        if self.spec.force_max is not None:
            # |F(v)| <= F_max on the grid: (F_max - F)(F_max + F) >= 0, scaled
            f = ca.vertcat(*[family.raw(float(vi), theta) for vi in v]) / self.spec.force_max
            rows.append((1 - f) * (1 + f))
        return ca.vertcat(*rows)

    @cached_property
    def evaluate(self) -> ca.Function:
        """``theta_s -> (total, limit aggregate, passivity, d total / d theta_s)``."""
        grad = ca.gradient(self.total, self.theta_s)
        return ca.Function(
            "damper_objective",
            [self.theta_s],
            [self.total, self.limits, self.passivity, grad],
            ["theta_s"],
            ["J", "limit", "passivity", "grad"],
        )

    @cached_property
    def check(self) -> ca.Function:
        """``theta_s -> (total, limit aggregate, passivity)``: one rollout, no derivative."""
        return ca.Function(
            "damper_check", [self.theta_s], [self.total, self.limits, self.passivity]
        )

    @cached_property
    def solver(self) -> ca.Function:
        """IPOPT on theta_s: min total s.t. limits <= 1, passivity >= 0.

        IPOPT asks for f and g at every trial point and for the objective gradient and the
        constraint Jacobian at every iterate: all four come from one sweep of the rollouts with
        their sensitivities per point (the cached node :class:`_LastPoint`), the Jacobian
        through :attr:`joint`. CasADi's own ``nlp_f`` and ``nlp_g`` would roll out twice and
        its Jacobian of ``g`` take an adjoint sweep per row (about five forward sweeps each).
        """
        g = ca.vertcat(self.limits, self.passivity)
        nlp = {"x": self.theta_s, "f": self.total, "g": g}
        cache: dict[str, Any] = {}
        self._callbacks = [
            _JointPart(f"damper_{name}", self.joint, part, cache) for name, part in ROLES
        ]
        options = {
            "ipopt": IPOPT_OPTIONS,
            "print_time": False,
            **{name: cb for (name, _), cb in zip(ROLES, self._callbacks, strict=True)},
        }
        return ca.nlpsol("damper_nlp", "ipopt", nlp, options)

    def _aggregate(self, Ys: list[Any]) -> tuple[Any, Any, Any]:
        """Summed objective, KS aggregate of the scaled limits (<= 1) and per-scenario J from
        each scenario's channels Y (ny, N+1)."""
        per, limits = [], []
        for Y, d in zip(Ys, self.data, strict=True):
            per.append(ca.sqrt(self.ch.objective_sq(Y, 1.0 / d.scenario.dt)))
            travel, tyre = self.ch.limit_rows(Y)
            limits += [ca.vec(travel), -ca.vec(travel), -ca.vec(tyre)]
        per_v = ca.vertcat(*per)
        return ca.sum1(per_v), ks_max(ca.vertcat(*limits)), per_v

    @cached_property
    def _channels(self) -> tuple[ca.Function, ca.Function]:
        """``theta_s -> (Y, Dt)``: every scenario's channels stacked (``vec`` of each, in order)
        and their parameter derivative ``Dt`` (n, ny (N+1) summed) from one forward sweep with
        sensitivities (:class:`LawSensitivityRollout`, compiled and cached across processes);
        and the aggregate ``Y -> (J, limit)`` on the stacked channels."""
        m, fam = self.model, self.family
        step, outputs = law_sensitivity_step(m, fam), law_sensitivity_outputs(m, fam)
        if JIT:
            step = compile_function(step) or step
            outputs = compile_function(outputs) or outputs
        ts = ca.MX.sym("theta_s", fam.n)
        theta = ts * ca.DM(fam.scale)
        rollouts: dict[int, LawSensitivityRollout] = {}
        Ys, Dts = [], []
        for d in self.data:
            n = d.scenario.n_steps
            ro = rollouts.setdefault(n, LawSensitivityRollout(m, n, step, outputs))
            Y, Dt = ro.channels(theta, d, self.p)
            Ys.append(ca.vec(Y))
            Dts.append(Dt * ca.repmat(ca.DM(fam.scale), 1, Dt.shape[1]))  # d / d theta_s
        channels = ca.Function("damper_channels", [ts], [ca.vertcat(*Ys), ca.horzcat(*Dts)])
        y_all = ca.MX.sym("Y", channels.size1_out(0))
        shapes = [(len(m.outputs), d.scenario.n_steps + 1) for d in self.data]
        cuts = np.concatenate([[0], np.cumsum([r * c for r, c in shapes])]).astype(int)
        y_sym = [
            ca.reshape(y_all[int(a) : int(b)], r, c)
            for a, b, (r, c) in zip(cuts[:-1], cuts[1:], shapes, strict=True)
        ]
        total, ks, _ = self._aggregate(y_sym)
        return channels, ca.Function("damper_aggregate", [y_all], [total, ks])

    @cached_property
    def sensitivities(self) -> ca.Function:
        """``theta_s -> (J, limit, dJ/dtheta_s, dlimit/dtheta_s)``: the channels with their
        sensitivities (:attr:`_channels`), then two adjoint seeds through the aggregate only."""
        channels, aggregate = self._channels
        ts = ca.MX.sym("theta_s", self.family.n)
        Y, Dt = channels(ts)
        y = ca.MX.sym("Y", Y.shape[0])
        total, ks = aggregate(y)
        adjoint = ca.Function(
            "damper_aggregate_adjoint", [y], [total, ks, ca.jacobian(ca.vertcat(total, ks), y)]
        )
        tot, lim, W = adjoint(Y)
        grad = ca.mtimes(Dt, W.T)  # (n, 2)
        return ca.Function("damper_sensitivities", [ts], [tot, lim, grad[:, 0], grad[:, 1]])

    @cached_property
    def joint(self) -> ca.Function:
        """``theta_s -> (J, dJ/dtheta_s, g, dg/dtheta_s)``: g = (limit aggregate, passivity)."""
        x = self.theta_s
        g = ca.vertcat(self.limits, self.passivity)
        jac = ca.vertcat(
            self._d_limit.T,
            ca.jacobian(self.passivity, x) if self.passivity.numel() else ca.MX(0, x.numel()),
        )
        return ca.Function("damper_joint", [x], [self.total, self._d_total, g, jac])

    def bounds(self) -> dict[str, np.ndarray]:
        """Constraint bounds for :attr:`solver`."""
        n_l, n_p = self.limits.numel(), self.passivity.numel()
        return {
            "lbg": np.concatenate([np.full(n_l, -np.inf), np.zeros(n_p)]),
            "ubg": np.concatenate([np.ones(n_l), np.full(n_p, np.inf)]),
            "lbx": self.family.lower / self.family.scale,
        }

    def scaled(self, theta: np.ndarray) -> np.ndarray:
        """theta / scale."""
        return np.asarray(theta, dtype=float) / self.family.scale

    def feasible(self, theta: np.ndarray, tol: float = 1e-6) -> bool:
        """True when theta meets every aggregate limit and the passivity conditions."""
        return self.score(theta, tol)[1]

    def score(self, theta: np.ndarray, tol: float = 1e-6) -> tuple[float, bool]:
        """Summed objective at theta [m/s^2] and whether theta is feasible (one rollout)."""
        out = self.check(self.scaled(theta))
        return float(out[0]), bool(
            np.all(np.array(out[1]) <= 1 + tol)
            and np.all(np.array(out[2]) >= -tol)
            and np.all(np.asarray(theta) >= self.family.lower)
        )

    def value(self, theta: np.ndarray) -> float:
        """Summed objective at theta [m/s^2]."""
        return float(self.check(self.scaled(theta))[0])

    def optimise(self, starts: list[tuple[str, np.ndarray]]) -> FamilyOptimum:
        """IPOPT from each start; the best feasible point among results and (feasible) starts.

        The starts are independent: they run on :func:`~halfcar_opt.engine.parallel.map_jobs`
        workers (``HALFCAR_OPT_WORKERS``), the scoring here, in the order of ``starts``.
        """
        t0 = time.perf_counter()
        best: tuple[float, np.ndarray, str] | None = None
        tried = []
        last_status = "not run"
        _ = self.solver  # built here, before the workers fork
        jobs = [partial(self._candidates, name, theta0) for name, theta0 in starts]
        with bar(len(jobs), f"optimize damper ({self.family.name})", "start") as b:
            results = map_jobs(jobs, lambda _: b.update(1))
        for candidates in results:
            for label, theta, status in candidates:
                value, ok = self.score(theta)
                tried.append({"start": label, "status": status, "objective": value, "feasible": ok})
                last_status = status
                if ok and (best is None or value < best[0]):
                    best = (value, theta, label)
        elapsed = time.perf_counter() - t0
        if best is None:
            raise self._infeasible(starts, tried, last_status)
        return FamilyOptimum(self.family, best[1], best[0], best[2], tried, elapsed)

    def _candidates(self, name: str, theta0: np.ndarray) -> list[tuple[str, np.ndarray, str]]:
        sol = self.solver(x0=self.scaled(theta0), **self.bounds())
        status = str(self.solver.stats()["return_status"])
        # IPOPT may end a hair outside a bound (relaxed bounds); project back onto them
        theta = np.maximum(np.array(sol["x"]).ravel() * self.family.scale, self.family.lower)
        return [
            (f"{name} (start)", np.asarray(theta0, dtype=float), "start"),
            (f"{name} -> ipopt", theta, status),
        ]

    def _infeasible(
        self, starts: list[tuple[str, np.ndarray]], tried: list[dict[str, Any]], status: str
    ) -> UserError:
        """Name the scenarios and limits the least-violating point breaks."""
        theta = min(((t, self._violation(t)) for _, t in starts), key=lambda x: x[1])[0]
        parts = []
        for sc in self.scenarios:
            run = simulate_law(self.model, self.p, self.family.law(theta), sc)
            parts += [f"{sc.title}: {v}" for v in self.ch.violations(sc.t, run.Y)]
        if parts:
            return UserError(
                "no passive law of this family meets the limits on every scenario "
                f"(IPOPT status {status}); at the least-violating start: " + "; ".join(parts)
            )
        return OptimizationFailed(
            f"IPOPT found no feasible point (last status {status}) although "
            "a start meets the sampled limits; best point: "
            f"{np.round(theta, 6).tolist()}",
            status,
            {"theta": theta.tolist(), "tried": tried},
        )

    def _violation(self, theta: np.ndarray) -> float:
        out = self.check(self.scaled(theta))
        return float(
            np.sum(np.maximum(np.array(out[1]) - 1, 0)) + np.sum(np.maximum(-np.array(out[2]), 0))
        )


def best_linear(
    model: Model,
    p: np.ndarray,
    scenarios: list[RideScenario],
    spec: RideSpec,
    c_range: tuple[float, float] = (200.0, 20000.0),
    n_scan: int = 25,
) -> FamilyOptimum:
    """The best ``F = c v`` [N s/m]: a log-spaced scan of c, then IPOPT from the best scanned c."""
    prob = DamperProblem(model, p, scenarios, spec, LinearFamily())
    grid = np.geomspace(*c_range, n_scan)
    scores = [(*prob.score(np.array([c])), c) for c in grid]
    values = [(value, c) for value, ok, c in scores if ok]
    if not values:
        raise prob._infeasible([("scan", np.array([c])) for c in grid], [], "scan")
    c0 = min(values)[1]
    return prob.optimise([(f"c = {c0:.5g}", np.array([c0]))])


def random_starts(
    family: PolynomialFamily | TableFamily, c_lin: float, count: int, seed: int = 0
) -> list[tuple[str, np.ndarray]]:
    """Seeded random passive laws near a linear law of coefficient c [N s/m].

    Polynomial: softening cubics; table: each segment slope c exp(U(-0.7, 0.7)).
    """
    rng = np.random.default_rng(seed)
    if isinstance(family, TableFamily):
        return [
            (f"random {k + 1}", c_lin * np.exp(rng.uniform(-0.7, 0.7, family.n)))
            for k in range(count)
        ]
    lo, hi = family.velocity_range
    v_ref = max(-lo, hi)
    out = []
    for k in range(count):
        c = c_lin * math.exp(rng.uniform(-0.7, 0.7))
        coeffs = np.zeros(family.n)
        coeffs[-2] = c
        if family.order >= 3:
            # a softening cubic term: F = c v (1 - s (v / v_ref)^2), s in [0, 0.5] keeps F v >= 0
            coeffs[-4] = -c * rng.uniform(0.0, 0.5) / v_ref**2
        out.append((f"random {k + 1}", coeffs))
    return out


@dataclass
class DamperDesign:
    """The optimal passive law with its references, each scored by simulation."""

    optimal: LawScore
    paper: LawScore
    linear: LawScore
    best_linear_c: float
    optimum: FamilyOptimum
    linear_optimum: FamilyOptimum
    nlp_objective: float
    passive_dense: bool
    solve_time: float


def design_damper(
    model: Model,
    p: np.ndarray,
    scenarios: list[RideScenario],
    spec: RideSpec,
    family: PolynomialFamily | TableFamily | PerPortFamily,
    paper: DamperLaw,
    n_random: int = 2,
    seed: int = 0,
) -> DamperDesign:
    """Best linear, then the optimal law from best linear, ``paper`` and random starts.

    A :class:`PerPortFamily` starts every port from the same law (best linear, paper, each
    random start); the references stay one law on every port.
    """
    t0 = time.perf_counter()
    lin = best_linear(model, p, scenarios, spec)
    c_best = float(lin.theta[0])
    prob = DamperProblem(model, p, scenarios, spec, family)
    base = family.base if isinstance(family, PerPortFamily) else family
    copies = len(family.ports) if isinstance(family, PerPortFamily) else 1
    starts = [(f"best linear c = {c_best:.5g}", family.embed(lin.law))]
    if isinstance(base, TableFamily) or (
        isinstance(paper, PolynomialDamper)
        and paper.velocity_range == base.velocity_range
        and len(paper.coefficients) <= base.n
    ):
        starts.append((paper.name, family.embed(paper)))
    starts += [
        (name, np.tile(theta, copies))
        for name, theta in random_starts(base, c_best, n_random, seed)
    ]
    opt = prob.optimise(starts)
    law = family.law(opt.theta, name="optimal")
    lo, hi = base.velocity_range
    dense = np.linspace(lo - 0.5 * (hi - lo), hi + 0.5 * (hi - lo), 20001)
    laws = law.values() if isinstance(law, dict) else [law]
    return DamperDesign(
        optimal=score_law(model, p, law, scenarios, spec),
        paper=score_law(model, p, paper, scenarios, spec),
        linear=score_law(model, p, lin.law, scenarios, spec),
        best_linear_c=c_best,
        optimum=opt,
        linear_optimum=lin,
        nlp_objective=opt.objective,
        passive_dense=all(is_passive(x, dense, atol=1e-6) for x in laws),
        solve_time=time.perf_counter() - t0,
    )
