"""Force-velocity plot of damper laws: the law as used (range rule applied), its valid
range shaded, and the raw formula dashed beyond the range.

Regenerate the docs figure with ``python -m halfcar_opt.plots.damper``.
"""

from __future__ import annotations

import math
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from halfcar_opt.engine.dampers import PRESETS, DamperLaw
from halfcar_opt.plots.figures import save_figure, subplots

DEFAULT_FIGURE = Path("docs/figures/damper_laws.png")


def plot_laws(laws: Sequence[DamperLaw], path: str | Path, v_max: float = 1.0) -> Path:
    """Plot F(v) [N] of ``laws`` over ``[-v_max, v_max]`` [m/s] and save a PNG to ``path``."""
    path = Path(path)
    v = np.linspace(-v_max, v_max, 801)
    fig, ax = subplots(figsize=(7.0, 4.5))
    for i, law in enumerate(laws):
        color = f"C{i}"
        ax.plot(v, law.force(v), color=color, lw=2, label=f"{law.name} (outside: {law.outside})")
        lo, hi = law.velocity_range
        if not (math.isfinite(lo) and math.isfinite(hi)):
            continue
        ax.axvspan(
            lo, hi, color=color, alpha=0.12, label=f"{law.name} valid range [{lo:g}, {hi:g}] m/s"
        )
        if law.outside != "formula":
            raw = np.where((v < lo) | (v > hi), law.raw_force(v), np.nan)
            ax.plot(v, raw, color=color, ls="--", lw=1, label=f"{law.name} raw formula")
    ax.axhline(0.0, color="k", lw=0.5)
    ax.axvline(0.0, color="k", lw=0.5)
    ax.set_xlim(-v_max, v_max)
    ax.set_xlabel("deflection velocity v [m/s] (compression +)")
    ax.set_ylabel("damper force F [N]")
    ax.set_title("Damper force-velocity laws")
    ax.legend(fontsize=8, loc="upper left")
    ax.grid(alpha=0.3)
    return save_figure(fig, path, dpi=120)


def main(argv: Sequence[str] | None = None) -> int:
    """Draw the shipped presets to ``argv[0]`` (default docs/figures/damper_laws.png)."""
    args = list(sys.argv[1:] if argv is None else argv)
    out = plot_laws([PRESETS["linear"], PRESETS["paper"]], args[0] if args else DEFAULT_FIGURE)
    print(out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
