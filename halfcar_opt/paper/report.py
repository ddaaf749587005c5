"""Figures, CSV tables and ``report.md`` of the seed study (:mod:`halfcar_opt.paper.study`)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from halfcar_opt.engine.model import load_model
from halfcar_opt.engine.scenario import IRREGULAR_DURATION, SWEEP_SPEEDS
from halfcar_opt.paper.study import (
    BUMP_SPEEDS,
    CHECK_SPEED,
    IRREGULAR_SPEEDS,
    PSD_SPEED,
    RMS_WINDOW_START,
    SETTLING_BAND,
    PaperStudy,
    percent_difference,
    resonance_speed,
)
from halfcar_opt.plots.damper import plot_laws
from halfcar_opt.plots.figures import save_figure, subplots
from halfcar_opt.plots.road import plot_roads
from halfcar_opt.results import write_csv

STYLE = {"linear": {"color": "C0", "ls": "-"}, "paper": {"color": "C3", "ls": "--"}}
LABEL = {"linear": "linear (c = 2417 N s/m)", "paper": "polynomial (seed Table 2)"}


def _time_grid_figure(
    study: PaperStudy,
    runs: dict,
    speeds: tuple[float, ...],
    channels: list[tuple[str, str]],
    title: str,
    path: Path,
) -> Path:
    fig, axes = subplots(
        len(channels),
        len(speeds),
        figsize=(3.2 * len(speeds), 2.3 * len(channels)),
        sharex="col",
        squeeze=False,
    )
    for j, speed in enumerate(speeds):
        for i, (ch, label) in enumerate(channels):
            ax = axes[i, j]
            for name in study.laws:
                r = runs[(name, speed)]
                ax.plot(r.t, r.channel(ch), lw=1.1, label=LABEL[name], **STYLE[name])
            ax.grid(alpha=0.3)
            if j == 0:
                ax.set_ylabel(label, fontsize=8)
            if i == 0:
                ax.set_title(f"{speed:g} m/s", fontsize=9)
            if i == len(channels) - 1:
                ax.set_xlabel("t [s]")
    axes[0, 0].legend(fontsize=7)
    fig.suptitle(title, fontsize=10)
    return save_figure(fig, path)


def write_figures(study: PaperStudy, out: Path) -> dict[str, Path]:
    """Every PNG of the study into ``out``."""
    figs = {
        "damper_laws": plot_laws(list(study.laws.values()), out / "damper_laws.png", v_max=1.0),
        # the seed's Fig. 4: both road profiles against distance
        "roads": plot_roads(
            [study.bump_road, study.sine_road], out / "road_profiles.png", x_max=20.0
        ),
    }
    bump_ch = [
        ("body_acc", "body acc [m/s²]"),
        ("body_disp", "body disp [m]"),
        ("damper_force_front", "front damper force [N]"),
    ]
    figs["bump"] = _time_grid_figure(
        study,
        study.bump,
        BUMP_SPEEDS,
        bump_ch,
        f"Bump (Eq. 8, {study.bump_road.bump_height:g} m high, "
        f"{study.bump_road.bump_width:g} m wide): linear vs polynomial damper",
        out / "bump_time_histories.png",
    )
    figs["irregular"] = _time_grid_figure(
        study,
        study.irregular,
        IRREGULAR_SPEEDS,
        bump_ch,
        "Irregular sinusoidal road (Eq. 9): linear vs polynomial damper",
        out / "irregular_time_histories.png",
    )
    sweep = study.sweep_table
    panels = [
        ("rms_body_disp", "body displacement [m]"),
        ("rms_body_acc", "body acceleration [m/s²]"),
        ("rms_defl_front", "front suspension deflection [m]"),
        ("rms_damper_force_front", "front damper force [N]"),
        ("rms_damper_power_front", "front damper power [W]"),
    ]
    fig, axes = subplots(1, len(panels), figsize=(3.3 * len(panels), 3.2))
    for ax, (col, label) in zip(axes, panels, strict=True):
        for name in study.laws:
            rows = sweep[sweep.damper == name]
            ax.plot(rows.speed_m_s, rows[col], marker="o", ms=3, label=LABEL[name], **STYLE[name])
        ax.set_xlabel("speed [m/s]")
        ax.set_title(f"RMS {label}", fontsize=8)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    figs["rms"] = save_figure(fig, out / "rms_vs_speed.png")
    fig, ax = subplots(figsize=(6, 3.6))
    for name, (f, pxx) in study.psd.items():
        ax.semilogy(f, pxx, label=LABEL[name], **STYLE[name])
    ax.set_xlim(0, 30)
    ax.set_xlabel("frequency [Hz]")
    ax.set_ylabel("PSD of body acc [(m/s²)²/Hz]")
    ax.set_title(f"Body acceleration PSD, irregular road at {PSD_SPEED:g} m/s", fontsize=9)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    figs["psd"] = save_figure(fig, out / "psd_body_acc.png")
    return figs


#: CSV header names and units of the tables' columns whose names carry a unit suffix; ``rms_<channel>``
#: columns take the channel's unit.
TABLE_COLUMNS = {
    "damper": ("damper", None),
    "speed_m_s": ("speed", "m/s"),
    "peak_body_acc_m_s2": ("peak_body_acc", "m/s^2"),
    "peak_body_disp_m": ("peak_body_disp", "m"),
    "peak_damper_force_front_N": ("peak_damper_force_front", "N"),
    "peak_defl_vel_front_m_s": ("peak_defl_vel_front", "m/s"),
    "rms_body_acc_m_s2": ("rms_body_acc", "m/s^2"),
    "settling_time_s": ("settling_time", "s"),
}


def write_tables(study: PaperStudy, out: Path) -> dict[str, Path]:
    """CSV tables (bump summary, irregular summary, RMS sweep)."""
    paths = {
        "bump": out / "bump_summary.csv",
        "irregular": out / "irregular_summary.csv",
        "rms": out / "rms_vs_speed.csv",
    }
    model = load_model("halfcar")
    channel_units = dict(zip(model.outputs, model.output_units, strict=True))
    for key, table in (
        ("bump", study.bump_table),
        ("irregular", study.irregular_table),
        ("rms", study.sweep_table),
    ):
        names = {c: TABLE_COLUMNS.get(c, (c, None))[0] for c in table.columns}
        units = {
            names[c]: TABLE_COLUMNS[c][1]
            if c in TABLE_COLUMNS
            else channel_units[c.removeprefix("rms_")]
            for c in table.columns
        }
        write_csv(paths[key], table.rename(columns=names), units, float_format="%.6g")
    return paths


SEED_RESONANCE = 12.5  # m/s, the seed's claim


def quantities(study: PaperStudy) -> dict[str, float]:
    """Numbers the report's prose quotes, computed from the study's laws and roads."""
    sine, bump, paper = study.sine_road, study.bump_road, study.laws["paper"]
    k = int(np.argmin(sine.frequencies))
    hi = paper.velocity_range[1]
    roots = np.roots(paper.coefficients)
    positive = sorted(r.real for r in roots if abs(r.imag) < 1e-9 and r.real > hi)
    return {
        "n0": float(sine.frequencies[k]),
        "A0_mm": 1e3 * float(sine.amplitudes[k]),
        "slope0": paper.linear_equivalent(),
        "c_linear": study.laws["linear"].linear_equivalent(),
        "v_hi": hi,
        "F_hi": float(paper.force(hi)),
        "v_negative": positive[0] if positive else float("nan"),
        "bump_h": bump.bump_height,
        "bump_w": bump.bump_width,
        "bump_x": bump.bump_position,
    }


def _fmt(x: float, digits: int = 3) -> str:
    return "n/a" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.{digits}g}"


def findings(study: PaperStudy) -> dict[str, float]:
    """The headline numbers of the report."""
    sweep = study.sweep_table
    res_lin = resonance_speed(sweep, "linear")
    res_pap = resonance_speed(sweep, "paper")
    res_acc = resonance_speed(sweep, "linear", "rms_body_acc")
    bt = study.bump_table
    settle = {(r.damper, r.speed_m_s): r.settling_time_s for r in bt.itertuples()}
    faster = [s for s in BUMP_SPEEDS if settle[("paper", s)] < settle[("linear", s)]]
    return {
        "resonance_speed_linear": res_lin,
        "resonance_speed_paper": res_pap,
        "resonance_speed_acc_linear": res_acc,
        "disp_diff_at_resonance_pct": percent_difference(sweep, "rms_body_disp", res_lin),
        "acc_diff_at_resonance_pct": percent_difference(sweep, "rms_body_acc", res_lin),
        "disp_diff_at_12_pct": percent_difference(sweep, "rms_body_disp", 12.0),
        "acc_diff_at_30_pct": percent_difference(sweep, "rms_body_acc", 30.0),
        "bump_faster_decay_count": len(faster),
    }


def write_report(study: PaperStudy, out: Path, seconds: float) -> Path:
    """``report.md``: the findings in numbers next to the seed's claims."""
    f = findings(study)
    q = quantities(study)
    bt = study.bump_table
    lines = [
        "# Seed study reproduced: linear vs 7th-order polynomial damper on the half-car",
        "",
        f"Made by `python -m halfcar_opt paper` in {seconds:.1f} s. Model: `derive/specs/halfcar.toml` "
        "(equations in `generated/halfcar/equations.md`), parameters of the seed's Table 1; "
        f"pitch inertia I = {study.params['I']:g} kg m² is **our assumption** (M l_1 l_2; the seed gives none).",
        "",
        "## Findings next to the seed's claims",
        "",
        "| seed's claim | ours | agrees? |",
        "|---|---|---|",
        f"| resonance at {SEED_RESONANCE:g} m/s on the irregular road | RMS body displacement peaks at "
        f"{f['resonance_speed_linear']:g} m/s (linear) and {f['resonance_speed_paper']:g} m/s (polynomial); "
        f"RMS body acceleration peaks at {f['resonance_speed_acc_linear']:g} m/s (linear) | "
        + (
            "yes |"
            if abs(f["resonance_speed_linear"] - SEED_RESONANCE) <= 1.5
            else f"no: a 1 m/s sweep peaks at {f['resonance_speed_linear']:g} m/s; {SEED_RESONANCE:g} m/s is the nearest of the "
            "seed's four speeds (explained below) |"
        ),
        f"| the nonlinear damper gives lower RMS body displacement at resonance | "
        f"{f['disp_diff_at_resonance_pct']:+.1f} % (polynomial vs linear at {f['resonance_speed_linear']:g} m/s); "
        f"RMS body acceleration {f['acc_diff_at_resonance_pct']:+.1f} % | "
        f"{'yes' if f['disp_diff_at_resonance_pct'] < 0 else 'no'} |",
        f"| faster decay after the bump with the nonlinear damper | settling of body displacement "
        f"into ±{SETTLING_BAND:g}×bump height is faster at {f['bump_faster_decay_count']} of "
        f"{len(BUMP_SPEEDS)} speeds (table below) | "
        f"{'yes' if f['bump_faster_decay_count'] == len(BUMP_SPEEDS) else 'partly' if f['bump_faster_decay_count'] else 'no'} |",
        "",
        "Where the resonance comes from: linearised with the linear damper, the half-car's modes are "
        + ", ".join(f"{fn:.2f} Hz (ζ = {z:.2f})" for fn, z in study.modes)
        + f". The road's longest component, {q['n0']:g} cycles/m with {q['A0_mm']:g} mm amplitude, meets the "
        "body modes at "
        + " and ".join(f"{fn / q['n0']:.1f} m/s" for fn, _ in study.modes[:2])
        + ": the peak of our sweep. Of the seed's irregular-road speeds ("
        + ", ".join(f"{v:g}" for v in IRREGULAR_SPEEDS)
        + f" m/s), {SEED_RESONANCE:g} m/s is the one nearest "
        "to it, which is what the seed reports; a 1 m/s sweep puts it higher.",
        "",
        f"Why the polynomial damps the resonance harder: its slope at v = 0 is a_7 = {q['slope0']:.0f} N s/m, "
        f"{100 * (q['slope0'] / q['c_linear'] - 1):.0f} % above the linear {q['c_linear']:.0f} N s/m, and at resonance the deflection velocities stay small (well inside its "
        "valid range), where the polynomial acts as a stiffer linear damper. At high speed the "
        f"polynomial's force saturates near {q['F_hi'] / 1e3:.2g} kN (|v| ≈ {q['v_hi']:g} m/s), which is why its "
        "body acceleration "
        f"is {f['acc_diff_at_30_pct']:+.1f} % against the linear damper at 30 m/s.",
        "",
        f"## Bump (Eq. 8: {q['bump_h']:g} m high, {q['bump_w']:g} m wide, centred at {q['bump_x']:g} m)",
        "",
        "| speed [m/s] | damper | peak body acc [m/s²] | peak body disp [mm] | peak front damper force [N] | "
        "peak |v| [m/s] | settling [s] |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in bt.itertuples():
        lines.append(
            f"| {r.speed_m_s:g} | {r.damper} | {r.peak_body_acc_m_s2:.3f} | {1e3 * r.peak_body_disp_m:.2f} | "
            f"{r.peak_damper_force_front_N:.0f} | {r.peak_defl_vel_front_m_s:.3f} | {_fmt(r.settling_time_s)} |"
        )
    lines += [
        "",
        f"Settling time: from the moment the rear wheel is over the bump centre until the body displacement "
        f"stays within ±{SETTLING_BAND * 1e3 * q['bump_h']:.1f} mm ({SETTLING_BAND:g} × the bump height).",
        "",
        "## Irregular road (Eq. 9) and RMS against speed",
        "",
        "Both road profiles against distance, as the seed's Fig. 4: `road_profiles.png` (bump of Eq. 8, "
        "irregular sinusoid of Eq. 9 with φ_i = 0, 0-20 m).",
        "",
        f"Runs of {IRREGULAR_DURATION:g} s from rest under the road heights at t = 0; RMS over "
        f"t ≥ {RMS_WINDOW_START:g} s (the start-up transient excluded). Sweep: {len(SWEEP_SPEEDS)} speeds from {SWEEP_SPEEDS[0]:g} to {SWEEP_SPEEDS[-1]:g} m/s, "
        f"compiled RK4 at 1 ms; its RMS body acceleration at {CHECK_SPEED:g} m/s differs from CVODES (rtol 1e-8) by "
        + ", ".join(f"{100 * v:.2g} % ({k})" for k, v in study.cross_check.items())
        + ".",
        "",
        "| speed [m/s] | damper | RMS body disp [mm] | RMS body acc [m/s²] | RMS front defl [mm] | "
        "RMS front damper force [N] | RMS front damper power [W] |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in study.irregular_table.itertuples():
        lines.append(
            f"| {r.speed_m_s:g} | {r.damper} | {1e3 * r.rms_body_disp:.3f} | {r.rms_body_acc:.3f} | "
            f"{1e3 * r.rms_defl_front:.3f} | {r.rms_damper_force_front:.1f} | {r.rms_damper_power_front:.2f} |"
        )
    lines += [
        "",
        "## Where ours differ from the seed, and why",
        "",
        "- **Pitch inertia.** The seed gives no I; we assume I = M l_1 l_2 (dynamic index 1), which decouples "
        "front and rear body motion. Another I moves the pitch mode and changes the body acceleration above the "
        "axles (try `--param I=...` with `simulate`).",
        "- **Road phases.** Eq. (9) gives no phases; we use φ_i = 0 (set others with `--phases`). Measured: "
        f"with seeded random phases (seed {study.phase_check['seed']}) the polynomial damper's RMS body "
        f"displacement changes by up to {study.phase_check['max_rms_disp_change_pct']:.2f} % over the sweep "
        f"and its peak is at {study.phase_check['resonance_speed']:g} m/s. With the linear damper the RMS "
        "cannot depend on the phases (superposition of distinct frequencies).",
        "- **Spatial frequencies.** The seed writes the f_i of Eq. (9) in Hz, but w is a function of distance; "
        f"we read them as cycles/m, so the body modes ({study.modes[0][0]:.2f} and {study.modes[1][0]:.2f} Hz) "
        f"are excited by the {q['n0']:g} cycles/m component near {study.modes[0][0] / q['n0']:.1f}-"
        f"{study.modes[1][0] / q['n0']:.1f} m/s. Read as temporal Hz, the {q['n0']:g} Hz component could excite "
        f"nothing near {SEED_RESONANCE:g} m/s.",
        f"- **The polynomial's range.** The seed's polynomial is only valid to |v| ≈ {q['v_hi']:g} m/s (it peaks "
        f"there and damps negatively beyond {q['v_negative']:.2f} m/s). Outside we continue it linearly with its end slope, and every run "
        "that left the range says so:",
        "",
    ]
    lines += [f"  - {note}" for note in study.range_notes] or ["  - no run left the valid range."]
    lines += [
        "",
        "- **Equations.** The derived equations follow the Lagrangian and our sign conventions, not the "
        "seed's printed Eqs. (1)-(4), which contain three typos (see `generated/halfcar/equations.md`).",
        "",
        "## Files",
        "",
        "`road_profiles.png` (Fig. 4), `damper_laws.png`, `bump_time_histories.png`, `irregular_time_histories.png`, `rms_vs_speed.png`, "
        "`psd_body_acc.png`, `bump_summary.csv`, `irregular_summary.csv`, `rms_vs_speed.csv`.",
        "",
    ]
    path = out / "report.md"
    path.write_text("\n".join(lines), encoding="utf-8")
    return path
