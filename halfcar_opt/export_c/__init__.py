"""Export a spec as a standalone C99 library (``python -m halfcar_opt export-c``, docs/export_c.md)."""

from halfcar_opt.export_c.writer import Export, export_c

__all__ = ["Export", "export_c"]
