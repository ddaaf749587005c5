"""Code-generation backends: each turns a :class:`derive.lagrange.Derived` into files of one kind.

One module per target (``python``, ``c``, ``markdown``), in the spirit of SymForce's
``codegen/backends/``: a backend is a module with a :func:`render` function of the
:class:`Backend` shape, listed in :data:`derive.generate.BACKENDS`. The recipe for a new target
is in ``docs/architecture.md`` ("New code-generation target"); ``tests/test_recipes.py`` follows it.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Protocol

if TYPE_CHECKING:
    from derive.lagrange import Derived


class Backend(Protocol):
    """What :func:`derive.generate.generate` needs of a backend module."""

    def render(self, derived: Derived, spec_file: str) -> dict[str, str]:
        """File name (relative to ``generated/<model>/``) -> text, deterministic for one spec."""
        ...
