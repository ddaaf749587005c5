"""optimize suspension (issue 12, step 3): springs and dampers against comfort, road holding and
travel on the quarter car; the front dominates the default and every point, re-simulated by
``simulate``, meets its limits."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from halfcar_opt import results
from halfcar_opt.engine.dampers import LinearDamper
from halfcar_opt.engine.formats import split_unit
from halfcar_opt.engine.model import load_model
from tests.test_optimal_force import _cli


@pytest.fixture(scope="module")
def result(tmp_path_factory):
    out = tmp_path_factory.mktemp("susp") / "s.json"
    assert (
        _cli(
            [
                "optimize",
                "suspension",
                "--spec",
                "quartercar",
                "--scenarios",
                "iso8608:C@20",
                "--dt",
                "0.01",
                "--duration",
                "4",
                "--front",
                "4",
                "--json",
                str(out),
            ]
        )
        == 0
    )
    doc = json.loads(out.read_text())
    results.validate(doc)  # halfcar_opt/schemas/optimize_suspension.schema.json
    return doc


def test_front_dominates_the_default_design(result):
    d0 = result["default"]
    front = result["front"]
    assert any(
        p["comfort"] <= d0["comfort"]
        and p["holding"] <= d0["holding"]
        and (p["comfort"] < d0["comfort"] or p["holding"] < d0["holding"])
        for p in front
    )
    comfort = [p["comfort"] for p in front]
    holding = [p["holding"] for p in front]
    assert all(np.diff(holding) > 0) and all(np.diff(comfort) < 0)  # a trade-off, not a point


def test_every_front_point_meets_its_limits_when_simulate_runs_it(result, tmp_path):
    model = load_model("quartercar")
    for k, point in enumerate(result["front"]):
        values = point["values"]
        law = tmp_path / f"c{k}.toml"
        LinearDamper(values["c"]).save(law)
        csv = tmp_path / f"run{k}.csv"
        assert (
            _cli(
                [
                    "simulate",
                    "--spec",
                    "quartercar",
                    "--road",
                    "iso8608:C",
                    "--speed",
                    "20",
                    "--integrator",
                    "rk4",
                    "--dt",
                    "0.01",
                    "--duration",
                    "4",
                    "--param",
                    f"k={values['k']!r}",
                    "--damper",
                    str(law),
                    "--out",
                    str(csv),
                ]
            )
            == 0
        )
        run = _read(csv)
        p = model.params({"k": values["k"]})
        offset = model.output_offset(p)
        static_load = abs(offset[model.index("outputs", "tyre_force")])
        holding = np.sqrt(np.mean(run["tyre_force"] ** 2)) / static_load
        assert point["holding_limit"] is None or holding <= point["holding_limit"]
        assert holding == pytest.approx(point["holding"], rel=1e-6)
        assert np.max(np.abs(run["defl"])) <= 0.075
        assert offset[model.index("outputs", "defl")] <= 0.25  # static sag
        assert np.sqrt(np.mean(run["body_acc"] ** 2)) == pytest.approx(point["comfort"], rel=1e-6)


def test_bad_design_names_exit_2():
    assert _cli(["optimize", "suspension", "--spec", "quartercar", "--design", "k,zz"]) == 2
    assert _cli(["optimize", "suspension", "--spec", "quartercar", "--travel", "max:1"]) == 2


def _read(path):
    """A result CSV with its ``name [unit]`` headers reduced to the names."""
    frame = pd.read_csv(path)
    frame.columns = [split_unit(c)[0] for c in frame.columns]
    return frame
