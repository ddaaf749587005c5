"""Export a spec as a standalone C99 library (``python -m halfcar_opt export-c``, docs/export_c.md).

``export_c`` and ``Export`` load the writer (and with it the SymPy derivation) on first use, so
that the engine can use :mod:`.damper_c` without importing SymPy.
"""

from __future__ import annotations

from typing import Any

__all__ = ["Export", "export_c"]


def __getattr__(name: str) -> Any:
    if name in __all__:
        from halfcar_opt.export_c import writer

        return getattr(writer, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
