"""Headline metrics of one simulated run: comfort (ISO 2631-1 Wk), damper power, bump settling."""

from __future__ import annotations

import numpy as np

from halfcar_opt.engine.excitation import wheelbase
from halfcar_opt.engine.integrators import SimResult
from halfcar_opt.engine.metrics import mean_damper_power, rms, settling_time, wk_weighted_rms
from halfcar_opt.engine.model import Model
from halfcar_opt.engine.roads import BumpRoad, Road

SETTLING_FRACTION = 0.05  # of the bump height, on body displacement


def headline_metrics(result: SimResult, model: Model, p: np.ndarray, road: Road | None, speed: float) -> dict[str, float]:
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
            out["settling_time_s"] = settling_time(result.t, result.channel("body_disp"), t_event=t_rear,
                                                   band=SETTLING_FRACTION * road.bump_height)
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
                "(physics left out: tyre_liftoff)")
    return messages
