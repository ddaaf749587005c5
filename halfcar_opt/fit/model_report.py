"""Text tables, JSON, the fitted parameter file and the overlay figure of ``fit model``."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from derive.spec_writer import toml_table
from halfcar_opt.engine.estimation import FitResult, WindowScore
from halfcar_opt.plots.figures import save_figure, subplots


def _window_dict(w: WindowScore, fs: float) -> dict[str, Any]:
    return {
        "samples": [w.start, w.stop],
        "t": [float(w.t[0]), float(w.t[-1])],
        "scored_from_sample": w.start + w.scored_from,
        "rmse": w.rmse,
        "nrmse": w.nrmse,
        "initial_state": w.x0.tolist(),
        "fs": fs,
    }


def to_json(result: FitResult, extra: dict[str, Any] | None = None) -> dict[str, Any]:
    """The ``--json`` document: ``parameters`` (name -> value, stderr or null, stderr_status,
    start, unit), ``converged`` and ``stop_reason``,
    ``correlation``, ``train``/``test`` (``rmse``, ``nrmse``: channel -> value, in the channels'
    units), noise levels, every parameter's value, and run information."""
    fs = 1.0 / float(result.train.t[1] - result.train.t[0])
    return {
        "model": result.model,
        **(extra or {}),
        "channels": dict(zip(result.channels, result.channel_units, strict=True)),
        "parameters": result.parameters(),
        "correlation": {"names": result.free, "matrix": np.nan_to_num(result.correlation).tolist()},
        "train": _window_dict(result.train, fs),
        "test": _window_dict(result.test, fs) if result.test else None,
        "noise": result.noise,
        "residual_scale": result.residual_scale,
        "all_parameters": dict(zip(result.param_names, map(float, result.p), strict=True)),
        "iterations": result.iterations,
        "seconds": result.seconds,
        "options": result.options.__dict__,
        "warnings": result.warnings,
        "residual_autocorrelation_time": result.residual_tau,
        "converged": result.converged,
        "stop_reason": result.stop_reason or None,
        "nrmse_definition": "RMSE / standard deviation of the measured channel over the scored samples",
    }


def _scaled(value: float, unit: str) -> str:
    """An RMSE with a readable prefix for volts and metres."""
    if unit in ("V", "m") and abs(value) < 1.0:
        return f"{value * 1e3:.4g} m{unit}"
    return f"{value:.4g} {unit}"


def format_report(result: FitResult) -> str:
    """The text ``fit model`` prints: parameters with standard errors, correlations, scores."""
    lines = [
        f"fit model: {result.model}, {len(result.free)} free parameter(s), channels "
        f"{', '.join(result.channels)}; {result.iterations} iterations, {result.seconds:.1f} s"
    ]
    lines.append(f"  {'parameter':<12}{'value':>14}{'stderr':>12}{'rel.':>9}{'start':>14}  unit")
    if not result.converged:
        lines.append(f"  NOT CONVERGED: {result.stop_reason}")
        lines.append("  the values and scores below are the best point found, not an optimum")
    notes = []
    for name, d in result.parameters().items():
        if d["stderr"] is None:
            se, rel = f"{'n/a':>12}", f"{'':>9}"
            notes.append(f"  {name}: no standard error: {d['stderr_status']}")
        else:
            se = f"{d['stderr']:>12.3g}"
            rel = f"{d['stderr'] / abs(d['value']):>9.2%}" if d["value"] else f"{'':>9}"
        lines.append(f"  {name:<12}{d['value']:>14.6g}{se}{rel}{d['start']:>14.6g}  {d['unit']}")
    lines += notes
    if len(result.free) > 1:
        lines.append("  correlations:")
        for i, name in enumerate(result.free):
            row = " ".join(f"{result.correlation[i, j]:6.3f}" for j in range(len(result.free)))
            lines.append(f"    {name:<10}{row}")
    lines.append(
        "  noise levels (weights): "
        + ", ".join(
            f"{c}={_scaled(s, u)}"
            for (c, s), u in zip(result.noise.items(), result.channel_units, strict=True)
        )
        + f"; residual scale {result.residual_scale:.3g}"
    )
    for w in (result.train, result.test):
        if w is None:
            continue
        head = f"  {w.name} samples {w.start}:{w.stop} ({w.t[0]:.6g}:{w.t[-1]:.6g} s)" + (
            f", scored after the first {w.scored_from} (initial state)" if w.scored_from else ""
        )
        lines.append(head)
        for c, u in zip(result.channels, result.channel_units, strict=True):
            lines.append(f"    {c:<20} RMSE {_scaled(w.rmse[c], u):>16}   NRMSE {w.nrmse[c]:.4f}")
    lines += [f"  warning: {text}" for text in result.warnings]
    return "\n".join(lines)


def write_parameters(path: str | Path, result: FitResult, source: str) -> None:
    """The full parameter set (fitted values replacing the starting ones) as TOML."""
    head = [
        f"# parameters of model '{result.model}' fitted by `fit model` to {source}",
        "# free: " + ", ".join(result.free),
    ]
    if not result.converged:
        head.append(
            "# NOT CONVERGED (best point found): " + result.stop_reason.splitlines()[0][:200]
        )
    valid = {n: d["stderr"] for n, d in result.parameters().items() if d["stderr"] is not None}
    text = (
        "\n".join(head)
        + "\n[parameters]\n"
        + toml_table(dict(zip(result.param_names, map(float, result.p), strict=True)))
        + "\n[stderr]\n"
        + toml_table(valid)
    )
    Path(path).write_text(text)


def plot_overlay(path: str | Path, result: FitResult, zoom: float | None = None) -> None:
    """Measured vs simulated per channel (the test window, else train; ``zoom`` [s] after the
    scored start, default 0.5 s) and the error over both windows."""

    main = result.test or result.train
    ny = len(result.channels)
    fig, axes = subplots(ny, 2, figsize=(12, 2.8 * ny + 0.6), squeeze=False)
    dt = float(main.t[1] - main.t[0])
    n0 = main.scored_from
    n1 = min(main.t.size, n0 + max(round((zoom or 0.5) / dt), 10))
    for i, (c, u) in enumerate(zip(result.channels, result.channel_units, strict=True)):
        ax = axes[i, 0]
        ax.plot(main.t[n0:n1], main.measured[i, n0:n1], "k", lw=1.2, label="measured")
        ax.plot(main.t[n0:n1], main.simulated[i, n0:n1], "C1--", lw=1.2, label="model (free run)")
        ax.set_ylabel(f"{c} [{u}]")
        ax.set_title(
            f"{main.name}: RMSE {_scaled(main.rmse[c], u)}, NRMSE {main.nrmse[c]:.3f}", fontsize=9
        )
        ax.legend(fontsize=8, loc="upper right")
        ax = axes[i, 1]
        for w, color in ((result.train, "C0"), (result.test, "C3")):
            if w is not None:
                k = w.scored_from
                ax.plot(
                    w.t[k:],
                    (w.measured[i] - w.simulated[i])[k:],
                    color,
                    lw=0.4,
                    label=f"{w.name} error",
                )
        ax.set_ylabel(f"error [{u}]")
        ax.legend(fontsize=8, loc="upper right")
    axes[-1, 0].set_xlabel("t [s]")
    axes[-1, 1].set_xlabel("t [s]")
    names = ", ".join(f"{n}={v:.4g}" for n, v in zip(result.free, result.values, strict=True))
    fig.suptitle(f"fit model {result.model}: {names}", fontsize=10)
    save_figure(fig, path)
