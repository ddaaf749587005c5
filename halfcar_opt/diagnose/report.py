"""The diagnosis as JSON, a Markdown report with figures, and the augmented spec file."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from derive.spec_writer import spec_to_toml
from halfcar_opt.diagnose.pipeline import Diagnosis, fitted_data
from halfcar_opt.engine.specedit import read_spec_data
from halfcar_opt.plots.figures import save_figure, subplots


def _nrmse(d: Diagnosis, res) -> dict:
    rmse = np.sqrt(np.mean(res.residual[:, d.data.val] ** 2, axis=1))
    return {
        "val_nrmse": float(np.mean(res.nrmse(d.data.val))),
        "est_nrmse": float(np.mean(res.nrmse(d.data.est))),
        "val_nrmse_per_channel": dict(
            zip(d.data.channels, res.nrmse(d.data.val).tolist(), strict=True)
        ),
        "val_rmse_per_channel": dict(zip(d.data.channels, rmse.tolist(), strict=True)),
    }


def channel_units(d: Diagnosis) -> dict[str, str]:
    """Unit of each measured channel (the spec's output units)."""
    m = d.baseline.plant.model
    return {c: m.output_units[m.outputs.index(c)] for c in d.data.channels}


def format_rmse(value: float, unit: str) -> str:
    """An RMSE with its unit, volts as millivolts (Silverbox)."""
    return f"{1e3 * value:.3f} mV" if unit == "V" else f"{value:.4g} {unit}"


def to_json(d: Diagnosis) -> dict:
    """The machine-readable diagnosis (see docs/diagnose.md for the keys)."""
    v = d.verdict
    before = v.before or d.baseline
    after = v.after or d.baseline

    def finite(x: float | None) -> float | None:
        return None if x is None or not np.isfinite(x) else float(x)

    return {
        "verdict": {
            "effect": v.effect,
            "effects": v.effects,
            "summary": v.summary,
            "parameters": v.parameters,
            "confidence": v.confidence,
            "confidence_basis": v.confidence_basis,
            "near_ties": v.near_ties,
            "scale_ambiguity": v.scale_ambiguity,
            "identifiability": d.identifiability,
            "sindy": v.fallback,
        },
        "location": d.location.to_json(),
        "candidates": [
            {
                "effect": c.effect,
                "score": finite(c.score),
                "where": c.aug.where,
                "parameters": (
                    {n: c.result.estimate(n) for n in (f.name for f in c.aug.free)}
                    if c.result
                    else {}
                ),
                "val_nrmse": None if c.val_nrmse is None else float(np.mean(c.val_nrmse)),
                "excess_removed": finite(getattr(c, "excess_removed", None)),
                "substeps": c.substeps,
                "step_check": c.step_check,
                "evidence": c.evidence,
                "seconds": c.seconds,
                "error": c.error,
            }
            for c in d.candidates
        ],
        "fit": {
            "nominal": _nrmse(d, d.nominal),
            "baseline": _nrmse(d, d.baseline),
            "baseline_parameters": {n: d.baseline.estimate(n) for n in d.baseline.values},
            "before": _nrmse(d, before),
            "after": _nrmse(d, after),
            "units": channel_units(d),
        },
        "split": {
            "estimation_samples": int(d.data.est.sum()),
            "validation_samples": int(d.data.val.sum()),
        },
        "time_grid": d.time_grid,
        "seconds": d.seconds,
        "numerical_warnings": d.numerical,
    }


#: Smallest standard error relative to its value that a report may print.
SE_RELATIVE_MIN = 1e-12


def report_problems(obj: Any, path: str = "$") -> list[str]:
    """Every non-finite number and every too-small standard error in a JSON-like object."""
    out: list[str] = []
    if isinstance(obj, float):
        if not math.isfinite(obj):
            out.append(f"{path} = {obj}")
    elif isinstance(obj, dict):
        se = obj.get("stderr")
        value = obj.get("value", obj.get("coefficient"))
        if (
            isinstance(se, int | float)
            and isinstance(value, int | float)
            and math.isfinite(se)
            and se <= SE_RELATIVE_MIN * abs(value)
        ):
            out.append(f"{path}: stderr {se:g} below {SE_RELATIVE_MIN:g} of the value {value:g}")
        for k, v in obj.items():
            out += report_problems(v, f"{path}.{k}")
    elif isinstance(obj, list | tuple):
        for i, v in enumerate(obj):
            out += report_problems(v, f"{path}[{i}]")
    return out


def confidence_text(v) -> str:
    """What the verdict's confidence rests on, and its near ties by name (empty without a basis);
    ``v``: the verdict, or one entry of ``verdict.effects`` (a dict with the same fields)."""
    if isinstance(v, dict):
        b, ties = v.get("confidence_basis"), v.get("near_ties") or []
    else:
        b, ties = v.confidence_basis, v.near_ties
    if not b:
        return ""
    rival = "the baseline" if b["effect"] == "none" else b["effect"]
    text = (
        f" (closest rival {rival}: the verdict removes {100 * b['lead']:.0f}% of its remaining "
        f"validation error and is better in {b['blocks_won']} of {b['blocks']} validation blocks)"
    )
    if ties:
        text += "; near ties: " + ", ".join(
            f"{r['effect']} (score {r['score']:.3f}; to separate them: "
            f"{r['separated_by'] or 'an excitation where the two laws predict different forces'})"
            for r in ties
        )
    return text


def effects_lines(v) -> list[str]:
    """One line per accepted effect (``verdict.effects``, most important first): where, the error
    it removed and its own confidence with what it rests on (the decision of its round)."""
    return [
        f"- {e['effect']} at {', '.join(e['where'])}: validation NRMSE "
        f"{e['val_nrmse_before']:.4f} -> {e['val_nrmse_after']:.4f} "
        f"({100 * e['error_removed']:.0f}% of the first baseline's validation error); confidence "
        f"{e.get('confidence') or 'not ranked'}{confidence_text(e)}."
        for e in v.effects
    ]


def identifiability_lines(d: Diagnosis) -> list[str]:
    """Parameters fixed or not separable by the data, each with its reason."""
    info = d.identifiability or {}
    out = [f"{n} fixed at its spec value: {why}" for n, why in info.get("fixed", {}).items()]
    out += [
        f"{c['a']} and {c['b']} are not separable (correlation {c['correlation']:+.4f}): the data "
        f"fix {c['a']}/{c['b']} = {c['ratio']:.5g}"
        for c in info.get("correlated", [])
    ]
    return out


def numerical_line(d: Diagnosis) -> str:
    """The diagnosis' floating-point warnings in one line (empty when there were none)."""
    if not d.numerical:
        return ""
    return (
        "numerical warnings during the fits (trial points that overflowed were rejected; the "
        "reported fits are finite): " + "; ".join(d.numerical)
    )


def fitted_spec_text(d: Diagnosis) -> str | None:
    """The chosen model as a spec with the **fitted** values (None without a fit).

    Every spec parameter holds its fitted value; the measurement terms (sensor bias, gain and
    delay are not model physics) and the fitted initial state are written in the header, with the
    ``simulate`` options that start from that state.
    """
    v = d.verdict
    fitted = v.after
    if fitted is None:
        return None
    plant, p = fitted.plant, fitted.p
    data = fitted_data(
        v.chosen.aug.data if v.chosen is not None else read_spec_data(d.base_spec)[0],
        dict(zip(plant.param_names, p.tolist(), strict=True)),
    )
    words = [e["effect"] for e in v.effects] or [v.effect]
    lines = [
        f"diagnose: {', '.join(words)}; parameters hold the values fitted to {d.data.t.size} samples "
        "(not the start values)."
    ]
    if plant.measurement:
        lines.append(
            "Measurement terms (not in the model: apply them to its outputs): "
            "y_measured(t) = gain * y(t - delay) + bias, with"
        )
        lines += [
            f"  {m.name} = {float(p[plant.param_names.index(m.name)])!r}" for m in plant.measurement
        ]
    x_start = plant.x_start(p)
    moved = [(s, x_start[i]) for i, s in enumerate(plant.model.states) if p[plant.i_x0 + i] != 0.0]
    if moved:
        lines.append(
            "Fitted initial state (the fit started there, not at rest): simulate with "
            + " ".join(f"--initial {s}={float(x)!r}" for s, x in moved)
        )
    return spec_to_toml(data, "\n".join(lines))


def write_report(d: Diagnosis, folder: Path) -> Path:
    """Figures, ``report.md`` and the augmented spec into ``folder``; returns the report path."""

    folder.mkdir(parents=True, exist_ok=True)
    data, loc, v = d.data, d.location, d.verdict
    t = data.t
    R = data.Y - d.baseline.Y
    figs = []
    # residual over time with the located windows
    fig, axes = subplots(
        len(data.channels), 1, figsize=(10, 1.6 * len(data.channels) + 1), sharex=True
    )
    for ax, name, r in zip(np.atleast_1d(axes), data.channels, R, strict=True):
        ax.plot(t, r, lw=0.5)
        s = loc.noise_std[name]
        ax.axhline(3 * s, color="k", lw=0.5, ls=":")
        ax.axhline(-3 * s, color="k", lw=0.5, ls=":")
        for w in loc.windows:
            ax.axvspan(w["t0"], w["t1"], color="tab:red", alpha=0.15)
        ax.set_ylabel(name, fontsize=7)
    np.atleast_1d(axes)[-1].set_xlabel("t [s]")
    fig.suptitle("baseline residual (dotted: 3x noise floor; shaded: located windows)")
    figs.append(("residual_time.png", fig))
    # residual against the conditioning variable that gave it away
    if loc.conditioning:
        key = max(loc.conditioning, key=lambda k: loc.conditioning[k]["eta2"])
        k_ch = loc.conditioning[key]["channel"]
        fig, ax = subplots(figsize=(6, 4))
        m = data.est | data.val
        ax.plot(d.variables[key][m], R[k_ch][m], ".", ms=1, alpha=0.4)
        ax.set_xlabel(key)
        ax.set_ylabel(f"residual {data.channels[k_ch]}")
        ax.set_title(f"residual against {key} (eta^2 {loc.conditioning[key]['eta2']:.2f})")
        figs.append(("residual_conditioning.png", fig))
    # before/after overlays on the worst window
    after = v.after or d.baseline
    before = v.before or d.baseline
    w = loc.windows[0] if loc.windows else {"t0": t[0], "t1": t[min(t.size - 1, int(2 / data.dt))]}
    sel = (t >= w["t0"] - 0.5) & (t <= w["t1"] + 0.5)
    fig, axes = subplots(
        len(data.channels), 1, figsize=(10, 1.6 * len(data.channels) + 1), sharex=True
    )
    for i, ax in enumerate(np.atleast_1d(axes)):
        ax.plot(t[sel], data.Y[i, sel], "k", lw=0.8, label="measured")
        ax.plot(t[sel], before.Y[i, sel], "tab:orange", lw=0.8, label="before")
        ax.plot(t[sel], after.Y[i, sel], "tab:blue", lw=0.8, ls="--", label="after")
        ax.set_ylabel(data.channels[i], fontsize=7)
    np.atleast_1d(axes)[0].legend(fontsize=7, loc="upper right")
    np.atleast_1d(axes)[-1].set_xlabel("t [s]")
    fig.suptitle(f"before/after ({v.effect})")
    figs.append(("overlay.png", fig))
    # spectra
    fig, ax = subplots(figsize=(7, 4))
    for name, (f, P) in loc.spectra.items():
        ax.loglog(f[1:], P[1:] / (loc.noise_std[name] ** 2 / (0.5 / data.dt)), lw=0.8, label=name)
    ax.axhline(1, color="k", lw=0.6, ls=":")
    ax.set_xlabel("f [Hz]")
    ax.set_ylabel("residual PSD / noise floor")
    ax.legend(fontsize=6)
    figs.append(("residual_spectra.png", fig))
    for name, fig in figs:
        save_figure(fig, folder / name, dpi=100)
    spec_name = None
    text = fitted_spec_text(d)
    if text is not None:
        spec_name = "augmented_spec.toml"
        (folder / spec_name).write_text(text, encoding="utf-8")
    js = to_json(d)
    lines = [
        f"# Diagnosis: `{v.effect}`",
        "",
        v.summary,
        "",
        f"Confidence: {v.confidence}" + confidence_text(v) + ".",
        "",
        f"Validation NRMSE (mean over channels of RMSE / measured std): before "
        f"{js['fit']['before']['val_nrmse']:.4f}, after {js['fit']['after']['val_nrmse']:.4f} "
        f"(nominal spec {js['fit']['nominal']['val_nrmse']:.4f}).",
        "",
        "Validation RMSE per channel: "
        + ", ".join(
            f"{c} {format_rmse(js['fit']['before']['val_rmse_per_channel'][c], u)} -> "
            f"{format_rmse(js['fit']['after']['val_rmse_per_channel'][c], u)}"
            for c, u in js["fit"]["units"].items()
        )
        + ".",
        "",
    ]
    if len(v.effects) > 1:
        lines += ["## Effects (each with the confidence of its own round)", ""]
        lines += [*effects_lines(v), ""]
    if d.numerical:
        lines += [numerical_line(d), ""]
    lines += [f"- {t}" for t in identifiability_lines(d)] + (
        [""] if identifiability_lines(d) else []
    )
    if d.time_grid.get("regridded"):
        g = d.time_grid
        lines += [
            f"Time stamps: up to {g['max_deviation_s']:.3g} s off a uniform {g['dt_s']:.6g} s grid "
            f"(tolerance {g['tolerance_s']:.3g} s); the grid is used.",
            "",
        ]
    if v.fallback is not None:
        lines += [
            "## Sparse regression (fallback)",
            "",
            f"Formula: {v.fallback['formula'] or 'no term passes the validation test'}.",
            "",
        ]
    lines += [
        "## Where",
        "",
        f"Channels above the noise floor: {', '.join(loc.channels) or 'none'}.",
        "",
    ]
    lines += [
        f"- {w['t0']:.2f}-{w['t1']:.2f} s, score {w['score']:.1f} ({', '.join(w['channels'])})"
        for w in loc.windows[:6]
    ]
    lines += [
        "",
        "## Candidates (ranked on validation data)",
        "",
        "| effect | score | val NRMSE | evidence |",
        "|---|---|---|---|",
    ]
    for c in js["candidates"]:
        vn = "failed" if c["val_nrmse"] is None else f"{c['val_nrmse']:.4f}"
        sc = "-" if c["score"] is None else f"{c['score']:.4f}"
        lines.append(f"| {c['effect']} | {sc} | {vn} | {c['evidence'].get('signature', '')} |")
    lines += [""] + [f"![{n}]({n})" for n, _ in figs]
    if spec_name:
        lines += ["", f"Augmented spec: [{spec_name}]({spec_name})"]
    path = folder / "report.md"
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path
