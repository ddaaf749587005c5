"""Road profiles: formulas, casadi/numpy agreement, ISO 8608 spectrum, CSV handling, wheel inputs."""

from __future__ import annotations

import itertools
import math

import casadi
import numpy as np
import pytest
from scipy import signal

from derive import SPEC_DIR
from halfcar_opt.engine.excitation import RoadExcitation
from halfcar_opt.engine.model import load_model
from halfcar_opt.engine.roads import (
    ISO_CLASS_GD,
    BumpRoad,
    CsvRoad,
    ISO8608Road,
    SineRoad,
    parse_road,
)
from halfcar_opt.errors import UserError


@pytest.fixture(scope="module")
def halfcar():
    return load_model("halfcar")


def _casadi_eval(road, xs):
    """Evaluate height and slope through an SX function of a symbolic x."""
    x = casadi.SX.sym("x")
    fun = casadi.Function("f", [x], [road.height(x, casadi), road.slope(x, casadi)])
    out = [fun(v) for v in xs]
    return np.array([float(h) for h, _ in out]), np.array([float(s) for _, s in out])


def _central_difference(road, x, h=1e-6):
    return (road.height(x + h) - road.height(x - h)) / (2 * h)


def _write_csv(tmp_path, text, name="road.csv"):
    path = tmp_path / name
    path.write_text(text)
    return path


def test_bump_formula_and_defaults():
    road = parse_road("bump")
    assert isinstance(road, BumpRoad)
    assert road.height(np.array([5.0]))[0] == pytest.approx(0.03)
    # bw/2 is one standard deviation: w(bp + bw/2) = bh exp(-1/2)
    assert road.height(5.5) == pytest.approx(0.03 * math.exp(-0.5))
    assert road.height(0.0) < 1e-20


@pytest.mark.parametrize("text", ["bump", "sine", "iso8608:c"])
def test_slope_matches_finite_difference_and_casadi(text):
    road = parse_road(text, phases="random" if text == "sine" else None, seed=3)
    xs = np.linspace(-2.0, 12.0, 57)
    np.testing.assert_allclose(road.slope(xs), _central_difference(road, xs), atol=1e-6)
    h_cas, s_cas = _casadi_eval(road, xs)
    np.testing.assert_allclose(h_cas, road.height(xs), rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(s_cas, road.slope(xs), rtol=1e-12, atol=1e-15)


def test_sine_components_are_spatial():
    road = SineRoad()
    # zero phases: w(x) = sum A_i sin(2 pi f_i x); at x = 0.25 m the 1 cycle/m term is at its crest
    x = 0.25
    expected = sum(
        a * math.sin(2 * math.pi * f * x)
        for a, f in zip([0.005, 0.003, 0.002, 0.001, 0.0005], [0.1, 0.5, 1, 2, 10], strict=True)
    )
    assert road.height(x) == pytest.approx(expected, rel=1e-14)
    assert road.height(0.0) == 0.0


def test_sine_phases_fixed_random_and_bad_count():
    fixed = parse_road("sine", phases=[0.1, 0.2, 0.3, 0.4, 0.5])
    np.testing.assert_allclose(fixed.phases, [0.1, 0.2, 0.3, 0.4, 0.5])
    r1 = parse_road("sine", phases="random", seed=7)
    r2 = parse_road("sine", phases="random", seed=7)
    r3 = parse_road("sine", phases="random", seed=8)
    np.testing.assert_array_equal(r1.phases, r2.phases)
    assert not np.allclose(r1.phases, r3.phases)
    assert np.all((r1.phases >= 0) & (r1.phases < 2 * math.pi))
    with pytest.raises(UserError, match="5 finite numbers"):
        parse_road("sine", phases=[0.0, 1.0])
    with pytest.raises(UserError, match="'random' or 5"):
        parse_road("sine", phases="fast")


def test_iso8608_psd_matches_target_over_band():
    road = ISO8608Road("C", seed=1)
    dx = 0.1  # Nyquist 5 cycles/m > 2.83
    x = np.arange(0.0, 40000.0, dx)
    w = road.height(x)
    assert np.std(w) == pytest.approx(math.sqrt(road.variance()), rel=0.05)
    n, pxx = signal.welch(w, fs=1.0 / dx, nperseg=2**15)
    # compare band powers: a Welch estimate of a line spectrum is smeared within a band, so the
    # check is on the power per one-third octave (about 8 harmonics each) over 0.011..2.83 cycles/m
    edges = 0.011 * 2.0 ** (np.arange(0, 25) / 3.0)
    ratios = []
    for lo, hi in itertools.pairwise(edges):
        sel = (n >= lo) & (n < hi)
        measured = np.trapezoid(pxx[sel], n[sel])
        target = road.gd_n0 * 0.1**2 * (1.0 / lo - 1.0 / hi)
        ratios.append(measured / target)
    ratios = np.array(ratios)
    assert np.all(np.abs(ratios - 1.0) < 0.25), ratios
    assert np.mean(ratios) == pytest.approx(1.0, abs=0.05)


def test_iso8608_classes_scale_by_four_in_psd():
    x = np.arange(0.0, 5000.0, 0.1)
    psd = {}
    for letter in "CD":
        _, psd[letter] = signal.welch(ISO8608Road(letter, seed=2).height(x), fs=10.0, nperseg=4096)
    np.testing.assert_allclose(psd["D"][1:] / psd["C"][1:], 4.0, rtol=1e-9)
    assert ISO_CLASS_GD["A"] == pytest.approx(16e-6)
    assert ISO_CLASS_GD["H"] / ISO_CLASS_GD["A"] == pytest.approx(4.0**7)


def test_iso8608_bad_class():
    with pytest.raises(UserError, match=r"A\.\.H"):
        parse_road("iso8608:Z")
    with pytest.raises(UserError, match=r"iso8608:<A\.\.H>"):
        parse_road("iso8608")
    assert parse_road("ISO8608:b").road_class == "B"


def test_csv_road_interpolation_hold_and_casadi(tmp_path):
    path = _write_csv(tmp_path, "x,w\n0,0\n1,0.01\n2,0\n4,0.02\n")
    road = parse_road(str(path))
    assert isinstance(road, CsvRoad)
    xs = np.array([-1.0, 0.0, 0.5, 1.5, 3.0, 4.0, 9.0])
    np.testing.assert_allclose(road.height(xs), [0, 0, 0.005, 0.005, 0.01, 0.02, 0.02])
    np.testing.assert_allclose(
        road.slope(np.array([-1.0, 0.5, 1.5, 3.0, 9.0])), [0, 0.01, -0.01, 0.01, 0]
    )
    for sym in (casadi.SX, casadi.MX):
        x = sym.sym("x")
        fun = casadi.Function("f", [x], [road.height(x, casadi), road.slope(x, casadi)])
        for v in (-1.0, 0.5, 1.5, 3.0, 9.0):
            h, s = fun(v)
            assert float(h) == pytest.approx(float(road.height(v)), abs=1e-15)
            assert float(s) == pytest.approx(float(road.slope(np.array([v]))[0]), abs=1e-15)


def test_csv_road_integrates_in_cvodes(tmp_path):
    # dy/dt = w(t): y(T) is the area under the piecewise-linear profile (hold beyond the end)
    path = _write_csv(tmp_path, "x,w\n0,0\n1,1\n2,0\n3,2\n")
    road = CsvRoad(path)
    t = casadi.SX.sym("t")
    y = casadi.SX.sym("y")
    integ = casadi.integrator(
        "I",
        "cvodes",
        {"x": y, "t": t, "ode": road.height(t, casadi)},
        0.0,
        5.0,
        {"abstol": 1e-10, "reltol": 1e-10},
    )
    area = 0.5 + 0.5 + 1.0 + 2.0 * 2.0
    assert float(integ(x0=0)["xf"]) == pytest.approx(area, rel=1e-6)


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("x,w\n0,0\n1,nan\n", r"line 3, column 'w'"),
        ("x,w\n0,0\n1,abc\n", r"line 3, column 'w'"),
        ("x,w\n0,0\n2,0\n1,0\n", r"line 4, column 'x'.*strictly increasing"),
        ("x,w\n0,0\n0,1\n", r"line 3, column 'x'"),
        ("y,w\n0,0\n1,0\n", r"missing column\(s\) \['x'\]"),  # (t, w is a time-based road)
        ("x,w\n0,0\n", r"at least 2 data rows"),
    ],
)
def test_csv_road_bad_input(tmp_path, text, match):
    path = _write_csv(tmp_path, text)
    with pytest.raises(UserError, match=match):
        CsvRoad(path)


def test_unknown_road_and_missing_file():
    with pytest.raises(UserError, match="not a known road"):
        parse_road("cobblestones")
    with pytest.raises(UserError, match="no such file"):
        CsvRoad("/nonexistent/road.csv")


def test_road_inputs_rear_delay(halfcar):
    road = BumpRoad()
    speed = 5.0
    p = halfcar.params()
    wheelbase = p[halfcar.param_names.index("l_1")] + p[halfcar.param_names.index("l_2")]
    excitation = RoadExcitation(halfcar, road)
    t = np.linspace(0.0, 3.0, 301)
    front, rear = excitation.values(t, speed, p)
    np.testing.assert_allclose(front, road.height(speed * t))
    np.testing.assert_allclose(rear, road.height(speed * t - wheelbase))
    # rear sees the front's profile wheelbase/speed later
    assert t[int(np.argmax(rear))] - t[int(np.argmax(front))] == pytest.approx(
        wheelbase / speed, abs=0.011
    )
    ts, ps = casadi.SX.sym("t"), casadi.SX.sym("p", halfcar.np)
    fun = casadi.Function("u", [ts, ps], [excitation.casadi(ts, speed, ps)])
    assert float(fun(1.5, p)[1]) == pytest.approx(road.height(speed * 1.5 - wheelbase))


def test_road_rate_inputs_are_the_time_derivative(tmp_path):
    """A spec with tyre damping takes road_dot = V w'(V t) as an input (analytic slope)."""
    text = (SPEC_DIR / "quartercar.toml").read_text()
    text = text.replace(
        "g = { value = 9.81", 'c_t = { value = 100.0, unit = "N*s/m" }\ng = { value = 9.81', 1
    )
    text = text.replace('force = "k_t*d"', 'force = "k_t*d + c_t*v"', 1)
    spec = tmp_path / "quartercar_tyre_damping.toml"
    spec.write_text(text)
    model = load_model(spec)
    assert model.inputs == ["road", "road_dot"]
    road, speed, h = SineRoad(), 12.0, 1e-6
    t = np.linspace(0.0, 2.0, 201)
    w, w_dot = RoadExcitation(model, road).values(t, speed, model.params())
    numeric = (road.height(speed * (t + h)) - road.height(speed * (t - h))) / (2 * h)
    np.testing.assert_allclose(w, road.height(speed * t))
    np.testing.assert_allclose(w_dot, numeric, atol=1e-6)


@pytest.mark.parametrize("speed", [0.0, -1.0, float("nan")])
def test_road_inputs_bad_speed(halfcar, speed):
    with pytest.raises(UserError, match="speed"):
        RoadExcitation(halfcar, BumpRoad()).values(np.zeros(1), speed, halfcar.params())


def test_describe_is_json_ready():
    import json

    for text in ("bump", "sine", "iso8608:A"):
        json.dumps(parse_road(text).describe())
