"""Figure of road profiles w(x) for the docs (matplotlib)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from halfcar_opt.engine.roads import Road, parse_road
from halfcar_opt.plots.figures import save_figure, subplots

#: The roads of docs/figures/roads.png (the CSV is the synthetic example shipped in docs/examples).
DOC_ROADS = ("bump", "sine", "iso8608:C", "docs/examples/pothole_road.csv")


def plot_roads(
    roads: Sequence[Road], path: str | Path, *, x_max: float = 20.0, dx: float = 0.01
) -> Path:
    """Plot each road's height [mm] over 0..x_max [m] in its own panel; save to path; return it."""
    x = np.arange(0.0, x_max + dx / 2, dx)
    fig, axes = subplots(len(roads), 1, figsize=(8, 2.0 * len(roads)), sharex=True)
    for ax, road in zip(np.atleast_1d(axes), roads, strict=True):
        ax.plot(x, 1e3 * road.height(x), lw=1.0)
        ax.set_ylabel("w [mm]")
        ax.set_title(road.description, fontsize=9, loc="left")
        ax.grid(alpha=0.3)
    np.atleast_1d(axes)[-1].set_xlabel("distance x [m]")
    return save_figure(fig, path, dpi=120)


def main() -> None:
    """Regenerate docs/figures/roads.png (run from the repository root)."""
    plot_roads([parse_road(r) for r in DOC_ROADS], "docs/figures/roads.png")


if __name__ == "__main__":
    main()
