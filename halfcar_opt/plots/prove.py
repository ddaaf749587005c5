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
    sensor noise, log axis), one line per effect, with the ``found_rate`` level drawn."""
    fig, ax = subplots(figsize=(8, 5))
    markers = "osD^v<>phX*"
    for k, (effect, c) in enumerate(sorted(curves.items())):
        pts = c["points"]
        ax.plot(
            [max(p["size"], 1e-3) for p in pts],
            [p["rate"] for p in pts],
            marker=markers[k % len(markers)],
            label=effect,
        )
    ax.axhline(found_rate, color="grey", ls="--", lw=0.8)
    ax.set_xscale("log")
    ax.set_ylim(-0.05, 1.05)
    ax.set_xlabel("effect size: RMS change of the most affected channel / its sensor noise")
    ax.set_ylabel("detection rate (word named by diagnose)")
    ax.set_title("prove: detection rate per effect")
    ax.legend(fontsize=7, ncol=2, loc="lower right")
    ax.grid(True, which="both", alpha=0.3)
    return save_figure(fig, path)
