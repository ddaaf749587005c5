"""optimize damper: AD gradients against finite differences of the engine's simulation, the KS
bound, a small design whose saved law reproduces its figures under simulate's RK4, the
consistency chain, and a clear message when no passive law meets the limits."""

from __future__ import annotations

import json

import numpy as np
import pytest

from halfcar_opt.engine.dampers import is_passive, load_law, read_law_file
from halfcar_opt.engine.law_families import PolynomialFamily
from halfcar_opt.engine.model import load_model
from halfcar_opt.errors import UserError
from halfcar_opt.optimize.damper import DamperProblem, design_damper, ks_max, score_law
from halfcar_opt.optimize.ride_problem import (
    RideSpec,
    make_ride_scenario,
    parse_ride_scenarios,
    simulate_law,
)
from halfcar_opt.results import validate
from tests.test_optimal_force import _cli

MODEL = load_model("halfcar")
P = MODEL.param_defaults
FAMILY = PolynomialFamily(7, (-0.68, 0.68))


def _scenarios(*items, t_end=2.0):
    return [make_ride_scenario(MODEL, P, r, v, dt=0.01, t_end=t_end) for r, v in items]


def test_ks_bounds_the_max():
    import casadi as ca

    g = np.random.default_rng(0).uniform(-1, 1, 2000)
    val = float(ks_max(ca.DM(g)))
    assert g.max() <= val <= g.max() + np.log(g.size) / 400.0


def test_gradient_against_finite_differences_of_simulation():
    scs = _scenarios(("bump", 7.5), ("sine", 12.5))
    spec = RideSpec(weighting="wk", pitch_weight=0.5)
    prob = DamperProblem(MODEL, P, scs, spec, FAMILY)
    theta = FAMILY.embed(load_law("paper"))
    out = prob.evaluate(prob.scaled(theta))
    grad = np.array(out[3]).ravel() / FAMILY.scale  # d J / d theta
    assert float(out[0]) == pytest.approx(
        score_law(MODEL, P, load_law("paper"), scs, spec).total, rel=1e-10
    )
    for i in (0, 4, 6):  # v^7, v^3 and v coefficients
        h = 1e-4 * FAMILY.scale[i]
        up, dn = theta.copy(), theta.copy()
        up[i] += h
        dn[i] -= h
        fd = (
            score_law(MODEL, P, FAMILY.law(up), scs, spec).total
            - score_law(MODEL, P, FAMILY.law(dn), scs, spec).total
        ) / (2 * h)
        assert grad[i] == pytest.approx(fd, rel=1e-5, abs=1e-12 * FAMILY.scale[i])


def test_limit_jacobian_is_the_rollout_slope_and_one_sweep_per_point(monkeypatch):
    """The constraint Jacobian IPOPT gets (forward sensitivities through the aggregate) equals
    central differences of the limit aggregate, and f, g, gradient and Jacobian at one point
    cost one sweep of the rollouts (the cached point)."""
    scs = _scenarios(("bump", 10.0), ("sine", 20.0), t_end=1.5)
    prob = DamperProblem(MODEL, P, scs, RideSpec(), FAMILY)
    ts = prob.scaled(FAMILY.embed(load_law("paper")))
    sweeps = []
    sens = prob.sensitivities
    monkeypatch.setattr(prob._last, "derivatives", lambda: sweeps.append(1) or sens)
    _, _, g, jac = (np.array(v) for v in prob.joint(ts))
    assert float(prob.check(ts)[1]) == pytest.approx(g[0, 0], rel=1e-12)  # same point: cached
    assert len(sweeps) == 1
    for i in (0, 3, 6):
        h = 1e-6
        up, dn = ts.copy(), ts.copy()
        up[i] += h
        dn[i] -= h
        fd = (float(prob.check(up)[1]) - float(prob.check(dn)[1])) / (2 * h)
        assert jac[0, i] == pytest.approx(fd, rel=1e-5, abs=1e-9)
    assert len(sweeps) == 7


@pytest.fixture(scope="module")
def design():
    scs = _scenarios(("bump", 5.0), ("sine", 20.0))
    return scs, design_damper(
        MODEL, P, scs, RideSpec(force_max=3000.0), FAMILY, load_law("paper"), n_random=1
    )


def test_design_beats_references_and_is_passive(design):
    _, d = design
    assert d.optimal.total <= d.paper.total
    assert d.optimal.total <= d.linear.total
    assert d.optimal.feasible
    assert d.optimal.total == pytest.approx(d.nlp_objective, rel=1e-10)
    lo, hi = FAMILY.velocity_range
    assert is_passive(d.optimal.law, np.linspace(1.5 * lo, 1.5 * hi, 4001), atol=1.0)
    assert np.all(np.abs(d.optimal.law.force(np.linspace(lo, hi, 801))) <= 3000.0 * (1 + 1e-6))


def test_saved_law_reproduces_each_scenario(design, tmp_path):
    scs, d = design
    path = tmp_path / "law.toml"
    d.optimal.law.save(path)
    law = read_law_file(path)
    from halfcar_opt.optimize.ride_problem import RideChannels

    ch = RideChannels(MODEL, P, RideSpec())
    for sc, score in zip(scs, d.optimal.scenarios, strict=True):
        run = simulate_law(MODEL, P, law, sc)
        assert ch.objective_numpy(run.Y, 1 / sc.dt) == pytest.approx(score.objective, rel=1e-12)


def test_no_passive_law_meets_a_tiny_rattle_space():
    scs = _scenarios(("bump", 10.0))
    with pytest.raises(UserError, match="rattle space"):
        design_damper(MODEL, P, scs, RideSpec(rattle=0.002), FAMILY, load_law("paper"), n_random=0)


def test_cli_damper_chain(tmp_path):
    out, law = tmp_path / "d.json", tmp_path / "law.toml"
    rc = _cli(
        [
            "optimize",
            "damper",
            "--scenarios",
            "bump@10",
            "--dt",
            "0.01",
            "--duration",
            "1.5",
            "--starts",
            "0",
            "--chain",
            "--json",
            str(out),
            "--out-law",
            str(law),
            "--plot",
            str(tmp_path / "d.png"),
        ]
    )
    assert rc == 0
    data = json.loads(out.read_text())
    validate(data)  # against halfcar_opt/schemas/optimize_damper.schema.json
    assert set(data["objective"]) == {"optimal", "paper", "best_linear"}
    assert len(data["coefficients"]) == 8
    assert data["scenarios"][0]["road"] == "bump" and data["scenarios"][0]["speed"] == 10.0
    assert data["chain"]["holds"]
    tot = data["chain"]["total"]
    assert (
        tot["active"]
        <= tot["semi-active"]
        <= tot["optimal_passive"]
        <= min(tot["paper"], tot["best_linear"])
    )
    assert read_law_file(law).coefficients == tuple(data["coefficients"])


def test_bad_scenarios_exit_2(capsys):
    assert _cli(["optimize", "damper", "--scenarios", "bump@fast"]) == 2
    assert "speed 'fast' is not a number" in capsys.readouterr().err
    assert _cli(["optimize", "damper", "--range", "0.1:0.5"]) == 2
    with pytest.raises(UserError):
        parse_ride_scenarios(MODEL, P, [" , "])


def test_table_law_beats_best_linear_and_reproduces(tmp_path):
    from halfcar_opt.engine.law_families import TableFamily
    from halfcar_opt.optimize.ride_problem import RideChannels

    scs = _scenarios(("bump", 5.0), ("sine", 20.0))
    fam = TableFamily(6, (-0.68, 0.68))
    spec = RideSpec(force_max=3000.0)
    d = design_damper(MODEL, P, scs, spec, fam, load_law("paper"), n_random=1)
    assert d.optimal.feasible
    assert d.optimal.total <= d.linear.total
    assert d.optimal.total == pytest.approx(d.nlp_objective, rel=1e-9)
    law = d.optimal.law
    assert np.all(np.diff(law.forces) >= 0) and law.force(0.0) == 0.0  # monotone through (0, 0)
    assert is_passive(law, np.linspace(-2.0, 2.0, 4001))
    path = tmp_path / "table.toml"
    law.save(path)
    again = read_law_file(path)
    ch = RideChannels(MODEL, P, RideSpec())
    for sc, score in zip(scs, d.optimal.scenarios, strict=True):
        run = simulate_law(MODEL, P, again, sc)  # the engine's RK4 simulator, as simulate runs it
        assert ch.objective_numpy(run.Y, 1 / sc.dt) == pytest.approx(score.objective, rel=1e-10)


def test_cli_table_law_is_monotone_passive_and_reproduced_by_simulate(tmp_path, capsys):
    """``optimize damper --law table:N`` writes a monotone passive table that ``simulate`` reproduces."""
    from halfcar_opt.cli import main

    law_file, out_json = tmp_path / "table.toml", tmp_path / "table.json"
    assert (
        main(
            [
                "optimize",
                "damper",
                "--law",
                "table:6",
                "--scenarios",
                "sine@20",
                "--duration",
                "2",
                "--dt",
                "0.01",
                "--starts",
                "0",
                "--out-law",
                str(law_file),
                "--json",
                str(out_json),
            ]
        )
        == 0
    )
    result = json.loads(out_json.read_text())
    validate(result)
    assert (
        result["law"] == "table"
        and result["objective"]["optimal"] <= result["objective"]["best_linear"] + 1e-9
    )
    law = read_law_file(law_file)
    forces = np.array(law.forces)
    assert np.all(np.diff(forces) >= -1e-9) and is_passive(law, np.linspace(-2, 2, 801))
    capsys.readouterr()
    assert (
        main(
            [
                "simulate",
                "--road",
                "sine",
                "--speed",
                "20",
                "--damper",
                str(law_file),
                "--integrator",
                "rk4",
                "--dt",
                "0.01",
                "--duration",
                "2",
            ]
        )
        == 0
    )
    line = next(
        s for s in capsys.readouterr().out.splitlines() if s.startswith("rms_body_acc_m_s2")
    )
    assert float(line.split()[-1]) == pytest.approx(result["scenarios"][0]["objective"], rel=1e-3)
    assert main(["optimize", "damper", "--law", "spline:3"]) == 2
