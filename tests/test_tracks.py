"""Two-track roads, the ISO road's fade-in and time-based profiles (issue 12, step 2)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import quad

from halfcar_opt.engine.dampers import load_law
from halfcar_opt.engine.excitation import RoadExcitation
from halfcar_opt.engine.integrators import Simulator
from halfcar_opt.engine.model import load_model
from halfcar_opt.engine.roads import ISO8608Road, parse_road
from halfcar_opt.engine.run_metrics import liftoff_messages
from halfcar_opt.engine.system import ClosedLoop
from halfcar_opt.engine.tracks import isotropic_coherence, right_track
from halfcar_opt.errors import UserError


def _isotropic_psd(eta: float, kappa: float) -> float:
    """2-D isotropic PSD ~ |k|^-3 at (kappa, eta) [rad/m] (its 1-D along-track PSD ~ kappa^-2)."""
    return (kappa**2 + eta**2) ** -1.5


def test_coherence_is_the_isotropic_surface_integral():
    """rho = G_b / G of a 2-D isotropic PSD ~ k^-3 (1-D ~ n^-2), by quadrature, not the Bessel form."""
    b = 1.5
    for n in (0.02, 0.1, 0.3, 1.0):
        kappa = 2 * math.pi * n
        cross = quad(_isotropic_psd, 0, np.inf, args=(kappa,), weight="cos", wvar=b)[0]
        direct = quad(_isotropic_psd, 0, np.inf, args=(kappa,))[0]
        assert isotropic_coherence(np.array([n]), b)[0] == pytest.approx(
            cross / direct, rel=1e-6, abs=1e-7
        )
    assert isotropic_coherence(np.array([0.0]), b)[0] == 1.0


def test_right_track_has_the_psd_and_the_cross_spectrum_on_average():
    """Over 400 seeds: E[A_R^2] / A^2 = 1 and E[A_R cos(phi_L - phi_R)] / A = rho per harmonic."""
    b = 1.5
    ratio, cross = [], []
    for seed in range(400):
        left = ISO8608Road("C", seed, components=40, fade_in=0)
        right = right_track(left, b, seed)
        ratio.append((right.amplitudes / left.amplitudes) ** 2)
        cross.append(right.amplitudes / left.amplitudes * np.cos(left.phases - right.phases))
    rho = isotropic_coherence(left.frequencies, b)
    sigma = np.sqrt((1 - rho**2) / 2 / 400) + 1e-12
    assert np.all(np.abs(np.mean(cross, axis=0) - rho) < 5 * sigma)
    assert np.all(np.abs(np.mean(ratio, axis=0) - 1) < 5 * 2 * sigma + 1e-9)
    assert rho[0] > 0.98 and rho[-1] < 0.01  # long waves common to both tracks, short independent


def _fullcar_run(road_text: str, speed: float = 20.0):
    model = load_model("fullcar")
    p = model.param_defaults
    t = np.arange(0, 4.0001, 0.002)
    sim = Simulator(
        ClosedLoop(model, load_law("linear")),
        RoadExcitation(model, parse_road(road_text)),
        t,
        "rk4",
        compile_c=False,
    )
    return sim.run(p, speed=speed, check_range=False)


def test_full_car_rolls_on_a_two_track_road_and_not_on_one_track():
    iso = _fullcar_run("iso8608:C")
    same = _fullcar_run("sine")
    roll, pitch = (np.sqrt(np.mean(iso.channel(c) ** 2)) for c in ("roll", "pitch"))
    assert roll > 0.5 * pitch > 0  # measured roll 6.9e-3 rad RMS, pitch 3.9e-3 at 20 m/s
    assert np.max(np.abs(same.channel("roll"))) < 1e-12
    # the left wheels run the single-track profile, the right ones another
    np.testing.assert_allclose(iso.channel("road_fl"), parse_road("iso8608:C").height(20.0 * iso.t))
    assert not np.allclose(iso.channel("road_fl"), iso.channel("road_fr"))
    with pytest.raises(UserError, match="track"):
        parse_road("iso8608:C:track=-1")


def test_iso_road_fades_in_so_no_lift_off_at_t0():
    model = load_model("halfcar")
    p = model.param_defaults

    def run(text: str):
        road = parse_road(text)
        sim = Simulator(
            ClosedLoop(model, load_law("paper")),
            RoadExcitation(model, road),
            np.arange(0, 1.0001, 0.001),
            "rk4",
            compile_c=False,
        )
        return road, liftoff_messages(sim.run(p, speed=10.0, check_range=False), model, p)

    stepped, messages = run("iso8608:D:fade=0")  # the case: -43 mm under the front tyre
    assert stepped.height(0.0) == pytest.approx(-0.0429, abs=2e-4)
    assert messages and "first at t = 0 s" in messages[0]
    faded, messages = run("iso8608:D")
    assert faded.height(0.0) == 0.0 and faded.height(-2.3) == 0.0
    assert messages == []
    x = np.linspace(-1, 12, 2601)
    np.testing.assert_allclose(
        faded.slope(x)[1:-1],
        np.gradient(faded.height(x), x)[1:-1],
        atol=2e-3 * np.max(np.abs(faded.slope(x))),
    )
    np.testing.assert_array_equal(faded.height(x[x >= 10]), stepped.height(x[x >= 10]))


def test_time_based_profile_is_the_same_under_the_front_wheel_at_any_speed(tmp_path):
    path = tmp_path / "rig.csv"
    t = np.linspace(0, 2, 201)
    path.write_text("t,w\n" + "\n".join(f"{a},{0.01 * math.sin(6 * a)}" for a in t))
    model = load_model("halfcar")
    p = model.param_defaults
    exc = RoadExcitation(model, parse_road(str(path)))
    grid = np.linspace(0, 2, 41)
    slow, fast = exc.values(grid, 5.0, p), exc.values(grid, 20.0, p)
    np.testing.assert_allclose(slow[0], fast[0])
    np.testing.assert_allclose(slow[0], np.interp(grid, t, 0.01 * np.sin(6 * t)))
    delay = 2.3 / 5.0
    np.testing.assert_allclose(slow[1], np.interp(grid - delay, t, 0.01 * np.sin(6 * t)))


def test_track_width_parameter_sets_the_coherence():
    """--param b (the spec's track width) gives the right track of that width, not the default's."""
    model = load_model("fullcar")
    road = parse_road("iso8608:C:fade=0")
    x = np.linspace(0.0, 60.0, 601)
    fr = model.inputs.index("road_fr")
    narrow = model.params({"b": 1.0})
    got = RoadExcitation(model, road, narrow).values(x / 20.0, 20.0, narrow)[fr]
    want = right_track(road, 1.0, road.seed).height(x)
    np.testing.assert_allclose(got, want, atol=1e-15)
    default = RoadExcitation(model, road).values(x / 20.0, 20.0, model.param_defaults)[fr]
    assert np.max(np.abs(default - got)) > 1e-4  # the default 1.5 m is another track


def test_two_measured_tracks(tmp_path):
    """tracks:LEFT:RIGHT: the left file under the left wheels, the right file under the right,
    the rear wheels a wheelbase behind."""
    import pandas as pd

    x = np.linspace(0.0, 50.0, 501)
    left, right = 0.01 * np.sin(0.7 * x), 0.02 * np.cos(0.3 * x)
    pd.DataFrame({"x": x, "w": left}).to_csv(tmp_path / "l.csv", index=False)
    pd.DataFrame({"x": x, "w": right}).to_csv(tmp_path / "r.csv", index=False)
    road = parse_road(f"tracks:{tmp_path / 'l.csv'}:{tmp_path / 'r.csv'}")
    model = load_model("fullcar")
    p = model.param_defaults
    t = np.linspace(0.5, 2.0, 31)
    u = RoadExcitation(model, road).values(t, 10.0, p)
    wb = 2.3
    for name, profile, back in (
        ("road_fl", left, 0),
        ("road_fr", right, 0),
        ("road_rl", left, wb),
        ("road_rr", right, wb),
    ):
        np.testing.assert_allclose(
            u[model.inputs.index(name)], np.interp(10 * t - back, x, profile)
        )
    run = _fullcar_run(f"tracks:{tmp_path / 'l.csv'}:{tmp_path / 'r.csv'}")
    assert np.max(np.abs(run.channel("roll"))) > 1e-4  # different tracks: the car rolls
    with pytest.raises(UserError, match="right track"):
        parse_road(f"tracks:{tmp_path / 'l.csv'}:{tmp_path / 'missing.csv'}")
