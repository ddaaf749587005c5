"""The seed paper's study, numerics only: bump and irregular-road runs, RMS against speed, findings.

Linear damper (c = 2417.42 N s/m) against the seed's 7th-order polynomial (``paper``) on the
half-car spec.  Time histories use CVODES; the RMS sweep uses the compiled fixed-step RK4 with
all speeds in one mapped call, and is cross-checked against CVODES at one speed.  Figures and
the report are made by :mod:`halfcar_opt.paper.report`.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from halfcar_opt.engine.dampers import DamperLaw, RangeWarning, load_law
from halfcar_opt.engine.excitation import RoadExcitation, wheelbase
from halfcar_opt.engine.integrators import SimResult, Simulator
from halfcar_opt.engine.metrics import rms, settling_time, welch_psd
from halfcar_opt.engine.model import Model, load_model
from halfcar_opt.engine.roads import BumpRoad, SineRoad
from halfcar_opt.engine.scenario import IRREGULAR_DURATION, SWEEP_SPEEDS, default_duration
from halfcar_opt.engine.system import ClosedLoop

BUMP_SPEEDS = (2.5, 5.0, 7.5, 10.0)
IRREGULAR_SPEEDS = (5.0, 12.5, 20.0, 27.5)
DAMPERS = ("linear", "paper")
DT = 1e-3
RMS_WINDOW_START = 3.0
SETTLING_BAND = 0.05  # fraction of the bump height, on body displacement
PHASE_CHECK_SEED = 1
CHECK_SPEED = 12.0  # m/s, where the RK4 sweep is checked against CVODES
PSD_SPEED = 12.5  # m/s
RMS_CHANNELS = (
    "body_disp",
    "body_acc",
    "defl_front",
    "defl_rear",
    "damper_force_front",
    "damper_force_rear",
    "damper_power_front",
    "damper_power_rear",
    "pitch_acc",
)


@dataclass
class PaperStudy:
    """Every number the report states, with the runs behind the figures."""

    laws: dict[str, DamperLaw]
    bump_road: BumpRoad
    sine_road: SineRoad
    bump: dict[tuple[str, float], SimResult] = field(default_factory=dict)
    irregular: dict[tuple[str, float], SimResult] = field(default_factory=dict)
    bump_table: pd.DataFrame | None = None
    irregular_table: pd.DataFrame | None = None
    sweep_table: pd.DataFrame | None = None
    psd: dict[str, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)
    range_notes: list[str] = field(default_factory=list)
    cross_check: dict[str, float] = field(default_factory=dict)
    params: dict[str, float] = field(default_factory=dict)
    modes: list[tuple[float, float]] = field(default_factory=list)
    phase_check: dict[str, float] = field(default_factory=dict)


def _grid(duration: float) -> np.ndarray:
    return np.arange(round(duration / DT) + 1) * DT


def _collect(caught: list, notes: list[str]) -> None:
    for w in caught:
        if issubclass(w.category, RangeWarning):
            notes.append(str(w.message))


def run_study(
    progress: Callable[[str], None] = lambda _: None,
    sine: SineRoad | None = None,
    model: Model | None = None,
) -> PaperStudy:
    """Run the whole study; ``progress(label)`` is called after each task (for a progress bar)."""
    model = model or load_model("halfcar")
    p = model.params()
    laws = {name: load_law(name) for name in DAMPERS}
    study = PaperStudy(
        laws=laws,
        bump_road=BumpRoad(),
        sine_road=sine or SineRoad(),
        params=dict(zip(model.param_names, p.tolist(), strict=True)),
        modes=closed_loop_modes(model, p, laws["linear"].linear_equivalent()),
    )
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", RangeWarning)
        _bump_runs(study, model, p, progress)
        references = _irregular_runs(study, model, p, progress)
        _sweep(study, model, p, references, progress)
        _phase_check(study, model, p, progress)
    _collect(caught, study.range_notes)
    return study


def _bump_runs(
    study: PaperStudy, model: Model, p: np.ndarray, progress: Callable[[str], None]
) -> None:
    """One CVODES simulator per law on the slowest run's grid; faster runs are cut to length."""
    bump = study.bump_road
    L = float(wheelbase(model, p))
    durations = {v: default_duration(bump, v, model, p) for v in BUMP_SPEEDS}
    t = _grid(max(durations.values()))
    rows = []
    for name, law in study.laws.items():
        sim = Simulator(ClosedLoop(model, law), RoadExcitation(model, bump), t, "cvodes")
        for speed in BUMP_SPEEDS:
            r = sim.run(p, speed=speed).until(durations[speed])
            progress(f"bump {name} {speed:g} m/s")
            study.bump[(name, speed)] = r
            z = r.channel("body_disp")
            t_rear = (bump.bump_position + L) / speed
            rows.append(
                {
                    "damper": name,
                    "speed_m_s": speed,
                    "peak_body_acc_m_s2": float(np.max(np.abs(r.channel("body_acc")))),
                    "peak_body_disp_m": float(np.max(np.abs(z))),
                    "peak_damper_force_front_N": float(
                        np.max(np.abs(r.channel("damper_force_front")))
                    ),
                    "peak_defl_vel_front_m_s": float(np.max(np.abs(r.channel("defl_vel_front")))),
                    "rms_body_acc_m_s2": rms(r.channel("body_acc")),
                    "settling_time_s": settling_time(
                        r.t, z, t_event=t_rear, band=SETTLING_BAND * bump.bump_height
                    ),
                }
            )
    study.bump_table = pd.DataFrame(rows)


def _rest_start(model: Model, p: np.ndarray, excitation: RoadExcitation) -> np.ndarray:
    """At rest under the road heights at t = 0 (the rear tyre of the sine road does not start at 0)."""
    return model.rest_state(p, excitation.values(np.zeros(1), 1.0, p)[:, 0])


def _irregular_runs(
    study: PaperStudy, model: Model, p: np.ndarray, progress: Callable[[str], None]
) -> dict[str, Simulator]:
    """CVODES runs at the seed's four speeds; returns the simulators (reused for the cross-check)."""
    t = _grid(IRREGULAR_DURATION)
    window = t >= RMS_WINDOW_START
    excitation = RoadExcitation(model, study.sine_road)
    x0 = _rest_start(model, p, excitation)
    rows, sims = [], {}
    for name, law in study.laws.items():
        sims[name] = Simulator(ClosedLoop(model, law), excitation, t, "cvodes")
        for speed in IRREGULAR_SPEEDS:
            r = sims[name].run(p, speed=speed, x0=x0)
            progress(f"irregular {name} {speed:g} m/s")
            study.irregular[(name, speed)] = r
            rows.append(
                {
                    "damper": name,
                    "speed_m_s": speed,
                    **{f"rms_{c}": rms(r.channel(c)[window]) for c in RMS_CHANNELS},
                }
            )
    study.irregular_table = pd.DataFrame(rows)
    for name in study.laws:
        r = study.irregular[(name, PSD_SPEED)]
        study.psd[name] = welch_psd(r.t[window], r.channel("body_acc")[window])
    return sims


def _sweep(
    study: PaperStudy,
    model: Model,
    p: np.ndarray,
    references: dict[str, Simulator],
    progress: Callable[[str], None],
) -> None:
    """RMS against speed with compiled RK4, all speeds in one mapped call, checked against CVODES."""
    t = _grid(IRREGULAR_DURATION)
    window = t >= RMS_WINDOW_START
    excitation = RoadExcitation(model, study.sine_road)
    x0 = _rest_start(model, p, excitation)
    rows = []
    for name, law in study.laws.items():
        sim = Simulator(ClosedLoop(model, law), excitation, t, "rk4")
        runs = sim.run_many(p, list(SWEEP_SPEEDS), x0=x0)
        for speed, r in zip(SWEEP_SPEEDS, runs, strict=True):
            rows.append(
                {
                    "damper": name,
                    "speed_m_s": speed,
                    **{f"rms_{c}": rms(r.channel(c)[window]) for c in RMS_CHANNELS},
                }
            )
        ref = references[name].run(p, speed=CHECK_SPEED, x0=x0)
        fixed = runs[SWEEP_SPEEDS.index(CHECK_SPEED)]
        study.cross_check[name] = abs(
            rms(fixed.channel("body_acc")[window]) / rms(ref.channel("body_acc")[window]) - 1
        )
        progress(f"RMS sweep {name} ({len(SWEEP_SPEEDS)} speeds, rk4)")
    study.sweep_table = pd.DataFrame(rows)


def _phase_check(
    study: PaperStudy, model: Model, p: np.ndarray, progress: Callable[[str], None]
) -> None:
    """How much the unknown phases matter: the polynomial-damper sweep again with seeded random phases.

    (For the linear damper the steady RMS does not depend on the phases: the response is a sum of
    sinusoids at distinct frequencies.)
    """
    t = _grid(IRREGULAR_DURATION)
    window = t >= RMS_WINDOW_START
    sine = study.sine_road
    other = SineRoad(
        np.random.default_rng(PHASE_CHECK_SEED).uniform(0, 2 * np.pi, len(sine.phases))
    )
    excitation = RoadExcitation(model, other)
    sim = Simulator(ClosedLoop(model, study.laws["paper"]), excitation, t, "rk4")
    runs = sim.run_many(p, list(SWEEP_SPEEDS), x0=_rest_start(model, p, excitation))
    disp = np.array([rms(r.channel("body_disp")[window]) for r in runs])
    base = study.sweep_table[study.sweep_table.damper == "paper"].rms_body_disp.to_numpy()
    study.phase_check = {
        "seed": PHASE_CHECK_SEED,
        "resonance_speed": SWEEP_SPEEDS[int(np.argmax(disp))],
        "max_rms_disp_change_pct": float(100 * np.max(np.abs(disp / base - 1))),
    }
    progress("phase check (random phases, polynomial damper)")


def closed_loop_modes(model: Model, p: np.ndarray, c: float) -> list[tuple[float, float]]:
    """(natural frequency [Hz], damping ratio) of the linearisation with F = c v at every damper port."""
    lin = model.linearize(p)
    gain = np.zeros((model.nf, 2 * model.nf))
    for i, kind in enumerate(model.port_types):
        gain[i, 2 * i + 1] = c if kind == "damper" else 0.0
    eig = np.linalg.eigvals(lin["A"] + lin["B_F"] @ gain @ lin["P"])
    modes = {(round(abs(e), 9), round(-e.real / abs(e), 9)) for e in eig if e.imag > 0}
    return sorted((float(w / (2 * np.pi)), float(z)) for w, z in modes)


def resonance_speed(sweep: pd.DataFrame, damper: str, channel: str = "rms_body_disp") -> float:
    """Speed [m/s] of the largest RMS of ``channel`` in the sweep for ``damper``."""
    rows = sweep[sweep.damper == damper]
    return float(rows.speed_m_s.iloc[int(np.argmax(rows[channel].to_numpy()))])


def percent_difference(sweep: pd.DataFrame, channel: str, speed: float) -> float:
    """(paper - linear) / linear of ``channel`` at ``speed`` [%]."""
    lin = sweep[(sweep.damper == "linear") & (sweep.speed_m_s == speed)][channel].iloc[0]
    pap = sweep[(sweep.damper == "paper") & (sweep.speed_m_s == speed)][channel].iloc[0]
    return float(100 * (pap - lin) / lin)
