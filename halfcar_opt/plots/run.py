"""Time-history plots of simulated runs (reporting only; no numerics here)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from halfcar_opt.engine.integrators import SimResult
from halfcar_opt.plots.figures import save_figure, subplots

DEFAULT_CHANNELS = (
    "road_front",
    "body_acc",
    "body_disp",
    "pitch",
    "defl_front",
    "damper_force_front",
    "tyre_force_front",
)


def plot_runs(
    runs: dict[str, SimResult],
    path: str | Path,
    channels: Sequence[str] = DEFAULT_CHANNELS,
    title: str = "",
) -> Path:
    """One panel per channel, one line per labelled run; saves a PNG."""
    first = next(iter(runs.values()))
    chans = [c for c in channels if c in first.outputs] or list(first.outputs[:6])
    fig, axes = subplots(
        len(chans), 1, figsize=(8, 1.7 * len(chans) + 0.6), sharex=True, squeeze=False
    )
    units = dict(zip(first.outputs, first.units, strict=True))
    for ax, ch in zip(axes[:, 0], chans, strict=True):
        for i, (label, run) in enumerate(runs.items()):
            ax.plot(run.t, run.channel(ch), color=f"C{i}", lw=1.2, label=label)
        ax.set_ylabel(f"{ch}\n[{units.get(ch, '')}]", fontsize=8)
        ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=8, loc="upper right")
    axes[-1, 0].set_xlabel("t [s]")
    if title:
        fig.suptitle(title, fontsize=10)
    return save_figure(fig, path)
