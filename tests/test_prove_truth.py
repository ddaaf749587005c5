"""The independent truth simulator against the derived model and against physics."""

import numpy as np
import pytest

from halfcar_opt.diagnose import prove_truth as pt


def _road(fs=200.0, T=4.0):
    t = np.arange(int(T * fs)) / fs
    f = 0.02 * np.exp(-(((t - 1.0) / 0.08) ** 2))
    r = 0.02 * np.exp(-(((t - 1.23) / 0.08) ** 2))
    return t, f, r


def test_linear_truth_matches_generated_model():
    """Two code paths (hand-written + own RK4 vs derived spec + CVODES) agree on the nominal car."""
    from halfcar_opt.engine.dampers import load_law
    from halfcar_opt.engine.excitation import SampledExcitation
    from halfcar_opt.engine.integrators import Simulator
    from halfcar_opt.engine.model import load_model
    from halfcar_opt.engine.system import ClosedLoop

    t, f, r = _road()
    truth = pt.simulate_truth(pt.TruthCase("none"), t, f, r)
    m = load_model("halfcar")
    sim = Simulator(
        ClosedLoop(m, load_law("linear")),
        SampledExcitation(m, t, {"road_front": f, "road_rear": r}),
        t,
        "cvodes",
        max_step=1e-3,
    )
    res = sim.run()
    for ch in ("body_acc_front", "wheel_acc_rear", "defl_front", "tyre_force_front"):
        ref = res.channel(ch)
        assert np.max(np.abs(truth[ch] - ref)) < 2e-3 * np.max(np.abs(ref)), ch


def test_liftoff_clips_tyre_force_at_static_load():
    t, f, r = _road()
    f = 0.08 * np.exp(-(((t - 1.0) / 0.03) ** 2))
    lin = pt.simulate_truth(pt.TruthCase("none"), t, f, r)
    lift = pt.simulate_truth(pt.TruthCase("tyre_liftoff", effect_params={"liftoff": 1.0}), t, f, r)
    _, _, Tf, _ = pt._static_loads(pt._case_params(pt.TruthCase("none")))
    assert lin["tyre_force_front"].min() < -Tf  # the linear tyre pulls
    assert lift["tyre_force_front"].min() == pytest.approx(-Tf, rel=1e-9)


def test_sensor_delay_shifts_channel():
    t, f, r = _road(fs=500.0)
    a = pt.simulate_truth(pt.TruthCase("none"), t, f, r)
    b = pt.simulate_truth(pt.TruthCase("sensor_delay", delay={"defl_front": 0.01}), t, f, r)
    assert np.allclose(
        b["defl_front"][5:],
        a["defl_front"][:-5],
        atol=1e-6 * np.max(np.abs(a["defl_front"])) + 1e-7,
    )
    assert np.array_equal(a["defl_rear"], b["defl_rear"])
