"""Runtime view of a generated model: parameters, NumPy evaluation, CasADi functions, equilibrium.

``load_model("halfcar")`` imports ``generated/halfcar/model.py``; a spec given by path (or a
shipped spec whose generated code is stale) is derived once into a cache directory keyed by
the spec's structure (its text without the parameter values, which are only the derived code's
defaults) and imported from there, through the same derivation and Python backend.
"""

from __future__ import annotations

import hashlib
import importlib
import importlib.util
import json
import tomllib
import warnings
from functools import cached_property
from pathlib import Path
from types import ModuleType
from typing import Any, TypeVar

import casadi as ca
import numpy as np

from derive import resolve_spec_path
from halfcar_opt.errors import UserError
from halfcar_opt.outputs import cache_dir

#: A CasADi symbolic type: functions that build the same expression for SX and MX take this.
Sym = TypeVar("Sym", ca.SX, ca.MX)


class RestLoadWarning(UserWarning):
    """A one-sided element carries load at rest (see :meth:`Model.rest_loads`)."""


class Model:
    """A generated model with its parameter defaults; arrays are SI, states x = [q; q']."""

    def __init__(self, module: ModuleType, spec_path: Path):
        self.module = module
        self.spec_path = spec_path
        self.name: str = module.NAME
        self.param_names: list[str] = [p[0] for p in module.PARAMETERS]
        self.param_defaults = np.array([p[1] for p in module.PARAMETERS], dtype=float)
        self.param_units: list[str] = [p[2] for p in module.PARAMETERS]
        self.param_bounds: list[tuple[float, float] | None] = [p[4] for p in module.PARAMETERS]
        self.states: list[str] = list(module.STATES)
        self.coordinates: list[str] = list(module.COORDINATES)
        #: coordinates with no static equilibrium: held at 0 in rest states, else given by the caller
        self.free: list[str] = list(module.FREE_COORDINATES)
        self.inputs: list[str] = list(module.INPUTS)
        self.ports: list[str] = list(module.PORTS)
        self.port_types: list[str] = list(module.PORT_TYPES)
        self.outputs: list[str] = [o[0] for o in module.OUTPUTS]
        self.output_units: list[str] = [o[1] for o in module.OUTPUTS]
        self.from_equilibrium = np.array([o[3] for o in module.OUTPUTS], dtype=bool)
        #: elements' internal states, after [q; q'] in the state vector
        self.internal: list[str] = list(module.INTERNAL_STATES)
        self.nq, self.nx, self.nz = len(self.coordinates), len(self.states), len(self.internal)
        self.nu, self.nf = len(self.inputs), len(self.ports)
        self.np, self.ny = len(self.param_names), len(self.outputs)

    def __repr__(self) -> str:
        return f"Model({self.name!r}, nx={self.nx}, nu={self.nu}, ports={self.ports})"

    # -- parameters ------------------------------------------------------------------
    def params(self, values: dict[str, float] | None = None, **overrides: float) -> np.ndarray:
        """Parameter vector: defaults with ``values``/``overrides`` by name (unknown name: UserError)."""
        p = self.param_defaults.copy()
        for name, value in {**(values or {}), **overrides}.items():
            if name not in self.param_names:
                raise UserError(
                    f"model '{self.name}' has no parameter '{name}' "
                    f"(parameters: {', '.join(self.param_names)})"
                )
            p[self.param_names.index(name)] = float(value)
        return p

    def index(self, kind: str, name: str) -> int:
        """Position of ``name`` among ``states``, ``inputs``, ``ports``, ``outputs`` or ``params``."""
        names = self.param_names if kind == "params" else getattr(self, kind)
        if name not in names:
            raise UserError(
                f"model '{self.name}' has no {kind[:-1]} '{name}' (has: {', '.join(names)})"
            )
        return names.index(name)

    # -- NumPy evaluation (elementwise over trailing axes) -----------------------------
    def rhs(self, x: np.ndarray, u: np.ndarray, F: np.ndarray, p: np.ndarray) -> np.ndarray:
        """x' [SI] for states x (nx, ...), inputs u (nu, ...), port forces F (nf, ...)."""
        return _stack(self.module.rhs(x, u, F, p, np), np.shape(x)[1:])

    def outputs_absolute(
        self, x: np.ndarray, u: np.ndarray, F: np.ndarray, p: np.ndarray
    ) -> np.ndarray:
        """Output channels before the equilibrium offset is removed, shape (ny, ...)."""
        return _stack(self.module.outputs(x, u, F, p, np), np.shape(x)[1:])

    def output_values(
        self, x: np.ndarray, u: np.ndarray, F: np.ndarray, p: np.ndarray
    ) -> np.ndarray:
        """Output channels as reported: change from static equilibrium where the spec says so."""
        y = self.outputs_absolute(x, u, F, p)
        offset = self.output_offset(p).reshape((-1,) + (1,) * (y.ndim - 1))
        return y - offset

    def port_kinematics(self, x: np.ndarray, u: np.ndarray, p: np.ndarray) -> np.ndarray:
        """Per port: deflection [m] and rate [m/s], shape (2 nf, ...)."""
        return _stack(self.module.port_kinematics(x, u, p, np), np.shape(x)[1:])

    def energy(self, x: np.ndarray, u: np.ndarray, p: np.ndarray) -> np.ndarray:
        """T + V [J]."""
        return _stack(self.module.energy(x, u, p, np), np.shape(x)[1:])[0]

    def mass_matrix(self, q: np.ndarray, p: np.ndarray) -> np.ndarray:
        """M(q) [kg, kg m^2]."""
        return np.array(self.module.mass_matrix(q, p, np), dtype=float).reshape(self.nq, self.nq)

    # -- equilibrium and linearisation -------------------------------------------------
    def equilibrium(self, p: np.ndarray) -> np.ndarray:
        """Static equilibrium q* under gravity with zero inputs and port forces [m, rad]."""
        closed = self.module.equilibrium(p, np)
        if closed is not None:
            return np.array(closed, dtype=float)
        return self._solve_static(p)

    def _solve_static(self, p: np.ndarray) -> np.ndarray:
        return self._newton_rest(p, np.zeros(self.nu), np.zeros(self.nq))

    def _newton_rest(self, p: np.ndarray, u: np.ndarray, q: np.ndarray) -> np.ndarray:
        """Coordinates [m, rad] where the accelerations vanish at rest under inputs ``u`` (Newton)."""
        if self.nq == 0:
            return q
        acc, jac = (np.array(a) for a in self._rest_newton(q, u, p))
        tol = 1e-10 * (1 + np.max(np.abs(acc)))
        for _ in range(100):
            if np.max(np.abs(acc)) < tol:
                return q
            q = q + np.linalg.lstsq(jac, -acc.ravel(), rcond=None)[0]
            acc, jac = (np.array(a) for a in self._rest_newton(q, u, p))
        raise UserError(
            f"model '{self.name}': no static equilibrium found (Newton did not converge "
            f"from q = {np.round(q, 6).tolist()} under inputs {np.asarray(u).tolist()}; "
            f"largest acceleration {np.max(np.abs(acc)):.3g}); check the springs and gravity"
        )

    @cached_property
    def _rest_newton(self) -> ca.Function:
        q, u, p = ca.SX.sym("q", self.nq), ca.SX.sym("u", self.nu), ca.SX.sym("p", self.np)
        x = self.state_at_rest(q, p)
        acc = self.casadi_expressions(x, u, ca.SX.zeros(self.nf), p)["rhs"][self.nq :]
        # a free coordinate has no rest position: hold it at 0 while the others settle
        acc = ca.vertcat(
            *(q[i] if n in self.free else acc[i] for i, n in enumerate(self.coordinates))
        )
        return ca.Function("rest_newton", [q, u, p], [acc, ca.jacobian(acc, q)])

    def rest_state(self, p: np.ndarray, u: np.ndarray) -> np.ndarray:
        """State at rest in static equilibrium under constant inputs ``u`` (input rates taken as 0).

        Starting a run there avoids the step a road that does not start at zero would give.
        """
        u = np.array(u, dtype=float)
        u[[i for i, n in enumerate(self.inputs) if n.endswith("_dot")]] = 0.0
        return self.state_at_rest(self._newton_rest(p, u, self.equilibrium(p)), p)

    def x_equilibrium(self, p: np.ndarray) -> np.ndarray:
        """Full state at rest at static equilibrium."""
        return self.state_at_rest(self.equilibrium(p), p)

    def state_at_rest(self, q: Any, p: Any) -> Any:
        """State ``[q; 0; z0(p)]`` at rest at coordinates ``q``, internal states at their initial
        values; NumPy arrays in, NumPy out, or CasADi expressions in and out."""
        if isinstance(q, np.ndarray):
            z0 = np.array(self.module.internal_initial(p, np), dtype=float).reshape(self.nz)
            return np.concatenate([q, np.zeros(self.nq), z0])
        return ca.vertcat(q, type(q).zeros(self.nq), *self.module.internal_initial(p, ca))

    def rest_loads(self, p: np.ndarray) -> list[str]:
        """Messages for one-sided elements (max/min/piecewise laws, not tyres) that carry load at rest
        in static equilibrium under zero inputs: a hint that a stop was written "from ride height"."""
        if not self.module.ONE_SIDED:
            return []
        x = self.x_equilibrium(p)
        forces = np.array(
            self.module.one_sided_forces(x, np.zeros(self.nu), p, np), dtype=float
        ).ravel()
        return [
            f"model '{self.name}': element '{name}' has a one-sided law and carries {force:.6g} N at rest "
            "(static equilibrium, zero inputs); its deflection d is measured from the free length "
            "(every coordinate 0), not from the rest position: if it is meant to be unloaded at rest "
            "(a bump stop with a gap from ride height), shift its law by the static deflection"
            for name, force in zip(self.module.ONE_SIDED, forces, strict=True)
            if abs(force) > 1e-9
        ]

    def output_offset(self, p: np.ndarray) -> np.ndarray:
        """Output values at static equilibrium (zero where the output is reported absolute)."""
        y0 = self.outputs_absolute(self.x_equilibrium(p), np.zeros(self.nu), np.zeros(self.nf), p)
        return np.where(self.from_equilibrium, y0, 0.0)

    def linearize(self, p: np.ndarray) -> dict[str, np.ndarray]:
        """A, B_u, B_F, C, D_u, D_F at static equilibrium, plus P = d(port kinematics)/dx, P_u."""
        x0 = self.x_equilibrium(p)
        jac = self.module.jacobians(x0, np.zeros(self.nu), np.zeros(self.nf), p, np)
        shapes = {
            "A": (self.nx, self.nx),
            "B_u": (self.nx, self.nu),
            "B_F": (self.nx, self.nf),
            "C": (self.ny, self.nx),
            "D_u": (self.ny, self.nu),
            "D_F": (self.ny, self.nf),
        }
        out = {k: np.array(jac[k], dtype=float).reshape(s) for k, s in shapes.items()}
        xs, us, ps = ca.SX.sym("x", self.nx), ca.SX.sym("u", self.nu), ca.SX.sym("p", self.np)
        pk = ca.vertcat(*self.module.port_kinematics(xs, us, ps, ca)) if self.nf else ca.SX(0, 1)
        f = ca.Function("pk_jac", [xs, us, ps], [ca.jacobian(pk, xs), ca.jacobian(pk, us)])
        P, P_u = f(x0, np.zeros(self.nu), p)
        out["P"], out["P_u"] = (
            np.array(P).reshape(2 * self.nf, self.nx),
            np.array(P_u).reshape(2 * self.nf, self.nu),
        )
        return out

    # -- CasADi ------------------------------------------------------------------------
    def casadi_expressions(self, x: Sym, u: Sym, F: Sym, p: Sym) -> dict[str, Sym]:
        """Symbolic ``rhs``, ``outputs`` (absolute), ``ports`` (kinematics), ``energy``."""
        m = self.module
        empty = type(x)(0, 1)
        return {
            "rhs": ca.vertcat(*m.rhs(x, u, F, p, ca)),
            "outputs": ca.vertcat(*m.outputs(x, u, F, p, ca)) if self.ny else empty,
            "ports": ca.vertcat(*m.port_kinematics(x, u, p, ca)) if self.nf else empty,
            "energy": ca.vertcat(*m.energy(x, u, p, ca)),
        }

    @cached_property
    def casadi(self) -> dict[str, ca.Function]:
        """SX Functions ``rhs(x,u,F,p)``, ``outputs(x,u,F,p)``, ``ports(x,u,p)``, ``energy(x,u,p)``."""
        x, u = ca.SX.sym("x", self.nx), ca.SX.sym("u", self.nu)
        F, p = ca.SX.sym("F", self.nf), ca.SX.sym("p", self.np)
        e = self.casadi_expressions(x, u, F, p)
        return {
            "rhs": ca.Function(
                f"{self.name}_rhs", [x, u, F, p], [e["rhs"]], ["x", "u", "F", "p"], ["xdot"]
            ),
            "outputs": ca.Function(
                f"{self.name}_outputs", [x, u, F, p], [e["outputs"]], ["x", "u", "F", "p"], ["y"]
            ),
            "ports": ca.Function(
                f"{self.name}_ports", [x, u, p], [e["ports"]], ["x", "u", "p"], ["dv"]
            ),
            "energy": ca.Function(
                f"{self.name}_energy", [x, u, p], [e["energy"]], ["x", "u", "p"], ["E"]
            ),
        }


def _stack(items: list, shape: tuple[int, ...]) -> np.ndarray:
    """Stack a generated function's list output, broadcasting constant entries."""
    return (
        np.stack([np.broadcast_to(np.asarray(v, dtype=float), shape) for v in items])
        if items
        else np.zeros((0, *shape))
    )


_LOADED: dict[tuple[str, str], Model] = {}


def load_model(spec: str | Path = "halfcar") -> Model:
    """The model for a shipped spec name or a spec path (derived and cached when needed)."""
    from derive.errors import SpecError

    try:
        path = resolve_spec_path(spec).resolve()
    except SpecError as exc:
        raise UserError(str(exc)) from None
    digest = hashlib.sha256(path.read_bytes()).hexdigest()
    key = (str(path), digest)
    if key not in _LOADED:
        _LOADED[key] = Model(_import_generated(path, digest), path)
        for message in _LOADED[key].rest_loads(_LOADED[key].param_defaults):
            warnings.warn(message, RestLoadWarning, stacklevel=2)
    return _LOADED[key]


def _import_generated(path: Path, digest: str) -> ModuleType:
    from derive import SPEC_DIR

    if path.parent == SPEC_DIR.resolve():
        try:
            module = importlib.import_module(f"generated.{path.stem}.model")
        except ModuleNotFoundError:
            module = None
        if module is not None and digest == module.SPEC_SHA256:
            return module
        warnings.warn(
            f"generated code for '{path.stem}' is missing or stale; deriving it into the cache "
            "(run `python -m halfcar_opt derive` to refresh generated/)",
            stacklevel=3,
        )
    return _derive_into_cache(path, digest)


def _structure(text: str) -> tuple[str, dict[str, float] | None]:
    """The spec's structure as canonical text: its TOML data without the parameters' values
    (and without comments), and those values by name.  The derived code takes parameters as
    arguments, so it depends on the structure only; the values are its defaults.  Text that is
    not a spec with numeric values is its own structure (``None``: the derivation reports it)."""
    try:
        data = tomllib.loads(text)
        values = {n: float(e["value"]) for n, e in data["parameters"].items()}
        for entry in data["parameters"].values():
            entry.pop("value")
        return json.dumps(data, sort_keys=True), values
    except (tomllib.TOMLDecodeError, KeyError, TypeError, ValueError, AttributeError):
        return text, None


def _derive_into_cache(path: Path, digest: str) -> ModuleType:
    """Derive a spec into the cache, keyed by the spec's *structure* (:func:`_structure`) and the
    derivation code's hash, and import it with this spec's parameter defaults.

    Specs that differ only in parameter values (diagnose's candidates on each record, holding
    fitted values) share one derivation.  A derivation made with other values is reused after
    the checks that depend on values: the spec is read again (positive masses and inertias,
    values within their bounds) and the mass matrix at q = 0 and the closed-form equilibrium
    must be regular and finite at the new defaults; otherwise the spec is derived afresh, which
    gives the derivation's own error message.  The cached files keep the first values.
    """
    from derive.generate import derive_code_digest, generate, write
    from derive.spec import load_spec

    structure, values = _structure(path.read_text(encoding="utf-8"))
    key = hashlib.sha256(
        (hashlib.sha256(structure.encode()).hexdigest() + derive_code_digest()).encode()
    ).hexdigest()[:16]
    # a hit needs no derivation (the folder name holds both hashes; the spec name is inside)
    hits = sorted(cache_dir().glob(f"*-{key}/*/model.py"))
    module = _import_module(hits[0], key) if hits else None
    if module is not None and values is not None and _values(module) != values:
        load_spec(path)  # the value checks of reading (SpecError, as a derivation gives it)
        _set_values(module, values)
        if not _regular_at_defaults(module):
            module = None
    if module is None:
        gen = generate(path)
        out = cache_dir() / f"{gen.spec.name}-{key}"
        write(gen, out)
        module = _import_module(out / gen.spec.name / "model.py", key)
    module.__dict__["SPEC_SHA256"] = digest
    return module


def _import_module(module_file: Path, key: str) -> ModuleType:
    """Import a derived model.py under a name of its own (not kept in ``sys.modules``)."""
    mod_spec = importlib.util.spec_from_file_location(
        f"_halfcar_generated_{module_file.parent.name}_{key}", module_file
    )
    if mod_spec is None or mod_spec.loader is None:
        raise UserError(f"cannot import the model derived into {module_file}")
    module = importlib.util.module_from_spec(mod_spec)
    mod_spec.loader.exec_module(module)
    return module


def _values(module: ModuleType) -> dict[str, float]:
    """A derived module's parameter defaults by name."""
    return {p[0]: float(p[1]) for p in module.PARAMETERS}


def _set_values(module: ModuleType, values: dict[str, float]) -> None:
    """Give a derived module (of the same structure) other parameter defaults."""
    module.__dict__["PARAMETERS"] = tuple((p[0], values[p[0]], *p[2:]) for p in module.PARAMETERS)


def _regular_at_defaults(module: ModuleType) -> bool:
    """Whether, at the module's parameter defaults and q = 0 (the derivation's test point), the
    mass matrix and the static stiffness of the held coordinates are regular and the closed-form
    equilibrium (if any) is finite: the value-dependent checks of the derivation."""
    p = np.array([v[1] for v in module.PARAMETERS], dtype=float)
    nq, nx = len(module.COORDINATES), len(module.STATES)
    if nq == 0:
        return True
    held = [i for i, c in enumerate(module.COORDINATES) if c not in module.FREE_COORDINATES]
    try:
        with np.errstate(all="ignore"):
            mass = np.array(module.mass_matrix(np.zeros(nq), p, np), dtype=float).reshape(nq, nq)
            z0 = np.array(module.internal_initial(p, np), dtype=float).ravel()
            x = np.concatenate([np.zeros(2 * nq), z0])
            jac = module.jacobians(
                x, np.zeros(len(module.INPUTS)), np.zeros(len(module.PORTS)), p, np
            )
            stiff = np.array(jac["A"], dtype=float).reshape(nx, nx)[nq:][held][:, held]
            closed = module.equilibrium(p, np)
            q = np.zeros(nq) if closed is None else np.array(closed, dtype=float)
    except (ArithmeticError, ValueError):
        return False

    def regular(m: np.ndarray, tol: float) -> bool:
        if m.size == 0:
            return True
        if not np.all(np.isfinite(m)):
            return False
        sv = np.linalg.svd(m, compute_uv=False)
        return bool(sv[-1] > tol * max(sv[0], 1e-300))

    return regular(mass, 1e-12) and regular(stiff, 1e-9) and bool(np.all(np.isfinite(q)))
