"""Figures, tables and JSON of the optimisers and sweeps (``optimize force|damper``, ``study``)."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from halfcar_opt.engine.dampers import DamperLaw
from halfcar_opt.errors import UserError
from halfcar_opt.plots.figures import save_figure, subplots

if TYPE_CHECKING:
    import pandas as pd


def _save(fig: Any, path: str | Path) -> None:
    try:
        save_figure(fig, path, dpi=120)
    except OSError as exc:
        raise UserError(f"{path}: cannot write the figure ({exc.strerror})") from None


def plot_forces(
    t: np.ndarray,
    runs: Mapping[str, tuple[np.ndarray, np.ndarray]],
    ports: Sequence[str],
    path: str | Path,
    title: str,
) -> None:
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


def plot_optimal_laws(
    laws: Sequence[DamperLaw],
    v_max: float,
    path: str | Path,
    title: str,
    v_seen: float | None = None,
) -> None:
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
        mesh = ax.pcolormesh(
            grid.columns.to_numpy(),
            grid.index.to_numpy(),
            grid.to_numpy(),
            shading="nearest",
            cmap="viridis",
        )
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
            sc = ax.scatter(
                front["road_holding"],
                front["comfort"],
                c=front["travel"] * 1000,
                s=8,
                cmap="plasma",
            )
            ax.annotate(
                f"{speed:g} m/s",
                (front["road_holding"].iloc[0], front["comfort"].iloc[0]),
                fontsize=7,
            )
        fig.colorbar(sc, ax=ax, label="peak travel [mm]")
        ax.set_xlabel("road holding: RMS dynamic tyre force / static load [-]")
        ax.set_ylabel("comfort J [m/s^2]")
        ax.set_title(f"{road}: Pareto fronts (comfort, road holding, travel)")
    _save(fig, path)


def plot_speed_sweep(
    df: pd.DataFrame,
    channels: Sequence[str],
    units: Mapping[str, str],
    path: str | Path,
    title: str,
) -> None:
    """RMS of each channel against speed, one panel per channel, one line per damper."""
    n = len(channels)
    cols = min(n, 3)
    rows = math.ceil(n / cols)
    fig, axes = subplots(rows, cols, figsize=(4.8 * cols, 3.4 * rows), squeeze=False)
    for ax, c in zip(axes.flat, channels, strict=False):
        for damper, g in df.groupby("damper", sort=False):
            ax.plot(g["speed_m_s"], g[f"rms_{c}"], "o-", ms=3, label=damper)
        ax.set_title(c)
        ax.set_xlabel("speed [m/s]")
        ax.set_ylabel(f"RMS [{units.get(c, '')}]")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    for ax in list(axes.flat)[n:]:
        ax.set_visible(False)
    fig.suptitle(title)
    fig.tight_layout()
    _save(fig, path)


def plot_suspension_front(
    front: pd.DataFrame, default: Mapping[str, float], path: str | Path, title: str
) -> None:
    """Comfort [m/s^2] against road holding [-]: the Pareto front and the default design."""
    fig, ax = subplots(figsize=(7, 4.8))
    ax.plot(
        front["holding"], front["comfort"], "o-", label="Pareto front (optimal springs and dampers)"
    )
    design = [c for c in front.columns if c.startswith("design_")]
    for _, row in front.iterrows():
        text = ", ".join(f"{c.removeprefix('design_')}={row[c]:.4g}" for c in design)
        ax.annotate(
            text,
            (row["holding"], row["comfort"]),
            fontsize=7,
            xytext=(4, 4),
            textcoords="offset points",
        )
    ax.plot([default["holding"]], [default["comfort"]], "r*", ms=12, label="spec default")
    ax.set_xlabel("road holding: RMS dynamic tyre load / static load [-]")
    ax.set_ylabel("comfort J [m/s^2]")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(title, fontsize=9)
    _save(fig, path)


def plot_bode(
    f: np.ndarray,
    H: np.ndarray,
    outputs: Sequence[str],
    units: Mapping[str, str],
    input_label: str,
    path: str | Path,
    title: str,
) -> None:
    """Magnitude (log-log) and phase [deg] of each output against one input."""
    fig, axes = subplots(2, 1, figsize=(7.5, 6.5), sharex=True)
    for name, h in zip(outputs, H, strict=True):
        axes[0].loglog(f, np.abs(h), label=f"{name} [{units.get(name, '')}] / {input_label}")
        axes[1].semilogx(f, np.degrees(np.unwrap(np.angle(h))), label=name)
    axes[0].set_ylabel("|H|")
    axes[1].set_ylabel("phase [deg]")
    axes[1].set_xlabel("frequency [Hz]")
    for ax in axes:
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=8)
    fig.suptitle(title, fontsize=10)
    _save(fig, path)
