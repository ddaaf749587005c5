"""Every tool runs the new language (issue 11 §4): ``simulate --inputs/--initial`` and ``fit model``
on a free coordinate, a driven point and internal states (export-c: tests/test_export_c.py)."""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from scipy.integrate import solve_ivp
from test_free_coordinates import _command, _stage_by_hand, _stage_record

from halfcar_opt import cli
from halfcar_opt.engine.formats import split_unit
from halfcar_opt.engine.model import load_model


def _read(path) -> pd.DataFrame:
    """A command's CSV: headers carry units (docs/results.md), stripped here to the channel names."""
    frame = pd.read_csv(path)
    frame.columns = [split_unit(c)[0] for c in frame.columns]
    return frame


def _model(name: str):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return load_model(name)


def test_simulate_a_free_stage_from_recorded_inputs_and_a_given_state(tmp_path: Path, capsys):
    t = np.arange(0, 2.0, 1e-3)
    u = _command(t, seed=2)
    pd.DataFrame({"t": t, "u": u}).to_csv(tmp_path / "u.csv", index=False, float_format="%.17g")
    out = tmp_path / "run.csv"
    assert (
        cli.main(
            [
                "simulate",
                "--spec",
                "friction_stage",
                "--inputs",
                str(tmp_path / "u.csv"),
                "--initial",
                "x=0.1",
                "--initial",
                "x_dot=0.05",
                "--param",
                "F_c=1.0",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    assert "friction_stage: inputs" in capsys.readouterr().out
    run = _read(out)
    model = _model("friction_stage")
    named = dict(zip(model.param_names, model.params(F_c=1.0), strict=True))
    ref = solve_ivp(
        _stage_by_hand(named, lambda s: np.interp(s, t, u)),
        (0, t[-1]),
        [0.1, 0.05],
        t_eval=t,
        rtol=1e-11,
        atol=1e-13,
        method="DOP853",
        max_step=1e-3,
    )
    np.testing.assert_allclose(run["position"], ref.y[0], atol=1e-6)
    assert (
        cli.main(
            [
                "simulate",
                "--spec",
                "friction_stage",
                "--inputs",
                str(tmp_path / "u.csv"),
                "--initial",
                "q=1",
            ]
        )
        == 2
    )
    assert "has no state 'q' (has: x, x_dot)" in capsys.readouterr().err


def test_simulate_a_driven_rig_and_internal_states_from_recorded_inputs(tmp_path: Path, capsys):
    t = np.arange(0, 1.0, 5e-4)
    stroke = 0.01 * np.sin(2 * np.pi * 2 * t)
    pd.DataFrame({"t": t, "stroke": stroke}).to_csv(
        tmp_path / "s.csv", index=False, float_format="%.17g"
    )
    assert (
        cli.main(
            [
                "simulate",
                "--spec",
                "damper_rig",
                "--inputs",
                str(tmp_path / "s.csv"),
                "--damper",
                "linear",
                "--out",
                str(tmp_path / "rig.csv"),
            ]
        )
        == 0
    )
    rig = _read(tmp_path / "rig.csv")
    c = 2417.42  # the linear law; at 2 Hz the rod compliance is negligible: load cell = c v_stroke
    late = rig["t"] > 0.2
    np.testing.assert_allclose(
        rig["load_cell"][late], c * np.gradient(stroke, t)[late], rtol=0, atol=0.01 * c * 0.13
    )
    road = 0.02 * np.sin(2 * np.pi * 1.5 * t)
    volt = (t > 0.5).astype(float)
    pd.DataFrame({"t": t, "road": road, "u_V": volt}).to_csv(tmp_path / "q.csv", index=False)
    assert (
        cli.main(
            [
                "simulate",
                "--spec",
                "qcar_maxwell_boucwen",
                "--inputs",
                str(tmp_path / "q.csv"),
                "--out",
                str(tmp_path / "q_out.csv"),
            ]
        )
        == 0
    )
    q = _read(tmp_path / "q_out.csv")
    assert "no damper port" in capsys.readouterr().out
    assert np.max(np.abs(q["mr_z"])) > 1e-4 and np.max(np.abs(q["mount_force"])) > 1.0


def test_fit_model_command_recovers_the_stage_with_its_initial_state_estimated(tmp_path: Path):
    truth = {"m": 3.0, "c": 12.0, "offset": 0.8}
    rec = _stage_record(truth, seed=7, sigma=2e-5)
    path = tmp_path / "stage.csv"
    rec.to_frame().to_csv(path, index=False, float_format="%.12g")
    out = tmp_path / "fit.json"
    assert (
        cli.main(
            [
                "fit",
                "model",
                str(path),
                "--spec",
                "friction_stage",
                "--free",
                "m,c,offset",
                "--start",
                "m=2,c=15,offset=0",
                "--outputs",
                "position",
                "--substeps",
                "2",
                "--json",
                str(out),
            ]
        )
        == 0
    )
    doc = json.loads(out.read_text())
    for name, value in truth.items():
        d = doc["parameters"][name]
        assert abs(d["value"] - value) < 2 * d["stderr"], (name, d)
    assert doc["train"]["rmse"]["position"] == pytest.approx(2e-5, rel=0.15)
