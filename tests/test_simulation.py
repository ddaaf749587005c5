"""Simulation engine against independent references: frequency response, convergence order,
integrator agreement, a hand-written bump reference, and sensitivities."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from halfcar_opt.engine.dampers import LinearDamper, load_law
from halfcar_opt.engine.excitation import RoadExcitation, SampledExcitation
from halfcar_opt.engine.integrators import Simulator, rms_metric
from halfcar_opt.engine.model import load_model
from halfcar_opt.engine.roads import BumpRoad, HarmonicRoad
from halfcar_opt.engine.system import ClosedLoop

C_LIN = 2417.42


class OneSine(HarmonicRoad):
    """A single spatial sinusoid, w = A sin(2 pi n x)."""

    name = "one-sine"
    description = "single sinusoid"

    def describe(self) -> dict:
        return {"road": self.name}


@pytest.fixture(scope="module")
def halfcar():
    return load_model("halfcar")


def _closed_loop_lti(model, p, c):
    """State-space (A, B, C, D) of the model with F = c v at each damper port, from the linearisation."""
    lin = model.linearize(p)
    K = np.zeros((model.nf, 2 * model.nf))
    for i in range(model.nf):
        K[i, 2 * i + 1] = c
    A = lin["A"] + lin["B_F"] @ K @ lin["P"]
    B = lin["B_u"] + lin["B_F"] @ K @ lin["P_u"]
    C = lin["C"] + lin["D_F"] @ K @ lin["P"]
    D = lin["D_u"] + lin["D_F"] @ K @ lin["P_u"]
    return A, B, C, D


@pytest.mark.parametrize("speed,n", [(10.0, 0.1), (10.0, 0.9), (20.0, 0.4)])
def test_steady_state_matches_frequency_response(halfcar, speed, n):
    """Sinusoidal road: simulated steady state = analytic H(jw) incl. the wheelbase delay (amplitude, phase)."""
    p = halfcar.params()
    amp = 0.004
    road = OneSine([amp], [n], [0.0])
    omega = 2 * np.pi * n * speed
    A, B, C, D = _closed_loop_lti(halfcar, p, C_LIN)
    L = p[halfcar.param_names.index("l_1")] + p[halfcar.param_names.index("l_2")]
    u_phasor = np.array([1.0, np.exp(-1j * omega * L / speed)])  # w(Vt) = Im(amp e^{j w t})
    H = C @ np.linalg.solve(1j * omega * np.eye(halfcar.nx) - A, B @ u_phasor) + D @ u_phasor
    t = np.arange(0, 30.0, 2e-3)
    sim = Simulator(
        ClosedLoop(halfcar, LinearDamper(C_LIN)),
        RoadExcitation(halfcar, road),
        t,
        "cvodes",
        rtol=1e-10,
        atol=1e-12,
    )
    res = sim.run(p, speed=speed)
    tail = t > 20.0
    basis = np.column_stack([np.sin(omega * t[tail]), np.cos(omega * t[tail])])
    for ch in ("body_acc", "pitch_acc", "defl_front", "tyre_force_rear"):
        i = halfcar.outputs.index(ch)
        coef, *_ = np.linalg.lstsq(basis, res.channel(ch)[tail], rcond=None)
        sim_phasor = coef[0] + 1j * coef[1]  # y = Im(Y e^{jwt}) = Re(Y) sin + Im(Y) cos
        expected = amp * H[i]
        assert abs(sim_phasor - expected) < 1e-5 * abs(expected) + 1e-12, ch


def test_rk4_converges_at_order_four(halfcar):
    p = halfcar.params()
    system = ClosedLoop(halfcar, load_law("paper"))
    ex = RoadExcitation(halfcar, BumpRoad())
    t = np.arange(0, 2.0 + 1e-9, 0.02)
    ref = Simulator(system, ex, t, "cvodes", rtol=1e-12, atol=1e-14).run(p, speed=5.0).X
    errors = []
    for sub in (2, 4, 8):
        X = Simulator(system, ex, t, "rk4", substeps=sub, compile_c=False).run(p, speed=5.0).X
        errors.append(np.max(np.abs(X - ref)))
    orders = np.log2(np.array(errors[:-1]) / np.array(errors[1:]))
    assert np.all((orders > 3.7) & (orders < 4.4)), (errors, orders)


def test_integrators_agree(halfcar):
    p = halfcar.params()
    system = ClosedLoop(halfcar, load_law("paper"))
    ex = RoadExcitation(halfcar, BumpRoad())
    t = np.arange(0, 2.5 + 1e-9, 1e-3)
    runs = {
        m: Simulator(system, ex, t, m, substeps=(4 if m == "rk4" else 1)).run(p, speed=5.0)
        for m in ("cvodes", "rk4", "rk45")
    }
    scale = np.max(np.abs(runs["cvodes"].Y), axis=1, keepdims=True) + 1e-12
    for m in ("rk4", "rk45"):
        assert np.max(np.abs(runs[m].Y - runs["cvodes"].Y) / scale) < 2e-5, m


def _hand_halfcar(p: dict, law, road, speed):
    """Half-car written by hand from docs/conventions.md §1 (Newton), coordinates from static equilibrium."""
    M, inertia, Mw, k, kt, l1, l2 = (p[n] for n in ("M", "I", "M_w", "k", "k_t", "l_1", "l_2"))

    def f(t, s):
        yc, th, yf, yr, vc, om, vf, vr = s
        wf, wr = road.height(speed * t), road.height(speed * t - (l1 + l2))
        zf, zr = yc + l1 * th, yc - l2 * th
        df, dr = yf - zf, yr - zr
        vdf, vdr = vf - (vc + l1 * om), vr - (vc - l2 * om)
        Ff, Fr = k * df + law.force(vdf), k * dr + law.force(vdr)  # push body up, wheel down
        return [
            vc,
            om,
            vf,
            vr,
            (Ff + Fr) / M,
            (l1 * Ff - l2 * Fr) / inertia,
            (kt * (wf - yf) - Ff) / Mw,
            (kt * (wr - yr) - Fr) / Mw,
        ]

    return f


def test_bump_run_matches_hand_written_reference(halfcar):
    p = halfcar.params()
    law = load_law("paper")
    road = BumpRoad()
    speed = 7.5
    t = np.arange(0, 3.0 + 1e-9, 1e-3)
    res = Simulator(
        ClosedLoop(halfcar, law), RoadExcitation(halfcar, road), t, "cvodes", rtol=1e-10, atol=1e-12
    ).run(p, speed=speed)
    f = _hand_halfcar(dict(zip(halfcar.param_names, p, strict=True)), law, road, speed)
    ref = solve_ivp(f, (0, t[-1]), np.zeros(8), method="DOP853", t_eval=t, rtol=1e-11, atol=1e-13)
    acc = np.array([f(tt, s)[4] for tt, s in zip(t, ref.y.T, strict=True)])
    for got, want in (
        (res.channel("body_disp"), ref.y[0]),
        (res.channel("pitch"), ref.y[1]),
        (res.channel("body_acc"), acc),
    ):
        assert np.max(np.abs(got - want)) < 1e-6 * np.max(np.abs(want))


@pytest.mark.parametrize("method", ["cvodes"])
def test_sensitivities_agree_with_rk_plugin_and_finite_differences(halfcar, method):
    p = halfcar.params()
    system = ClosedLoop(halfcar, load_law("paper"))
    ex = RoadExcitation(halfcar, BumpRoad())
    t = np.arange(0, 2.0 + 1e-9, 2e-3)
    wrt = ["M", "I", "k", "k_t"]  # four joint directions: the case of casadi issue 4383
    metric = rms_metric(halfcar, "body_acc")
    value, fwd = Simulator(system, ex, t, method, rtol=1e-10, atol=1e-12).sensitivity(
        metric, p, wrt, speed=5.0, mode="forward"
    )
    _, adj = Simulator(system, ex, t, method, rtol=1e-10, atol=1e-12).sensitivity(
        metric, p, wrt, speed=5.0, mode="adjoint"
    )
    _, rk_plugin = Simulator(system, ex, t, "rk", substeps=4).sensitivity(metric, p, wrt, speed=5.0)
    rk4 = Simulator(system, ex, t, "rk4", compile_c=False)
    _, rk4_ad = rk4.sensitivity(metric, p, wrt, speed=5.0)
    fd = []
    for name in wrt:
        i = halfcar.param_names.index(name)
        h = 1e-5 * p[i]
        up, dn = p.copy(), p.copy()
        up[i] += h
        dn[i] -= h
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            fd.append(
                (
                    np.sqrt(np.mean(rk4.run(up, 5.0).channel("body_acc") ** 2))
                    - np.sqrt(np.mean(rk4.run(dn, 5.0).channel("body_acc") ** 2))
                )
                / (2 * h)
            )
    fd = np.array(fd)
    assert value > 0
    np.testing.assert_allclose(rk4_ad, fd, rtol=1e-5)  # AD = FD on the same fixed-step path
    np.testing.assert_allclose(fwd, rk_plugin, rtol=2e-4)  # CVODES forward = CasADi rk plugin
    np.testing.assert_allclose(adj, rk_plugin, rtol=2e-4)  # CVODES adjoint = CasADi rk plugin
    np.testing.assert_allclose(fwd, adj, rtol=1e-5)


def test_sampled_excitation_reproduces_road_run(halfcar):
    """A recording of the road inputs drives the model like the analytic road (rk4 at the sample step)."""
    p = halfcar.params()
    t = np.arange(0, 2.0 + 1e-9, 1e-3)
    system = ClosedLoop(halfcar, load_law("linear"))
    road_ex = RoadExcitation(halfcar, BumpRoad())
    U = road_ex.values(t, 5.0, p)
    sampled = SampledExcitation(halfcar, t, dict(zip(halfcar.inputs, U, strict=True)))
    a = Simulator(system, road_ex, t, "cvodes").run(p, speed=5.0)
    b = Simulator(system, sampled, t, "cvodes").run(p, speed=5.0)
    assert np.max(np.abs(a.channel("body_acc") - b.channel("body_acc"))) < 2e-3 * np.max(
        np.abs(a.channel("body_acc"))
    )


def test_channels_follow_conventions(halfcar):
    expected = {
        "road_front",
        "road_rear",
        "body_disp",
        "body_vel",
        "body_acc",
        "pitch",
        "pitch_rate",
        "pitch_acc",
        "body_acc_front",
        "body_acc_rear",
        "wheel_disp_front",
        "wheel_disp_rear",
        "wheel_acc_front",
        "wheel_acc_rear",
        "defl_front",
        "defl_rear",
        "defl_vel_front",
        "defl_vel_rear",
        "damper_force_front",
        "damper_force_rear",
        "damper_power_front",
        "damper_power_rear",
        "tyre_force_front",
        "tyre_force_rear",
    }
    assert expected <= set(halfcar.outputs)
    p = halfcar.params()
    t = np.arange(0, 1.0, 1e-3)
    r = Simulator(
        ClosedLoop(halfcar, load_law("linear")),
        RoadExcitation(halfcar, BumpRoad()),
        t,
        "rk4",
        compile_c=False,
    ).run(p, speed=10.0)
    frame = r.frame()
    assert list(frame.columns[:1]) == ["t"]
    # consistency of channels with each other: power = F v, body acc above the front axle
    np.testing.assert_allclose(
        r.channel("damper_power_front"),
        r.channel("damper_force_front") * r.channel("defl_vel_front"),
        atol=1e-9,
    )
    l1 = p[halfcar.param_names.index("l_1")]
    np.testing.assert_allclose(
        r.channel("body_acc_front"), r.channel("body_acc") + l1 * r.channel("pitch_acc"), atol=1e-9
    )
    # compression positive: the wheel rising into the body compresses the suspension
    np.testing.assert_allclose(
        r.channel("defl_front"),
        r.channel("wheel_disp_front") - r.channel("body_disp") - l1 * r.channel("pitch"),
        atol=1e-12,
    )


@pytest.mark.parametrize("method", ["cvodes", "rk4"])
def test_sensitivity_away_from_defaults_includes_wheelbase(halfcar, method):
    """At non-default parameters, value and gradient (incl. the rear road's wheelbase delay) match run()."""
    p = halfcar.params(l_1=1.4, M=900.0)
    system = ClosedLoop(halfcar, load_law("paper"))
    ex = RoadExcitation(halfcar, BumpRoad())
    t = np.arange(0, 2.5 + 1e-9, 2e-3)
    sim = Simulator(system, ex, t, method, compile_c=False, rtol=1e-10, atol=1e-12)
    wrt = ["l_1", "M", "k"]
    value, grad = sim.sensitivity(rms_metric(halfcar, "tyre_force_rear"), p, wrt, speed=5.0)

    def metric(pp: np.ndarray) -> float:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return float(np.sqrt(np.mean(sim.run(pp, 5.0).channel("tyre_force_rear") ** 2)))

    assert value == pytest.approx(metric(p), rel=1e-9)
    for name, g in zip(wrt, grad, strict=True):
        i = halfcar.param_names.index(name)
        h = 1e-5 * p[i]
        up, dn = p.copy(), p.copy()
        up[i] += h
        dn[i] -= h
        assert g == pytest.approx((metric(up) - metric(dn)) / (2 * h), rel=1e-4), name


def test_rest_state_under_inputs_is_static(halfcar):
    p = halfcar.params()
    u = np.array([0.012, -0.004])
    x = halfcar.rest_state(p, u)
    xdot = halfcar.rhs(x, u, np.zeros(halfcar.nf), p)
    assert np.max(np.abs(xdot)) < 1e-9
    # linear springs: the rest state moves from equilibrium by the static compliance times the road
    assert not np.allclose(x, halfcar.x_equilibrium(p))


def test_compiled_rk4_equals_casadi_virtual_machine(halfcar):
    """The compiled kernel (road in C, substeps > 1, batches) gives the VM's numbers."""
    p = halfcar.params()
    system = ClosedLoop(halfcar, load_law("paper"))
    ex = RoadExcitation(halfcar, OneSine([0.004, 0.001], [0.5, 2.0], [0.3, 1.0]))
    t = np.arange(0, 1.0 + 1e-9, 1e-3)
    fast = Simulator(system, ex, t, "rk4", substeps=2)
    if fast._native is None:
        pytest.skip("no C compiler")
    slow = Simulator(system, ex, t, "rk4", substeps=2, compile_c=False)
    np.testing.assert_allclose(fast.run(p, 20.0).X, slow.run(p, 20.0).X, rtol=0, atol=1e-13)
    runs = fast.run_many(p, [10.0, 20.0])
    np.testing.assert_allclose(runs[1].X, slow.run(p, 20.0).X, rtol=0, atol=1e-13)
