"""Declarative model specs: read a TOML file, validate it, and parse its expressions safely.

A spec names parameters, generalised coordinates, inputs, body points, bodies (mass, vertical
position of the centre of gravity, rotations with inertias), gravity, two-point force elements
(springs, dampers, tyres; compression positive, see docs/conventions.md §1), point forces, and outputs.
Every message for a malformed spec names the file, the key, the line where it can be found,
and what was expected.  See ``docs/spec_format.md``.
"""

from __future__ import annotations

import hashlib
import math
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import sympy as sp

from derive import resolve_spec_path
from derive.elements import ELEMENT_TYPES, ElementType, element_type
from derive.errors import SpecError
from derive.expressions import ExpressionError, parse_expression
from derive.limits import MAX_MODEL_NAME_CHARS, MAX_SECTION_ENTRIES, MAX_TEXT_CHARS
from derive.names import name_problem
from derive.spec_writer import TABLES

_MODEL_NAME = re.compile(r"[a-z][a-z0-9_]*")


@dataclass(frozen=True)
class Parameter:
    """A named constant with its default value and unit."""

    name: str
    value: float
    unit: str
    description: str
    bounds: tuple[float, float] | None


@dataclass(frozen=True)
class Quantity:
    """A coordinate or an input: a named signal with its unit."""

    name: str
    unit: str
    description: str
    #: a coordinate declared free (no static equilibrium; starts from a given state)
    free: bool = False


@dataclass(frozen=True)
class Point:
    """A named point whose vertical position [m] is an expression of the coordinates."""

    name: str
    expr: sp.Expr
    description: str


@dataclass(frozen=True)
class Rotation:
    """A rotational degree of freedom of a body: angle expression [rad] and inertia [kg m^2]."""

    angle: sp.Expr
    inertia: sp.Expr


@dataclass(frozen=True)
class Body:
    """A rigid body moving vertically: mass [kg], CG height expression [m], rotations."""

    name: str
    mass: sp.Expr
    z: sp.Expr
    rotations: tuple[Rotation, ...]


@dataclass(frozen=True)
class InternalState:
    """A first-order state declared by an element: ``name' = rate`` from ``initial``.

    ``name`` is the global name ``<element>_<local>`` (in the state vector and outputs); inside its
    element's ``force`` and ``rate`` expressions it is ``local``.  ``rate`` and ``initial`` are
    already expressed in global symbols (``rate`` in d, v of the element: see the derivation).
    """

    name: str
    local: str
    rate: sp.Expr
    initial: sp.Expr
    unit: str
    description: str


@dataclass(frozen=True)
class Element:
    """A force element.

    Two-point elements (spring, damper, tyre) act between ``top`` and ``bottom`` with
    deflection ``d = z_bottom - z_top`` (compression positive) and force ``F(d, v) > 0``
    pushing ``top`` up and ``bottom`` down.  A ``force`` element applies ``F`` upwards at
    point ``at``.  A port element's force is chosen at run time (damper law, optimiser).
    """

    name: str
    type: str
    top: str | None
    bottom: str | None
    at: str | None
    force: sp.Expr | None
    port: bool
    description: str
    states: tuple[InternalState, ...] = ()

    @property
    def kind(self) -> ElementType:
        """This element's entry in the element-type registry (:mod:`derive.elements`)."""
        return element_type(self.type)


@dataclass(frozen=True)
class Output:
    """A named output channel: an expression, its unit, and whether it is reported about equilibrium."""

    name: str
    expr: sp.Expr
    unit: str
    description: str
    from_equilibrium: bool


@dataclass
class Spec:
    """A validated model spec; expressions are SymPy objects over :attr:`symbols`."""

    name: str
    description: str
    notes: str
    path: Path
    sha256: str
    parameters: list[Parameter]
    coordinates: list[Quantity]
    inputs: list[Quantity]
    points: list[Point]
    bodies: list[Body]
    gravity: sp.Expr | None
    elements: list[Element]
    outputs: list[Output]
    symbols: dict[str, sp.Symbol] = field(default_factory=dict)
    source_lines: tuple[str, ...] = ()

    def error(self, key: str, message: str) -> SpecError:
        """A :class:`SpecError` for ``key`` of this spec, with file and line (for checks after parsing)."""
        return located_error(self.path, self.source_lines, key, message)

    @property
    def ports(self) -> list[Element]:
        """Elements whose force is an input of the generated model, in spec order."""
        return [e for e in self.elements if e.port]

    def parameter(self, name: str) -> Parameter:
        """The parameter called ``name``."""
        return next(p for p in self.parameters if p.name == name)

    def defaults(self) -> dict[sp.Symbol, float]:
        """Substitution map of every parameter symbol to its default value."""
        return {self.symbols[p.name]: p.value for p in self.parameters}


def sym(name: str) -> sp.Symbol:
    """The SymPy symbol used for ``name`` everywhere in the derivation."""
    return sp.Symbol(name, real=True)


def located_error(
    path: Path, lines: list[str] | tuple[str, ...], key: str, message: str
) -> SpecError:
    """``<file>:<line>: [<key>] <message>`` as a :class:`SpecError` (the line when it can be found)."""
    line = _line_of(lines, key)
    where = f"{path}:{line}" if line else str(path)
    return SpecError(f"{where}: [{key}] {message}")


def _line_of(lines: list[str] | tuple[str, ...], key: str) -> int | None:
    """Best-effort 1-based line of a dotted key such as ``bodies.body.mass``."""
    parts = key.split(".")
    for split in range(len(parts), 0, -1):
        table, rest = ".".join(parts[:split]), parts[split:]
        header = re.compile(r"^\s*\[\[?\s*" + re.escape(table) + r"\s*\]\]?\s*(#.*)?$")
        for i, line in enumerate(lines):
            if header.match(line):
                if not rest:
                    return i + 1
                keyline = re.compile(r"^\s*" + re.escape(rest[0]) + r"\s*=")
                for j in range(i + 1, len(lines)):
                    if lines[j].lstrip().startswith("["):
                        break
                    if keyline.match(lines[j]):
                        return j + 1
                return i + 1
    if len(parts) == 1:
        keyline = re.compile(r"^\s*" + re.escape(parts[0]) + r"\s*=")
        return next((i + 1 for i, line in enumerate(lines) if keyline.match(line)), None)
    return None


def _non_finite(value: Any, key: str) -> tuple[str, float] | None:
    """The dotted key and value of the first NaN or infinite float anywhere in parsed TOML."""
    if isinstance(value, float) and not math.isfinite(value):
        return key, value
    items = (
        value.items()
        if isinstance(value, dict)
        else enumerate(value)
        if isinstance(value, list)
        else ()
    )
    for k, v in items:
        found = _non_finite(v, f"{key}.{k}" if isinstance(k, str) else key)
        if found is not None:
            return found
    return None


def load_spec(name_or_path: str | Path) -> Spec:
    """Read, validate and parse a spec; raises :class:`SpecError` with file, key and line."""
    path = resolve_spec_path(name_or_path)
    raw_bytes = path.read_bytes()
    text = raw_bytes.decode("utf-8", errors="replace")
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SpecError(f"{path}: TOML syntax error: {exc}") from None
    return _Reader(path, text, data, hashlib.sha256(raw_bytes).hexdigest()).read()


class _Reader:
    """Builds a :class:`Spec` from parsed TOML, with located error messages."""

    def __init__(self, path: Path, text: str, data: dict[str, Any], digest: str):
        self.path = path
        self.lines = text.splitlines()
        self.data = data
        self.digest = digest
        self.symbols: dict[str, sp.Symbol] = {}
        self.kinds: dict[str, str] = {}

    # -- error helpers -------------------------------------------------------------
    def fail(self, key: str, message: str) -> SpecError:
        return located_error(self.path, self.lines, key, message)

    def expr(self, key: str, value: Any, namespace: dict[str, sp.Expr]) -> sp.Expr:
        try:
            return parse_expression(value, namespace)
        except ExpressionError as exc:
            col = f" (column {exc.col + 1} of the expression)" if exc.col is not None else ""
            raise self.fail(key, f"{exc}{col}") from None

    def table(self, key: str, required: bool = True) -> dict[str, Any]:
        value = self.data.get(key)
        if value is None:
            if required:
                raise self.fail(key, f"missing table [{key}]")
            return {}
        if not isinstance(value, dict):
            raise self.fail(key, f"expected a table, got {type(value).__name__}")
        if len(value) > MAX_SECTION_ENTRIES:
            raise self.fail(
                key, f"{len(value)} entries: at most {MAX_SECTION_ENTRIES} (derive.limits)"
            )
        return value

    def check_name(self, key: str, name: str) -> None:
        problem = name_problem(name)
        if problem is not None:
            raise self.fail(key, f"name {name!r} {problem}")

    def declare(self, key: str, name: str, kind: str) -> sp.Symbol:
        self.check_name(key, name)
        if name in self.kinds:
            raise self.fail(key, f"duplicate name '{name}': already used as a {self.kinds[name]}")
        twin = next(
            (n for n, k in self.kinds.items() if k == kind and n.upper() == name.upper()), None
        )
        if twin is not None:
            raise self.fail(
                key,
                f"name '{name}' differs from the {kind} '{twin}' only in case; generated C "
                "constants are upper case, so use distinct names",
            )
        self.kinds[name] = kind
        self.symbols[name] = sym(name)
        return self.symbols[name]

    @staticmethod
    def check_keys(reader: _Reader, key: str, entry: dict[str, Any], allowed: set[str]) -> None:
        for k in entry:
            if k not in allowed:
                raise reader.fail(
                    f"{key}.{k}",
                    f"unknown key '{k}' (expected one of: {', '.join(sorted(allowed))})",
                )

    def entry(self, key: str, value: Any, allowed: set[str]) -> dict[str, Any]:
        if not isinstance(value, dict):
            raise self.fail(
                key,
                f'expected a table such as {{ unit = "m", description = "..." }}, got {value!r}',
            )
        self.check_keys(self, key, value, allowed)
        return value

    def string(self, key: str, value: Any, default: str | None = None) -> str:
        if value is None and default is not None:
            return default
        if not isinstance(value, str):
            raise self.fail(key, f"expected a string, got {value!r}")
        if len(value) > MAX_TEXT_CHARS:
            raise self.fail(
                key, f"text of {len(value)} characters: at most {MAX_TEXT_CHARS} (derive.limits)"
            )
        return value

    # -- sections ------------------------------------------------------------------
    def read(self) -> Spec:
        bad = _non_finite(self.data, "")
        if bad is not None:
            raise self.fail(
                bad[0].lstrip("."),
                f"expected a finite number, got {bad[1]!r}: every number in a spec "
                "must be finite (NaN and infinity are refused at parse time)",
            )
        self.check_keys(
            self,
            "(top level)",
            self.data,
            set(TABLES),
        )
        model = self.table("model")
        self.check_keys(self, "model", model, {"name", "description", "notes"})
        name = self.string("model.name", model.get("name"))
        if not _MODEL_NAME.fullmatch(name) or "__" in name or len(name) > MAX_MODEL_NAME_CHARS:
            raise self.fail(
                "model.name",
                f"{name!r} must be ASCII lower-case letters, digits and single '_', "
                f"starting with a letter, at most {MAX_MODEL_NAME_CHARS} characters "
                "(it names generated files and prefixes every C symbol)",
            )
        parameters = self.read_parameters()
        # an empty [coordinates] table is a bench: every element between prescribed ends
        coordinates = self.read_quantities("coordinates", "coordinate", required=True)
        self.bench = not coordinates
        inputs = self.read_quantities("inputs", "input", required=False)
        points = self.read_points()
        elements_raw = self.table("elements", required=False)
        bodies = self.read_bodies()
        gravity = self.read_gravity()
        elements = self.read_elements(elements_raw)
        outputs = self.read_outputs(elements)
        spec = Spec(
            name=name,
            description=self.string("model.description", model.get("description"), ""),
            notes=self.string("model.notes", model.get("notes"), ""),
            path=self.path,
            sha256=self.digest,
            parameters=parameters,
            coordinates=coordinates,
            inputs=inputs,
            points=points,
            bodies=bodies,
            gravity=gravity,
            elements=elements,
            outputs=outputs,
            symbols=dict(self.symbols),
            source_lines=tuple(self.lines),
        )
        self.check_coordinates_in_energy(spec)
        return spec

    def read_parameters(self) -> list[Parameter]:
        out = []
        for pname, value in self.table("parameters").items():
            key = f"parameters.{pname}"
            entry = self.entry(key, value, {"value", "unit", "description", "bounds"})
            if "value" not in entry:
                raise self.fail(key, "missing 'value' (a number)")
            val = entry["value"]
            if isinstance(val, bool) or not isinstance(val, int | float) or not math.isfinite(val):
                raise self.fail(f"{key}.value", f"expected a finite number, got {val!r}")
            bounds = entry.get("bounds")
            if bounds is not None:
                ok = (
                    isinstance(bounds, list)
                    and len(bounds) == 2
                    and all(isinstance(b, int | float) and not isinstance(b, bool) for b in bounds)
                )
                if not ok or not bounds[0] < bounds[1]:
                    raise self.fail(
                        f"{key}.bounds",
                        f"expected [lower, upper] with lower < upper, got {bounds!r}",
                    )
                if not bounds[0] <= val <= bounds[1]:
                    raise self.fail(f"{key}.value", f"value {val} lies outside its bounds {bounds}")
                bounds = (float(bounds[0]), float(bounds[1]))
            self.declare(key, pname, "parameter")
            out.append(
                Parameter(
                    pname,
                    float(val),
                    self.string(f"{key}.unit", entry.get("unit"), ""),
                    self.string(f"{key}.description", entry.get("description"), ""),
                    bounds,
                )
            )
        return out

    def read_quantities(self, section: str, kind: str, required: bool) -> list[Quantity]:
        table = self.table(section, required=required)
        out = []
        for qname, value in table.items():
            key = f"{section}.{qname}"
            entry = self.entry(
                key,
                value,
                {"unit", "description"} | ({"free"} if section == "coordinates" else set()),
            )
            free = entry.get("free", False)
            if not isinstance(free, bool):
                raise self.fail(f"{key}.free", f"expected true or false, got {free!r}")
            self.declare(key, qname, kind)
            out.append(
                Quantity(
                    qname,
                    self.string(f"{key}.unit", entry.get("unit"), ""),
                    self.string(f"{key}.description", entry.get("description"), ""),
                    free,
                )
            )
        if section == "coordinates":
            for q in out:
                self.declare(f"{section}.{q.name}", f"{q.name}_dot", "coordinate rate")
        return out

    def namespace(self, *kinds: str) -> dict[str, sp.Expr]:
        return {n: self.symbols[n] for n, k in self.kinds.items() if k in kinds}

    def read_points(self) -> list[Point]:
        out: list[Point] = []
        ns = self.namespace("parameter", "coordinate")
        for pname, value in self.table("points", required=False).items():
            key = f"points.{pname}"
            entry = self.entry(key, value, {"expr", "description"})
            if "expr" not in entry:
                raise self.fail(
                    key, "missing 'expr' (the point's height as an expression of the coordinates)"
                )
            expr = self.expr(f"{key}.expr", entry["expr"], {**ns, **{p.name: p.expr for p in out}})
            self.declare(key, pname, "point")
            out.append(
                Point(pname, expr, self.string(f"{key}.description", entry.get("description"), ""))
            )
        self.point_exprs = {p.name: p.expr for p in out}
        return out

    def geometry_namespace(self) -> dict[str, sp.Expr]:
        return {**self.namespace("parameter", "coordinate"), **self.point_exprs}

    def positive_at_defaults(self, key: str, expr: sp.Expr, what: str) -> None:
        defaults = {self.symbols[n]: self.param_values[n] for n in self.param_values}
        value = expr.subs(defaults)
        if value.free_symbols:
            raise self.fail(key, f"{what} must be made of parameters only, got '{expr}'")
        value = sp.N(value)
        if not (value.is_real and value.is_finite):
            raise self.fail(
                key, f"{what} must be a finite real number, got {value} at the default parameters"
            )
        if not float(value) > 0:
            raise self.fail(
                key, f"{what} must be positive, got {float(value):g} at the default parameters"
            )

    def read_bodies(self) -> list[Body]:
        self.param_values = {n: v["value"] for n, v in self.table("parameters").items()}
        params = self.namespace("parameter")
        geo = self.geometry_namespace()
        out = []
        bodies = self.table("bodies", required=not self.bench)
        if self.bench and bodies:
            raise self.fail(
                "bodies",
                "a spec without coordinates (a bench whose elements all sit between "
                "prescribed ends) has no bodies: declare the coordinates the bodies move with",
            )
        if not bodies and not self.bench:
            raise self.fail("bodies", "at least one body is required")
        for bname, value in bodies.items():
            key = f"bodies.{bname}"
            self.check_name(key, bname)
            entry = self.entry(key, value, {"mass", "z", "rotations", "description"})
            for req in ("mass", "z"):
                if req not in entry:
                    raise self.fail(key, f"missing '{req}'")
            mass = self.expr(f"{key}.mass", entry["mass"], params)
            self.positive_at_defaults(f"{key}.mass", mass, "mass")
            z = self.expr(f"{key}.z", entry["z"], geo)
            rotations = []
            rot_list = entry.get("rotations", [])
            if not isinstance(rot_list, list):
                raise self.fail(
                    f"{key}.rotations", "expected a list of { angle = ..., inertia = ... }"
                )
            for i, rot in enumerate(rot_list):
                rkey = f"{key}.rotations"
                if not isinstance(rot, dict) or set(rot) != {"angle", "inertia"}:
                    raise self.fail(
                        rkey,
                        f'entry {i + 1}: expected {{ angle = "...", inertia = "..." }}, got {rot!r}',
                    )
                inertia = self.expr(rkey, rot["inertia"], params)
                self.positive_at_defaults(rkey, inertia, f"inertia of rotation {i + 1}")
                rotations.append(Rotation(self.expr(rkey, rot["angle"], geo), inertia))
            out.append(Body(bname, mass, z, tuple(rotations)))
        return out

    def read_gravity(self) -> sp.Expr | None:
        table = self.table("gravity", required=False)
        if not table:
            return None
        self.check_keys(self, "gravity", table, {"g"})
        return self.expr("gravity.g", table.get("g"), self.namespace("parameter"))

    def endpoint(self, key: str, value: Any, allow_inputs: bool) -> str:
        allowed = {n for n, k in self.kinds.items() if k in ("point", "coordinate")}
        allowed |= {"ground"}
        if allow_inputs:
            allowed |= {n for n, k in self.kinds.items() if k == "input"}
        if not isinstance(value, str) or value not in allowed:
            raise self.fail(
                key, f"unknown point {value!r}: expected one of {', '.join(sorted(allowed))}"
            )
        return value

    def read_elements(self, table: dict[str, Any]) -> list[Element]:
        out = []
        local = {"d": sym("d"), "v": sym("v")}
        ns = {**self.namespace("parameter", "input"), **local}
        for ename, value in table.items():
            key = f"elements.{ename}"
            etype = value.get("type") if isinstance(value, dict) else None
            if etype not in ELEMENT_TYPES:
                self.entry(
                    key, value, {"type"} | {k for t in ELEMENT_TYPES.values() for k in t.keys}
                )
                raise self.fail(
                    f"{key}.type", f"expected one of {', '.join(ELEMENT_TYPES)}, got {etype!r}"
                )
            kind = ELEMENT_TYPES[etype]
            entry = self.entry(key, value, set(kind.keys))
            port = entry.get("port", kind.port_by_default and "force" not in entry)
            if not isinstance(port, bool):
                raise self.fail(f"{key}.port", f"expected true or false, got {port!r}")
            if port and "force" in entry:
                raise self.fail(
                    key,
                    "a port element takes its force at run time: give either 'force' or 'port = true'",
                )
            if not port and "force" not in entry:
                raise self.fail(
                    key, "missing 'force' (an expression in d [m] and v [m/s]) or 'port = true'"
                )
            top = bottom = at = None
            if not kind.two_point:
                if "at" not in entry:
                    raise self.fail(
                        key,
                        f"a '{etype}' element needs 'at' (the point it pushes up), not top/bottom",
                    )
                at = self.endpoint(f"{key}.at", entry["at"], allow_inputs=False)
            else:
                for end in ("top", "bottom"):
                    if end not in entry:
                        raise self.fail(
                            key, f"missing '{end}' (a point, coordinate, ground or input)"
                        )
                # either end may be a driven point: an input is a prescribed height [m]
                top = self.endpoint(f"{key}.top", entry["top"], allow_inputs=True)
                bottom = self.endpoint(f"{key}.bottom", entry["bottom"], allow_inputs=True)
                if top == bottom:
                    raise self.fail(key, f"top and bottom are the same point '{top}'")
                if kind.bottom_must_be_input and self.kinds.get(bottom) != "input":
                    raise self.fail(
                        f"{key}.bottom", f"a {etype}'s bottom must be a road input, got '{bottom}'"
                    )
                if not self.bench and all(
                    self.kinds.get(end) == "input" or end == "ground" for end in (top, bottom)
                ):
                    raise self.fail(
                        key,
                        f"both ends ('{top}', '{bottom}') are prescribed (inputs or ground): "
                        "the element would act on no coordinate (only a bench spec, with an "
                        "empty [coordinates] table, holds such elements)",
                    )
            states, local_states = self.read_states(key, ename, entry.get("states"), ns, port)
            force = (
                self.expr(f"{key}.force", entry["force"], {**ns, **local_states})
                if "force" in entry
                else None
            )
            self.declare(key, ename, "element")
            if port and f"F_{ename}" in self.kinds:
                raise self.fail(
                    key,
                    f"the port force of '{ename}' is called 'F_{ename}', which is already a "
                    f"{self.kinds[f'F_{ename}']}: rename one of them",
                )
            out.append(
                Element(
                    ename,
                    etype,
                    top,
                    bottom,
                    at,
                    force,
                    port,
                    self.string(f"{key}.description", entry.get("description"), ""),
                    states,
                )
            )
        return out

    def read_states(
        self, key: str, element: str, table: Any, ns: dict[str, sp.Expr], port: bool
    ) -> tuple[tuple[InternalState, ...], dict[str, sp.Expr]]:
        """An element's ``states`` table: local name -> { rate, initial, unit, description }."""
        if table is None:
            return (), {}
        key = f"{key}.states"
        if not isinstance(table, dict) or not table:
            raise self.fail(
                key,
                'expected a table of states such as { F = { rate = "k*(v - F/c)", unit = "N" } }',
            )
        if port:
            raise self.fail(
                key,
                "a port element's force is chosen at run time: internal states belong to "
                "elements with a 'force' law",
            )
        local = {}
        for sname in table:
            if not isinstance(sname, str) or name_problem(sname) is not None or sname in ns:
                raise self.fail(
                    f"{key}.{sname}",
                    f"state name '{sname}' must be a name that is not 'd', 'v', "
                    "a parameter or an input",
                )
            local[sname] = self.declare(f"{key}.{sname}", f"{element}_{sname}", "internal state")
        states = []
        scope = {**ns, **local}
        params = self.namespace("parameter")
        for sname, value in table.items():
            skey = f"{key}.{sname}"
            entry = self.entry(skey, value, {"rate", "initial", "unit", "description"})
            if "rate" not in entry:
                raise self.fail(
                    skey,
                    "missing 'rate' (the state's time derivative: an expression in d, v, "
                    "parameters, inputs and the element's states)",
                )
            states.append(
                InternalState(
                    local[sname].name,
                    sname,
                    self.expr(f"{skey}.rate", entry["rate"], scope),
                    self.expr(f"{skey}.initial", entry.get("initial", 0), params),
                    self.string(f"{skey}.unit", entry.get("unit"), ""),
                    self.string(f"{skey}.description", entry.get("description"), ""),
                )
            )
        return tuple(states), local

    def read_outputs(self, elements: list[Element]) -> list[Output]:
        ns = dict(
            self.namespace("parameter", "coordinate", "input", "coordinate rate", "internal state")
        )
        ns.update(self.point_exprs)
        for q in (n for n, k in self.kinds.items() if k in ("coordinate", "point", "input")):
            ns[f"{q}_dot"] = sym(f"{q}_dot")
            if self.kinds[q] != "input":
                ns[f"{q}_ddot"] = sym(f"{q}_ddot")
        for e in elements:
            for prefix in e.kind.output_prefixes():
                ns[f"{prefix}_{e.name}"] = sym(f"{prefix}_{e.name}")
        out: list[Output] = []
        for oname, value in self.table("outputs", required=False).items():
            key = f"outputs.{oname}"
            if isinstance(value, str):
                value = {"expr": value}
            entry = self.entry(key, value, {"expr", "unit", "description", "from_equilibrium"})
            if "expr" not in entry:
                raise self.fail(key, "missing 'expr'")
            self.check_name(key, oname)
            twin = next((o.name for o in out if o.name.upper() == oname.upper()), None)
            if twin is not None:
                raise self.fail(
                    key,
                    f"output '{oname}' differs from the output '{twin}' only in case; generated C "
                    "constants are upper case, so use distinct names",
                )
            feq = entry.get("from_equilibrium", True)
            if not isinstance(feq, bool):
                raise self.fail(f"{key}.from_equilibrium", f"expected true or false, got {feq!r}")
            out.append(
                Output(
                    oname,
                    self.expr(f"{key}.expr", entry["expr"], ns),
                    self.string(f"{key}.unit", entry.get("unit"), ""),
                    self.string(f"{key}.description", entry.get("description"), ""),
                    feq,
                )
            )
        return out

    def check_coordinates_in_energy(self, spec: Spec) -> None:
        moving: set[sp.Symbol] = set()
        for b in spec.bodies:
            moving |= b.z.free_symbols
            for r in b.rotations:
                moving |= r.angle.free_symbols
        for q in spec.coordinates:
            if self.symbols[q.name] not in moving:
                raise self.fail(
                    f"coordinates.{q.name}",
                    f"coordinate '{q.name}' appears in no kinetic energy term: no body's 'z' or "
                    "rotation angle depends on it (its mass matrix row would be zero)",
                )
