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


def _run(effect_params, T=4.0, fs=200.0, **kw):
    t, f, r = _road(fs=fs, T=T)
    return pt.simulate_truth(pt.TruthCase("x", effect_params=effect_params, **kw), t, f, r)


def _close(a, b, rel):
    for ch in ("body_acc_front", "body_acc_rear", "defl_front", "defl_rear"):
        assert np.max(np.abs(a[ch] - b[ch])) <= rel * np.max(np.abs(b[ch])), ch


def _far(a, b, rel):
    assert (
        max(
            np.max(np.abs(a[ch] - b[ch])) / np.max(np.abs(b[ch]))
            for ch in ("body_acc_rear", "defl_rear")
        )
        > rel
    )


def test_free_play_between_its_limits():
    """A clearance wider than any stroke disconnects the rear damper; a vanishing one is the
    linear car; one in between differs from both."""
    lin = _run({})
    no_rear_damper = pt.simulate_truth(
        pt.TruthCase("x", params=dict(pt.NOMINAL, c_r=0.0)), *_road()
    )
    _close(_run({"play_rear": 1.0}), no_rear_damper, 1e-9)
    _close(_run({"play_rear": 1e-9}), lin, 1e-4)
    mid = _run({"play_rear": 0.003})
    _far(mid, lin, 0.02)
    _far(mid, no_rear_damper, 0.02)
    assert all(np.all(np.isfinite(y)) for y in mid.values())


def test_play_operator_state_stays_in_the_clearance():
    """The offset between deflection and damper stroke never leaves [-b, b] (projected)."""
    import casadi as ca

    P = pt._case_params(pt.TruthCase("x", effect_params={"play_rear": 0.002}))
    x, w, wd = ca.SX.sym("x", pt.N_STATES), ca.SX.sym("w", 2), ca.SX.sym("wd", 2)
    xdot, _ = pt._rhs(x, w, wd, P)
    f = ca.Function("f", [x, w, wd], [xdot])
    i, vr = pt.STATES.index("play_r"), pt.STATES.index("vr")

    def rate(e, v):
        x0 = np.zeros(pt.N_STATES)
        x0[i], x0[vr] = e, v
        return float(f(x0, [0, 0], [0, 0])[i])

    assert rate(0.0, 0.1) == pytest.approx(0.1)  # inside: the deflection moves, the stroke not
    assert rate(0.002, 0.1) == 0.0  # engaged in the direction of motion
    assert rate(0.002, -0.1) == pytest.approx(-0.1)  # reversing: free again
    assert rate(-0.002, -0.1) == 0.0


def test_stribeck_with_equal_static_friction_is_the_tanh_law():
    _close(_run({"Fc": 30.0, "Fs": 30.0}), _run({"Fc": 30.0}), 1e-9)
    _far(_run({"Fc": 30.0, "Fs": 60.0, "vs": 0.02}), _run({"Fc": 30.0}), 0.01)


def test_lugre_and_bouc_wen_laws():
    """LuGre's steady state is the Stribeck curve; Bouc-Wen (n = 2, b = g = 1/2) loads as
    F_bw tanh(x / x_bw) and unloads at its initial stiffness."""
    import casadi as ca

    P = pt._case_params(
        pt.TruthCase("x", effect_params={"Fc": 30.0, "Fs": 45.0, "vs": 0.01, "lugre_s0": 1e5})
    )
    v, z = ca.SX.sym("v"), ca.SX.sym("z")
    F, zdot = pt._friction(P, "f", v, z)
    fz = ca.Function("fz", [v, z], [F, zdot])
    for vel in (-0.05, 0.004, 0.2):
        g = 30 + 15 * np.exp(-((vel / 0.01) ** 2))
        z_ss = np.sign(vel) * g / 1e5
        force, rate = (float(a) for a in fz(vel, z_ss))
        assert rate == pytest.approx(0.0, abs=1e-12) and force == pytest.approx(np.sign(vel) * g)

    P = pt._case_params(pt.TruthCase("x", effect_params={"F_bw": 40.0, "x_bw": 0.002}))
    x = ca.SX.sym("x", pt.N_STATES)
    xdot, _ = pt._rhs(x, ca.SX.zeros(2), ca.SX.zeros(2), P)
    f = ca.Function("f", [x], [xdot])
    i, vf = pt.STATES.index("Fbw_f"), pt.STATES.index("vf")

    def dF_dx(Fv, vel):
        x0 = np.zeros(pt.N_STATES)
        x0[i], x0[vf] = Fv, vel
        return float(f(x0)[i]) / vel

    for Fv in (0.0, 10.0, 30.0, 39.0):  # d/dx [F_bw tanh(x/x_bw)] = (F_bw/x_bw)(1 - (F/F_bw)^2)
        assert dF_dx(Fv, 0.1) == pytest.approx(40 / 0.002 * (1 - (Fv / 40) ** 2))
        assert dF_dx(Fv, -0.1) == pytest.approx(40 / 0.002)


def test_piecewise_spring_and_smoothed_stop():
    """The piecewise spring is linear inside its band; the smoothed stop approaches the hard
    stop as its width shrinks, and has no force at the static position."""
    lin = _run({})
    _close(_run({"k_pw": 5e4, "d_pw": 1.0}), lin, 1e-12)
    _far(_run({"k_pw": 5e4, "d_pw": 0.002}), lin, 0.02)
    hard = _run({"k_bs": 1.5e5, "gap": 0.005})
    soft = _run({"k_ss": 1.5e5, "gap_ss": 0.005, "w_ss": 1e-5})
    _close(soft, hard, 1e-3)
    _far(_run({"k_ss": 1.5e5, "gap_ss": 0.005, "w_ss": 0.003}), hard, 0.01)
    t, _, _ = _road()
    zero = np.zeros_like(t)
    rest = pt.simulate_truth(
        pt.TruthCase("x", effect_params={"k_ss": 1.5e5, "gap_ss": 0.035}), t, zero, zero
    )
    assert np.max(np.abs(rest["defl_front"])) < 1e-9  # at rest it stays at rest


def test_stiff_top_mount_is_integrated_stably():
    """A nearly rigid top mount (k_m / c = 2e4 1/s, beyond RK4's reach at 8 steps a sample)
    gets finer steps and tends to the plain damper."""
    _close(_run({"k_m": 5e7}), _run({}), 0.03)
