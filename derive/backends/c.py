"""C backend: a C99 source and header evaluating the right-hand side, outputs and port kinematics.

No allocation, no state held in globals, only ``<math.h>``.  Every symbol carries the model's
prefix (``halfcar_rhs``, ``HALFCAR_NX``, ...); the C export (``export-c``) adds the fixed-step
integrator, parameter struct and damper law on top of these functions.
"""

from __future__ import annotations

import sympy as sp
from sympy.printing.c import C99CodePrinter
from sympy.printing.precedence import PRECEDENCE

from derive.backends.common import E_LITERAL, PI_LITERAL, cse, refuse_non_finite, used_symbols
from derive.lagrange import Derived
from derive.names import c_comment, c_string, identifier


class _Printer(C99CodePrinter):
    """C99 printer: small integer powers as products, pi and E as double literals (C99 has no M_PI),
    integers beyond int range as doubles, and no NaN or infinity ever.

    ``late``: symbols known last when the function runs inside an integrator (the port forces, and
    the temporaries computed from them).  A sum adds its one late term last, or its late terms
    grouped (forces times lever arms: 1.09x more DP5 steps per second in the engine kernel), and a
    late product divides by a symbol as a multiplication by its
    reciprocal (computed off the chain), so that the dependency chain from a damper force to an
    acceleration is short: with Estrin's damper polynomial, about 1.5x more RK4 steps per second
    for the half-car (docs/benchmarks.md).
    """

    math_macros: dict = {}  # noqa: RUF012 -- no M_SQRT2, M_PI, ...: they are not C99
    late: frozenset = frozenset()

    def _print_Add(self, expr: sp.Add, order: str | None = None) -> str:
        late = [a for a in expr.args if a.free_symbols & self.late]
        if not late or len(late) == len(expr.args):
            return super()._print_Add(expr, order)
        early = self._print(sp.Add(*[a for a in expr.args if a not in late]))
        if len(late) > 1:
            return f"{early} + ({self._print(sp.Add(*late))})"
        term = late[0]
        if term.could_extract_minus_sign():
            return f"{early} - {self.parenthesize(-term, PRECEDENCE['Add'] + 1)}"
        return f"{early} + {self.parenthesize(term, PRECEDENCE['Add'])}"

    def _print_Mul(self, expr: sp.Mul) -> str:
        inverse = [f for f in expr.args if f.is_Pow and f.exp == -1 and f.base.is_Symbol]
        if not inverse or not expr.free_symbols & self.late:
            return super()._print_Mul(expr)
        rest = sp.Mul(*[f for f in expr.args if f not in inverse])
        return "*".join(
            [self.parenthesize(rest, PRECEDENCE["Mul"])]
            + [f"(1.0/{self._print(f.base)})" for f in inverse]
        )

    def _print_Pi(self, expr: sp.Expr) -> str:
        return PI_LITERAL

    def _print_Exp1(self, expr: sp.Expr) -> str:
        return E_LITERAL

    def _print_Integer(self, expr: sp.Integer) -> str:
        return str(int(expr)) if abs(int(expr)) < 2**31 else repr(float(expr))

    _print_NaN = _print_Infinity = _print_NegativeInfinity = _print_ComplexInfinity = (
        refuse_non_finite
    )

    def _print_Pow(self, expr: sp.Pow) -> str:
        if expr.exp.is_Integer and 2 <= int(expr.exp) <= 3:
            base = self.parenthesize(expr.base, 100)
            return "*".join([base] * int(expr.exp))
        if expr.exp == -1:
            return f"1.0/{self.parenthesize(expr.base, 100)}"
        return super()._print_Pow(expr)


_PRINTER = _Printer()


def _c_function(
    prefix: str,
    name: str,
    doc: str,
    args: list[tuple[str, list[sp.Symbol]]],
    exprs: list[sp.Expr],
    out: str,
) -> tuple[str, str]:
    """(prototype, definition) of ``void <prefix>_<name>(const double *a, ..., double *out)``."""
    replacements, reduced = cse(exprs, "_c")
    used = used_symbols(replacements, reduced)
    late = {s for a, symbols in args if a == "_f" for s in symbols}
    for s, value in replacements:
        if value.free_symbols & late:
            late.add(s)
    _PRINTER.late = frozenset(late)
    params = ", ".join([f"const double *{a}" for a, _ in args] + [f"double *{out}"])
    proto = f"/** {doc} */\nvoid {prefix}_{name}({params});"
    body = [f"void {prefix}_{name}({params})", "{"]
    for argname, symbols in args:
        if not any(s in used for s in symbols):
            body.append(f"    (void){argname};")
        for i, s in enumerate(symbols):
            if s in used:
                body.append(f"    const double {identifier(s.name)} = {argname}[{i}];")
    for s, value in replacements:
        body.append(f"    const double {s.name} = {_PRINTER.doprint(value)};")
    for i, e in enumerate(reduced):
        body.append(f"    {out}[{i}] = {_PRINTER.doprint(e)};")
    if not reduced:
        body.append(f"    (void){out};")
    body.append("}")
    return proto, "\n".join(body) + "\n"


def render(derived: Derived, spec_file: str) -> dict[str, str]:
    """``{"<model>.h": header, "<model>.c": source}``."""
    spec = derived.spec
    prefix = spec.name
    up = prefix.upper()
    x, u, f, p = derived.states, derived.inputs, derived.ports, derived.params
    xufp = [("_x", x), ("_u", u), ("_f", f), ("_p", p)]
    functions = [
        _c_function(
            prefix,
            "rhs",
            "State derivative _xdot[NX] = f(x, u, F; p), SI units.",
            xufp,
            list(derived.rhs),
            "_xdot",
        ),
        _c_function(
            prefix,
            "outputs",
            "Output channels _y[NY] (absolute, not relative to equilibrium).",
            xufp,
            list(derived.outputs),
            "_y",
        ),
        _c_function(
            prefix,
            "port_kinematics",
            "Per port: deflection [m] and rate [m/s], _dv[2*NF].",
            [("_x", x), ("_u", u), ("_p", p)],
            list(derived.port_kinematics),
            "_dv",
        ),
        _c_function(
            prefix,
            "energy",
            "Mechanical energy T + V [J] into _e[1].",
            [("_x", x), ("_u", u), ("_p", p)],
            [derived.kinetic + derived.potential],
            "_e",
        ),
        _c_function(
            prefix,
            "internal_initial",
            "Initial values _z0[NZ] of the elements' internal states.",
            [("_p", p)],
            list(derived.z_initial),
            "_z0",
        ),
        _c_function(
            prefix,
            "static_residual",
            "Static generalised forces _r[NQ] at rest, zero inputs.",
            [("_q", derived.q), ("_p", p)],
            list(derived.static_residual),
            "_r",
        ),
    ]
    if derived.equilibrium is not None:
        functions.append(
            _c_function(
                prefix,
                "equilibrium",
                "Static equilibrium _qs[NQ] under gravity.",
                [("_p", p)],
                list(derived.equilibrium),
                "_qs",
            )
        )

    def enum(kind: str, names: list[str]) -> list[str]:
        if not names:
            return []
        items = ",\n".join(
            f"    {up}_{kind}_{identifier(n).upper()} = {i}" for i, n in enumerate(names)
        )
        return [f"enum {{\n{items}\n}};"]

    def names_array(kind: str, names: list[str]) -> str:
        body = ", ".join(c_string(identifier(n)) for n in names) or '""'
        return f"static const char *const {up}_{kind}_NAMES[] = {{{body}}};"

    defaults = ", ".join(repr(q.value) for q in spec.parameters)
    header = [
        f"/* Generated by `python -m halfcar_opt derive` from {c_comment(spec_file)}: do not edit.",
        f" * spec sha256 {spec.sha256}",
        f" * {c_comment(spec.description)}",
        " * Arrays: _x[NX] = [q; qdot; z] (z: internal states), _u[NU] inputs, _f[NF] port forces [N], _p[NP] parameters (SI);",
        " * argument names start with '_' so that they never clash with a spec's names. */",
        f"#ifndef {up}_MODEL_H",
        f"#define {up}_MODEL_H",
        "",
        f"#define {up}_NQ {len(derived.q)}",
        f"#define {up}_NX {len(x)}",
        f"#define {up}_NZ {len(derived.z)}",
        f"#define {up}_NU {len(u)}",
        f"#define {up}_NF {len(f)}",
        f"#define {up}_NP {len(p)}",
        f"#define {up}_NY {len(derived.outputs)}",
        f"#define {up}_HAS_EQUILIBRIUM {int(derived.equilibrium is not None)}",
        "",
        *enum("X", [s.name for s in x]),
        *enum("U", [s.name for s in u]),
        *enum("F", [e.name for e in spec.ports]),
        *enum("P", [s.name for s in p]),
        *enum("Y", [o.name for o in spec.outputs]),
        "",
        names_array("X", [s.name for s in x]),
        names_array("U", [s.name for s in u]),
        names_array("P", [s.name for s in p]),
        names_array("Y", [o.name for o in spec.outputs]),
        "/** 1 where an output is reported as the change from static equilibrium. */",
        f"static const int {up}_Y_FROM_EQUILIBRIUM[] = {{{', '.join(str(int(o.from_equilibrium)) for o in spec.outputs) or '0'}}};",
        f"/** Default parameter values, in {up}_P_* order. */",
        f"static const double {up}_P_DEFAULT[] = {{{defaults}}};",
        "",
        *[proto for proto, _ in functions],
        "",
        f"#endif /* {up}_MODEL_H */",
    ]
    source = [
        f"/* Generated by `python -m halfcar_opt derive` from {c_comment(spec_file)}: do not edit.",
        f" * spec sha256 {spec.sha256} */",
        f'#include "{prefix}.h"',
        "#include <math.h>",
        "",
        "\n".join(defn for _, defn in functions),
    ]
    return {f"{prefix}.h": "\n".join(header) + "\n", f"{prefix}.c": "\n".join(source)}
