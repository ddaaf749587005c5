"""Every optimisation and study command on the quarter car and the full car (issue 12, step 1).

The consistency chain active <= semi-active <= optimal passive <= min(paper, best linear) must
hold on other specs than the half-car; --ports holds the other ports on their passive law; a
sweep of a spec parameter or a law coefficient is the engine's simulation of that change; the
speed sweep of the linear quarter car equals its frequency response (written out here by hand).
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from halfcar_opt.engine.dampers import LinearDamper, load_law
from halfcar_opt.engine.model import load_model
from halfcar_opt.engine.roads import SineRoad
from halfcar_opt.optimize.force import ForceOptimizer
from halfcar_opt.optimize.ride_problem import (
    RideChannels,
    RideSpec,
    make_ride_scenario,
    scenario_data,
    simulate_law,
)
from halfcar_opt.optimize.speed_sweep import SpeedSweep, run_speed_sweep
from halfcar_opt.optimize.sweep import SweepSpec, run_local
from tests.test_optimal_force import _cli


@pytest.mark.parametrize("spec", ["quartercar", "fullcar"])
def test_damper_chain_holds_on_other_specs(spec, tmp_path):
    out = tmp_path / "d.json"
    assert (
        _cli(
            [
                "optimize",
                "damper",
                "--spec",
                spec,
                "--scenarios",
                "bump@10",
                "--dt",
                "0.01",
                "--duration",
                "1.2",
                "--order",
                "3",
                "--starts",
                "0",
                "--chain",
                "--json",
                str(out),
                "--out-law",
                str(tmp_path / "law.toml"),
            ]
        )
        == 0
    )
    data = json.loads(out.read_text())
    assert data["model"] == spec
    tot = data["chain"]["total"]
    assert data["chain"]["holds"]
    assert (
        tot["active"]
        <= tot["semi-active"]
        <= tot["optimal_passive"]
        <= min(tot["paper"], tot["best_linear"])
    )
    # the optimal cubic is clearly better than both references here (measured 0.91 on the
    # quarter car)
    assert tot["optimal_passive"] < 0.95 * min(tot["paper"], tot["best_linear"])


def test_force_on_named_ports_holds_the_others_on_the_law():
    model = load_model("fullcar")
    p = model.param_defaults
    sc = make_ride_scenario(model, p, "bump", 10.0, dt=0.01, t_end=1.0)
    d = scenario_data(model, p, sc)
    law = load_law("linear")
    opt = ForceOptimizer(
        model, p, sc.n_steps, sc.dt, RideSpec(), "active", ["damper_fl", "damper_fr"], law
    )
    sol = opt.solve(d, opt.warm_start(d, law))
    rates = model.port_kinematics(sol.X, d.U, p)[1::2]
    for j in (2, 3):  # rear ports: F = c v at every node
        np.testing.assert_allclose(sol.F[j], law.force(rates[j]), rtol=1e-9, atol=1e-6)
    passive = RideChannels(model, p, RideSpec()).objective_numpy(
        simulate_law(model, p, law, sc).Y, 100.0
    )
    assert sol.objective < passive
    assert _cli(["optimize", "force", "--spec", "fullcar", "--ports", "damper_x"]) == 2


def test_spec_parameter_and_law_coefficient_sweeps_are_simulations():
    model = load_model("quartercar")
    ch = RideChannels(model, model.param_defaults, RideSpec())
    df = run_local(
        SweepSpec(
            "k", (30000.0, 70000.0), (10.0,), ("bump",), dt=0.01, t_end=1.5, model="quartercar"
        ),
        progress=False,
    )
    for k, comfort in zip(df["k"], df["comfort"], strict=True):
        p = model.params({"k": k})
        sc = make_ride_scenario(model, p, "bump", 10.0, dt=0.01, t_end=1.5)
        assert comfort == pytest.approx(
            ch.objective_numpy(simulate_law(model, p, load_law("paper"), sc).Y, 100.0), rel=1e-10
        )
    paper = load_law("paper")
    df = run_local(
        SweepSpec("law:a_7", (1500.0,), (10.0,), ("bump",), dt=0.01, t_end=1.5, model="quartercar"),
        progress=False,
    )
    changed = list(paper.coefficients)
    changed[6] = 1500.0
    law = type(paper)(tuple(changed), velocity_range=paper.velocity_range, outside=paper.outside)
    p = model.param_defaults
    sc = make_ride_scenario(model, p, "bump", 10.0, dt=0.01, t_end=1.5)
    assert df["comfort"].iloc[0] == pytest.approx(
        ch.objective_numpy(simulate_law(model, p, law, sc).Y, 100.0), rel=1e-10
    )
    assert _cli(["study", "damping", "--spec", "quartercar", "--parameter", "I"]) == 2


def test_speed_sweep_is_the_quarter_car_frequency_response():
    """Linear quarter car on the seed's multisine at 5 m/s: every component's period divides the
    10 s window, so the RMS is sqrt(sum |H_i A_i|^2 / 2) with H from the equations of motion."""
    model = load_model("quartercar")
    p = model.param_defaults
    values = dict(zip(model.param_names, p, strict=True))
    M, Mw, k, kt, c = values["M"], values["M_w"], values["k"], values["k_t"], 2417.42
    speed = 5.0
    df = run_speed_sweep(
        model,
        p,
        SineRoad(),
        [LinearDamper(c)],
        SpeedSweep((speed,), ("body_acc",), duration=13.0, window_start=3.0, dt=5e-4),
        progress=False,
    )
    road = SineRoad()
    total = 0.0
    for A, f in zip(road.amplitudes, road.frequencies, strict=True):
        s = 2j * np.pi * f * speed
        K = np.array(
            [[M * s**2 + c * s + k, -(c * s + k)], [-(c * s + k), Mw * s**2 + c * s + k + kt]]
        )
        yb = np.linalg.solve(K, np.array([0.0, kt * A]))[0]
        total += abs(s**2 * yb) ** 2 / 2
    assert df["rms_body_acc"].iloc[0] == pytest.approx(np.sqrt(total), rel=2e-4)  # measured 4e-5


def test_one_law_per_port_is_what_simulation_of_the_saved_laws_gives(tmp_path):
    from halfcar_opt.engine.dampers import read_law_file

    out = tmp_path / "pp.json"
    assert (
        _cli(
            [
                "optimize",
                "damper",
                "--per-port",
                "--order",
                "3",
                "--scenarios",
                "sine@20",
                "--dt",
                "0.01",
                "--duration",
                "1.0",
                "--starts",
                "0",
                "--json",
                str(out),
                "--out-law",
                str(tmp_path / "law.toml"),
            ]
        )
        == 0
    )
    data = json.loads(out.read_text())
    model = load_model("halfcar")
    p = model.param_defaults
    laws = {port: read_law_file(entry["law_file"]) for port, entry in data["per_port"].items()}
    assert set(laws) == {"damper_front", "damper_rear"}
    assert laws["damper_front"].coefficients != laws["damper_rear"].coefficients
    sc = make_ride_scenario(model, p, "sine", 20.0, dt=0.01, t_end=1.0)
    comfort = RideChannels(model, p, RideSpec()).objective_numpy(
        simulate_law(model, p, laws, sc).Y, 100.0
    )
    assert comfort == pytest.approx(data["scenarios"][0]["objective"], rel=1e-9)
    assert comfort < 0.9 * data["objective"]["best_linear"]


@pytest.mark.parametrize("spec", ["quartercar", "fullcar"])
def test_force_and_study_commands_on_other_specs(spec, tmp_path):
    semi, act = tmp_path / "semi.json", tmp_path / "act.json"
    common = ["--spec", spec, "--speed", "10", "--dt", "0.01", "--duration", "1.2"]
    assert _cli(["optimize", "force", *common, "--mode", "semi-active", "--json", str(semi)]) == 0
    assert _cli(["optimize", "force", *common, "--json", str(act)]) == 0
    s, a = json.loads(semi.read_text())["objective"], json.loads(act.read_text())["objective"]
    assert a["optimal"] <= s["optimal"] <= min(s["linear"], s["paper"])
    out = tmp_path / "study.json"
    assert (
        _cli(
            [
                "study",
                "damping",
                "--spec",
                spec,
                "--values",
                "1000:5000:5",
                "--speeds",
                "10",
                "--dt",
                "0.01",
                "--duration",
                "1.2",
                "--json",
                str(out),
            ]
        )
        == 0
    )
    best = json.loads(out.read_text())["best_per_speed"][0]
    assert best["comfort"] >= s["optimal"]  # no linear damper beats the semi-active optimum
