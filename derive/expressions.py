"""Safe parsing of spec expressions into SymPy, against an allow-list of symbols and functions.

A spec is data: its expressions are parsed with :mod:`ast` and converted node by node.
Nothing is evaluated, no attribute access, subscripts, keywords or lambdas are accepted,
and only names in the given namespace resolve.  ``^`` is read as a power, as in SymPy.
"""

from __future__ import annotations

import ast
import math
from collections.abc import Callable, Mapping

import sympy as sp

#: Functions a spec may call, by name, with their number of arguments.
FUNCTIONS: dict[str, tuple[Callable[..., sp.Expr], int]] = {
    "sin": (sp.sin, 1),
    "cos": (sp.cos, 1),
    "tan": (sp.tan, 1),
    "atan": (sp.atan, 1),
    "exp": (sp.exp, 1),
    "log": (sp.log, 1),
    "sqrt": (sp.sqrt, 1),
    "tanh": (sp.tanh, 1),
    "abs": (sp.Abs, 1),
    "sign": (sp.sign, 1),
    "max": (sp.Max, 2),
    "min": (sp.Min, 2),
}

CONSTANTS: dict[str, sp.Expr] = {"pi": sp.pi}
#: Largest |exponent| of a power with a numeric exponent (larger ones are refused: they only
#: make the derivation slow, as in ``d^(9^9^9)``).
MAX_EXPONENT = 64

_BINOPS: dict[type, Callable[[sp.Expr, sp.Expr], sp.Expr]] = {
    ast.Add: lambda a, b: a + b,
    ast.Sub: lambda a, b: a - b,
    ast.Mult: lambda a, b: a * b,
    ast.Div: lambda a, b: a / b,
    ast.Pow: lambda a, b: a**b,
}


class ExpressionError(ValueError):
    """An expression uses something outside the allow-list; ``col`` is 0-based, or None."""

    def __init__(self, message: str, col: int | None = None):
        super().__init__(message)
        self.col = col


def parse_expression(text: str | int | float, namespace: Mapping[str, sp.Expr]) -> sp.Expr:
    """Parse ``text`` into a SymPy expression using only ``namespace``, :data:`FUNCTIONS` and pi."""
    if isinstance(text, bool):
        raise ExpressionError(f"expected a number or an expression string, got {text!r}")
    if isinstance(text, int | float):
        return sp.Float(text) if isinstance(text, float) else sp.Integer(text)
    if not isinstance(text, str):
        raise ExpressionError(f"expected a number or an expression string, got {type(text).__name__}")
    source = text.strip()
    # '^' is a power with the precedence of '**' (Python's '^' would bind looser than '+');
    # columns in messages are mapped back to the text as written.
    python_text = source.replace("^", "**")
    try:
        tree = ast.parse(python_text, mode="eval")
    except SyntaxError as exc:
        col = _original_column(source, exc.offset - 1) if exc.offset else None
        raise ExpressionError(f"cannot parse expression {text!r}: {exc.msg}", col) from None
    try:
        return _convert(tree.body, namespace, python_text)
    except ExpressionError as exc:
        raise ExpressionError(str(exc), _original_column(source, exc.col)) from None


def _original_column(source: str, col: int | None) -> int | None:
    """Column in ``source`` of column ``col`` of its '^' -> '**' rewrite."""
    if col is None:
        return None
    shift = 0
    for i, ch in enumerate(source):
        if i + shift >= col:
            return i
        shift += ch == "^"
    return col - shift


def _convert(node: ast.AST, ns: Mapping[str, sp.Expr], text: str) -> sp.Expr:
    col = getattr(node, "col_offset", None)
    if isinstance(node, ast.Constant):
        if isinstance(node.value, bool) or not isinstance(node.value, int | float):
            raise ExpressionError(f"only numeric constants are allowed, found {node.value!r}", col)
        if not math.isfinite(node.value):
            raise ExpressionError(f"constant {ast.get_source_segment(text, node)} is not a finite number", col)
        return sp.Integer(node.value) if isinstance(node.value, int) else sp.Float(node.value)
    if isinstance(node, ast.Name):
        if node.id in ns:
            return ns[node.id]
        if node.id in CONSTANTS:
            return CONSTANTS[node.id]
        if node.id in FUNCTIONS:
            raise ExpressionError(f"function '{node.id}' used without a call", col)
        known = ", ".join(sorted(ns)) or "(none)"
        raise ExpressionError(f"unknown symbol '{node.id}' (known here: {known})", col)
    if isinstance(node, ast.BinOp) and type(node.op) in _BINOPS:
        left, right = _convert(node.left, ns, text), _convert(node.right, ns, text)
        if isinstance(node.op, ast.Pow | ast.BitXor) and right.is_Number and abs(right) > MAX_EXPONENT:
            raise ExpressionError(f"exponent {right} is too large (at most {MAX_EXPONENT} in magnitude)", col)
        return _BINOPS[type(node.op)](left, right)
    if isinstance(node, ast.UnaryOp) and isinstance(node.op, ast.USub | ast.UAdd):
        operand = _convert(node.operand, ns, text)
        return -operand if isinstance(node.op, ast.USub) else operand
    if isinstance(node, ast.Call):
        if not isinstance(node.func, ast.Name) or node.func.id not in FUNCTIONS:
            name = node.func.id if isinstance(node.func, ast.Name) else ast.unparse(node.func)
            allowed = ", ".join(sorted(FUNCTIONS))
            raise ExpressionError(f"function '{name}' is not allowed (allowed: {allowed})", col)
        if node.keywords:
            raise ExpressionError(f"keyword arguments are not allowed in '{node.func.id}(...)'", col)
        func, nargs = FUNCTIONS[node.func.id]
        if len(node.args) != nargs:
            raise ExpressionError(
                f"'{node.func.id}' takes {nargs} argument(s), got {len(node.args)}", col
            )
        return func(*(_convert(a, ns, text) for a in node.args))
    snippet = ast.get_source_segment(text, node) or type(node).__name__
    raise ExpressionError(f"'{snippet}' is not allowed in an expression (only numbers, "
                          "known symbols, + - * / ** ^ and the allowed functions)", col)
