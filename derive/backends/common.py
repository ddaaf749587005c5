"""What the backends share: ordered, deterministic common-subexpression elimination."""

from __future__ import annotations

import math
from collections.abc import Sequence

import sympy as sp


def cse(
    exprs: Sequence[sp.Expr], prefix: str
) -> tuple[list[tuple[sp.Symbol, sp.Expr]], list[sp.Expr]]:
    """Common subexpressions of ``exprs`` as ``(name, value)`` pairs named ``prefix0, prefix1, ...``.

    SymPy's ``cse`` with a fixed symbol generator and canonical ordering; the result does not
    depend on hash randomisation, so generated files are byte-identical across runs.
    """
    exprs = [almost_everywhere(sp.sympify(e)) for e in exprs]
    symbols = sp.numbered_symbols(prefix, real=True)
    replacements, reduced = sp.cse(exprs, symbols=symbols, order="canonical")
    return list(replacements), list(reduced)


#: Double literals of SymPy's constants, printed by every backend (C99 has no M_PI or M_E).
PI_LITERAL = repr(math.pi)
E_LITERAL = repr(math.e)


class NonFiniteExpression(ValueError):
    """A derived expression contains NaN, an infinity or complex infinity (``1/0``)."""


def refuse_non_finite(printer: object, expr: sp.Expr) -> str:
    """Printer method for nan, oo and zoo: generated code must never contain them."""
    raise NonFiniteExpression(f"a derived expression contains {expr} (not a finite number)")


def almost_everywhere(expr: sp.Expr) -> sp.Expr:
    """``expr`` with the derivatives of non-smooth functions by their value away from the kink:
    ``DiracDelta`` (of ``sign``) is 0, ``Heaviside`` (of ``max``, ``min``) is ``(sign(x) + 1)/2``;
    neither NumPy, CasADi nor C has the distributions."""
    if not expr.has(sp.DiracDelta, sp.Heaviside):
        return expr
    return expr.replace(sp.DiracDelta, lambda *args: sp.Integer(0)).replace(
        sp.Heaviside, lambda x, *h0: (sp.sign(x) + 1) / 2
    )


def used_symbols(
    replacements: list[tuple[sp.Symbol, sp.Expr]], reduced: Sequence[sp.Expr]
) -> set[sp.Symbol]:
    """Every symbol that the CSE'd block reads."""
    free: set[sp.Symbol] = set()
    for _, value in replacements:
        free |= value.free_symbols
    for e in reduced:
        free |= sp.sympify(e).free_symbols
    return free
