"""Lagrangian derivation of a spec's equations of motion with SymPy.

Kinetic energy ``T`` of vertically moving rigid bodies (heave and small rotations about
body axes), potential energy ``V`` of gravity and of conservative elements (forces that
depend on the deflection alone and are polynomial in it), generalised forces of every other
element by virtual work, then Lagrange's equations

    d/dt(dL/dq') - dL/dq = Q,   L = T - V,

put in the form ``M(q) q'' = f(q, q', z, u, F)``, solved for the explicit first-order system
``x' = [q'; M^-1 f; z']`` where ``z`` are the elements' internal states with their own
first-order equations (a Maxwell mount's force, a Bouc-Wen hysteresis variable).  Also: outputs with every placeholder substituted, the static
equilibrium under gravity, and the Jacobians that linearise the model about it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import sympy as sp
from sympy.polys.matrices import DomainMatrix
from sympy.polys.matrices.exceptions import DMNonInvertibleMatrixError, DMNotAField

from derive.spec import Element, Spec, sym


@dataclass
class Derived:
    """Everything the code generators need, as SymPy expressions over x, u, F and p."""

    spec: Spec
    q: list[sp.Symbol]
    qd: list[sp.Symbol]
    inputs: list[sp.Symbol]
    ports: list[sp.Symbol]
    params: list[sp.Symbol]
    kinetic: sp.Expr
    potential: sp.Expr
    gen_forces: sp.Matrix
    mass_matrix: sp.Matrix
    forcing: sp.Matrix
    qdd: sp.Matrix
    rhs: sp.Matrix
    port_kinematics: sp.Matrix
    outputs: sp.Matrix
    static_residual: sp.Matrix
    equilibrium: sp.Matrix | None
    conservative: list[str]
    free: list[str]
    #: internal states of elements (spec order), their rates and initial values
    z: list[sp.Symbol]
    z_rates: sp.Matrix
    z_initial: sp.Matrix
    #: elements with a one-sided law (max, min, piecewise) to check for load at rest, and their
    #: forces as expressions of x, u, p
    one_sided: list[str]
    one_sided_forces: sp.Matrix

    @property
    def states(self) -> list[sp.Symbol]:
        """State vector x = [q; q'; z] (z: the elements' internal states, in spec order)."""
        return [*self.q, *self.qd, *self.z]

    def jacobians(self) -> dict[str, sp.Matrix]:
        """A = df/dx, B_u = df/du, B_F = df/dF, C = dy/dx, D_u = dy/du, D_F = dy/dF."""
        x = sp.Matrix(self.states)
        u = sp.Matrix(self.inputs)
        f = sp.Matrix(self.ports)
        return {
            "A": self.rhs.jacobian(x),
            "B_u": self.rhs.jacobian(u) if self.inputs else sp.zeros(len(x), 0),
            "B_F": self.rhs.jacobian(f) if self.ports else sp.zeros(len(x), 0),
            "C": self.outputs.jacobian(x),
            "D_u": self.outputs.jacobian(u) if self.inputs else sp.zeros(len(self.outputs), 0),
            "D_F": self.outputs.jacobian(f) if self.ports else sp.zeros(len(self.outputs), 0),
        }


class _Kinematics:
    """Time derivatives along the motion: q' for q, u' for inputs, q'' placeholders."""

    def __init__(self, spec: Spec):
        self.q = [sym(c.name) for c in spec.coordinates]
        self.qd = [sym(f"{c.name}_dot") for c in spec.coordinates]
        self.qdd = [sym(f"{c.name}_ddot") for c in spec.coordinates]
        self.u = [sym(i.name) for i in spec.inputs]
        self.ud = [sym(f"{i.name}_dot") for i in spec.inputs]

    def dt(self, expr: sp.Expr) -> sp.Expr:
        """Total time derivative of an expression of q, q' and u (inputs' rates are symbols)."""
        pairs = [
            *zip(self.q, self.qd, strict=True),
            *zip(self.qd, self.qdd, strict=True),
            *zip(self.u, self.ud, strict=True),
        ]
        return sp.Add(*(sp.diff(expr, a) * b for a, b in pairs if expr.has(a)))


def _height(spec: Spec, name: str) -> sp.Expr:
    """Vertical position [m] of a named point, coordinate or input; ``ground`` is 0."""
    if name == "ground":
        return sp.Integer(0)
    for p in spec.points:
        if p.name == name:
            return p.expr
    return spec.symbols[name]


def _element_kinematics(spec: Spec, kin: _Kinematics, e: Element) -> tuple[sp.Expr, sp.Expr]:
    """(d, v): deflection (compression positive) and its rate, or (z, z') for a point force."""
    if not e.kind.two_point:
        assert e.at is not None, "the spec reader requires `at` of a point force"
        z = _height(spec, e.at)
        return z, kin.dt(z)
    assert e.bottom is not None and e.top is not None, "the spec reader requires both ends"
    d = _height(spec, e.bottom) - _height(spec, e.top)
    return d, kin.dt(d)


def _is_conservative(e: Element) -> bool:
    if e.port or e.force is None or e.states or not e.kind.may_store_energy:
        return False
    d = sym("d")
    return sym("v") not in e.force.free_symbols and e.force.is_polynomial(d)


def derive(spec: Spec) -> Derived:
    """Derive the equations of motion of ``spec``."""
    kin = _Kinematics(spec)
    local_d, local_v = sym("d"), sym("v")

    kinetic = sp.Integer(0)
    potential = sp.Integer(0)
    for body in spec.bodies:
        kinetic += body.mass * kin.dt(body.z) ** 2 / 2
        for rot in body.rotations:
            kinetic += rot.inertia * kin.dt(rot.angle) ** 2 / 2
        if spec.gravity is not None:
            potential += body.mass * spec.gravity * body.z

    ports = [sym(f"F_{e.name}") for e in spec.ports]
    element_subs: dict[sp.Symbol, sp.Expr] = {}
    gen_forces = sp.zeros(len(kin.q), 1)
    port_kin = []
    conservative = []
    z, z_rates, z_initial = [], [], []
    one_sided: dict[str, sp.Expr] = {}
    for e in spec.elements:
        d, v = _element_kinematics(spec, kin, e)
        if e.port:
            force = sym(f"F_{e.name}")
        else:
            assert e.force is not None, "the spec reader gives every non-port element a law"
            force = e.force.subs({local_d: d, local_v: v})
            if e.kind.warn_one_sided_load and e.force.has(
                sp.Max, sp.Min, sp.Piecewise, sp.Heaviside
            ):
                one_sided[e.name] = force
        for st in e.states:
            z.append(sym(st.name))
            z_rates.append(st.rate.subs({local_d: d, local_v: v}))
            z_initial.append(st.initial)
        for prefix, value in zip(("d", "v", "F"), (d, v, force), strict=True):
            if prefix in e.kind.output_prefixes():
                element_subs[sym(f"{prefix}_{e.name}")] = value
        if e.port:
            port_kin += [d, v]
        if _is_conservative(e):
            assert e.force is not None
            s = sp.Dummy("s")
            potential += sp.integrate(e.force.subs(local_d, s), (s, 0, d))
            conservative.append(e.name)
            continue
        # virtual work: two-point elements do -F dd, point forces F dz
        for i, qi in enumerate(kin.q):
            gen_forces[i] += e.kind.virtual_work_sign * force * sp.diff(d, qi)

    lagrangian = kinetic - potential
    n = len(kin.q)
    eom = sp.Matrix(
        n,
        1,
        [
            kin.dt(sp.diff(lagrangian, qdi)) - sp.diff(lagrangian, qi) - gen_forces[i]
            for i, (qi, qdi) in enumerate(zip(kin.q, kin.qd, strict=True))
        ],
    )
    # a bench (no coordinates) has an empty mass matrix: only its elements' internal states move
    mass_matrix = eom.jacobian(sp.Matrix(kin.qdd)) if n else sp.zeros(0, 0)
    zero_acc = dict.fromkeys(kin.qdd, 0)
    forcing = (-eom.subs(zero_acc)).applyfunc(sp.expand)
    mass_matrix = mass_matrix.applyfunc(sp.expand)
    _check_mass_matrix(spec, kin, mass_matrix)
    if mass_matrix.is_diagonal():
        qdd = sp.Matrix(n, 1, [forcing[i] / mass_matrix[i, i] for i in range(n)])
    else:
        qdd = mass_matrix.LUsolve(forcing)
    rhs = sp.Matrix([*kin.qd, *qdd, *z_rates])

    outputs = _outputs(spec, kin, qdd, element_subs)
    static = forcing.subs(
        {
            **dict.fromkeys(kin.qd, 0),
            **dict.fromkeys(kin.u, 0),
            **dict.fromkeys(kin.ud, 0),
            **dict.fromkeys(ports, 0),
            **dict(zip(z, z_initial, strict=True)),
        }
    )
    free = _free_coordinates(spec, kin, static)
    static, equilibrium = _rest(spec, kin, static, free)
    used_inputs = _used_inputs(kin, [rhs, outputs, sp.Matrix(port_kin)])
    return Derived(
        spec=spec,
        q=kin.q,
        qd=kin.qd,
        inputs=used_inputs,
        ports=ports,
        params=[spec.symbols[p.name] for p in spec.parameters],
        kinetic=sp.expand(kinetic),
        potential=sp.expand(potential),
        gen_forces=gen_forces,
        mass_matrix=mass_matrix,
        forcing=forcing,
        qdd=qdd,
        rhs=rhs,
        port_kinematics=sp.Matrix(port_kin),
        outputs=outputs,
        static_residual=static,
        equilibrium=equilibrium,
        conservative=conservative,
        free=[q.name for q, f in zip(kin.q, free, strict=True) if f],
        z=z,
        z_rates=sp.Matrix(len(z), 1, z_rates),
        z_initial=sp.Matrix(len(z), 1, z_initial),
        one_sided=list(one_sided),
        one_sided_forces=sp.Matrix(len(one_sided), 1, list(one_sided.values())),
    )


def _check_mass_matrix(spec: Spec, kin: _Kinematics, mass_matrix: sp.Matrix) -> None:
    """Refuse a mass matrix that is singular at the default parameters and q = 0, naming the
    coordinates that move together (for example two coordinates of one body)."""
    if not kin.q:
        return
    at = {**spec.defaults(), **dict.fromkeys(kin.q, 0)}
    numeric = np.array(mass_matrix.subs(at).evalf().tolist(), dtype=float)
    if not np.all(np.isfinite(numeric)):
        raise spec.error("bodies", "the mass matrix is not finite at the default parameters")
    _, sv, vt = np.linalg.svd(numeric)
    if sv[-1] > 1e-12 * max(sv[0], 1e-300):
        return
    names = [c.name for c, w in zip(spec.coordinates, vt[-1], strict=True) if abs(w) > 1e-6]
    raise spec.error(
        f"coordinates.{names[0]}",
        f"coordinates {', '.join(repr(n) for n in names)} are not independent: the mass matrix is "
        "singular at the default parameters (do two coordinates move one body the same way?); "
        "give each coordinate its own body or rotation",
    )


def _outputs(
    spec: Spec, kin: _Kinematics, qdd: sp.Matrix, element_subs: dict[sp.Symbol, sp.Expr]
) -> sp.Matrix:
    acc = dict(zip(kin.qdd, qdd, strict=True))
    subs: dict[sp.Symbol, sp.Expr] = dict(acc)
    for p in spec.points:
        subs[sym(f"{p.name}_dot")] = kin.dt(p.expr)
        subs[sym(f"{p.name}_ddot")] = kin.dt(kin.dt(p.expr)).subs(acc)
    for key, value in element_subs.items():
        subs[key] = value.subs(acc)
    return sp.Matrix([o.expr.subs(subs) for o in spec.outputs]) if spec.outputs else sp.zeros(0, 1)


def _used_inputs(kin: _Kinematics, exprs: list[sp.Matrix]) -> list[sp.Symbol]:
    """Declared inputs, then the rates of those whose derivative appears anywhere."""
    free: set[sp.Symbol] = set()
    for m in exprs:
        free |= m.free_symbols
    return [*kin.u, *(ud for ud in kin.ud if ud in free)]


def _numeric(spec: Spec, m: sp.Matrix, kin: _Kinematics) -> np.ndarray:
    """``m`` at the default parameters and q = 0 (the structure checks' test point)."""
    at = {**spec.defaults(), **dict.fromkeys(kin.q, 0)}
    return np.array(m.subs(at).evalf().tolist(), dtype=complex).real


def _null_names(kin: _Kinematics, matrix: np.ndarray, columns: list[int]) -> str | None:
    """The coordinates a null vector of ``matrix`` moves, or None when it is regular."""
    if matrix.size == 0:
        return None
    _, sv, vt = np.linalg.svd(matrix)
    if sv[-1] > 1e-9 * max(sv[0], 1e-300):
        return None
    vec = vt[-1]
    moved = [
        kin.q[columns[i]].name for i in range(len(vec)) if abs(vec[i]) > 1e-6 * np.max(np.abs(vec))
    ]
    return ", ".join(f"'{n}'" for n in moved)


def _free_coordinates(spec: Spec, kin: _Kinematics, static: sp.Matrix) -> list[bool]:
    """Per coordinate: free (declared so, or no static force depends on it).

    A coordinate nothing holds but gravity pulls is a floating body: an error unless declared free.
    """
    if not kin.q:
        return []
    jac = static.jacobian(sp.Matrix(kin.q))
    free = []
    for i, c in enumerate(spec.coordinates):
        unheld = all(sp.expand(jac[r, i]) == 0 for r in range(jac.rows))
        if unheld and not c.free and spec.gravity is not None:
            pull = sum(
                (b.mass * spec.gravity * sp.diff(b.z, kin.q[i]) for b in spec.bodies), sp.Integer(0)
            )
            if sp.expand(pull) != 0:
                raise spec.error(
                    f"coordinates.{c.name}",
                    f"coordinate '{c.name}' is held by nothing (no element's force depends on it) "
                    "and gravity pulls it: a floating body has no rest state. Add an element that "
                    "holds it, or declare it `free = true` to start it from a given state",
                )
        free.append(c.free or unheld)
    return free


def _rest(
    spec: Spec, kin: _Kinematics, static: sp.Matrix, free: list[bool]
) -> tuple[sp.Matrix, sp.Matrix | None]:
    """The rest residual and its closed-form root (None: solve numerically at run time).

    Rows of free coordinates are replaced by the coordinate itself: a free coordinate is held at
    its reference 0 while the others settle.  A singular static stiffness of the held coordinates
    (a motion no element resists) is a spec error naming the coordinates.
    """
    n = len(kin.q)
    held = [i for i in range(n) if not free[i]]
    at_zero = {kin.q[i]: 0 for i in range(n) if free[i]}
    residual = sp.Matrix([kin.q[i] if free[i] else static[i].subs(at_zero) for i in range(n)])
    if not held:
        return residual, sp.zeros(n, 1)
    sub = residual.extract(held, [0])
    jac = sub.jacobian(sp.Matrix([kin.q[i] for i in held]))
    if not any(jac.has(kin.q[i]) for i in held):
        moved = _null_names(kin, _numeric(spec, jac, kin), held)
        if moved is not None:
            first = moved.split(", ")[0].strip("'")
            raise spec.error(
                f"coordinates.{first}",
                f"no static equilibrium: a motion of coordinate(s) {moved} is resisted by no "
                "element (the static stiffness is singular at the default parameters). Add an "
                "element that holds it, or declare one of them `free = true`",
            )
    solved = _linear_equilibrium(sub, [kin.q[i] for i in held])
    if solved is None:
        return residual, None
    full = sp.zeros(n, 1)
    for row, i in enumerate(held):
        full[i] = solved[row]
    return residual, full


def _linear_equilibrium(static: sp.Matrix, q: list[sp.Symbol]) -> sp.Matrix | None:
    """Closed-form static equilibrium when the static forces are affine in q, else None."""
    jac = static.jacobian(sp.Matrix(q))
    if any(jac.has(qi) for qi in q) or jac.has(sp.Max, sp.Min, sp.Abs, sp.sign):
        return None
    offset = static.subs(dict.fromkeys(q, 0))
    # Solve over the field of rational functions of the parameters: unlike Matrix.LUsolve this
    # cancels as it goes, so a 7-DOF car takes a fraction of a second instead of many minutes.
    lhs, rhs = DomainMatrix.from_Matrix(jac).to_field(), DomainMatrix.from_Matrix(-offset)
    domain = lhs.domain.unify(rhs.domain)
    try:
        sol = lhs.convert_to(domain).lu_solve(rhs.convert_to(domain)).to_Matrix()
    except (DMNonInvertibleMatrixError, DMNotAField, ZeroDivisionError):
        return None
    return sol.applyfunc(sp.factor)
