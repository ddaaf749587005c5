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


# -- springs and dampers per element (issue 12, closing note item 2) --------------------------
def _halfcar_problem(design: list[str]):
    from halfcar_opt.optimize.ride_problem import RideSpec, parse_ride_scenarios
    from halfcar_opt.optimize.suspension import SuspensionLimits, SuspensionProblem

    model = load_model("halfcar")
    p = model.param_defaults
    scenarios = parse_ride_scenarios(model, p, ["iso8608:C@20"], 0.01, 3.0)
    return SuspensionProblem(
        model, p, scenarios, RideSpec(), design, SuspensionLimits(None, 0.075, "peak", 0.25)
    )


@pytest.fixture(scope="module")
def per_element():
    return _halfcar_problem(["springs", "dampers"])


def test_per_element_variant_reproduces_the_shared_design_at_its_defaults(per_element):
    shared = _halfcar_problem(["k", "c"])
    assert per_element.design == [
        "k_spring_front",
        "k_spring_rear",
        "c_damper_front",
        "c_damper_rear",
    ]
    assert per_element.model.port_types == []  # both damper ports became linear dampers
    a, b = per_element.default(), shared.default()
    for name in ("comfort", "holding", "travel"):
        assert getattr(a, name) == pytest.approx(getattr(b, name), rel=1e-10), name


def test_per_element_gradient_is_exact(per_element):
    # CasADi's gradient against central differences of the same rollout, at an asymmetric point
    z = np.array([0.8, 1.1, 0.7, 1.3])
    grad = np.array(per_element.evaluate(z)[5]).ravel()
    for i in range(z.size):
        h = np.zeros(z.size)
        h[i] = 1e-6
        fd = (float(per_element.evaluate(z + h)[0]) - float(per_element.evaluate(z - h)[0])) / 2e-6
        assert grad[i] == pytest.approx(fd, rel=1e-5, abs=1e-9), i


def test_per_axle_optimum_beats_the_shared_one_and_simulate_reproduces_it(per_element, tmp_path):
    shared = _halfcar_problem(["k", "c"]).best_comfort(holding=0.15)
    best = per_element.best_comfort(holding=0.15)
    # the shared design is one point of the per-axle design space: never better
    assert best.comfort <= shared.comfort * (1 + 1e-6)
    assert best.holding <= 0.15 * (1 + 1e-6)
    v = best.values
    assert v["k_spring_front"] != pytest.approx(v["k_spring_rear"], rel=1e-3)  # axles differ
    # the design is parameters of the variant spec: `simulate` runs it as it is
    csv = tmp_path / "run.csv"
    args = ["simulate", "--spec", str(per_element.spec_path), "--road", "iso8608:C"]
    args += ["--speed", "20", "--integrator", "rk4", "--dt", "0.01", "--duration", "3"]
    for name, value in v.items():
        args += ["--param", f"{name}={value!r}"]
    assert _cli([*args, "--out", str(csv)]) == 0
    run = _read(csv)
    assert np.sqrt(np.mean(run["body_acc"] ** 2)) == pytest.approx(best.comfort, rel=1e-6)
    model = per_element.model
    p = model.params(v)
    offset = model.output_offset(p)
    for tyre in ("tyre_force_front", "tyre_force_rear"):
        load = abs(offset[model.index("outputs", tyre)])
        assert np.sqrt(np.mean(run[tyre] ** 2)) / load <= 0.15 * (1 + 1e-6)
    for defl in ("defl_front", "defl_rear"):
        assert np.max(np.abs(run[defl])) <= 0.075


def test_named_elements_and_unknown_words():
    from halfcar_opt.errors import UserError

    prob = _halfcar_problem(["spring_rear", "c"])
    assert prob.design == ["c", "k_spring_rear"]
    assert prob.model.port_types == ["damper", "damper"]
    with pytest.raises(UserError, match="tyre_front"):  # a tyre is not a spring/damper word
        _halfcar_problem(["tyre_front"])
    with pytest.raises(UserError, match="k would have no effect"):  # both springs have their own
        _halfcar_problem(["springs", "k"])


# -- a scenario from a recording (closing note item 1) ---------------------------------------
def test_suspension_on_a_recorded_road_is_what_simulate_inputs_runs(tmp_path):
    from halfcar_opt.optimize.ride_problem import RideSpec, parse_ride_scenarios
    from halfcar_opt.optimize.suspension import SuspensionLimits, SuspensionProblem

    t = np.arange(0, 3.0 + 1e-9, 0.005)
    w = 0.01 * np.sin(2 * np.pi * 1.7 * t) + 0.004 * np.sin(2 * np.pi * 6.1 * t) + 0.003
    rec = tmp_path / "road.csv"
    pd.DataFrame({"t": t, "road": w}).to_csv(rec, index=False)  # not at 0 at t = 0
    model = load_model("quartercar")
    p = model.param_defaults
    scenarios = parse_ride_scenarios(model, p, [f"inputs:{rec}"], 0.005)
    assert scenarios[0].label == f"inputs:{rec}" and scenarios[0].t[-1] == pytest.approx(3.0)
    prob = SuspensionProblem(
        model, p, scenarios, RideSpec(), ["k", "c"], SuspensionLimits(0.5, 0.075, "peak", 0.25)
    )
    best = prob.best_comfort(holding=0.1)
    law = tmp_path / "c.toml"
    LinearDamper(best.values["c"]).save(law)
    csv = tmp_path / "run.csv"
    args = ["simulate", "--spec", "quartercar", "--inputs", str(rec), "--integrator", "rk4"]
    args += ["--param", f"k={best.values['k']!r}", "--damper", str(law), "--out", str(csv)]
    assert _cli(args) == 0
    run = _read(csv)
    assert np.sqrt(np.mean(run["body_acc"] ** 2)) == pytest.approx(best.comfort, rel=1e-6)
    offset = model.output_offset(model.params({"k": best.values["k"]}))
    load = abs(offset[model.index("outputs", "tyre_force")])
    holding = np.sqrt(np.mean(run["tyre_force"] ** 2)) / load
    assert holding == pytest.approx(best.holding, rel=1e-6) and holding <= 0.1 * (1 + 1e-6)


def test_seat_on_a_floor_recording_has_one_comfort_optimum(tmp_path):
    """No tyre: no road holding to trade, the "front" is the comfort optimum within travel and
    sag; simulate --inputs of the design (cushion k, a linear seat damper) gives its comfort."""
    t = np.arange(0, 6.0 + 1e-9, 0.005)
    w = 0.004 * np.sin(2 * np.pi * 1.1 * t) + 0.003 * np.sin(2 * np.pi * 2.9 * t + 1.0)
    floor = tmp_path / "floor.csv"
    pd.DataFrame({"t": t, "floor": w}).to_csv(floor, index=False)
    out = tmp_path / "s.json"
    args = ["optimize", "suspension", "--spec", "seat", "--scenarios", f"inputs:{floor}"]
    args += ["--comfort", "seat_acc", "--design", "k,c", "--travel", "peak:0.02", "--sag", "0.05"]
    assert _cli([*args, "--json", str(out)]) == 0
    doc = json.loads(out.read_text())
    results.validate(doc)
    (point,) = doc["front"]
    assert point["comfort"] < doc["default"]["comfort"] and point["travel"] <= 0.02
    assert point["simulated"]["sag"] <= 0.05 * (1 + 1e-6)
    law, csv = tmp_path / "c.toml", tmp_path / "run.csv"
    LinearDamper(point["values"]["c"]).save(law)
    run = ["simulate", "--spec", "seat", "--inputs", str(floor), "--integrator", "rk4"]
    run += ["--param", f"k={point['values']['k']!r}", "--damper", str(law), "--out", str(csv)]
    assert _cli(run) == 0
    acc = _read(csv)["seat_acc"]
    assert np.sqrt(np.mean(acc**2)) == pytest.approx(point["comfort"], rel=1e-6)


def _progressive_quartercar(tmp_path):
    """The shipped quarter car with a progressive spring k d + k3 d^3 and, instead of its damper
    port, a polynomial damper element c1 v + c3 v^3 (c3 starting at 0), every parameter bounded."""
    from pathlib import Path

    text = Path(load_model("quartercar").spec_path).read_text(encoding="utf-8")
    text = text.replace('force = "k*d"', 'force = "k*d + k3*d**3"', 1)
    text = text.replace("port = true", 'force = "c1*v + c3*v**3"', 1)
    extra = (
        'k3 = { value = 2.0e6, unit = "N/m^3", description = "progressive term", '
        "bounds = [0.0, 1.0e8] }\n"
        'c1 = { value = 2417.42, unit = "N s/m", description = "damping", bounds = [100.0, 2.0e4] }\n'
        'c3 = { value = 0.0, unit = "N s^3/m^3", description = "cubic damping", '
        "bounds = [0.0, 1.0e5] }\n"
    )
    text = text.replace("[parameters]\n", "[parameters]\n" + extra, 1)
    path = tmp_path / "qcar_progressive.toml"
    path.write_text(text, encoding="utf-8")
    return load_model(str(path))


def test_nonlinear_elements_are_designed_per_element_with_every_coefficient(tmp_path):
    """--design spring,damper on a progressive spring and a polynomial damper: every coefficient
    gets its own copy (value and bounds of the source; c3 starts at 0, so the NLP's scaling must
    not divide by it), the variant equals the original at the defaults, and simulate of the
    optimum reproduces its comfort; it is no worse than the best design without the cubic
    damping (the start best_comfort adds for terms at 0)."""
    from halfcar_opt.optimize.ride_problem import RideSpec, parse_ride_scenarios
    from halfcar_opt.optimize.suspension import SuspensionLimits, SuspensionProblem

    model = _progressive_quartercar(tmp_path)
    p = model.param_defaults
    scenarios = parse_ride_scenarios(model, p, ["iso8608:D@20"], 0.01, 2.0)
    limits = SuspensionLimits(None, 0.075, "peak", 0.25)

    def problem(design):
        return SuspensionProblem(model, p, scenarios, RideSpec(), design, limits)

    own, shared = problem(["spring", "damper"]), problem(["k", "k3", "c1", "c3"])
    assert own.design == ["k_spring", "k3_spring", "c1_damper", "c3_damper"]
    i = own.model.index("params", "k3_spring")
    assert own.model.param_bounds[i] == (0.0, 1.0e8) and own.model.param_defaults[i] == 2.0e6
    a, b = own.default(), shared.default()
    for name in ("comfort", "holding", "travel"):
        assert getattr(a, name) == pytest.approx(getattr(b, name), rel=1e-10), name
    best = own.best_comfort(holding=0.3)
    # no worse than the best design with the cubic damping held at 0 (a local optimum the two
    # plain starts miss on this problem: 1.550 against 1.466 m/s^2)
    held = own.solve("comfort", 0.3, pinned=[own.design.index("c3_damper")])
    assert best.comfort <= held.comfort * (1 + 1e-6)
    assert best.values["k3_spring"] != pytest.approx(2.0e6, rel=1e-3)  # k3 was designed
    csv = tmp_path / "run.csv"
    args = ["simulate", "--spec", str(own.spec_path), "--road", "iso8608:D", "--speed", "20"]
    args += ["--integrator", "rk4", "--dt", "0.01", "--duration", "2"]
    for name, value in best.values.items():
        args += ["--param", f"{name}={value!r}"]
    assert _cli([*args, "--out", str(csv)]) == 0
    acc = _read(csv)["body_acc"]
    assert np.sqrt(np.mean(acc**2)) == pytest.approx(best.comfort, rel=1e-6)
