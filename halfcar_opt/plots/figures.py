"""Figures built without pyplot's global state, saved the same way everywhere.

:func:`subplots` makes a :class:`matplotlib.figure.Figure` that pyplot does not know about, so
building or saving a figure never switches the backend of a notebook or an interactive session
(saving a bare ``Figure`` renders with Agg by itself); matplotlib is imported on first use only.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from matplotlib.figure import Figure


def subplots(
    nrows: int = 1, ncols: int = 1, *, figsize: tuple[float, float] | None = None, **kwargs: Any
) -> tuple[Figure, Any]:
    """A new figure of ``figsize`` [inch] and its axes, like ``pyplot.subplots`` but unregistered."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize)
    return fig, fig.subplots(nrows, ncols, **kwargs)


def save_figure(fig: Figure, path: str | Path, dpi: int = 110) -> Path:
    """Lay out and write ``fig`` as PNG to ``path`` (creating folders); returns the path."""
    out = Path(path)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=dpi)
    return out
