"""Figures of ``prove``: the confusion matrix and the detection-rate curve of every effect."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from halfcar_opt.plots.figures import save_figure, subplots


def plot_confusion(matrix: np.ndarray, labels: list[str], path: Path) -> Path:
    """Counts of (concealed effect, verdict); only the rows and columns that occur are drawn."""
    used = [i for i in range(len(labels)) if matrix[i].any() or matrix[:, i].any()]
    m = matrix[np.ix_(used, used)]
    names = [labels[i] for i in used]
    fig, ax = subplots(figsize=(1.2 + 0.45 * len(names), 1.0 + 0.42 * len(names)))
    ax.imshow(m, cmap="Blues")
    ax.set_xticks(range(len(names)), names, rotation=70, ha="right", fontsize=8)
    ax.set_yticks(range(len(names)), names, fontsize=8)
    for i in range(len(names)):
        for j in range(len(names)):
            if m[i, j]:
                colour = "white" if m[i, j] > 0.6 * m.max() else "black"
                ax.text(j, i, str(m[i, j]), ha="center", va="center", fontsize=8, color=colour)
    ax.set_xlabel("first effect named by diagnose")
    ax.set_ylabel("concealed effect (truth)")
    ax.set_title(f"prove: confusion matrix ({int(np.trace(m))}/{int(m.sum())} on the diagonal)")
    return save_figure(fig, path)


def plot_detection(curves: dict[str, dict], path: Path, found_rate: float = 0.9) -> Path:
    """Detection rate against effect size (RMS change of the most affected channel over its
    sensor noise, log axis), one panel per effect, each point labelled hits/records, with the
    ``found_rate`` level and the smallest size found that often (dotted) drawn."""
    names = sorted(curves)
    ncols = min(4, len(names))
    nrows = -(-len(names) // ncols)
    fig, axes = subplots(nrows, ncols, figsize=(3.0 * ncols, 2.4 * nrows), squeeze=False)
    sizes = [max(p["size"], 1e-3) for c in curves.values() for p in c["points"]]
    lo, hi = min(sizes) / 2, max(sizes) * 2
    for ax, effect in zip(axes.flat, names, strict=False):
        pts = curves[effect]["points"]
        x = [max(p["size"], 1e-3) for p in pts]
        ax.plot(x, [p["rate"] for p in pts], marker="o")
        for xi, p in zip(x, pts, strict=True):
            ax.annotate(f"{p['hits']}/{p['n']}", (xi, p["rate"]), textcoords="offset points",
                        xytext=(0, -12 if p["rate"] > 0.5 else 6), ha="center", fontsize=7)  # fmt: skip
        ax.axhline(found_rate, color="grey", ls="--", lw=0.8)
        found = curves[effect]["found_90_size"]
        if found is not None:
            ax.axvline(found, color="green", ls=":", lw=1)
        ax.set_xscale("log")
        ax.set_xlim(lo, hi)
        ax.set_ylim(-0.1, 1.1)
        ax.set_title(effect, fontsize=9)
        ax.tick_params(labelsize=7)
        ax.grid(True, which="both", alpha=0.3)
    for ax in list(axes.flat)[len(names) :]:
        ax.set_visible(False)
    for ax in list(axes.flat)[max(0, len(names) - ncols) : len(names)]:
        ax.set_xlabel("size [x sensor noise]", fontsize=8)
    for ax in axes[:, 0]:
        ax.set_ylabel("detection rate", fontsize=8)
    fig.suptitle("prove: detection rate per effect (size: RMS change of the most affected channel)")
    return save_figure(fig, path)
