"""C backend for damper laws: ``<prefix>_damper_force(v)`` exactly as :mod:`halfcar_opt.engine.dampers`.

The emitted function evaluates the same expression as ``DamperLaw.force`` (the NumPy path):
the velocity is clamped to the valid range, the raw formula (``c v``, a polynomial by Estrin's scheme, or
the hinge form of a table) is evaluated at the clamped velocity, and rule ``"linear"`` adds the
end slope times the excess.  Every constant (coefficients, table slopes, end slopes) is computed
here in Python and written with 17 significant digits, so C and Python use the same doubles.
A NaN velocity gives a NaN force (like NumPy), so a diverged run stays visible.
"""

from __future__ import annotations

import math

import numpy as np

from derive.names import c_comment
from halfcar_opt.engine.dampers import DamperLaw, LinearDamper, PolynomialDamper, TableDamper


def c_double(x: float) -> str:
    """A C double literal that reads back as exactly ``x`` (``HUGE_VAL`` for infinities)."""
    x = float(x)
    if math.isinf(x):
        return "HUGE_VAL" if x > 0 else "(-HUGE_VAL)"
    if math.isnan(x):
        raise ValueError("a damper constant is NaN")
    text = repr(x)
    return f"({text})" if text.startswith("-") else text


def _c_array(name: str, values: list[float], comment: str) -> str:
    items = ", ".join(c_double(v) for v in values)
    return f"    /* {comment} */\n    static const double {name}[{len(values)}] = {{{items}}};\n"


def _formula(law: DamperLaw, v: str) -> tuple[str, str]:
    """(declarations, expression) of the raw formula at the C variable ``v``."""
    if isinstance(law, LinearDamper):
        return "", f"{c_double(law.c)} * {v}"
    if isinstance(law, PolynomialDamper):
        return _estrin([c_double(c) for c in reversed(law.coefficients)], v)
    if isinstance(law, TableDamper):
        s = np.diff(law.forces) / np.diff(law.velocity)
        ds = np.diff(s)
        knots = list(law.velocity[1:-1])
        expr = f"{c_double(law.forces[0])} + {c_double(s[0])} * ({v} - {c_double(law.velocity[0])})"
        if not knots:
            return "", expr
        decl = _c_array("knot", knots, "interior table velocities [m/s]")
        decl += _c_array("dslope", [float(x) for x in ds], "slope change at each knot [N s/m]")
        decl += (
            f"    double f = {expr};\n    int i;\n"
            f"    for (i = 0; i < {len(knots)}; ++i) {{\n"
            f"        f += dslope[i] * ({v} > knot[i] ? {v} - knot[i] : 0.0);  /* hinge */\n    }}\n"
        )
        return decl, "f"
    raise TypeError(f"no C backend for damper law type {type(law).__name__}")


def _estrin(coeffs: list[str], v: str) -> tuple[str, str]:
    """(declarations, expression) of ``sum coeffs[i] v^i`` by Estrin's scheme (lowest power first).

    Pairs ``c_i + c_(i+1) v`` then ``+ v^2 (...)``, ``+ v^4 (...)``: a dependency chain of about
    log2(degree) multiply-adds instead of Horner's ``degree`` (measured 1.2x more RK4 steps/s for
    the seed's degree 7; the roundings differ from Horner's by a few units in the last place).
    """
    terms, power = coeffs, v
    decls: list[str] = []
    while len(terms) > 1:
        terms = [
            f"({terms[i]} + {power} * {terms[i + 1]})" if i + 1 < len(terms) else terms[i]
            for i in range(0, len(terms), 2)
        ]
        if len(terms) > 1:
            square = f"{v}{2 ** (len(decls) + 1)}"
            decls.append(f"    const double {square} = {power} * {power};\n")
            power = square
    comment = "    /* Estrin's scheme, coefficients [N, m/s] from the lowest power up */\n"
    return (comment + "".join(decls)) if decls else "", terms[0]


def describe(law: DamperLaw) -> str:
    """One line for the exported files: name, kind, valid range and the rule outside it."""
    lo, hi = law.velocity_range
    if isinstance(law, LinearDamper):
        what = f"linear, F = c v with c = {law.c:g} N s/m"
    elif isinstance(law, PolynomialDamper):
        what = f"polynomial of degree {len(law.coefficients) - 1}"
    elif isinstance(law, TableDamper):
        what = f"piecewise-linear table of {len(law.velocity)} points"
    else:
        what = type(law).__name__
    rule = {
        "linear": "continued with the end slope",
        "hold": "held at the end force",
        "formula": "the raw formula",
    }[law.outside]
    return f"'{law.name}': {what}; valid range [{lo:g}, {hi:g}] m/s; outside: {rule} (rule '{law.outside}')"


def law_function(law: DamperLaw, name: str = "damper_law") -> str:
    """C definition of ``static inline double <name>(double v)``: the law's force [N] at ``v`` [m/s]."""
    lo, hi = law.velocity_range
    body = []
    arg = "v"
    if law.outside != "formula" and (math.isfinite(lo) or math.isfinite(hi)):
        arg = "vc"
        body.append("    double vc = v;  /* velocity clamped to the valid range */")
        if math.isfinite(lo):
            body.append(f"    vc = (vc < {c_double(lo)}) ? {c_double(lo)} : vc;")
        if math.isfinite(hi):
            body.append(f"    vc = (vc > {c_double(hi)}) ? {c_double(hi)} : vc;")
    decl, expr = _formula(law, arg)
    if decl:
        body.append(decl.rstrip("\n"))
    ends = [(b, cmp) for b, cmp in ((hi, ">"), (lo, "<")) if math.isfinite(b)]
    if law.outside == "linear" and ends:
        # the end-slope terms are summed first and added once: one add after the formula, not two
        extra = [
            f"{c_double(float(law.slope(b)))} * (v {cmp} {c_double(b)} ? v - {c_double(b)} : 0.0)"
            for b, cmp in ends
        ]
        body.append(
            f"    const double beyond = {' + '.join(extra)};  /* end slopes outside the range */"
        )
        body.append(f"    return {expr} + beyond;")
    else:
        body.append(f"    return {expr};")
    force = "\n".join(body)
    return f"""/* Damper law {c_comment(describe(law))}.
 * static inline: inlined where the ports are evaluated, so that the ports' chains overlap. */
static inline double {name}(double v)
{{
{force}
}}
"""


def render(law: DamperLaw, prefix: str) -> str:
    """C definitions of ``damper_law`` and ``<prefix>_damper_force``, ``_damper_in_range``, ``_damper_range``."""
    lo, hi = law.velocity_range
    return (
        law_function(law)
        + f"""
double {prefix}_damper_force(double v)
{{
    return damper_law(v);
}}

int {prefix}_damper_in_range(double v)
{{
    return v >= {c_double(lo)} && v <= {c_double(hi)};
}}

void {prefix}_damper_range(double *v_min, double *v_max)
{{
    *v_min = {c_double(lo)};
    *v_max = {c_double(hi)};
}}
"""
    )
