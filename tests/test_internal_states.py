"""Internal states of elements (issue 11 §3): a Maxwell top mount and a voltage-dependent
Bouc-Wen MR damper in ``qcar_maxwell_boucwen``.

References: the linear model's frequency response written by hand (the Maxwell element's complex
stiffness k_m c_m jw / (k_m + c_m jw) in parallel with the spring), and a SciPy integration of the
hand-written six-state equations with the Bouc-Wen damper driven by a coil voltage.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from derive.errors import SpecError
from derive.spec import load_spec
from halfcar_opt.engine.excitation import SampledExcitation
from halfcar_opt.engine.integrators import Simulator
from halfcar_opt.engine.model import load_model
from halfcar_opt.engine.system import ClosedLoop

NAME = "qcar_maxwell_boucwen"
SPEC = Path(__file__).resolve().parents[1] / "derive" / "specs" / f"{NAME}.toml"


def _model():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return load_model(NAME)


def _amplitude(t: np.ndarray, y: np.ndarray, f: float) -> complex:
    w = 2 * np.pi * f
    basis = np.stack([np.cos(w * t), np.sin(w * t), np.ones_like(t)], axis=1)
    a, b, _ = np.linalg.lstsq(basis, y, rcond=None)[0]
    return complex(a, -b)


def test_state_vector_has_the_internal_states_after_q_and_q_dot():
    m = _model()
    assert m.states == ["y_b", "y_w", "y_b_dot", "y_w_dot", "mount_F", "mr_z"]
    assert m.internal == ["mount_F", "mr_z"] and m.nz == 2 and m.nx == 6
    x = m.x_equilibrium(m.param_defaults)
    assert x[4:].tolist() == [0.0, 0.0]
    xdot = m.rhs(x[:, None], np.zeros((2, 1)), np.zeros((0, 1)), m.param_defaults)
    np.testing.assert_allclose(xdot, 0.0, atol=1e-12)
    assert (
        "Internal states of elements"
        in (SPEC.parents[2] / "generated" / NAME / "equations.md").read_text()
    )


@pytest.mark.parametrize("f", [1.2, 10.0, 30.0])
def test_maxwell_mount_matches_the_hand_written_frequency_response(f):
    m = _model()
    p = m.params(c0_a=0.0, c0_b=0.0, alpha_a=0.0, alpha_b=0.0)
    v = dict(zip(m.param_names, p, strict=True))
    w = 2 * np.pi * f
    t = np.arange(0, 15.0 + 10 / f, min(1e-3, 1 / (60 * f)))
    road = 1e-3 * np.sin(w * t)
    sim = Simulator(
        ClosedLoop(m, None),
        SampledExcitation(m, t, {"road": road, "u_V": 0 * t}),
        t,
        "cvodes",
        rtol=1e-10,
        atol=1e-13,
    )
    y_b = sim.run(p).channel("body_disp")
    late = t > 15.0  # the start's transient has decayed (body mode: exp(-1.8 t))
    got = _amplitude(t[late], y_b[late], f) / _amplitude(t[late], road[late], f)
    K = v["k"] + v["k_m"] * v["c_m"] * 1j * w / (v["k_m"] + v["c_m"] * 1j * w)
    a = np.array([[-v["M"] * w**2 + K, -K], [-K, -v["M_w"] * w**2 + K + v["k_t"]]])
    ref = np.linalg.solve(a, np.array([0.0, v["k_t"]]))[0]
    # the road samples are interpolated linearly: their fundamental is sinc^2(w h / 2 pi) smaller
    ref *= np.sinc(w * (t[1] - t[0]) / (2 * np.pi)) ** 2
    assert abs(got - ref) < 1e-5 * abs(ref)


def _by_hand(v: dict[str, float], road, volt):
    """[y_b, y_w, y_b', y_w', F_m, z]' from free-body diagrams (force > 0 pushes the body up)."""

    def f(t: float, x: np.ndarray) -> list[float]:
        yb, yw, vb, vw, Fm, z = x
        d, dv = yw - yb, vw - vb
        u = volt(t)
        Fmr = (v["c0_a"] + v["c0_b"] * u) * dv + (v["alpha_a"] + v["alpha_b"] * u) * z
        S = v["k"] * d + Fm + Fmr
        return [
            vb,
            vw,
            (S - v["M"] * v["g"]) / v["M"],
            (-S + v["k_t"] * (road(t) - yw) - v["M_w"] * v["g"]) / v["M_w"],
            v["k_m"] * (dv - Fm / v["c_m"]),
            v["A"] * dv - v["gamma"] * abs(dv) * z * abs(z) - v["beta"] * dv * z * z,
        ]

    return f


def test_bouc_wen_damper_with_coil_voltage_matches_scipy():
    m = _model()
    p = m.param_defaults
    v = dict(zip(m.param_names, p, strict=True))
    t = np.arange(0, 2.0, 1e-3)
    road = 0.03 * np.exp(-(((t - 0.5) / 0.08) ** 2)) + 0.005 * np.sin(2 * np.pi * 4 * t)
    volt = np.clip(np.sin(2 * np.pi * 1.0 * t), 0, None)  # the coil switched on and off
    exc = SampledExcitation(m, t, {"road": road, "u_V": volt})
    run = Simulator(ClosedLoop(m, None), exc, t, "cvodes", rtol=1e-10, atol=1e-12).run(p)
    x0 = m.x_equilibrium(p)
    ref = solve_ivp(
        _by_hand(v, lambda s: np.interp(s, t, road), lambda s: np.interp(s, t, volt)),
        (0, t[-1]),
        x0,
        t_eval=t,
        rtol=1e-11,
        atol=1e-13,
        max_step=1e-3,
    )
    np.testing.assert_allclose(run.X[5], ref.y[5], atol=1e-7 * np.max(np.abs(ref.y[5])))
    np.testing.assert_allclose(run.X[4], ref.y[4], atol=1e-7 * np.max(np.abs(ref.y[4])))
    np.testing.assert_allclose(run.channel("body_disp"), ref.y[0] - x0[0], atol=1e-9)
    # hysteresis: the MR force is not a function of the velocity alone, and the voltage matters
    z_sat = np.sqrt(v["A"] / (v["gamma"] + v["beta"]))
    assert 0.3 * z_sat < np.max(np.abs(ref.y[5])) <= z_sat * (1 + 1e-6)
    Fmr = run.channel("mr_force")
    assert np.corrcoef(Fmr, run.channel("defl_vel"))[0, 1] < 0.999


def test_states_table_errors_name_the_key(tmp_path):
    text = SPEC.read_text()
    cases = [
        (
            text.replace(
                'states.F = { rate = "k_m*(v - F/c_m)"', 'states.F = { rat = "k_m*(v - F/c_m)"'
            ),
            r"\[elements.mount.states.F.rat\] unknown key 'rat'",
        ),
        (
            text.replace(
                'states.F = { rate = "k_m*(v - F/c_m)"', 'states.F = { rate = "k_m*(v - G/c_m)"'
            ),
            r"\[elements.mount.states.F.rate\] unknown symbol 'G'",
        ),
        (
            text.replace("states.F = {", "states.k = {"),
            r"\[elements.mount.states.k\] state name 'k' must be",
        ),
        (
            text.replace('mr_z = { expr = "mr_z"', 'mr_z = { expr = "mount_z"'),
            r"unknown symbol 'mount_z'",
        ),
    ]
    for i, (bad, message) in enumerate(cases):
        path = tmp_path / f"bad{i}.toml"
        path.write_text(bad)
        with pytest.raises(SpecError, match=message):
            load_spec(path)


def test_fit_model_recovers_mount_and_voltage_dependence_from_a_synthetic_record():
    """Output-error fit through the internal states: k_m, c_m of the Maxwell mount and the MR
    damper's hysteretic stiffness per volt, from body acceleration and deflection (1 % noise)."""
    from scipy.signal import butter, lfilter

    from halfcar_opt.engine.estimation import Estimator, FitOptions
    from halfcar_opt.engine.recording import Recording

    m = _model()
    t = np.arange(0, 6.0, 1e-3)
    rng = np.random.default_rng(1)
    road = 0.1 * lfilter(*butter(2, 8 / 500), rng.normal(size=t.size))
    volt = (np.sin(2 * np.pi * 0.5 * t) > 0).astype(float)
    truth = {"k_m": 1.5e5, "c_m": 1800.0, "alpha_b": 1.3e5}
    sim = Simulator(
        ClosedLoop(m, None),
        SampledExcitation(m, t, {"road": road, "u_V": volt}),
        t,
        "cvodes",
        rtol=1e-10,
        atol=1e-12,
    )
    run = sim.run(m.params(truth))
    acc = run.channel("body_acc")
    rec = Recording(
        t,
        {
            "road": road,
            "u_V": volt,
            "body_acc": acc + 0.01 * acc.std() * rng.normal(size=t.size),
            "defl": run.channel("defl") + 1e-5 * rng.normal(size=t.size),
        },
    )
    est = Estimator(ClosedLoop(m, None), ["body_acc", "defl"], list(truth), FitOptions(substeps=2))
    result = est.fit(rec, (0, t.size), p=m.params(k_m=2e5, c_m=1500.0, alpha_b=1e5))
    z = (result.values - np.array(list(truth.values()))) / result.stderr
    assert np.all(np.abs(z) < 2), z
    assert np.all(result.stderr < 0.01 * np.array(list(truth.values())))
