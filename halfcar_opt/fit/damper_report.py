"""Tables, JSON, law files and the force-velocity figure of ``fit damper``."""

from __future__ import annotations

import json
import math
import re
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from derive.spec_writer import toml_table
from halfcar_opt.fit.damper import BenchData, DamperFit, ModelFit, VoltageBoucWen
from halfcar_opt.plots.figures import save_figure, subplots


def _fmt(value: Any) -> str:
    if isinstance(value, list):
        return "[" + ", ".join(f"{x:.4g}" for x in value) + "]"
    if isinstance(value, float):
        return f"{value:.5g}"
    return str(value)


#: Units of the fit table's columns ("" dimensionless, None text), for its CSV header.
TABLE_UNITS = {
    "model": None,
    "rmse": "N",
    "r2": "",
    "v_min": "m/s",
    "v_max": "m/s",
    "val_rmse": "N",
    "val_r2": "",
    "val_share_outside": "",
    "val_rmse_inside": "N",
    "parameters": None,
}


def fit_table(result: DamperFit) -> pd.DataFrame:
    """One row per model: RMSE [N], R^2, valid velocity range [m/s], cross-record scores,
    parameters (SI, polynomial coefficients highest power first); units in :data:`TABLE_UNITS`."""
    rows = []
    for m in result.models:
        row: dict[str, Any] = {
            "model": m.name,
            "rmse": m.rmse,
            "r2": m.r2,
            "v_min": m.velocity_range[0],
            "v_max": m.velocity_range[1],
        }
        if result.validation:
            val = result.validation.get(m.name, {})
            row["val_rmse"] = val.get("rmse", math.nan)
            row["val_r2"] = val.get("r2", math.nan)
            row["val_share_outside"] = val.get("share_outside_range", math.nan)
            row["val_rmse_inside"] = val.get("rmse_inside_range", math.nan)
        row["parameters"] = "; ".join(f"{k}={_fmt(v)}" for k, v in m.parameters.items())
        rows.append(row)
    return pd.DataFrame(rows)


def format_report(result: DamperFit) -> str:
    """The text ``fit damper`` prints: input notes, offset, order choice, hysteresis, table."""
    lines = [f"fit damper: {result.source} ({result.n_points} points)"]
    lines += [f"  {note}" for note in result.notes]
    lines.append(f"  force offset (intercept of F = c v + f0): {result.force_offset:.1f} N")
    if result.order_choice is not None:
        oc = result.order_choice
        lines.append(
            f"  order chosen by {oc.folds}-fold CV ({oc.scheme}, one-standard-error "
            f"rule): {oc.order}"
        )
    lines.append(f"  {result.hysteresis.reason}")
    if result.validation:
        lines.append(f"  cross-record validation on {result.validation_source}")
    table = fit_table(result)
    with pd.option_context("display.width", 200, "display.max_colwidth", 90):
        lines.append(table.to_string(index=False, float_format=lambda x: f"{x:.4g}"))
    lines.append(f"  law for simulate/optimise: {result.primary.name}")
    return "\n".join(lines)


def to_json(result: DamperFit) -> dict[str, Any]:
    """The JSON document of ``--json``: ``models`` (name, rmse, r2, velocity_range, and
    ``coefficients`` for polynomials, highest power first, N and m/s), ``hysteresis``
    (``detected`` and the evidence), the order choice, validation and input notes."""
    doc: dict[str, Any] = {
        "source": result.source,
        "n_points": result.n_points,
        "notes": result.notes,
        "units": {
            "velocity": "m/s",
            "force": "N",
            "rmse": "N",
            "coefficients": "highest power first, F in N for v in m/s (numpy.polyval)",
        },
        "force_offset": result.force_offset,
        "primary_law": result.primary.name,
        "models": [m.to_dict() for m in result.models],
        "hysteresis": result.hysteresis.to_dict(),
    }
    if result.order_choice is not None:
        doc["order_choice"] = result.order_choice.__dict__
    if result.validation:
        doc["validation"] = {"source": result.validation_source, "models": result.validation}
    return doc


def write_law(path: str | Path, result: DamperFit) -> None:
    """Write the primary memoryless law as a damper TOML file (``halfcar_opt.engine.dampers``)."""
    m = result.primary
    m.law.save(
        path,
        meta={
            "source": result.source,
            "rmse_N": m.rmse,  # type: ignore[attr-defined]
            "r2": m.r2,
            "hysteresis_detected": bool(result.hysteresis.detected),
        },
    )


def write_dynamic(path: str | Path, model: ModelFit) -> None:
    """Write a fitted dynamic law as TOML: a ``[dynamic]`` table (type, equations, parameters).
    simulate and the optimiser read only memoryless ``[damper]`` laws; this file is a record."""
    assert model.dynamic is not None
    table = {
        "type": "bouc_wen",
        "equations": "F = c0 v + k0 (x - mean x) + alpha w + f0; "
        "dw/dt = rho (v - sigma |v| |w|^(n-1) w + (sigma - 1) v |w|^n)",
        "units": "c0 N s/m, k0 N/m, alpha N, f0 N, rho 1/m, sigma and n dimensionless",
        "velocity_range": list(model.velocity_range),
        "rmse_N": model.rmse,
        "r2": model.r2,
        **model.dynamic.parameters(),
    }
    Path(path).write_text("[dynamic]\n" + toml_table(table), encoding="utf-8")


#: The fitted Bouc-Wen law as a bench spec (derive/specs format): no coordinates, the damper between
#: the fixed frame and the recorded displacement (a driven point), w its internal state.
_BOUC_WEN_SPEC = """\
# Written by `python -m halfcar_opt fit damper` from {source}: the fitted Bouc-Wen law as a bench
# spec that `simulate --inputs` and `export-c` run.  The damper sits between the fixed frame
# (`ground`) and the recorded displacement `stroke` (a driven point, compression positive as in
# the record); its hysteresis variable w is an internal state, w = 0 at the start:
#     F = c0 v + k0 (d - x_mean) + alpha w + f0
#     w' = rho (v - sigma |v| |w| w + (sigma - 1) v w^2)          (n = 2)
# d = stroke [m], v = stroke_dot [m/s] (an input too: give the recorded velocity, or it is
# differentiated from stroke).  x_mean is the training record's mean displacement.
# Fit on the training record: RMSE {rmse:.6g} N, R^2 {r2:.6g}.

[model]
name = "{name}"
description = "Bouc-Wen damper fitted by fit damper to {source_name}, on a displacement-driven bench (no coordinates)."

[parameters]
c0 = {{ value = {c0!r}, unit = "N s/m", description = "viscous coefficient" }}
k0 = {{ value = {k0!r}, unit = "N/m", description = "stiffness about x_mean (gas spring, accumulator)" }}
alpha = {{ value = {alpha!r}, unit = "N", description = "hysteretic force scale" }}
f0 = {{ value = {f0!r}, unit = "N", description = "force offset" }}
rho = {{ value = {rho!r}, unit = "1/m", description = "Bouc-Wen rate: how fast w saturates with stroke" }}
sigma = {{ value = {sigma!r}, unit = "1", description = "Bouc-Wen shape parameter" }}
x_mean = {{ value = {x_mean!r}, unit = "m", description = "mean displacement of the training record" }}

[coordinates]

[inputs]
stroke = {{ unit = "m", description = "damper displacement (compression positive, as recorded)" }}

[elements.damper]
type = "damper"
top = "ground"
bottom = "stroke"
force = "c0*v + k0*(d - x_mean) + alpha*w + f0"
description = "fitted Bouc-Wen damper (n = 2)"
states.w = {{ rate = "rho*(v - sigma*abs(v)*abs(w)*w + (sigma - 1)*v*w^2)", unit = "1", description = "normalised Bouc-Wen hysteresis variable" }}

[outputs]
stroke = {{ expr = "stroke", unit = "m", description = "damper displacement", from_equilibrium = false }}
velocity = {{ expr = "stroke_dot", unit = "m/s", description = "damper velocity", from_equilibrium = false }}
damper_force = {{ expr = "F_damper", unit = "N", description = "damper force", from_equilibrium = false }}
hysteresis = {{ expr = "damper_w", unit = "1", description = "Bouc-Wen hysteresis variable w", from_equilibrium = false }}
"""


#: The voltage-dependent law (``--voltage``): the same bench with the voltage a signal input and the
#: driver's lagged voltage u a second internal state.
_VOLTAGE_SPEC_CHANGES = {
    "the fitted Bouc-Wen law as a bench": "the fitted voltage-dependent Bouc-Wen law (Spencer et al. 1997) as a bench",
    "    F = c0 v + k0 (d - x_mean) + alpha w + f0\n": "    F = (c0 + c0_u u) v + k0 (d - x_mean) + (alpha + alpha_u u) w + f0\n"
    "#     u' = -eta (u - voltage)   (the current driver's lag; u = 0 at the start)\n",
    "differentiated from stroke).": "differentiated from stroke); voltage [V] is the recorded control voltage.",
    'description = "Bouc-Wen damper': 'description = "Voltage-dependent Bouc-Wen MR damper',
    "alpha = {{": 'c0_u = {{ value = {c0_u!r}, unit = "N s/(m V)", description = "viscous coefficient per volt of u" }}\n'
    'alpha_u = {{ value = {alpha_u!r}, unit = "N/V", description = "hysteretic force per volt of u" }}\n'
    'eta = {{ value = {eta!r}, unit = "1/s", description = "current-driver rate: u follows the voltage with time constant 1/eta" }}\n'
    "alpha = {{",
    'description = "damper displacement (compression positive, as recorded)" }}\n': 'description = "damper displacement (compression positive, as recorded)" }}\n'
    'voltage = {{ unit = "V", description = "control voltage to the damper circuit (a signal input)" }}\n',
    'force = "c0*v + k0*(d - x_mean) + alpha*w + f0"': 'force = "(c0 + c0_u*u)*v + k0*(d - x_mean) + (alpha + alpha_u*u)*w + f0"',
    '(n = 2)"\n': '(n = 2) with voltage-dependent c0 and alpha"\n'
    'states.u = {{ rate = "-eta*(u - voltage)", unit = "V", description = "lagged (effective) voltage of the current driver" }}\n',
}


def _voltage_template() -> str:
    """The spec template of the voltage-dependent law (:data:`_BOUC_WEN_SPEC` with its changes)."""
    text = _BOUC_WEN_SPEC
    for old, new in _VOLTAGE_SPEC_CHANGES.items():
        assert old in text, old
        text = text.replace(old, new, 1)
    return text + (
        'effective_voltage = {{ expr = "damper_u", unit = "V", description = '
        '"lagged voltage u", from_equilibrium = false }}\n'
    )


def write_dynamic_spec(
    path: str | Path, model: ModelFit, series: BenchData, source: str, stem: str | None = None
) -> None:
    """Write a fitted Bouc-Wen law (plain, or voltage-dependent with inputs ``stroke`` and
    ``voltage`` and states ``w``, ``u``) as a runnable bench spec: ``simulate --spec FILE --inputs
    REC`` replays it on a recorded motion and ``export-c`` exports it (its force is what the fit
    reports). The model is named after ``stem`` (default: the file's), made a valid model name."""
    assert model.dynamic is not None and series.displacement is not None
    bw = model.dynamic
    stem = re.sub(r"_+", "_", re.sub(r"[^a-z0-9_]", "_", (stem or Path(path).stem).lower()))[
        :24
    ].strip("_")
    name = stem if re.fullmatch(r"[a-z][a-z0-9_]*", stem) else "bouc_wen_damper"
    template = _voltage_template() if isinstance(bw, VoltageBoucWen) else _BOUC_WEN_SPEC
    extra = (
        {"c0_u": bw.c0_u, "alpha_u": bw.alpha_u, "eta": bw.eta}
        if isinstance(bw, VoltageBoucWen)
        else {}
    )
    Path(path).write_text(
        template.format(
            source=" ".join(source.split()),
            source_name=json.dumps(Path(source).name)[1:-1],
            name=name,
            rmse=model.rmse,
            r2=model.r2,
            c0=bw.c0,
            k0=bw.k0,
            alpha=bw.alpha,
            f0=bw.f0,
            rho=bw.rho,
            sigma=bw.sigma,
            x_mean=float(np.mean(series.displacement)),
            **extra,
        ),
        encoding="utf-8",
    )


def plot_fit(
    path: str | Path,
    result: DamperFit,
    bench: BenchData,
    series: BenchData | None = None,
    max_points: int = 6000,
) -> Path:
    """Force against velocity (like the seed's Figure 5): data, the linear and polynomial fits
    (and a constrained one); with a dynamic law, a second panel compares measured and predicted
    force over a short stretch of the time series."""

    path = Path(path)
    dyn = next((m for m in result.models if m.dynamic is not None), None)
    ncols = 2 if dyn is not None and series is not None else 1
    fig, axes = subplots(1, ncols, figsize=(6.4 * ncols, 4.6), squeeze=False)
    ax = axes[0, 0]
    step = max(1, bench.velocity.size // max_points)
    ax.plot(
        bench.velocity[::step],
        bench.force[::step],
        ".",
        ms=2,
        color="0.6",
        alpha=0.5,
        label=f"data ({bench.velocity.size} points)",
    )
    lo, hi = bench.velocity_range
    grid = np.linspace(lo, hi, 400)
    styles = ["--", "-.", "-", ":"]
    for i, m in enumerate(x for x in result.models if x.dynamic is None):
        ax.plot(
            grid,
            m.law.force(grid),
            styles[i % len(styles)],
            lw=1.8,  # type: ignore[attr-defined]
            label=f"{m.name} (RMSE {m.rmse:.0f} N, R² {m.r2:.3f})",
        )
    ax.set_xlabel("velocity v [m/s] (compression +)")
    ax.set_ylabel("damper force F [N]")
    ax.set_title(f"{Path(result.source).name}: force against velocity")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="upper left")
    if ncols == 2:
        assert series is not None and series.t is not None and dyn is not None
        ax2 = axes[0, 1]
        t = series.t
        i0 = int(np.argmax(np.abs(series.velocity)))
        n = min(t.size, round(0.3 / (t[1] - t[0])))
        a = max(0, min(i0 - n // 2, t.size - n))
        sl = slice(a, a + n)
        poly = result.primary
        ax2.plot(t[sl], series.force[sl], color="0.3", lw=1.2, label="measured")
        ax2.plot(
            t[sl],
            poly.predict(series)[sl],
            "--",
            lw=1.2,
            label=f"{poly.name} (RMSE {poly.rmse:.0f} N)",
        )
        ax2.plot(
            t[sl], dyn.predict(series)[sl], "-", lw=1.2, label=f"{dyn.name} (RMSE {dyn.rmse:.0f} N)"
        )
        ax2.set_xlabel("time t [s]")
        ax2.set_ylabel("damper force F [N]")
        ax2.set_title("memory: measured vs memoryless and dynamic law")
        ax2.grid(alpha=0.3)
        ax2.legend(fontsize=7, loc="upper left")
    return save_figure(fig, path, dpi=130)
