"""Headline metrics of one simulated run: comfort (ISO 2631-1 Wk), damper power, bump settling."""

from __future__ import annotations

import numpy as np

from halfcar_opt.engine.excitation import wheelbase
from halfcar_opt.engine.integrators import SimResult
from halfcar_opt.engine.metrics import mean_damper_power, rms, settling_time, wk_weighted_rms
from halfcar_opt.engine.model import Model
from halfcar_opt.engine.native import RunSums
from halfcar_opt.engine.roads import BumpRoad, Road

SETTLING_FRACTION = 0.05  # of the bump height, on body displacement


def headline_metrics(
    result: SimResult, model: Model, p: np.ndarray, road: Road | None, speed: float
) -> dict[str, float]:
    """Wk-weighted RMS body acceleration [m/s^2], mean damper power per port [W], bump settling time [s]."""
    out: dict[str, float] = {}
    if "body_acc" in result.outputs:
        acc = result.channel("body_acc")
        out["rms_body_acc_m_s2"] = rms(acc)
        out["wk_rms_body_acc_m_s2"] = wk_weighted_rms(result.t, acc)
    for i, port in enumerate(model.ports):
        if model.port_types[i] == "damper":
            v = model.port_kinematics(result.X, result.U, p)[2 * i + 1]
            out[f"mean_power_{port}_W"] = mean_damper_power(result.F[i], v)
    if isinstance(road, BumpRoad) and "body_disp" in result.outputs:
        t_rear = (road.bump_position + float(wheelbase(model, p))) / speed
        if t_rear < result.t[-1]:
            out["settling_time_s"] = settling_time(
                result.t,
                result.channel("body_disp"),
                t_event=t_rear,
                band=SETTLING_FRACTION * road.bump_height,
            )
    return out


def headline_from_sums(sums: RunSums, model: Model) -> list[dict[str, float]]:
    """Per run of the kernel's metrics mode: RMS body acceleration [m/s^2] and mean damper power
    per port [W], as :func:`headline_metrics` computes them from the time series.

    The Wk-weighted RMS (an FFT of the whole record) and the bump settling time (the last exit
    from a band) need the series: run :meth:`~halfcar_opt.engine.integrators.Simulator.run` for them.
    """
    acc = model.outputs.index("body_acc") if "body_acc" in model.outputs else None
    dampers = [(i, port) for i, port in enumerate(model.ports) if model.port_types[i] == "damper"]
    out = []
    for r in range(sums.sumsq.shape[0]):
        row: dict[str, float] = {}
        if acc is not None:
            row["rms_body_acc_m_s2"] = float(np.sqrt(sums.sumsq[r, acc] / sums.n))
        for i, port in dampers:
            row[f"mean_power_{port}_W"] = float(sums.power[r, i] / sums.n)
        out.append(row)
    return out


def liftoff_messages(result: SimResult, model: Model, p: np.ndarray) -> list[str]:
    """Where a bilateral tyre would have to pull: total force (static + dynamic) below zero."""
    offset = model.output_offset(p)
    messages = []
    for i, name in enumerate(result.outputs):
        if not name.startswith("tyre_force") or not model.from_equilibrium[i] or offset[i] <= 0:
            continue
        total = result.Y[i] + offset[i]
        pulling = total < 0
        if pulling.any():
            first = float(result.t[np.argmax(pulling)])
            messages.append(
                f"{name}: the tyre would lift off during {100 * pulling.mean():.1f} % of the run (first at "
                f"t = {first:.3g} s; least total force {total.min():.0f} N against a static load of "
                f"{offset[i]:.0f} N); the model's tyre is bilateral and pulls the wheel down there "
                "(physics left out: tyre_liftoff)"
            )
    return messages


def seat_metrics(
    result: SimResult, model: Model, seat: str, floor: str, weighting: str = "wk"
) -> dict[str, float]:
    """ISO 2631-1 comfort of a seat channel and its SEAT [%] against a floor input or channel.

    ``seat``: an acceleration output [m/s^2]; ``floor``: an input or output of the run, a floor
    height [m] (differentiated twice on the run's grid) unless its name ends in ``_acc``.
    Returns the weighted RMS a_w [m/s^2], VDV [m/s^1.75] and MTVV [m/s^2] of the seat and SEAT by
    RMS and by VDV (Griffin): weighted seat over weighted floor vibration.
    """
    from halfcar_opt.engine.metrics import mtvv, seat_value, vdv, weighted
    from halfcar_opt.errors import UserError

    if seat not in result.outputs:
        raise UserError(
            f"--seat {seat}:{floor}: no output {seat!r} (outputs: {', '.join(result.outputs)})"
        )
    if floor in result.outputs:
        signal = result.channel(floor)
    elif floor in model.inputs:
        signal = result.U[model.index("inputs", floor)]
    else:
        raise UserError(f"--seat {seat}:{floor}: no input or output {floor!r}")
    floor_acc = (
        signal if floor.endswith("_acc") else np.gradient(np.gradient(signal, result.t), result.t)
    )
    seat_acc = result.channel(seat)
    a_w = weighted(result.t, seat_acc, weighting)
    return {
        f"{weighting}_rms_{seat}_m_s2": rms(a_w),
        f"vdv_{seat}_m_s1.75": vdv(result.t, a_w),
        f"mtvv_{seat}_m_s2": mtvv(result.t, a_w),
        "seat_rms_percent": seat_value(result.t, floor_acc, seat_acc, weighting, "rms"),
        "seat_vdv_percent": seat_value(result.t, floor_acc, seat_acc, weighting, "vdv"),
    }
