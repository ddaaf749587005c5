"""RMS against forward speed for any spec (``study speed``), as the seed paper's Figs. 10-11.

Each damper law runs the road at every speed with the engine's compiled fixed-step RK4
(:meth:`~halfcar_opt.engine.integrators.Simulator.run_many`), starting at rest on the road's
heights at t = 0 (no step at the start); the RMS of each channel is taken over
``t >= window_start`` (the start transient left out, 3 s as the paper study).  Channels default
to the comfort and ride channels the spec has: ``body_acc``, ``body_disp``, ``pitch_acc``,
``roll_acc``, every ``defl*`` (not ``defl_vel*``) and every ``tyre_force*`` output.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd

from halfcar_opt.engine.dampers import DamperLaw
from halfcar_opt.engine.excitation import RoadExcitation
from halfcar_opt.engine.integrators import Simulator
from halfcar_opt.engine.metrics import rms
from halfcar_opt.engine.model import Model
from halfcar_opt.engine.progress import bar
from halfcar_opt.engine.roads import Road
from halfcar_opt.engine.system import ClosedLoop
from halfcar_opt.errors import UserError

#: Default RMS window start [s], run length [s] and output step [s] (the paper study's).
WINDOW_START = 3.0
DURATION = 13.0
DT = 1e-3


def default_channels(model: Model) -> list[str]:
    """The ride channels of ``model`` (see the module docstring), in output order."""
    named = {"body_acc", "body_disp", "pitch_acc", "roll_acc"}
    return [
        n
        for n in model.outputs
        if n in named
        or (n.startswith("defl") and not n.startswith("defl_vel"))
        or n.startswith("tyre_force")
    ]


@dataclass(frozen=True)
class SpeedSweep:
    """Dampers x speeds [m/s] on one road, RK4 step ``dt`` [s], RMS over [window_start, duration]."""

    speeds: tuple[float, ...]
    channels: tuple[str, ...]
    duration: float = DURATION
    window_start: float = WINDOW_START
    dt: float = DT

    def __post_init__(self) -> None:
        if not self.speeds or not all(math.isfinite(v) and v > 0 for v in self.speeds):
            raise UserError(f"--speeds: expected speeds > 0 m/s, got {list(self.speeds)}")
        for label, value in (("--duration", self.duration), ("--dt", self.dt)):
            if not (math.isfinite(value) and value > 0):
                raise UserError(f"{label} must be a finite number > 0 s, got {value}")
        if not 0 <= self.window_start < self.duration - self.dt:
            raise UserError(
                f"--window-start {self.window_start} s must be >= 0 and leave at least "
                f"two samples before the end of the run ({self.duration} s)"
            )

    def check_channels(self, model: Model) -> None:
        """Every channel is an output of ``model`` (clear error otherwise)."""
        missing = [c for c in self.channels if c not in model.outputs]
        if missing:
            raise UserError(
                f"model '{model.name}' has no output(s) {missing} "
                f"(outputs: {', '.join(model.outputs)})"
            )


def run_speed_sweep(
    model: Model,
    p: np.ndarray,
    road: Road,
    laws: Sequence[DamperLaw],
    sweep: SpeedSweep,
    progress: bool = True,
) -> pd.DataFrame:
    """One row per (damper, speed): ``damper``, ``speed_m_s``, ``rms_<channel>`` for each channel."""
    sweep.check_channels(model)
    t = np.arange(round(sweep.duration / sweep.dt) + 1) * sweep.dt
    window = t >= sweep.window_start
    excitation = RoadExcitation(model, road, p)  # p: the track width of a second ISO track
    rows = []
    runs = bar(len(laws) * len(sweep.speeds), "study speed", "run", enabled=progress)
    for law in laws:
        sim = Simulator(ClosedLoop(model, law), excitation, t, "rk4")
        for speed in sweep.speeds:
            x0 = model.rest_state(p, excitation.values(np.zeros(1), speed, p)[:, 0])
            r = sim.run(p, speed=speed, x0=x0)
            rows.append(
                {
                    "damper": law.name,
                    "speed_m_s": float(speed),
                    **{f"rms_{c}": rms(r.channel(c)[window]) for c in sweep.channels},
                }
            )
            runs.update(1)
    runs.close()
    return pd.DataFrame(rows)


def peak_speeds(df: pd.DataFrame, channels: Sequence[str]) -> pd.DataFrame:
    """Per damper and channel: the speed [m/s] of the largest RMS and that RMS."""
    rows = []
    for damper, g in df.groupby("damper", sort=False):
        for c in channels:
            k = g[f"rms_{c}"].idxmax()
            rows.append(
                {
                    "damper": damper,
                    "channel": c,
                    "peak_speed_m_s": g.loc[k, "speed_m_s"],
                    "peak_rms": g.loc[k, f"rms_{c}"],
                }
            )
    return pd.DataFrame(rows)
