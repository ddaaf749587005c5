"""What the backends share: ordered, deterministic common-subexpression elimination."""

from __future__ import annotations

from collections.abc import Sequence

import sympy as sp


def cse(exprs: Sequence[sp.Expr], prefix: str) -> tuple[list[tuple[sp.Symbol, sp.Expr]], list[sp.Expr]]:
    """Common subexpressions of ``exprs`` as ``(name, value)`` pairs named ``prefix0, prefix1, ...``.

    SymPy's ``cse`` with a fixed symbol generator and canonical ordering; the result does not
    depend on hash randomisation, so generated files are byte-identical across runs.
    """
    exprs = [sp.sympify(e) for e in exprs]
    symbols = sp.numbered_symbols(prefix, real=True)
    replacements, reduced = sp.cse(exprs, symbols=symbols, order="canonical")
    return list(replacements), list(reduced)


def used_symbols(replacements: list[tuple[sp.Symbol, sp.Expr]], reduced: Sequence[sp.Expr]) -> set[sp.Symbol]:
    """Every symbol that the CSE'd block reads."""
    free: set[sp.Symbol] = set()
    for _, value in replacements:
        free |= value.free_symbols
    for e in reduced:
        free |= sp.sympify(e).free_symbols
    return free
