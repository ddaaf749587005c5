"""Springs and dampers together: the ride trade-off (``optimize suspension``).

Design variables (``--design``): spec parameters (springs by default, ``k``; any parameter of the
spec may be named), ``c`` [N s/m], one linear damper on every damper port, and springs and
dampers *per element*: a spring or damper element's name (``spring_front``, ``damper_rr``), or
``springs`` / ``dampers`` for every one of the spec.  Each such element gets its own parameter in
a variant of the spec (:func:`per_element_spec`): a linear spring ``P*d`` becomes
``k_<element>*d``, a linear damper ``P*v`` becomes ``c_<element>*v``, a nonlinear element
(a progressive spring ``k*d + k3*d**3``, a polynomial damper) has every spec parameter ``P`` of
its law replaced by its own ``P_<element>``, a damper port becomes the linear damper
``c_<element>*v`` (starting from the seed's linear c; a nonlinear law on a port is the work of
``optimize damper``), each with the bounds of its source; the variant is derived like any spec (so ``simulate --spec VARIANT --param
k_spring_front=...`` re-runs a design exactly).  For each
scenario the RK4 rollout of :mod:`halfcar_opt.optimize.ride_problem` (the engine's discretisation,
what ``simulate --integrator rk4`` runs) is built with the parameters symbolic: the start state
is the static equilibrium of the designed parameters (the spec's closed form, or a CasADi
Newton rootfinder, both differentiable), the output offsets and static tyre loads follow it.

- comfort: ``J = sum over scenarios of sqrt(J^2)`` of :class:`RideChannels` (RMS body
  acceleration, or ISO 2631-1 Wk-weighted, or named channels) [m/s^2];
- road holding: per scenario and tyre, ``RMS(dynamic tyre force) / static load`` [-]; the
  constraint is every one ``<= holding``;
- travel: per scenario and ``defl*`` channel, RMS [m] ``<= travel`` (``travel_kind="rms"``), or
  the peak |defl| [m] ``<= travel`` (``"peak"``, as one Kreisselmeier-Steinhauser aggregate,
  which bounds the maximum from above).
- static sag: the static deflection of each ``defl*`` channel (compression from the springs'
  free length at equilibrium) ``<= sag`` [m]: travel is measured from equilibrium, so without it
  the softest spring would win however far the car sank (ride frequency ~ sqrt(g / sag) / 2 pi:
  0.25 m is 1.0 Hz).

Exact gradients by CasADi's algorithmic differentiation through the ``mapaccum`` rollouts; IPOPT.
The Pareto front comfort against road holding is the epsilon-constraint method: minimise J subject
to road holding ``<= eps`` for ``eps`` between the least road holding reachable within the travel
limit and the road holding of the comfort optimum.
"""

from __future__ import annotations

import math
import re
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

from halfcar_opt.engine.dampers import LinearDamper, load_law
from halfcar_opt.engine.law_families import LinearFamily
from halfcar_opt.engine.model import Model, load_model
from halfcar_opt.engine.progress import bar
from halfcar_opt.engine.specedit import add_parameter, clone, read_spec_data, write_spec
from halfcar_opt.errors import UserError
from halfcar_opt.optimize.damper import ks_max
from halfcar_opt.optimize.ride_problem import (
    LawRollout,
    RideChannels,
    RideScenario,
    RideSpec,
    law_step,
    scenario_data,
    simulate_law,
)
from halfcar_opt.outputs import cache_dir

TRAVEL_KINDS = ("rms", "peak")
#: Bounds of the damper coefficient c [N s/m] when the spec gives none.
C_BOUNDS = (100.0, 20000.0)
#: Relative margin the NLP keeps inside every limit, so a design re-simulated meets it exactly.
MARGIN = 1e-6
IPOPT_OPTIONS = {
    "print_level": 0,
    "tol": 1e-9,
    "acceptable_tol": 1e-7,
    "max_iter": 300,
    "sb": "yes",
}


@dataclass(frozen=True)
class SuspensionLimits:
    """Road holding limit [-] (None: free), travel limit [m] of kind ``rms`` or ``peak``."""

    holding: float | None = None
    travel: float = 0.075
    travel_kind: str = "peak"
    sag: float = 0.25

    def __post_init__(self) -> None:
        if self.travel_kind not in TRAVEL_KINDS:
            raise UserError(f"--travel: kind must be rms or peak, got {self.travel_kind!r}")
        if not (math.isfinite(self.travel) and self.travel > 0):
            raise UserError(f"--travel: the limit must be a finite number > 0 m, got {self.travel}")
        if not (math.isfinite(self.sag) and self.sag > 0):
            raise UserError(f"--sag must be a finite number > 0 m, got {self.sag}")
        if self.holding is not None and not (math.isfinite(self.holding) and self.holding > 0):
            raise UserError(
                f"--holding must be a finite number > 0 (a fraction of the static "
                f"load), got {self.holding}"
            )


#: --design words for every spring / every damper element of the spec.
ALL_OF = {"springs": "spring", "dampers": "damper"}
#: A linear element force: one parameter times d (springs) or v (dampers), either order.
_LINEAR = re.compile(r"^\s*(?:([A-Za-z_]\w*)\s*\*\s*([dv])|([dv])\s*\*\s*([A-Za-z_]\w*))\s*$")


def per_element_spec(
    model: Model, p: np.ndarray, elements: Sequence[str], designed: Sequence[str] = ()
) -> tuple[Model, np.ndarray, list[str]]:
    """A variant of ``model``'s spec with a parameter of its own for each spring/damper element
    named; returns (variant model, its parameters from ``p``, the new parameter names).

    Spring ``P*d`` -> ``k_<element>*d``, damper ``P*v`` -> ``c_<element>*v`` (value and bounds of
    ``P`` in ``p``); a nonlinear law (``k*d + k3*d**3``, a polynomial damper ``c1*v + c2*v*abs(v)``)
    -> every spec parameter ``P`` in it becomes its own ``P_<element>`` (value and bounds of ``P``);
    a damper port -> ``c_<element>*v`` at the seed's linear c, bounds C_BOUNDS.
    A parameter of ``designed`` that no longer appears in the variant (every element using it
    got its own) is a UserError: it would be a design variable without effect.
    """
    data, _ = read_spec_data(model.spec_path)
    data = clone(data)
    table = data.get("elements", {})
    new = []
    for name in elements:
        e = table[name]
        kind = e.get("type")
        prefix = "k" if kind == "spring" else "c"
        param = f"{prefix}_{name}"
        force = e.get("force")
        if force is None or e.get("port"):
            if kind != "damper":
                raise UserError(f"--design {name}: a {kind} port has no force law to design")
            value, unit, bounds = load_law("linear").c, "N s/m", C_BOUNDS
            e.pop("port", None)
        else:
            match = _LINEAR.match(str(force))
            source = match and (match.group(1) or match.group(4))
            rate = match and (match.group(2) or match.group(3))
            if source in model.param_names and rate == ("d" if prefix == "k" else "v"):
                own = {source: param}
            else:  # a nonlinear law: every spec parameter in it gets its own <P>_<element>
                own = {
                    q: f"{q}_{name}"
                    for q in dict.fromkeys(re.findall(r"[A-Za-z_]\w*", str(force)))
                    if q in model.param_names
                }
                if not own:
                    raise UserError(
                        f"--design {name}: its force '{force}' ({model.spec_path.name}) has no "
                        "spec parameter to design"
                    )
            for source, copy in own.items():
                i = model.index("params", source)
                if model.param_bounds[i] is None:
                    raise UserError(
                        f"--design {name}: the spec gives no bounds for {source}; add bounds = "
                        f"[lo, hi] to it in {model.spec_path.name}"
                    )
                if copy in data.get("parameters", {}):
                    raise UserError(f"--design {name}: the spec already has a parameter '{copy}'")
                add_parameter(
                    data,
                    copy,
                    float(p[i]),
                    model.param_units[i],
                    f"{kind} {name}: its own {source}",
                    model.param_bounds[i],
                )
                new.append(copy)
            e["force"] = re.sub(
                r"[A-Za-z_]\w*", lambda m, own=own: own.get(m.group(0), m.group(0)), str(force)
            )
            continue
        if param in data.get("parameters", {}):
            raise UserError(f"--design {name}: the spec already has a parameter '{param}'")
        add_parameter(data, param, value, unit, f"{kind} {name}: its own coefficient", bounds)
        e["force"] = f"{param}*v"
        new.append(param)
    rest = " ".join(_expressions({k: v for k, v in data.items() if k != "parameters"}))
    idle = [
        n
        for n in designed
        if n != "c" and n in model.param_names and not re.search(rf"\b{n}\b", rest)
    ]
    if idle:
        raise UserError(
            f"--design: {', '.join(idle)} would have no effect: every element using it is "
            f"designed per element ({', '.join(elements)}); drop it from --design"
        )
    data["model"]["name"] = f"{data['model']['name']}_per_element"
    header = (
        f"{model.spec_path.name} with its own parameter for {', '.join(elements)} "
        "(optimize suspension --design)"
    )
    variant = load_model(write_spec(data, header, cache_dir() / "suspension_specs"))
    values = {n: float(p[model.index("params", n)]) for n in model.param_names}
    values.update({n: float(data["parameters"][n]["value"]) for n in new})
    return variant, variant.params(values), new


def _expressions(table: Any) -> list[str]:
    """Every string of spec data that can hold an expression (not names, units, prose)."""
    if isinstance(table, dict):
        return [
            text
            for key, value in table.items()
            if key not in ("description", "notes", "name", "unit", "type")
            for text in _expressions(value)
        ]
    if isinstance(table, list):
        return [text for value in table for text in _expressions(value)]
    return [table] if isinstance(table, str) else []


def design_names(model: Model, design: Sequence[str]) -> tuple[list[str], list[str]]:
    """Split ``--design`` words into (parameter names and ``c``, element names), expanding
    ``springs`` / ``dampers``; UserError for unknown or repeated words."""
    data, _ = read_spec_data(model.spec_path)
    kinds = {n: str(e.get("type")) for n, e in data.get("elements", {}).items()}
    params, elements = [], []
    for word in design:
        if word in ALL_OF:
            elements += [n for n, k in kinds.items() if k == ALL_OF[word] and n not in elements]
        elif word == "c" or word in model.param_names:
            params.append(word)
        elif kinds.get(word) in ("spring", "damper"):
            elements.append(word)
        else:
            named = [n for n, k in kinds.items() if k in ("spring", "damper")]
            raise UserError(
                f"--design {','.join(design)}: '{word}' is none of c (the linear damper), "
                f"springs, dampers, the parameters of '{model.name}' "
                f"({', '.join(model.param_names)}) or its spring/damper elements "
                f"({', '.join(named)})"
            )
    if not (params or elements) or len(set(params + elements)) != len(params) + len(elements):
        raise UserError(f"--design {','.join(design)}: expected distinct names, at least one")
    return params, elements


@dataclass
class Design:
    """One design: the parameter values, and its numbers by the NLP's rollout."""

    values: dict[str, float]
    comfort: float
    holding: float
    travel: float
    status: str = ""
    extra: dict[str, Any] = field(default_factory=dict)


def symbolic_equilibrium(model: Model, p: Any, u: np.ndarray | None = None) -> Any:
    """Static rest q*(p) as a CasADi expression under constant inputs ``u`` (their rates taken as
    0; None: zero inputs, the closed form where the spec has one), else a Newton rootfinder."""
    loaded = u is not None and bool(np.any(u))
    closed = None if loaded else model.module.equilibrium(p, ca)
    if closed is not None:
        return ca.vertcat(*closed)
    u_rest = np.zeros(model.nu) if u is None else np.array(u, dtype=float)
    u_rest[[i for i, n in enumerate(model.inputs) if n.endswith("_dot")]] = 0.0
    q, ps = ca.MX.sym("q", model.nq), ca.MX.sym("p", model.np)
    x = ca.vertcat(q, ca.MX.zeros(model.nq))
    acc = model.casadi["rhs"](x, ca.DM(u_rest), ca.MX.zeros(model.nf), ps)[model.nq :]
    root = ca.rootfinder("static_equilibrium", "newton", {"x": q, "p": ps, "g": acc})
    return root(model.rest_state(model.param_defaults, u_rest)[: model.nq], p)


class SuspensionProblem:
    """Comfort, road holding and travel of (spring parameters, c) over scenarios, built once."""

    def __init__(
        self,
        model: Model,
        p: np.ndarray,
        scenarios: Sequence[RideScenario],
        ride: RideSpec,
        design: Sequence[str],
        limits: SuspensionLimits,
    ):
        if not scenarios:
            raise UserError("no scenarios: give at least one road@speed")
        design, elements = design_names(model, list(design))
        #: the spec the designs are for: the given one, or its per-element variant
        self.spec_path: Path = model.spec_path
        if elements:
            model, p, own = per_element_spec(model, p, elements, design)
            design = [n for n in design if n not in own] + own
            self.spec_path = model.spec_path
        if "c" in design and "damper" not in model.port_types:
            raise UserError(f"--design c: model '{model.name}' has no damper port")
        self.model, self.p, self.scenarios, self.ride, self.limits = (
            model,
            p,
            list(scenarios),
            ride,
            limits,
        )
        self.design = design
        self.ch = RideChannels(model, p, ride)
        if limits.holding is not None and not self.ch.tyre:
            raise UserError(f"--holding: model '{model.name}' has no tyre_force* output")
        self.c0 = load_law("linear").c
        self.start = np.array(
            [self.c0 if n == "c" else p[model.index("params", n)] for n in design]
        )
        self.lower, self.upper = self._bounds()
        # the NLP's variables are scaled: value = z * scale, the start's size (for a parameter
        # starting at 0, a cubic term's k3, the size of its larger bound)
        edge = np.maximum(
            np.abs(self.lower), np.where(np.isfinite(self.upper), np.abs(self.upper), 0)
        )
        self.scale = np.where(self.start != 0, np.abs(self.start), np.where(edge > 0, edge, 1.0))
        self.z = ca.MX.sym("z", len(design))
        value = self.z * ca.DM(self.scale)
        self._build(value)

    def _bounds(self) -> tuple[np.ndarray, np.ndarray]:
        lo, hi = [], []
        for n in self.design:
            if n == "c":
                b = C_BOUNDS
            else:
                b = self.model.param_bounds[self.model.index("params", n)]
                if b is None:
                    raise UserError(
                        f"--design {n}: the spec gives no bounds for {n}; add "
                        f"bounds = [lo, hi] to it in {self.model.spec_path.name}"
                    )
            lo.append(b[0])
            hi.append(b[1])
        return np.array(lo, dtype=float), np.array(hi, dtype=float)

    def _build(self, value: Any) -> None:
        m, ch = self.model, self.ch
        p = ca.MX(ca.DM(self.p))
        for j, n in enumerate(self.design):
            if n != "c":
                p[m.index("params", n)] = value[j]
        theta = value[self.design.index("c")] if "c" in self.design else ca.MX(self.c0)
        x0 = ca.vertcat(symbolic_equilibrium(m, p), ca.MX.zeros(m.nq))
        y0 = m.casadi["outputs"](x0, ca.MX.zeros(m.nu), ca.MX.zeros(m.nf), p)
        offset = y0 * ca.DM(m.from_equilibrium.astype(float))
        loads = ca.vertcat(*[ca.fabs(offset[i]) for i in ch.tyre])
        step = law_step(m, LinearFamily())
        rollouts: dict[int, LawRollout] = {}
        comfort, holding, travel = [], [], []
        for sc in self.scenarios:
            d = scenario_data(m, self.p, sc)
            n = sc.n_steps
            ro = rollouts.setdefault(n, LawRollout(m, LinearFamily(), n, step))
            # a recording starts at rest under its first input sample (as simulate --inputs)
            xs = (
                ca.vertcat(symbolic_equilibrium(m, p, d.U[:, 0]), ca.MX.zeros(m.nq))
                if sc.recorded
                else x0
            )
            X, _ = ro.accum(xs, d.U0, d.Um, d.U1, theta, p, d.h)
            Y, _ = ro.out_map(ca.horzcat(xs, X), d.U, theta, p)
            Y = Y - ca.repmat(offset, 1, n + 1)
            comfort.append(ca.sqrt(ch.objective_sq(Y, 1.0 / sc.dt)))
            holding += [
                ca.sqrt(ca.sumsqr(Y[i, :]) / (n + 1)) / loads[j] for j, i in enumerate(ch.tyre)
            ]
            if self.limits.travel_kind == "rms":
                travel += [ca.sqrt(ca.sumsqr(Y[i, :]) / (n + 1)) for i in ch.travel]
            else:
                travel += [ca.vec(Y[i, :]) for i in ch.travel]
        self.J = ca.sum1(ca.vertcat(*comfort))
        self.holding_rows = ca.vertcat(*holding) if holding else ca.MX(0, 1)
        if self.limits.travel_kind == "rms":
            rows = ca.vertcat(*travel) / self.limits.travel if travel else ca.MX(0, 1)
            self.travel_value = ca.mmax(ca.vertcat(*travel)) if travel else ca.MX(0)
        else:
            allv = ca.vertcat(*travel) if travel else ca.MX(0, 1)
            rows = ks_max(ca.vertcat(allv, -allv) / self.limits.travel) if travel else ca.MX(0, 1)
            self.travel_value = ca.mmax(ca.fabs(allv)) if travel else ca.MX(0)
        sag = ca.vertcat(*[offset[i] for i in ch.travel]) / self.limits.sag
        self.travel_rows = ca.vertcat(rows, sag)  # each <= 1
        self.evaluate = ca.Function(
            "suspension_eval",
            [self.z],
            [
                self.J,
                ca.mmax(self.holding_rows) if holding else ca.MX(0),
                self.travel_value,
                self.holding_rows,
                self.travel_rows,
                ca.gradient(self.J, self.z),
            ],
            ["z"],
            ["J", "holding", "travel", "holding_rows", "travel_rows", "grad"],
        )
        self._solvers: dict[str, ca.Function] = {}

    # -- solving ---------------------------------------------------------------------------------
    def _solver(self, goal: str) -> ca.Function:
        """IPOPT for ``goal`` ``comfort`` (min J s.t. holding <= eps, travel) or ``holding``."""
        if goal not in self._solvers:
            eps = ca.MX.sym("eps")
            if goal == "comfort":
                f, g = self.J, ca.vertcat(self.holding_rows - eps, self.travel_rows)
            else:  # least road holding: the sum of the holding rows, within the travel limit
                f, g = ca.sum1(self.holding_rows), self.travel_rows
            nlp = {"x": self.z, "p": eps, "f": f, "g": g}
            self._solvers[goal] = ca.nlpsol(
                f"suspension_{goal}", "ipopt", nlp, {"ipopt": IPOPT_OPTIONS, "print_time": False}
            )
        return self._solvers[goal]

    def solve(
        self,
        goal: str = "comfort",
        holding: float | None = None,
        start: np.ndarray | None = None,
        pinned: Sequence[int] = (),
    ) -> Design:
        """Optimal design for ``goal`` with road holding <= ``holding`` (None: unconstrained);
        the design variables of index ``pinned`` are held at their start."""
        solver = self._solver(goal)
        n_h = self.holding_rows.numel()
        n_t = self.travel_rows.numel()
        if goal == "comfort":
            ubg = np.concatenate([np.zeros(n_h), np.full(n_t, 1 - MARGIN)])
        else:
            ubg = np.full(n_t, 1 - MARGIN)
        eps = holding * (1 - MARGIN) if holding is not None else 1e6
        z0 = (start if start is not None else self.start) / self.scale
        lbx, ubx = self.lower / self.scale, self.upper / self.scale
        lbx[list(pinned)] = ubx[list(pinned)] = z0[list(pinned)]
        t0 = time.perf_counter()
        sol = solver(
            x0=z0,
            p=eps,
            lbx=lbx,
            ubx=ubx,
            lbg=-np.inf,
            ubg=ubg,
        )
        status = str(solver.stats()["return_status"])
        z = np.clip(np.array(sol["x"]).ravel(), self.lower / self.scale, self.upper / self.scale)
        design = self.design_at(z * self.scale, status)
        design.extra["solve_time_s"] = time.perf_counter() - t0
        return design

    def design_at(self, values: np.ndarray, status: str = "") -> Design:
        """Numbers of a design (parameter values in --design order) by the NLP's rollout."""
        out = self.evaluate(np.asarray(values, dtype=float) / self.scale)
        return Design(
            dict(zip(self.design, (float(v) for v in values), strict=True)),
            float(out[0]),
            float(out[1]),
            float(out[2]),
            status,
        )

    def best_comfort(self, holding: float | None = None, progress: Any = None) -> Design:
        """Least J from the default and from a softer start (the problem is not convex), and,
        when design variables start at 0 (a nonlinear law's higher terms), the optimum with those
        held at 0 and the one started from it (:attr:`solves` solves); ``progress``: a bar
        advanced once per solve."""
        soft = np.array(
            [0.5 * v if n == "c" else 0.4 * v for n, v in zip(self.design, self.start, strict=True)]
        )
        tries = []
        for start in (None, soft):
            tries.append(self.solve("comfort", holding, start))
            if progress is not None:
                progress.update(1)
        zero = [i for i, v in enumerate(self.start) if v == 0]
        if zero:  # the design without those terms (a candidate itself), then free from there
            base = self.solve("comfort", holding, pinned=zero)
            tries += [base, self.solve("comfort", holding, np.array(list(base.values.values())))]
            if progress is not None:
                progress.update(2)
        ok = [d for d in tries if d.status in ("Solve_Succeeded", "Solved_To_Acceptable_Level")]
        if not ok:
            raise UserError(
                "IPOPT found no design meeting the limits (statuses "
                + ", ".join(d.status for d in tries)
                + "); relax --travel, --sag or "
                "--holding"
            )
        return min(ok, key=lambda d: d.comfort)

    @property
    def solves(self) -> int:
        """IPOPT solves of :meth:`best_comfort`: 2 starts, 2 more with a design variable at 0."""
        return 4 if np.any(self.start == 0) else 2

    def default(self) -> Design:
        """The spec's default springs with the seed's linear damper."""
        return self.design_at(self.start, "default")

    def front(self, points: int) -> list[Design]:
        """The comfort / road holding Pareto front (epsilon-constraint), least holding first.

        A model without tyre channels (a seat) has no road holding to trade: its "front" is the
        one comfort optimum within the travel and sag limits."""
        if points < 2:
            raise UserError(f"--front needs at least 2 points, got {points}")
        if not self.ch.tyre:
            with bar(self.solves, "comfort optimum", "solve") as progress:
                best = self.best_comfort(progress=progress)
            best.extra["holding_limit"] = None
            return [best]
        # one bar over every IPOPT solve: the comfort starts, the least road holding, the points
        with bar(points + self.solves, "Pareto front", "solve") as progress:
            best = self.best_comfort(progress=progress)
            least = self.solve("holding", start=np.array(list(best.values.values())))
            progress.update(1)
            lo, hi = least.holding, best.holding
            best.extra["holding_limit"] = None  # the comfort optimum: road holding free
            if not hi > lo:
                return [best]
            out, start = [], np.array(list(least.values.values()))
            for eps in np.linspace(lo * (1 + 4 * MARGIN), hi, points)[:-1]:
                d = self.solve("comfort", float(eps), start)
                d.extra["holding_limit"] = float(eps)
                out.append(d)
                start = np.array(list(d.values.values()))
                progress.update(1)
        return [*out, best]

    # -- checks -----------------------------------------------------------------------------------
    def simulate(self, design: Design) -> dict[str, float]:
        """The design run by the engine's RK4 simulator on every scenario (as ``simulate``)."""
        m = self.model
        p = m.params({n: v for n, v in design.values.items() if n != "c"})
        law = LinearDamper(design.values.get("c", self.c0))
        ch = RideChannels(m, p, self.ride)
        comfort, holding, travel = 0.0, 0.0, 0.0
        sag = max((float(ch.offset[i]) for i in ch.travel), default=0.0)
        for sc in self.scenarios:
            run = simulate_law(m, p, law, sc)
            comfort += ch.objective_numpy(run.Y, 1.0 / sc.dt)
            for i, s in zip(ch.tyre, ch.static_load, strict=True):
                holding = max(holding, float(np.sqrt(np.mean(run.Y[i] ** 2)) / s))
            for i in ch.travel:
                value = (
                    np.sqrt(np.mean(run.Y[i] ** 2))
                    if self.limits.travel_kind == "rms"
                    else np.max(np.abs(run.Y[i]))
                )
                travel = max(travel, float(value))
        return {"comfort": comfort, "holding": holding, "travel": travel, "sag": sag}


def dominates(a: Design, b: Design) -> bool:
    """a is no worse than b in comfort and road holding and better in one."""
    return (
        a.comfort <= b.comfort
        and a.holding <= b.holding
        and (a.comfort < b.comfort or a.holding < b.holding)
    )
