"""Spec -> Lagrange derivation -> code generation for halfcar_opt models.

``derive.spec`` reads a declarative TOML model file, ``derive.lagrange`` derives the
equations of motion with SymPy, and ``derive.backends`` turn them into Python, C and
Markdown; ``derive.generate`` writes (or checks) ``generated/<model>/``.
"""

from pathlib import Path

SPEC_DIR = Path(__file__).resolve().parent / "specs"
