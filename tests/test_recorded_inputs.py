"""simulate --inputs REC (issue 12, step 5): a seat on a recorded floor motion against an
independent SciPy integration of the seat's equation written out here."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from scipy.integrate import solve_ivp

from halfcar_opt.engine.formats import split_unit
from tests.test_optimal_force import _cli

SEAT = Path(__file__).parent / "specs" / "seat.toml"
M, K, C, G = 80.0, 60000.0, 900.0, 9.81


def _floor(tmp_path: Path, column: str = "floor") -> tuple[Path, np.ndarray, np.ndarray]:
    t = np.arange(0, 4.0 + 1e-9, 0.002)
    w = (
        0.01 * np.sin(2 * np.pi * 1.3 * t)
        + 0.004 * np.sin(2 * np.pi * 4.1 * t + 1)
        + 0.002 * np.sin(2 * np.pi * 9 * t + 2)
        + 0.005
    )  # not at zero at t = 0
    path = tmp_path / "floor.csv"
    pd.DataFrame({"t": t, column: w}).to_csv(path, index=False)
    return path, t, w


def test_seat_on_a_recorded_floor_matches_scipy(tmp_path):
    path, tr, w = _floor(tmp_path)
    out = tmp_path / "seat.csv"
    assert _cli(["simulate", "--spec", str(SEAT), "--inputs", str(path), "--out", str(out)]) == 0
    run = _read(out)
    w_dot = np.gradient(w, tr)  # the documented rate of a recorded input without its _dot column

    def rhs(t: float, x: np.ndarray) -> list[float]:
        floor, floor_dot = np.interp(t, tr, w), np.interp(t, tr, w_dot)
        return [x[1], (-M * G + K * (floor - x[0]) + C * (floor_dot - x[1])) / M]

    y0 = w[0] - M * G / K  # at rest on the floor's first height
    sol = solve_ivp(
        rhs,
        (0, run["t"].iloc[-1]),
        [y0, 0.0],
        method="DOP853",
        t_eval=run["t"],
        rtol=1e-11,
        atol=1e-13,
        max_step=0.002,
    )
    y, yd = sol.y
    acc = (-M * G + K * (np.interp(sol.t, tr, w) - y) + C * (np.interp(sol.t, tr, w_dot) - yd)) / M
    disp = y + M * G / K  # from static equilibrium
    for name, ref in (("seat_acc", acc), ("seat_disp", disp)):
        err = np.sqrt(np.mean((run[name] - ref) ** 2)) / np.sqrt(np.mean(ref**2))
        assert err < 1e-4, (name, err)
    np.testing.assert_allclose(run["floor"], np.interp(run["t"], tr, w), atol=1e-12)


def test_a_recording_without_the_input_exits_2(tmp_path, capsys):
    path, _, _ = _floor(tmp_path, column="acc_floor")
    assert _cli(["simulate", "--spec", str(SEAT), "--inputs", str(path)]) == 2
    assert "floor" in capsys.readouterr().err


@pytest.mark.parametrize("integrator", ["rk4"])
def test_road_inputs_from_a_recording(tmp_path, integrator):
    """A quarter car's road from a recording equals the same road driven at a speed."""
    t = np.arange(0, 3.0 + 1e-9, 0.001)
    x = 5.0 * t
    w = 0.03 * np.exp(-((x - 5.0) ** 2) / (2 * 0.5**2))
    rec = tmp_path / "road.csv"
    pd.DataFrame({"t": t, "road": w}).to_csv(rec, index=False)
    a, b = tmp_path / "a.csv", tmp_path / "b.csv"
    assert (
        _cli(
            [
                "simulate",
                "--spec",
                "quartercar",
                "--inputs",
                str(rec),
                "--integrator",
                integrator,
                "--damper",
                "linear",
                "--out",
                str(a),
            ]
        )
        == 0
    )
    assert (
        _cli(
            [
                "simulate",
                "--spec",
                "quartercar",
                "--road",
                "bump",
                "--speed",
                "5",
                "--duration",
                "3",
                "--integrator",
                integrator,
                "--damper",
                "linear",
                "--out",
                str(b),
            ]
        )
        == 0
    )
    ra, rb = _read(a), _read(b)
    err = np.sqrt(np.mean((ra["body_acc"] - rb["body_acc"]) ** 2)) / np.sqrt(
        np.mean(rb["body_acc"] ** 2)
    )
    assert err < 1e-3  # linear interpolation of a 1 kHz recording


def test_seat_value_is_the_seat_transmissibility_at_one_frequency(tmp_path, capsys):
    """Floor A sin(2 pi f t): SEAT = 100 |seat_acc / floor_acc| at f (the weighting cancels),
    with the ratio from the linearisation (study frequency's engine)."""
    from halfcar_opt.engine.dampers import load_law
    from halfcar_opt.engine.frequency import frequency_response
    from halfcar_opt.engine.model import load_model

    f = 3.0
    t = np.arange(0, 30.0 + 1e-9, 0.002)
    path = tmp_path / "floor.csv"
    pd.DataFrame({"t": t, "floor": 0.005 * np.sin(2 * np.pi * f * t)}).to_csv(path, index=False)
    assert (
        _cli(
            [
                "simulate",
                "--spec",
                str(SEAT),
                "--inputs",
                str(path),
                "--integrator",
                "rk4",
                "--seat",
                "seat_acc:floor",
            ]
        )
        == 0
    )
    out = capsys.readouterr().out
    seat = float(out.split("seat_rms_percent:")[1].split()[0])
    model = load_model(str(SEAT))
    H = (
        frequency_response(
            model, model.param_defaults, load_law("linear"), "floor", ["seat_acc"], np.array([f])
        )[0, 0]
        / (2 * np.pi * f) ** 2
    )
    assert seat == pytest.approx(100 * abs(H), rel=5e-3)
    assert _cli(["simulate", "--spec", str(SEAT), "--inputs", str(path), "--seat", "x:floor"]) == 2


def _read(path):
    """A result CSV with its ``name [unit]`` headers reduced to the names."""
    frame = pd.read_csv(path)
    frame.columns = [split_unit(c)[0] for c in frame.columns]
    return frame


def test_optimize_damper_designs_the_seat_damper_on_a_floor_recording(tmp_path):
    """optimize damper on the shipped seat (its port seat_damper) with the scenario inputs:FILE:
    the law it writes, run by simulate --inputs on the same recording, gives its objective; the
    designed damper beats no seat damper and the paper law."""
    import json

    from halfcar_opt.engine.dampers import LinearDamper

    t = np.arange(0, 6.0 + 1e-9, 0.005)
    w = 0.004 * np.sin(2 * np.pi * 1.1 * t) + 0.003 * np.sin(2 * np.pi * 2.9 * t + 1.0)
    w += 0.001 * np.sin(2 * np.pi * 8.5 * t + 2.0) + 0.002  # not at zero at t = 0
    floor = tmp_path / "floor.csv"
    pd.DataFrame({"t": t, "floor": w}).to_csv(floor, index=False)
    law, doc = tmp_path / "seat_law.toml", tmp_path / "d.json"
    args = ["optimize", "damper", "--spec", "seat", "--scenarios", f"inputs:{floor}"]
    args += ["--comfort", "seat_acc", "--rattle", "0.05", "--starts", "0", "--law", "table:4"]
    assert _cli([*args, "--range=-0.3:0.3", "--out-law", str(law), "--json", str(doc)]) == 0
    result = json.loads(doc.read_text())
    objective = result["objective"]
    assert objective["optimal"] <= objective["best_linear"] * (1 + 1e-9) < objective["paper"]

    def seat_rms(damper: Path) -> float:
        out = tmp_path / f"{damper.stem}.csv"
        run = ["simulate", "--spec", "seat", "--inputs", str(floor), "--integrator", "rk4"]
        assert _cli([*run, "--damper", str(damper), "--out", str(out)]) == 0
        return float(np.sqrt(np.mean(_read(out)["seat_acc"] ** 2)))

    assert seat_rms(law) == pytest.approx(objective["optimal"], rel=1e-6)
    none = tmp_path / "none.toml"
    LinearDamper(0.0).save(none)
    assert objective["optimal"] < 0.8 * seat_rms(none)  # measured 1.243 against 1.863 m/s^2
