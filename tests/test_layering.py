"""The house's layering, checked on the import statements of every module (parsed with ``ast``).

- ``halfcar_opt.engine`` (model, closed loop, excitation, roads, dampers, integrators, recordings,
  metrics, scenarios, the output-error estimator) imports only the engine, the shared utilities
  (``errors``, ``limits``, ``outputs``, ``results``), ``derive`` and ``generated``.
- ``halfcar_opt.plots`` imports only the engine and ``errors``.
- A workflow package (fit, optimize, diagnose, paper, bench, export_c) imports only itself, the
  engine, plots, the shared utilities and derive: never another workflow.
- ``halfcar_opt.commands`` may import anything; nothing imports commands except the command line
  (``cli``, which loads them by name).  Argument blocks several commands share live beside it,
  in ``cli_options`` (the top layer, like ``cli``).
- ``derive/`` never imports ``halfcar_opt``; ``generated/`` is data and pure functions: it imports
  nothing and defines no classes.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
WORKFLOWS = ("fit", "optimize", "diagnose", "paper", "bench", "export_c")
# Shared utilities every layer may use: user errors, limits, output paths, result files. They
# import only each other.
SHARED = {"errors", "limits", "outputs", "results"}
ALLOWED: dict[str, set[str]] = {
    "engine": {"engine", "derive", "generated"} | SHARED,
    "plots": {"plots", "engine"} | SHARED,
    **{u: set(SHARED) for u in SHARED},
    **{w: {w, "engine", "plots", "derive"} | SHARED for w in WORKFLOWS},
}
# Imports between command modules that are allowed for now, each with its reason.
COMMAND_EXCEPTIONS = {
    # `fit damper` is a sub-command of `fit`: `fit` registers it (argument wiring only; the
    # workflow is halfcar_opt.fit.damper).
    ("halfcar_opt.commands.fit", "halfcar_opt.commands.fit_damper"),
}


def module_name(path: Path) -> str:
    """Dotted module name of a file under ROOT (a package is named by its ``__init__``)."""
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def modules(top: str) -> list[Path]:
    return sorted((ROOT / top).rglob("*.py"))


KNOWN = {module_name(p) for top in ("halfcar_opt", "derive", "generated") for p in modules(top)}


def imported(path: Path, source: str | None = None) -> set[str]:
    """Every module ``path`` (or ``source`` read as if it were ``path``) imports, anywhere in its
    body (function-level imports included)."""
    name = module_name(path)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out: set[str] = set()
    source = path.read_text(encoding="utf-8") if source is None else source
    for node in ast.walk(ast.parse(source, str(path))):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                target = ".".join([*base, node.module] if node.module else base)
            else:
                target = node.module or ""
            out.add(target)
            # `from halfcar_opt.fit import damper` imports the module halfcar_opt.fit.damper
            out.update(f"{target}.{a.name}" for a in node.names if f"{target}.{a.name}" in KNOWN)
    return out


def layer(name: str) -> str | None:
    """The layer of a first-party module; None for a third-party or standard-library module."""
    parts = name.split(".")
    if parts[0] in ("derive", "generated"):
        return parts[0]
    if parts[0] != "halfcar_opt":
        return None
    if len(parts) == 1 or parts[1] in ("cli", "cli_options", "__main__"):
        return "top"
    return parts[1]


def violations(path: Path, source: str | None = None) -> list[str]:
    name = module_name(path)
    own = layer(name)
    bad = []
    for target in sorted(imported(path, source)):
        other = layer(target)
        if other is None or target == "halfcar_opt":
            continue
        if other == "commands" and own != "top" and (name, target) not in COMMAND_EXCEPTIONS:
            bad.append(f"{name} imports {target}: nothing but the command line imports commands")
        elif own in ALLOWED and other not in ALLOWED[own]:
            bad.append(
                f"{name} ({own}) imports {target} ({other}); allowed: {sorted(ALLOWED[own])}"
            )
    return bad


@pytest.mark.parametrize("path", modules("halfcar_opt"), ids=lambda p: str(p.relative_to(ROOT)))
def test_runtime_layers(path: Path):
    assert violations(path) == []


def test_every_runtime_module_has_a_known_layer():
    """A new top-level module or package must be placed in the table above, not slip past it."""
    layers = {layer(module_name(p)) for p in modules("halfcar_opt")}
    assert layers <= {*ALLOWED, "commands", "top"}, layers


def test_derive_never_imports_the_runtime():
    bad = [
        f"{module_name(p)} imports {t}"
        for p in modules("derive")
        for t in imported(p)
        if t.split(".")[0] == "halfcar_opt"
    ]
    assert bad == []


def test_generated_holds_no_logic():
    """Generated code is constants and pure functions of (x, u, F, p, fn): no imports, no classes."""
    bad = []
    for path in modules("generated"):
        tree = ast.parse(path.read_text(encoding="utf-8"), str(path))
        doc = ast.get_docstring(tree) or ""
        if "do not edit" not in doc:
            bad.append(f"{path}: no 'do not edit' docstring")
        for node in ast.walk(tree):
            if isinstance(
                node, ast.Import | ast.ImportFrom | ast.ClassDef | ast.Global | ast.Nonlocal
            ):
                bad.append(f"{path}:{node.lineno}: {type(node).__name__}")
        allowed = (
            (ast.Expr,) if path.name == "__init__.py" else (ast.Expr, ast.Assign, ast.FunctionDef)
        )
        bad += [
            f"{path}:{n.lineno}: top-level {type(n).__name__}"
            for n in tree.body
            if not isinstance(n, allowed)
        ]
    assert bad == []


def test_checker_sees_a_violation():
    """The checker is not vacuous: an engine module importing a workflow or a command is caught."""
    engine = ROOT / "halfcar_opt" / "engine" / "model.py"
    assert any(
        "optimize" in v for v in violations(engine, "from halfcar_opt.optimize import force\n")
    )
    assert any(
        "commands" in v
        for v in violations(engine, "def f():\n    import halfcar_opt.commands.fit\n")
    )
    assert any(
        "paper" in v
        for v in violations(
            ROOT / "halfcar_opt" / "bench" / "benchmark.py",
            "from ..paper.study import SWEEP_SPEEDS\n",
        )
    )
    assert violations(engine, "from halfcar_opt.engine import roads\nimport numpy\n") == []
