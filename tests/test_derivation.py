"""Derived models against independent hand derivations (Newton's laws, docs/conventions.md §1).

Each reference below is written from free-body diagrams, not from the Lagrangian: suspension
force S = k d + F_D on the body point (up) and -S on the wheel, tyre force k_t (w - y_wheel)
on the wheel, gravity -m g.  Deflections are compression positive, d = y_wheel - z_body.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.optimize import brentq

from halfcar_opt.engine.model import Model, load_model

RNG_SEED = 20240611
SHIPPED = ("halfcar", "quartercar", "oscillator", "fullcar")


def _random_params(model: Model, rng: np.random.Generator) -> np.ndarray:
    """Defaults scaled by random factors in [0.5, 2]; zero defaults (k3) get a random value."""
    p = model.param_defaults * rng.uniform(0.5, 2.0, model.np)
    return np.where(model.param_defaults == 0.0, rng.uniform(0.1, 2.0, model.np), p)


def _named(model: Model, p: np.ndarray) -> dict[str, float]:
    return dict(zip(model.param_names, p, strict=True))


def _close(got: np.ndarray, ref: np.ndarray, scale: np.ndarray, rtol: float = 1e-12) -> None:
    """|got - ref| <= rtol * scale, where scale bounds the terms that were summed."""
    assert np.all(np.abs(got - ref) <= rtol * scale), (got, ref, np.abs(got - ref) / scale)


# -- hand derivations ---------------------------------------------------------------------------
def halfcar_by_hand(x, u, F, p):
    """Half-car x' from Newton: heave, pitch (arms l_1, -l_2), two wheels, tyres, gravity.

    Returns (x', scale) where scale is the sum of the magnitudes of the force terms / inertia.
    """
    y_c, th, y_f, y_r, vy_c, vth, vy_f, vy_r = x
    w_f, w_r = u
    F_f, F_r = F
    M, J, M_w, k, k_t, l_1, l_2, g = (
        p[n] for n in ("M", "I", "M_w", "k", "k_t", "l_1", "l_2", "g")
    )
    z_f, z_r = y_c + l_1 * th, y_c - l_2 * th
    S_f = k * (y_f - z_f) + F_f  # pushes the body up and the wheel down
    S_r = k * (y_r - z_r) + F_r
    T_f, T_r = k_t * (w_f - y_f), k_t * (w_r - y_r)
    acc = np.array(
        [
            (S_f + S_r - M * g) / M,
            (l_1 * S_f - l_2 * S_r) / J,
            (-S_f + T_f - M_w * g) / M_w,
            (-S_r + T_r - M_w * g) / M_w,
        ]
    )
    mag_f = k * (abs(y_f) + abs(y_c) + l_1 * abs(th)) + abs(F_f)
    mag_r = k * (abs(y_r) + abs(y_c) + l_2 * abs(th)) + abs(F_r)
    scale = np.array(
        [
            (mag_f + mag_r + M * g) / M,
            (l_1 * mag_f + l_2 * mag_r) / J,
            (mag_f + k_t * (abs(w_f) + abs(y_f)) + M_w * g) / M_w,
            (mag_r + k_t * (abs(w_r) + abs(y_r)) + M_w * g) / M_w,
        ]
    )
    return np.concatenate([[vy_c, vth, vy_f, vy_r], acc]), np.concatenate(
        [np.abs([vy_c, vth, vy_f, vy_r]), scale]
    )


def quartercar_by_hand(x, u, F, p):
    """Quarter-car x' from Newton: body and wheel, spring and damper port between, tyre, gravity."""
    y_b, y_w, v_b, v_w = x
    (w,), (F_d,) = u, F
    M, M_w, k, k_t, g = (p[n] for n in ("M", "M_w", "k", "k_t", "g"))
    S = k * (y_w - y_b) + F_d
    T = k_t * (w - y_w)
    acc = np.array([(S - M * g) / M, (-S + T - M_w * g) / M_w])
    mag = k * (abs(y_w) + abs(y_b)) + abs(F_d)
    scale = np.array([(mag + M * g) / M, (mag + k_t * (abs(w) + abs(y_w)) + M_w * g) / M_w])
    return np.array([v_b, v_w, *acc]), np.concatenate([np.abs([v_b, v_w]), scale])


def oscillator_by_hand(x, u, F, p):
    """m y'' = u - c y' - k y - k3 y^3."""
    y, v = x
    (force,) = u
    m, c, k, k3 = (p[n] for n in ("m", "c", "k", "k3"))
    acc = (force - c * v - k * y - k3 * y**3) / m
    scale = (abs(force) + abs(c * v) + abs(k * y) + abs(k3 * y**3)) / m
    return np.array([v, acc]), np.array([abs(v), scale])


CORNERS = ("fl", "fr", "rl", "rr")


def _fullcar_arms(p):
    """Per corner (longitudinal arm, lateral arm): z_corner = y_c + a theta + s phi."""
    half = p["b"] / 2
    return {
        "fl": (p["l_1"], half),
        "fr": (p["l_1"], -half),
        "rl": (-p["l_2"], half),
        "rr": (-p["l_2"], -half),
    }


def fullcar_by_hand(x, u, F, p):
    """Full car x' from Newton: heave, pitch, roll (left side up), four wheels."""
    q, qd = x[:7], x[7:]
    y_c, th, ph = q[:3]
    M, I_y, I_x, M_w, k, k_t, g = (p[n] for n in ("M", "I_y", "I_x", "M_w", "k", "k_t", "g"))
    arms = _fullcar_arms(p)
    acc, scale = np.zeros(7), np.zeros(7)
    force_body = moment_pitch = moment_roll = 0.0
    mag_body = mag_pitch = mag_roll = 0.0
    for i, c in enumerate(CORNERS):
        a, s = arms[c]
        y_w = q[3 + i]
        S = k * (y_w - (y_c + a * th + s * ph)) + F[i]
        mag = k * (abs(y_w) + abs(y_c) + abs(a * th) + abs(s * ph)) + abs(F[i])
        force_body += S
        moment_pitch += a * S
        moment_roll += s * S
        mag_body, mag_pitch, mag_roll = (
            mag_body + mag,
            mag_pitch + abs(a) * mag,
            mag_roll + abs(s) * mag,
        )
        acc[3 + i] = (-S + k_t * (u[i] - y_w) - M_w * g) / M_w
        scale[3 + i] = (mag + k_t * (abs(u[i]) + abs(y_w)) + M_w * g) / M_w
    acc[:3] = [(force_body - M * g) / M, moment_pitch / I_y, moment_roll / I_x]
    scale[:3] = [(mag_body + M * g) / M, mag_pitch / I_y, mag_roll / I_x]
    return np.concatenate([qd, acc]), np.concatenate([np.abs(qd), scale])


HAND = {
    "halfcar": halfcar_by_hand,
    "quartercar": quartercar_by_hand,
    "oscillator": oscillator_by_hand,
    "fullcar": fullcar_by_hand,
}


@pytest.mark.parametrize("name", SHIPPED)
def test_rhs_equals_hand_derivation(name):
    model = load_model(name)
    rng = np.random.default_rng(RNG_SEED)
    for _ in range(20):
        p = _random_params(model, rng)
        x = rng.normal(0.0, 0.05, model.nx) * np.where(np.arange(model.nx) < model.nq, 1.0, 10.0)
        u = rng.normal(0.0, 0.05, model.nu)
        F = rng.normal(0.0, 2000.0, model.nf)
        got = model.rhs(x, u, F, p)
        ref, scale = HAND[name](x, u, F, _named(model, p))
        _close(got, ref, scale)


def test_rhs_detects_a_wrong_moment_arm():
    """The reference is sensitive: the seed's typo (rear arm with the front's sign) is caught."""
    model = load_model("halfcar")
    p = model.param_defaults
    x = np.array([0.01, 0.02, -0.01, 0.015, 0, 0, 0, 0])
    u, F = np.zeros(2), np.array([100.0, -50.0])
    ref, _ = halfcar_by_hand(x, u, F, _named(model, p))
    named = _named(model, p)
    typo = (
        named["l_1"] * (named["k"] * (x[2] - x[0] - named["l_1"] * x[1]) + F[0])
        + named["l_2"] * (named["k"] * (x[3] - x[0] + named["l_2"] * x[1]) + F[1])
    ) / named["I"]
    got = model.rhs(x, u, F, p)
    assert got[5] == pytest.approx(ref[5], rel=1e-12)
    assert abs(got[5] - typo) > 1e-3 * abs(ref[5])


# -- energy -------------------------------------------------------------------------------------
def test_undamped_unforced_halfcar_conserves_energy():
    model = load_model("halfcar")
    p = model.param_defaults
    x_eq = model.x_equilibrium(p)
    x0 = x_eq + np.array([0.02, 0.01, -0.005, 0.008, 0.0, 0.0, 0.0, 0.0])
    zu, zf = np.zeros(model.nu), np.zeros(model.nf)
    sol = solve_ivp(
        lambda t, x: model.rhs(x, zu, zf, p),
        (0.0, 3.0),
        x0,
        method="DOP853",
        rtol=1e-12,
        atol=1e-14,
        dense_output=False,
        t_eval=np.linspace(0, 3.0, 301),
    )
    assert sol.success
    energy = model.energy(sol.y, np.zeros((model.nu, sol.y.shape[1])), p)
    oscillation = model.energy(x0, zu, p) - model.energy(x_eq, zu, p)
    assert oscillation > 1.0  # J: the run really moves
    drift = np.max(np.abs(energy - energy[0]))
    assert drift / abs(energy[0]) < 1e-8
    assert drift / oscillation < 1e-8
    # the body did oscillate: displacement changed sign about equilibrium
    assert np.min(sol.y[0] - x_eq[0]) < -0.01


def test_energy_is_kinetic_plus_potential_by_hand():
    model = load_model("quartercar")
    p = _named(model, model.param_defaults)
    x, u = np.array([0.01, -0.02, 0.3, -0.4]), np.array([0.005])
    y_b, y_w, v_b, v_w = x
    by_hand = (
        0.5 * p["M"] * v_b**2
        + 0.5 * p["M_w"] * v_w**2
        + p["g"] * (p["M"] * y_b + p["M_w"] * y_w)
        + 0.5 * p["k"] * (y_w - y_b) ** 2
        + 0.5 * p["k_t"] * (u[0] - y_w) ** 2
    )
    assert model.energy(x, u, model.param_defaults) == pytest.approx(by_hand, rel=1e-12)


# -- natural frequencies ------------------------------------------------------------------------
def _stiffness_by_hand(name: str, p: dict[str, float]) -> tuple[np.ndarray, np.ndarray]:
    """(M, K) built from spring geometry: K = sum k a a^T with d = a . q for each spring/tyre."""
    if name == "halfcar":
        springs = [
            (p["k"], [-1, -p["l_1"], 1, 0]),
            (p["k"], [-1, p["l_2"], 0, 1]),
            (p["k_t"], [0, 0, 1, 0]),
            (p["k_t"], [0, 0, 0, 1]),
        ]
        mass = np.diag([p["M"], p["I"], p["M_w"], p["M_w"]])
    else:
        springs = []
        for i, (a, s) in enumerate(_fullcar_arms(p).values()):
            wheel = np.eye(4)[i]
            springs += [(p["k"], [-1, -a, -s, *wheel]), (p["k_t"], [0, 0, 0, *wheel])]
        mass = np.diag([p["M"], p["I_y"], p["I_x"]] + [p["M_w"]] * 4)
    stiffness = sum(kk * np.outer(a, a) for kk, a in springs)
    return mass, stiffness


@pytest.mark.parametrize("name", ["halfcar", "fullcar"])
def test_natural_frequencies_equal_hand_mass_and_stiffness(name):
    model = load_model(name)
    rng = np.random.default_rng(RNG_SEED + 1)
    for p in (model.param_defaults, _random_params(model, rng)):
        lam = np.linalg.eigvals(model.linearize(p)["A"])
        assert np.max(np.abs(lam.real)) < 1e-8 * np.max(np.abs(lam))  # undamped: purely imaginary
        mass, stiffness = _stiffness_by_hand(name, _named(model, p))
        omega2 = np.linalg.eigvals(np.linalg.solve(mass, stiffness)).real
        expected = np.sort(np.repeat(np.sqrt(omega2), 2))
        np.testing.assert_allclose(np.sort(np.abs(lam.imag)), expected, rtol=1e-9)
        np.testing.assert_allclose(model.mass_matrix(model.equilibrium(p), p), mass, rtol=1e-14)


# -- equilibrium --------------------------------------------------------------------------------
@pytest.mark.parametrize("name", SHIPPED)
def test_rhs_vanishes_at_equilibrium(name):
    model = load_model(name)
    p = model.param_defaults
    xdot = model.rhs(model.x_equilibrium(p), np.zeros(model.nu), np.zeros(model.nf), p)
    g = dict(zip(model.param_names, p, strict=True)).get("g", 1.0)
    np.testing.assert_allclose(xdot, 0.0, atol=1e-12 * g)


def test_halfcar_static_tyre_loads_by_hand():
    """At equilibrium the tyres carry the axle loads from the lever rule, plus the wheels."""
    model = load_model("halfcar")
    p = model.param_defaults
    n = _named(model, p)
    y = model.outputs_absolute(model.x_equilibrium(p), np.zeros(2), np.zeros(2), p)
    front = (n["M"] * n["l_2"] / (n["l_1"] + n["l_2"]) + n["M_w"]) * n["g"]
    rear = (n["M"] * n["l_1"] / (n["l_1"] + n["l_2"]) + n["M_w"]) * n["g"]
    idx = model.outputs.index
    np.testing.assert_allclose(
        [y[idx("tyre_force_front")], y[idx("tyre_force_rear")]], [front, rear], rtol=1e-12
    )
    reported = model.output_values(model.x_equilibrium(p), np.zeros(2), np.zeros(2), p)
    assert np.max(np.abs(reported)) < 1e-9  # dynamic channels are zero at rest


@pytest.mark.parametrize("name", ["halfcar", "quartercar", "fullcar"])
def test_closed_form_equilibrium_agrees_with_newton(name):
    model = load_model(name)
    assert model.module.EQUILIBRIUM_CLOSED_FORM
    p = model.param_defaults
    np.testing.assert_allclose(model.equilibrium(p), model._solve_static(p), rtol=1e-9, atol=1e-14)


def test_quartercar_equilibrium_by_hand():
    model = load_model("quartercar")
    p = _named(model, model.param_defaults)
    y_w = -(p["M"] + p["M_w"]) * p["g"] / p["k_t"]  # the tyre carries both masses
    y_b = y_w - p["M"] * p["g"] / p["k"]  # the spring carries the body
    np.testing.assert_allclose(model.equilibrium(model.param_defaults), [y_b, y_w], rtol=1e-13)


NONLINEAR_QUARTERCAR = """
[model]
name = "quartercar_progressive"
[parameters]
M = { value = 417.5 }
M_w = { value = 50.0 }
k = { value = 52250.0 }
k3 = { value = 4.0e7 }
k_t = { value = 120000.0 }
g = { value = 9.81 }
[coordinates]
y_b = {}
y_w = {}
[inputs]
road = {}
[bodies.body]
mass = "M"
z = "y_b"
[bodies.wheel]
mass = "M_w"
z = "y_w"
[gravity]
g = "g"
[elements.spring]
type = "spring"
top = "y_b"
bottom = "y_w"
force = "k*d + k3*d^3"
[elements.damper]
type = "damper"
top = "y_b"
bottom = "y_w"
[elements.tyre]
type = "tyre"
top = "y_w"
bottom = "road"
force = "k_t*d"
"""


def test_nonlinear_spring_equilibrium_newton_matches_root_by_hand(tmp_path, monkeypatch):
    monkeypatch.setenv("HALFCAR_OPT_CACHE", str(tmp_path / "cache"))
    spec = tmp_path / "progressive.toml"
    spec.write_text(NONLINEAR_QUARTERCAR)
    model = load_model(spec)
    assert not model.module.EQUILIBRIUM_CLOSED_FORM
    p = model.param_defaults
    q = model.equilibrium(p)
    named = _named(model, p)
    # the spring's compression d carries the body: k d + k3 d^3 = M g (a hardening spring)
    d = brentq(
        lambda d: named["k"] * d + named["k3"] * d**3 - named["M"] * named["g"],
        0.0,
        1.0,
        xtol=1e-15,
    )
    y_w = -(named["M"] + named["M_w"]) * named["g"] / named["k_t"]
    np.testing.assert_allclose(q, [y_w - d, y_w], rtol=1e-10)
    assert d < named["M"] * named["g"] / named["k"]  # hardening: less sag than the linear spring
    np.testing.assert_allclose(
        model.rhs(model.x_equilibrium(p), np.zeros(1), np.zeros(1), p), 0.0, atol=1e-9
    )


# -- CasADi against NumPy -----------------------------------------------------------------------
@pytest.mark.parametrize("name", SHIPPED)
def test_casadi_functions_agree_with_numpy(name):
    model = load_model(name)
    rng = np.random.default_rng(RNG_SEED + 2)
    fun = model.casadi
    for _ in range(5):
        p = _random_params(model, rng)
        x, u, F = (
            rng.normal(0, 0.05, model.nx),
            rng.normal(0, 0.05, model.nu),
            rng.normal(0, 500, model.nf),
        )
        np.testing.assert_allclose(
            np.array(fun["rhs"](x, u, F, p)).ravel(), model.rhs(x, u, F, p), rtol=1e-13, atol=1e-10
        )
        np.testing.assert_allclose(
            np.array(fun["outputs"](x, u, F, p)).ravel(),
            model.outputs_absolute(x, u, F, p),
            rtol=1e-13,
            atol=1e-10,
        )
        np.testing.assert_allclose(
            np.array(fun["ports"](x, u, p)).ravel(),
            model.port_kinematics(x, u, p),
            rtol=1e-13,
            atol=1e-15,
        )
        np.testing.assert_allclose(float(fun["energy"](x, u, p)), model.energy(x, u, p), rtol=1e-13)


def test_port_kinematics_follow_the_deflection_convention():
    """d = y_wheel - z_body (compression positive) and v its time derivative, by hand."""
    model = load_model("halfcar")
    p = _named(model, model.param_defaults)
    x = np.array([0.01, 0.02, -0.01, 0.015, 0.1, -0.2, 0.3, -0.4])
    d_f = x[2] - (x[0] + p["l_1"] * x[1])
    v_f = x[6] - (x[4] + p["l_1"] * x[5])
    d_r = x[3] - (x[0] - p["l_2"] * x[1])
    v_r = x[7] - (x[4] - p["l_2"] * x[5])
    np.testing.assert_allclose(
        model.port_kinematics(x, np.zeros(2), model.param_defaults),
        [d_f, v_f, d_r, v_r],
        rtol=1e-14,
    )
