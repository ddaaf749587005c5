"""Frequency response from the linearisation (issue 12, step 4): against the quarter car's
equations written out here, and against the steady state of a time simulation."""

from __future__ import annotations

import math

import numpy as np
import pytest

from halfcar_opt.engine.dampers import LinearDamper, load_law
from halfcar_opt.engine.frequency import frequency_response, steady_state_ratio
from halfcar_opt.engine.model import load_model
from tests.test_optimal_force import _cli

MODEL = load_model("quartercar")
P = MODEL.param_defaults
C = 2417.42


def _by_hand(f: float) -> dict[str, complex]:
    """Body acceleration, deflection (compression +) and tyre force per metre of road."""
    v = dict(zip(MODEL.param_names, P, strict=True))
    M, Mw, k, kt = v["M"], v["M_w"], v["k"], v["k_t"]
    s = 2j * math.pi * f
    K = np.array([[M * s**2 + C * s + k, -(C * s + k)], [-(C * s + k), Mw * s**2 + C * s + k + kt]])
    yb, yw = np.linalg.solve(K, np.array([0.0, kt]))
    return {"body_acc": s**2 * yb, "defl": yw - yb, "tyre_force": kt * (1 - yw)}


def test_linearised_response_is_the_quarter_car_equations():
    f = np.array([0.3, 1.2, 1.5, 4.0, 10.9, 30.0])
    H = frequency_response(MODEL, P, LinearDamper(C), "road", ["body_acc", "defl", "tyre_force"], f)
    for k, fk in enumerate(f):
        ref = _by_hand(fk)
        for i, name in enumerate(("body_acc", "defl", "tyre_force")):
            assert abs(H[i, k] - ref[name]) <= 1e-9 * abs(ref[name])


@pytest.mark.parametrize("f", [0.8, 1.5, 9.0])
def test_transmissibility_is_the_simulated_steady_state(f):
    law = load_law("linear")
    H = frequency_response(MODEL, P, law, "road", ["body_disp", "body_acc"], np.array([f]))[:, 0]
    simulated = steady_state_ratio(MODEL, P, law, "road", ["body_disp", "body_acc"], f)
    for h, sim in zip(H, simulated, strict=True):
        assert abs(sim - h) <= 1e-4 * abs(h)  # measured 1e-8 .. 1e-7


def test_cli_frequency(tmp_path, capsys):
    assert (
        _cli(
            [
                "study",
                "frequency",
                "--spec",
                "fullcar",
                "--input",
                "road_fl",
                "--outputs",
                "body_acc,roll_acc",
                "--freqs",
                "0.5:20:50",
                "--out",
                str(tmp_path / "f.csv"),
                "--plot",
                str(tmp_path / "f.png"),
            ]
        )
        == 0
    )
    assert (tmp_path / "f.png").exists()
    assert _cli(["study", "frequency", "--spec", "quartercar", "--input", "floor"]) == 2
    assert _cli(["study", "frequency", "--spec", "quartercar", "--freqs", "0:10:5"]) == 2
    assert "no input 'floor'" in capsys.readouterr().err


HALF = load_model("halfcar")


@pytest.mark.parametrize("f", [1.0, 2.7, 9.0])
def test_road_response_with_the_rear_delay_is_the_simulated_steady_state(f):
    """One road profile under both axles, the rear a wheelbase / speed later: the linearised
    response against an RK4 run on a sinusoidal road (the engine's road excitation, not the
    phasor formula)."""
    from halfcar_opt.engine.frequency import road_response

    p, law, outs = HALF.param_defaults, load_law("linear"), ["body_disp", "pitch", "defl_rear"]
    H = road_response(HALF, p, law, outs, np.array([f]), 15.0)[:, 0]
    simulated = steady_state_ratio(HALF, p, law, "", outs, f, speed=15.0)
    for h, sim in zip(H, simulated, strict=True):
        assert abs(sim - h) <= 1e-4 * abs(h)  # measured 5e-9 .. 2e-7
    # the delay matters: without it (both axles in phase) the pitch would be another number
    front = frequency_response(HALF, p, law, "road_front", ["pitch"], np.array([f]))[0, 0]
    rear = frequency_response(HALF, p, law, "road_rear", ["pitch"], np.array([f]))[0, 0]
    assert abs(H[1] - (front + rear)) > 0.05 * abs(H[1])
    tau = 2.3 / 15.0  # l_1 + l_2 over the speed
    assert H[1] == pytest.approx(front + rear * np.exp(-2j * math.pi * f * tau), rel=1e-12)


def test_cli_frequency_road_profile(tmp_path, capsys):
    args = ["study", "frequency", "--spec", "halfcar", "--speed", "15", "--outputs", "pitch"]
    assert (
        _cli([*args, "--freqs", "0.5:5:20", "--check", "1.2", "--json", str(tmp_path / "f.json")])
        == 0
    )
    out = capsys.readouterr().out
    assert "road profile at 15 m/s" in out
    assert _cli(["study", "frequency", "--spec", "seat", "--speed", "15"]) == 2
