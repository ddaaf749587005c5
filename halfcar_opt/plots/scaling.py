"""The scaling figure of ``benchmarks/bench_scale.py``: runs per second against workers, and peak
memory against the number of runs (docs/benchmarks.md, "Studies at scale")."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

from halfcar_opt.plots.figures import save_figure, subplots


def plot_scaling(
    speed_rows: Sequence[dict[str, Any]],
    memory_rows: Sequence[dict[str, Any]],
    path: str | Path,
    title: str,
) -> Path:
    """Left: runs/s [1/s] against workers (threads or Dask worker processes), one line per runner
    and study size. Right: peak RSS [MiB] against runs (log axis), one line per mode.

    ``speed_rows``: dicts with ``runner``, ``workers``, ``runs``, ``runs_per_s``;
    ``memory_rows``: dicts with ``mode``, ``runs``, ``peak_rss_mib``.
    """
    fig, (ax, bx) = subplots(1, 2, figsize=(11, 4.2))
    keys = sorted({(r["runner"], r["runs"]) for r in speed_rows})
    for runner, runs in keys:
        rows = sorted(
            (r for r in speed_rows if (r["runner"], r["runs"]) == (runner, runs)),
            key=lambda r: r["workers"],
        )
        ax.plot(
            [r["workers"] for r in rows],
            [r["runs_per_s"] for r in rows],
            "o-" if runs < 500_000 else "s--",
            label=f"{runner}, {runs:,} runs",
        )
    ax.set_xlabel("workers (threads, or Dask worker processes)")
    ax.set_ylabel("runs per second (whole command)")
    ax.set_xticks(sorted({r["workers"] for r in speed_rows}))
    ax.set_ylim(bottom=0)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title("throughput")
    for mode in sorted({r["mode"] for r in memory_rows}):
        rows = sorted((r for r in memory_rows if r["mode"] == mode), key=lambda r: r["runs"])
        bx.plot([r["runs"] for r in rows], [r["peak_rss_mib"] for r in rows], "o-", label=mode)
    bx.set_xscale("log")
    bx.set_ylim(bottom=0)
    bx.set_xlabel("runs in the study")
    bx.set_ylabel("peak RSS of the command [MiB]")
    bx.grid(alpha=0.3)
    bx.legend(fontsize=8)
    bx.set_title("memory")
    fig.suptitle(title, fontsize=9)
    return save_figure(fig, path)
