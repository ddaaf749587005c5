"""Spec -> Lagrange derivation -> code generation for halfcar_opt models.

``derive.spec`` reads a declarative TOML model file, ``derive.lagrange`` derives the
equations of motion with SymPy, and ``derive.backends`` turn them into Python, C and
Markdown; ``derive.generate`` writes (or checks) ``generated/<model>/``.
"""

from __future__ import annotations

from pathlib import Path

SPEC_DIR = Path(__file__).resolve().parent / "specs"


def resolve_spec_path(name_or_path: str | Path) -> Path:
    """A shipped spec name (``halfcar``) or a path to a TOML file (here, free of SymPy, so the
    runtime can find a spec's generated code without importing the derivation)."""
    from derive.errors import SpecError

    candidate = Path(name_or_path)
    if candidate.suffix == ".toml" or candidate.exists() or "/" in str(name_or_path):
        if not candidate.exists():
            raise SpecError(f"{candidate}: spec file not found")
        return candidate
    shipped = SPEC_DIR / f"{name_or_path}.toml"
    if not shipped.exists():
        names = ", ".join(sorted(p.stem for p in SPEC_DIR.glob("*.toml")))
        raise SpecError(
            f"unknown spec '{name_or_path}': expected a path to a .toml file or one of: {names}"
        )
    return shipped
