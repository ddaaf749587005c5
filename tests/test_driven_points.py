"""Driven points (issue 11 §2): two-point elements that end at a prescribed input motion.

References: the seat's transmissibility written by hand (and a SciPy integration of its
equation), and the damper rig's load-cell frequency response with the rod compliance in series.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from derive.errors import SpecError
from derive.spec import load_spec
from halfcar_opt.engine.dampers import LinearDamper
from halfcar_opt.engine.excitation import SampledExcitation
from halfcar_opt.engine.integrators import Simulator
from halfcar_opt.engine.model import load_model
from halfcar_opt.engine.system import ClosedLoop


def _model(name: str):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return load_model(name)


def _amplitude_phase(t: np.ndarray, y: np.ndarray, f: float) -> complex:
    """Complex amplitude of the f [Hz] component of y over whole periods (least squares)."""
    w = 2 * np.pi * f
    basis = np.stack([np.cos(w * t), np.sin(w * t), np.ones_like(t)], axis=1)
    a, b, _ = np.linalg.lstsq(basis, y, rcond=None)[0]
    return complex(a, -b)


def test_rate_of_a_driven_point_becomes_an_input():
    seat = _model("seat")
    assert seat.inputs == ["floor", "floor_dot"]
    assert _model("damper_rig").inputs == ["stroke", "stroke_dot"]


@pytest.mark.parametrize("f", [1.0, 2.9, 8.0])
def test_seat_transmissibility_matches_the_analytic_one(f):
    seat = _model("seat")
    p = seat.param_defaults
    m, k, c = (p[seat.param_names.index(n)] for n in ("m", "k", "c"))
    periods = 12
    t = np.linspace(0, periods / f + 8.0, 40001)
    floor = 1e-3 * np.sin(2 * np.pi * f * t)
    sim = Simulator(
        ClosedLoop(seat, None),
        SampledExcitation(
            seat, t, {"floor": floor, "floor_dot": 2e-3 * np.pi * f * np.cos(2 * np.pi * f * t)}
        ),
        t,
        "cvodes",
        rtol=1e-10,
        atol=1e-13,
    )
    z = sim.run(p).channel("seat_disp")
    steady = t > 8.0
    ratio = _amplitude_phase(t[steady], z[steady], f) / _amplitude_phase(
        t[steady], floor[steady], f
    )
    w = 2 * np.pi * f
    ref = (k + 1j * c * w) / (k - m * w**2 + 1j * c * w)
    # the floor samples are linearly interpolated: an O(h^2) error, 1.2e-5 at 8 Hz on this grid
    assert abs(ratio - ref) < 3e-5 * abs(ref)


def test_seat_matches_scipy_on_a_recorded_floor_whose_rate_is_differentiated():
    """A record without floor_dot: the rate comes from differentiating the floor motion."""
    seat = _model("seat")
    p = seat.param_defaults
    m, k, c, g = (p[seat.param_names.index(n)] for n in ("m", "k", "c", "g"))
    t = np.arange(0, 2.0, 1e-3)
    floor = 0.01 * np.sin(2 * np.pi * 1.5 * t) * (1 - np.exp(-3 * t))
    exc = SampledExcitation(seat, t, {"floor": floor})
    run = Simulator(ClosedLoop(seat, None), exc, t, "rk4", substeps=4, compile_c=False).run(p)
    floor_dot = np.gradient(floor, t)

    def rhs(s, x):
        w, wd = np.interp(s, t, floor), np.interp(s, t, floor_dot)
        return [x[1], (-m * g + k * (w - x[0]) + c * (wd - x[1])) / m]

    ref = solve_ivp(
        rhs, (0, t[-1]), [-m * g / k, 0.0], t_eval=t, rtol=1e-10, atol=1e-13, max_step=1e-3
    )
    np.testing.assert_allclose(run.channel("seat_disp"), ref.y[0] + m * g / k, atol=2e-8)


@pytest.mark.parametrize("f", [2.0, 60.0, 400.0])
def test_damper_rig_load_cell_sees_the_rod_compliance_in_series(f):
    rig = _model("damper_rig")
    p = rig.param_defaults
    m_t, k_r = (p[rig.param_names.index(n)] for n in ("m_t", "k_r"))
    c = 2.0e4
    w = 2 * np.pi * f
    t = np.linspace(0, 30 / f, 30 * 200 + 1)
    stroke = 1e-3 * np.sin(w * t)
    exc = SampledExcitation(rig, t, {"stroke": stroke, "stroke_dot": 1e-3 * w * np.cos(w * t)})
    run = Simulator(ClosedLoop(rig, LinearDamper(c)), exc, t, "cvodes", rtol=1e-10, atol=1e-14).run(
        p
    )
    late = t > 10 / f
    ratio = _amplitude_phase(t[late], run.channel("load_cell")[late], f) / _amplitude_phase(
        t[late], stroke[late], f
    )
    ref = k_r * c * 1j * w / (k_r - m_t * w**2 + c * 1j * w)
    assert abs(ratio - ref) < 1e-4 * abs(ref)
    # a stiff rod (low f) passes the damper force through; a compliant one (high f) does not
    if f == 2.0:
        assert abs(ratio) == pytest.approx(c * w, rel=5e-3)


def test_element_between_two_prescribed_ends_is_refused(tmp_path: Path):
    text = (Path(__file__).resolve().parents[1] / "derive" / "specs" / "seat.toml").read_text()
    text = text.replace(
        'top = "z"\nbottom = "floor"\nforce = "c*v"',
        'top = "ground"\nbottom = "floor"\nforce = "c*v"',
    )
    path = tmp_path / "seat.toml"
    path.write_text(text)
    with pytest.raises(SpecError, match=r"\[elements.cushion_damper\] both ends .* are prescribed"):
        load_spec(path)


def test_fit_model_recovers_the_cushion_from_seat_acceleration_on_a_recorded_floor():
    from scipy.signal import butter, lfilter

    from halfcar_opt.engine.estimation import Estimator, FitOptions
    from halfcar_opt.engine.recording import Recording

    seat = _model("seat")
    t = np.arange(0, 5.0, 2e-3)
    rng = np.random.default_rng(3)
    floor = 0.05 * lfilter(*butter(2, 10 / 250), rng.normal(size=t.size))
    truth = {"k": 30000.0, "c": 700.0}
    sim = Simulator(
        ClosedLoop(seat, None),
        SampledExcitation(seat, t, {"floor": floor}),
        t,
        "cvodes",
        rtol=1e-10,
        atol=1e-12,
    )
    acc = sim.run(seat.params(truth)).channel("seat_acc")
    rec = Recording(
        t, {"floor": floor, "seat_acc": acc + 0.01 * acc.std() * rng.normal(size=t.size)}
    )
    est = Estimator(ClosedLoop(seat, None), ["seat_acc"], list(truth), FitOptions(substeps=2))
    result = est.fit(rec, (0, t.size), p=seat.params(k=25000.0, c=550.0))
    z = (result.values - np.array(list(truth.values()))) / result.stderr
    assert np.all(np.abs(z) < 2), z


def test_fit_model_recovers_rod_compliance_and_top_mass_from_the_load_cell():
    """The rig's series compliance and upper-eye mass from the load-cell force, a linear damper of
    known coefficient driven by a band-limited random stroke (0.5 % noise)."""
    from scipy.signal import butter, lfilter

    from halfcar_opt.engine.estimation import Estimator, FitOptions
    from halfcar_opt.engine.recording import Recording

    rig = _model("damper_rig")
    t = np.arange(0, 0.5, 2e-4)
    rng = np.random.default_rng(11)
    stroke = 2e-3 * lfilter(*butter(2, 400 / 2500), rng.normal(size=t.size))
    law = LinearDamper(2.0e4)
    truth = {"k_r": 3.0e6, "m_t": 1.5}
    signals = {"stroke": stroke, "stroke_dot": np.gradient(stroke, t)}
    sim = Simulator(
        ClosedLoop(rig, law),
        SampledExcitation(rig, t, signals),
        t,
        "cvodes",
        rtol=1e-10,
        atol=1e-14,
    )
    force = sim.run(rig.params(truth)).channel("load_cell")
    rec = Recording(
        t, {**signals, "load_cell": force + 0.005 * force.std() * rng.normal(size=t.size)}
    )
    est = Estimator(ClosedLoop(rig, law), ["load_cell"], list(truth), FitOptions(substeps=6))
    result = est.fit(rec, (0, t.size), p=rig.params(k_r=5.0e6, m_t=2.0))
    z = (result.values - np.array(list(truth.values()))) / result.stderr
    assert np.all(np.abs(z) < 2), (result.values, z)
