"""study damping: sweep metrics against the engine's simulation, threads and a local Dask cluster
giving identical numbers, Pareto and best-per-speed logic, and clear errors for bad grids."""

from __future__ import annotations

import json

import numpy as np
import pytest

from halfcar_opt.engine.dampers import LinearDamper, load_law
from halfcar_opt.engine.model import load_model
from halfcar_opt.errors import UserError
from halfcar_opt.optimize.damper import best_linear
from halfcar_opt.optimize.ride_problem import (
    RideChannels,
    RideSpec,
    make_ride_scenario,
    simulate_law,
)
from halfcar_opt.optimize.sweep import (
    SweepSpec,
    best_per_speed,
    pareto_mask,
    parse_range,
    run_dask,
    run_local,
)
from halfcar_opt.results import validate
from tests.test_optimal_force import _cli

MODEL = load_model("halfcar")
P = MODEL.param_defaults
SMALL = SweepSpec("c", (800.0, 2000.0, 3500.0, 6000.0), (5.0, 10.0), ("bump",), dt=0.01, t_end=2.0)


@pytest.fixture(scope="module")
def local():
    return run_local(SMALL, threads=2, chunk=3, progress=False)


def test_metrics_are_the_simulated_run(local):
    ch = RideChannels(MODEL, P, RideSpec())
    for c, speed in ((2000.0, 5.0), (6000.0, 10.0)):
        sc = make_ride_scenario(MODEL, P, "bump", speed, dt=0.01, t_end=2.0)
        run = simulate_law(MODEL, P, LinearDamper(c), sc)
        row = local[(local["c"] == c) & (local["speed"] == speed)].iloc[0]
        assert row["comfort"] == pytest.approx(ch.objective_numpy(run.Y, 100.0), rel=1e-12)
        travel = max(np.max(np.abs(run.channel(n))) for n in ("defl_front", "defl_rear"))
        assert row["travel"] == pytest.approx(travel, rel=1e-12)
        holding = max(
            np.sqrt(np.mean(run.channel(n) ** 2)) / s
            for n, s in zip(("tyre_force_front", "tyre_force_rear"), ch.static_load, strict=True)
        )
        assert row["road_holding"] == pytest.approx(holding, rel=1e-12)


def test_dask_local_cluster_gives_identical_results(local):
    dask = run_dask(SMALL, workers=2, chunk=3, progress=False)
    cols = ["comfort", "road_holding", "travel", "tyre_min"]
    np.testing.assert_array_equal(dask[cols].to_numpy(), local[cols].to_numpy())
    assert list(dask["c"]) == list(local["c"])


def test_scale_sweep_at_one_is_the_base_law():
    sw = SweepSpec("scale", (1.0,), (7.5,), ("sine",), dt=0.01, t_end=2.0)
    df = run_local(sw, progress=False)
    sc = make_ride_scenario(MODEL, P, "sine", 7.5, dt=0.01, t_end=2.0)
    run = simulate_law(MODEL, P, load_law("paper"), sc)
    ch = RideChannels(MODEL, P, RideSpec())
    assert df["comfort"].iloc[0] == pytest.approx(ch.objective_numpy(run.Y, 100.0), rel=1e-12)


def test_best_per_speed_brackets_the_1d_optimum():
    values = tuple(np.linspace(1000.0, 6000.0, 51).tolist())
    sw = SweepSpec("c", values, (10.0,), ("bump",), dt=0.01, t_end=2.0)
    best = best_per_speed(sw, run_local(sw, progress=False))
    sc = make_ride_scenario(MODEL, P, "bump", 10.0, dt=0.01, t_end=2.0)
    c_opt = float(best_linear(MODEL, P, [sc], RideSpec()).theta[0])
    assert abs(best["c"].iloc[0] - c_opt) <= values[1] - values[0]


def test_pareto_mask():
    pts = np.array([[1, 5, 1], [2, 2, 1], [3, 3, 1], [5, 1, 1], [2, 2, 2]], dtype=float)
    assert pareto_mask(pts).tolist() == [True, True, False, True, False]


@pytest.mark.parametrize("text", ["5:1:3", "a:b:c", "", "1:2:0"])
def test_bad_ranges(text):
    with pytest.raises(UserError):
        parse_range(text, "--values")


def test_cli_study(tmp_path, capsys):
    out = tmp_path / "s.json"
    assert (
        _cli(
            [
                "study",
                "damping",
                "--values",
                "1000:4000:4",
                "--speeds",
                "5,10",
                "--dt",
                "0.01",
                "--duration",
                "1.5",
                "--json",
                str(out),
                "--plot",
                str(tmp_path / "s.png"),
                "--out",
                str(tmp_path / "s.csv"),
            ]
        )
        == 0
    )
    data = json.loads(out.read_text())
    validate(data)  # against halfcar_opt/schemas/study_damping.schema.json
    assert data["runs"] == 8 and len(data["best_per_speed"]) == 2
    assert _cli(["study", "damping", "--speeds", "10:5:3"]) == 2
    assert _cli(["study", "damping", "--values=-100,200"]) == 2
    assert _cli(["study", "damping", "--roads", " , "]) == 2
    err = capsys.readouterr().err
    assert "range start must be below its end" in err and "empty" in err
