"""Figures, tables and JSON of the optimisers and sweeps (``optimize force|damper``, ``study``)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from halfcar_opt.engine.dampers import DamperLaw
from halfcar_opt.errors import UserError
from halfcar_opt.plots.figures import save_figure, subplots


def _save(fig: Any, path: str | Path) -> None:
    try:
        save_figure(fig, path, dpi=120)
    except OSError as exc:
        raise UserError(f"{path}: cannot write the figure ({exc.strerror})") from None


def plot_forces(t: np.ndarray, runs: Mapping[str, tuple[np.ndarray, np.ndarray]],
                ports: Sequence[str], path: str | Path, title: str) -> None:
    """Force [N] against time and against deflection velocity [m/s], one column per port.

    ``runs``: label -> (forces (nf, N), deflection velocities (nf, N)).
    """
    fig, axes = subplots(2, len(ports), figsize=(5.5 * len(ports), 7), squeeze=False)
    for label, (F, V) in runs.items():
        for j, port in enumerate(ports):
            axes[0, j].plot(t, F[j], lw=1, label=label)
            axes[1, j].plot(V[j], F[j], ".", ms=2, label=label)
            axes[0, j].set_title(port)
    for j in range(len(ports)):
        axes[0, j].set_xlabel("t [s]")
        axes[0, j].set_ylabel("force [N]")
        axes[1, j].set_xlabel("deflection velocity v [m/s]")
        axes[1, j].set_ylabel("force [N]")
        axes[1, j].axhline(0, color="k", lw=0.5)
        axes[1, j].axvline(0, color="k", lw=0.5)
        axes[0, j].legend(fontsize=8)
    fig.suptitle(title)
    _save(fig, path)


def plot_optimal_laws(laws: Sequence[DamperLaw], v_max: float, path: str | Path, title: str,
              v_seen: float | None = None) -> None:
    """F(v) of the laws over [-v_max, v_max] m/s; ``v_seen``: largest |v| the scenarios reach."""
    fig, ax = subplots(figsize=(7, 4.5))
    v = np.linspace(-v_max, v_max, 801)
    for law in laws:
        ax.plot(v, law.force(v), label=law.name)
    if v_seen:
        ax.axvspan(-v_seen, v_seen, color="0.9", label="|v| reached in the scenarios")
    ax.axhline(0, color="k", lw=0.5)
    ax.set_xlabel("deflection velocity v [m/s]")
    ax.set_ylabel("damper force F [N]")
    ax.set_title(title)
    ax.legend()
    _save(fig, path)


def markdown_table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    """A GitHub-flavoured Markdown table; floats with 4 significant digits."""
    def cell(x: Any) -> str:
        return f"{x:.4g}" if isinstance(x, float) else str(x)

    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(cell(x) for x in row) + " |" for row in rows]
    return "\n".join(lines)


def plot_sweep(df: pd.DataFrame, best: pd.DataFrame, parameter: str, path: str | Path) -> None:
    """Carpet plots (comfort over parameter x speed, one row per road) and Pareto fronts."""
    roads = list(dict.fromkeys(df["road"]))
    fig, axes = subplots(len(roads), 2, figsize=(12, 4.2 * len(roads)), squeeze=False)
    for r, road in enumerate(roads):
        sub = df[df["road"] == road]
        grid = sub.pivot_table(index="speed", columns=parameter, values="comfort")
        ax = axes[r, 0]
        mesh = ax.pcolormesh(grid.columns.to_numpy(), grid.index.to_numpy(), grid.to_numpy(),
                             shading="nearest", cmap="viridis")
        fig.colorbar(mesh, ax=ax, label="comfort J [m/s^2]")
        b = best[best["road"] == road]
        ax.plot(b[parameter], b["speed"], "w*-", ms=9, label="best per speed")
        infeasible = sub[~sub["feasible"]]
        if not infeasible.empty:
            ax.plot(infeasible[parameter], infeasible["speed"], "rx", ms=3, label="limits broken")
        ax.set_xlabel(parameter)
        ax.set_ylabel("speed [m/s]")
        ax.set_title(f"{road}: comfort")
        ax.legend(fontsize=8, loc="upper right")
        ax = axes[r, 1]
        for speed, g in sub.groupby("speed"):
            front = g[g["pareto"]].sort_values("comfort")
            ax.plot(g["road_holding"], g["comfort"], ".", ms=2, color="0.7")
            sc = ax.scatter(front["road_holding"], front["comfort"], c=front["travel"] * 1000,
                            s=8, cmap="plasma")
            ax.annotate(f"{speed:g} m/s", (front["road_holding"].iloc[0], front["comfort"].iloc[0]),
                        fontsize=7)
        fig.colorbar(sc, ax=ax, label="peak travel [mm]")
        ax.set_xlabel("road holding: RMS dynamic tyre force / static load [-]")
        ax.set_ylabel("comfort J [m/s^2]")
        ax.set_title(f"{road}: Pareto fronts (comfort, road holding, travel)")
    _save(fig, path)
