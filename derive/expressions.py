"""Safe parsing of spec expressions into SymPy, against an allow-list of symbols and functions.

A spec is data: its expressions are parsed with :mod:`ast` and converted node by node.
Nothing is evaluated, no attribute access, subscripts, keywords or lambdas are accepted,
and only names in the given namespace resolve.  ``^`` is read as a power, as in SymPy.
"""

from __future__ import annotations

import ast
import math
import warnings
from collections.abc import Callable, Mapping

import sympy as sp

from derive.limits import (
    MAX_CONSTANT,
    MAX_EXPONENT,
    MAX_EXPRESSION_CHARS,
    MAX_EXPRESSION_DEPTH,
    MAX_EXPRESSION_NODES,
    MAX_INTEGER,
)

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
        return _number(text, None, repr(text))
    if not isinstance(text, str):
        raise ExpressionError(
            f"expected a number or an expression string, got {type(text).__name__}"
        )
    if len(text) > MAX_EXPRESSION_CHARS:
        raise ExpressionError(
            f"expression of {len(text)} characters: at most {MAX_EXPRESSION_CHARS} "
            "(derive.limits.MAX_EXPRESSION_CHARS)"
        )
    source = text.strip()
    depth = _bracket_depth(source)
    if depth > MAX_EXPRESSION_DEPTH:
        raise ExpressionError(
            f"brackets nested {depth} deep: at most {MAX_EXPRESSION_DEPTH} "
            "(derive.limits.MAX_EXPRESSION_DEPTH)"
        )
    # '^' is a power with the precedence of '**' (Python's '^' would bind looser than '+');
    # columns in messages are mapped back to the text as written.
    python_text = source.replace("^", "**")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter(
                "ignore", SyntaxWarning
            )  # e.g. '1and': refused below or parsed as is
            tree = ast.parse(python_text, mode="eval")
    except SyntaxError as exc:
        col = _original_column(source, exc.offset - 1) if exc.offset else None
        raise ExpressionError(f"cannot parse expression {text!r}: {exc.msg}", col) from None
    except (RecursionError, MemoryError):
        raise ExpressionError(
            f"expression nested too deeply to parse (at most {MAX_EXPRESSION_DEPTH} levels)"
        ) from None
    _check_size(tree.body)
    try:
        return _convert(tree.body, namespace, python_text)
    except ExpressionError as exc:
        raise ExpressionError(str(exc), _original_column(source, exc.col)) from None


def _bracket_depth(text: str) -> int:
    """Deepest nesting of round brackets in ``text``."""
    depth = deepest = 0
    for ch in text:
        depth += (ch == "(") - (ch == ")")
        deepest = max(deepest, depth)
    return deepest


def _check_size(root: ast.AST) -> None:
    """Refuse a syntax tree deeper than MAX_EXPRESSION_DEPTH or larger than MAX_EXPRESSION_NODES
    (walked without recursion, so that a long chain ``d+d+...+d`` cannot exhaust the stack)."""
    stack, nodes = [(root, 1)], 0
    while stack:
        node, depth = stack.pop()
        nodes += 1
        if depth > MAX_EXPRESSION_DEPTH:
            raise ExpressionError(
                f"expression nested more than {MAX_EXPRESSION_DEPTH} operators deep "
                "(derive.limits.MAX_EXPRESSION_DEPTH): split it with points or parameters",
                getattr(node, "col_offset", None),
            )
        if nodes > MAX_EXPRESSION_NODES:
            raise ExpressionError(
                f"expression of more than {MAX_EXPRESSION_NODES} terms "
                "(derive.limits.MAX_EXPRESSION_NODES)"
            )
        stack += [
            (child, depth + 1)
            for child in ast.iter_child_nodes(node)
            if not isinstance(child, ast.expr_context | ast.operator | ast.unaryop)
        ]


def _number(value: object, col: int | None, text: str) -> sp.Expr:
    """A numeric literal as SymPy, refused when not finite or beyond MAX_INTEGER / MAX_CONSTANT."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ExpressionError(f"only numeric constants are allowed, found {value!r}", col)
    if isinstance(value, int):
        if abs(value) > MAX_INTEGER:
            raise ExpressionError(
                f"integer {text} is too large: at most 2^53 = {MAX_INTEGER} in magnitude "
                "(write a float such as 1e20 for larger numbers)",
                col,
            )
        return sp.Integer(value)
    if not math.isfinite(value):
        raise ExpressionError(f"constant {text} is not a finite number", col)
    if abs(value) > MAX_CONSTANT:
        raise ExpressionError(f"constant {text} is larger than {MAX_CONSTANT:g} in magnitude", col)
    return sp.Float(value)


def _check_constant(expr: sp.Expr, col: int | None, text: str) -> sp.Expr:
    """Refuse a constant sub-expression (no symbols) that is not finite or too large for a double."""
    if expr.free_symbols or not expr.is_number:
        return expr
    if expr.is_Integer:
        if abs(int(expr)) > MAX_INTEGER:
            raise ExpressionError(
                f"'{text}' is an integer larger than 2^53 = {MAX_INTEGER} in magnitude", col
            )
        return expr
    value = complex(sp.N(expr, 17)) if expr.has(sp.I) else None
    try:
        magnitude = abs(value) if value is not None else abs(float(sp.N(expr, 17)))
    except (TypeError, OverflowError):
        magnitude = math.inf
    if not magnitude <= MAX_CONSTANT:
        raise ExpressionError(
            f"'{text}' is not a finite number below {MAX_CONSTANT:g} in magnitude", col
        )
    return expr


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
        return _number(node.value, col, ast.get_source_segment(text, node) or repr(node.value))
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
        if isinstance(node.op, ast.Pow):
            if right.is_number and (not right.is_real or abs(right) > MAX_EXPONENT):
                raise ExpressionError(
                    f"exponent {right} is too large (at most {MAX_EXPONENT} in magnitude, "
                    "derive.limits.MAX_EXPONENT)",
                    col,
                )
            if left.is_number and left.is_zero and right.is_negative:
                raise ExpressionError("zero to a negative power is not finite", col)
        if isinstance(node.op, ast.Div) and right.is_number and right.is_zero:
            raise ExpressionError(
                "division by zero: the expression must be a finite real number", col
            )
        result = _BINOPS[type(node.op)](left, right)
        return _check_constant(result, col, ast.get_source_segment(text, node) or "")
    if isinstance(node, ast.UnaryOp) and isinstance(node.op, ast.USub | ast.UAdd):
        operand = _convert(node.operand, ns, text)
        return -operand if isinstance(node.op, ast.USub) else operand
    if isinstance(node, ast.Call):
        if not isinstance(node.func, ast.Name) or node.func.id not in FUNCTIONS:
            name = node.func.id if isinstance(node.func, ast.Name) else ast.unparse(node.func)
            allowed = ", ".join(sorted(FUNCTIONS))
            raise ExpressionError(f"function '{name}' is not allowed (allowed: {allowed})", col)
        if node.keywords:
            raise ExpressionError(
                f"keyword arguments are not allowed in '{node.func.id}(...)'", col
            )
        func, nargs = FUNCTIONS[node.func.id]
        if len(node.args) != nargs:
            raise ExpressionError(
                f"'{node.func.id}' takes {nargs} argument(s), got {len(node.args)}", col
            )
        result = func(*(_convert(a, ns, text) for a in node.args))
        return _check_constant(result, col, ast.get_source_segment(text, node) or "")
    snippet = ast.get_source_segment(text, node) or type(node).__name__
    raise ExpressionError(
        f"'{snippet}' is not allowed in an expression (only numbers, "
        "known symbols, + - * / ** ^ and the allowed functions)",
        col,
    )
