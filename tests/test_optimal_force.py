"""optimize force: the shared RK4 discretisation against the engine, the Wk recursion against
SciPy, the mode ordering active <= semi-active <= passive, passivity of the semi-active forces,
re-solving for a new road, and the infeasibility diagnosis (checked by re-solving at the limit)."""

from __future__ import annotations

import json

import casadi as ca
import numpy as np
import pytest
from scipy.signal import sosfilt

from halfcar_opt.engine.dampers import load_law
from halfcar_opt.engine.law_families import FixedFamily, PolynomialFamily
from halfcar_opt.engine.metrics import iso2631_wk_sos
from halfcar_opt.engine.model import load_model
from halfcar_opt.optimize.force import ForceOptimizer, InfeasibleProblem
from halfcar_opt.optimize.ride_problem import (
    LawRollout,
    RideChannels,
    RideSpec,
    make_ride_scenario,
    scenario_data,
    simulate_law,
    wk_step,
)
from halfcar_opt.results import validate

MODEL = load_model("halfcar")
P = MODEL.param_defaults
DT = 0.01


@pytest.fixture(scope="module")
def bump():
    sc = make_ride_scenario(MODEL, P, "bump", 10.0, dt=DT, t_end=2.0)
    return sc, scenario_data(MODEL, P, sc)


@pytest.fixture(scope="module")
def solved(bump):
    sc, d = bump
    spec = RideSpec()
    semi = ForceOptimizer(MODEL, P, sc.n_steps, DT, spec, "semi-active")
    warm = semi.warm_start(d, load_law("paper"))
    s = semi.solve(d, warm)
    act = ForceOptimizer(MODEL, P, sc.n_steps, DT, spec, "active")
    a = act.solve(d, warm)
    return warm, s, a, act


def test_law_rollout_is_the_engine_rk4(bump):
    sc, d = bump
    for law in (load_law("paper"), load_law("linear")):
        Y, _ = LawRollout(MODEL, FixedFamily(law), sc.n_steps).channels(ca.DM(0, 1), d, P)
        np.testing.assert_allclose(
            np.array(Y), simulate_law(MODEL, P, law, sc).Y, rtol=1e-12, atol=1e-9
        )


def test_polynomial_family_is_the_saved_law():
    fam = PolynomialFamily(7, (-0.68, 0.68))
    theta = np.array(load_law("paper").coefficients) * np.linspace(0.5, 1.5, 8)
    v = ca.SX.sym("v")
    f = ca.Function("f", [v], [fam.casadi(v, ca.DM(theta))])
    grid = np.linspace(-1.5, 1.5, 301)  # inside and outside the range
    np.testing.assert_allclose(
        np.array(f(grid[None, :])).ravel(), fam.law(theta).force(grid), rtol=1e-12, atol=1e-9
    )


def test_wk_recursion_is_scipy_sosfilt():
    fs = 1.0 / DT
    a = np.random.default_rng(1).normal(size=500)
    wk = wk_step(fs).mapaccum(a.size)
    _, y = wk(np.zeros(wk.size1_in(0)), a[None, :])
    np.testing.assert_allclose(
        np.array(y).ravel(), sosfilt(iso2631_wk_sos(fs), a), rtol=1e-10, atol=1e-12
    )


def test_mode_ordering_and_passivity(solved, bump):
    sc, d = bump
    warm, semi, act, _ = solved
    # the passive law replayed with the force hold differs from its engine run by discretisation only
    assert abs(warm.objective - warm.law_objective) < 2e-3 * warm.law_objective
    assert act.objective <= semi.objective <= warm.law_objective
    assert semi.objective < 0.8 * warm.law_objective  # semi-active control helps on a bump
    # ideal active forces (no bound) isolate the body: J -> 0
    assert act.objective < 1e-3
    v = MODEL.port_kinematics(semi.X, d.U, P)[1::2]
    assert np.min(semi.F * v) >= -1e-6 * np.max(np.abs(semi.F * v))
    ch = RideChannels(MODEL, P, RideSpec())
    assert ch.violations(sc.t, semi.Y) == [] and ch.violations(sc.t, act.Y) == []
    # the reported channels are the replayed run: the objective recomputes from them
    assert semi.objective == pytest.approx(ch.objective_numpy(semi.Y, 1 / DT), rel=1e-12)


def test_resolve_for_a_new_road(solved):
    _, _, _, act = solved
    sc = make_ride_scenario(MODEL, P, "sine", 12.5, dt=DT, t_end=2.0)
    d = scenario_data(MODEL, P, sc)
    again = act.solve(d, act.warm_start(d, load_law("linear")))
    fresh = ForceOptimizer(MODEL, P, sc.n_steps, DT, RideSpec(), "active")
    ref = fresh.solve(d, fresh.warm_start(d, load_law("linear")))
    assert again.objective == pytest.approx(ref.objective, rel=1e-6, abs=1e-9)


def test_infeasible_rattle_names_the_shortfall(bump):
    sc, d = bump
    spec = RideSpec(rattle=0.01, force_max=200.0)
    opt = ForceOptimizer(MODEL, P, sc.n_steps, DT, spec, "active")
    with pytest.raises(InfeasibleProblem, match="rattle space on defl_front") as info:
        opt.solve(d, opt.warm_start(d, load_law("linear")))
    short = info.value.shortfalls["rattle:defl_front"]
    assert short > 1e-4
    # independent check: with the rattle space the diagnosis says is needed, it is feasible
    needed = 0.01 + max(info.value.shortfalls.values()) + 2e-4
    ok = ForceOptimizer(
        MODEL, P, sc.n_steps, DT, RideSpec(rattle=needed, force_max=200.0), "active"
    )
    sol = ok.solve(d, ok.warm_start(d, load_law("linear")))
    assert np.max(np.abs(sol.Y[MODEL.index("outputs", "defl_front")])) <= needed * (1 + 1e-6)


def _cli(argv):
    """Run the CLI with the optimisation commands registered (the lead adds them to cli.py)."""
    import halfcar_opt.cli as cli

    old = cli.COMMAND_MODULES
    mine = ["halfcar_opt.commands.optimize", "halfcar_opt.commands.study"]
    cli.COMMAND_MODULES = [*old, *(m for m in mine if m not in old)]
    try:
        return cli.main(argv)
    finally:
        cli.COMMAND_MODULES = old


def test_cli_force_json(tmp_path):
    out = tmp_path / "f.json"
    rc = _cli(
        [
            "optimize",
            "force",
            "--road",
            "bump",
            "--speed",
            "10",
            "--dt",
            "0.01",
            "--duration",
            "1.5",
            "--json",
            str(out),
            "--plot",
            str(tmp_path / "f.png"),
            "--out",
            str(tmp_path / "f.csv"),
        ]
    )
    assert rc == 0
    data = json.loads(out.read_text())
    validate(data)  # against halfcar_opt/schemas/optimize_force.schema.json
    assert data["mode"] == "active"
    assert set(data["objective"]) == {"optimal", "linear", "paper"}
    assert data["objective"]["optimal"] <= min(
        data["objective"]["linear"], data["objective"]["paper"]
    )
    assert (tmp_path / "f.png").stat().st_size > 0


@pytest.mark.parametrize(
    "argv",
    [
        ["optimize", "force", "--speed", "-3"],
        ["optimize", "force", "--rattle", "0"],
        ["optimize", "force", "--dt", "0.01", "--duration", "0.01"],
        ["optimize", "force", "--road", "nowhere.csv"],
    ],
)
def test_cli_bad_input_exit_2(argv, capsys):
    assert _cli(argv) == 2
    assert "error:" in capsys.readouterr().err


@pytest.mark.parametrize(
    "mode, spec",
    [
        ("semi-active", RideSpec(weighting="wk", pitch_weight=0.5)),
        ("active", RideSpec(force_max=900.0)),
    ],
)
def test_assembled_derivatives_are_casadi_own(mode, spec):
    """The Jacobian and Lagrangian Hessian placed from per-stage blocks equal CasADi's AD of the
    whole NLP (f, g) at a random point with random multipliers."""
    opt = ForceOptimizer(MODEL, P, 12, DT, spec, mode)
    fun = opt.nlp_functions
    x, p = ca.MX.sym("x", fun["nlp"].size1_in(0)), ca.MX.sym("p", fun["nlp"].size1_in(1))
    f, g = fun["nlp"](x, p)
    lam_f, lam_g = ca.MX.sym("lf"), ca.MX.sym("lg", g.numel())
    ref_jac = ca.Function("j", [x, p], [ca.jacobian(g, x)])
    ref_grad = ca.Function("gr", [x, p], [ca.gradient(f, x)])
    ref_hess = ca.Function(
        "h", [x, p, lam_f, lam_g], [ca.triu(ca.hessian(lam_f * f + ca.dot(lam_g, g), x)[0])]
    )
    rng = np.random.default_rng(1)
    xv = rng.normal(0, 0.3, x.numel())
    pv = rng.normal(0, 0.01, p.numel())
    lv = rng.normal(0, 1, g.numel())
    np.testing.assert_allclose(
        np.array(fun["jac_g"](xv, pv)[1].full()), ref_jac(xv, pv).full(), rtol=1e-10, atol=1e-10
    )
    np.testing.assert_allclose(
        np.array(fun["grad_f"](xv, pv)[1]).ravel(),
        np.array(ref_grad(xv, pv)).ravel(),
        rtol=1e-10,
        atol=1e-12,
    )
    H = fun["hess_lag"](xv, pv, 0.7, lv).full()
    np.testing.assert_allclose(H, ref_hess(xv, pv, 0.7, lv).full(), rtol=1e-9, atol=1e-9)
    assert np.max(np.abs(np.tril(H, -1))) == 0  # IPOPT gets the upper triangle


def test_bench_case_times_the_whole_command(monkeypatch):
    """The bench case runs the command in a fresh process and keeps its objectives, with the
    L-BFGS run as its same-run reference (a short grid here)."""
    from halfcar_opt.bench import optimisation
    from halfcar_opt.bench.cases import Context

    short = ["--road", "bump", "--speed", "10", "--mode", "semi-active", "--dt", "0.02"]
    monkeypatch.setattr(optimisation, "FORCE", [*short, "--duration", "1"])
    entry = optimisation._force(Context(repeats=1, log=lambda _: None))
    ref = entry["reference"]
    assert entry["setting"] == "exact Hessian" and ref["setting"] == "limited-memory Hessian"
    for e in (entry, ref):
        assert e["seconds"] >= e["ipopt_s"] > 0 and len(e["runs"]) == 1
        assert e["objective"]["optimal"] < e["objective"]["paper"]


def test_a_recorded_scenario_has_no_speed(tmp_path, capsys):
    """Issue 12: `optimize force` on a recording prints no "m/s" with it and its JSON scenario has
    speed null (a recording has no speed; it used to list 1.0)."""
    import pandas as pd

    t = np.arange(0, 1.0 + 1e-9, 0.01)
    floor = tmp_path / "floor.csv"
    pd.DataFrame({"t": t, "floor": 0.004 * np.sin(2 * np.pi * 1.3 * t)}).to_csv(floor, index=False)
    out = tmp_path / "f.json"
    argv = ["optimize", "force", "--spec", "seat", "--road", f"inputs:{floor}", "--dt", "0.01"]
    argv += ["--comfort", "seat_acc", "--no-tyre-contact", "--json", str(out)]
    assert _cli(argv) == 0
    first = capsys.readouterr().out.splitlines()[0]
    assert f"on inputs:{floor}, 100 intervals" in first and "m/s" not in first
    data = json.loads(out.read_text())
    validate(data)
    assert data["scenario"]["speed"] is None and data["scenario"]["road"] == f"inputs:{floor}"
    sc = make_ride_scenario(MODEL, P, "bump", 5.0, dt=DT, t_end=1.0)
    assert sc.title == "bump@5 m/s" and sc.describe()["speed"] == 5.0


def test_optimisation_errors_come_back_from_a_worker_whole():
    """The chain solves scenarios on worker processes: its errors pickle with their details."""
    import pickle

    from halfcar_opt.optimize.force import OptimizationFailed

    err = pickle.loads(pickle.dumps(OptimizationFailed("no", "Maximum_Iterations", {"J": 1.0})))
    assert (str(err), err.status, err.best) == ("no", "Maximum_Iterations", {"J": 1.0})
    err2 = pickle.loads(pickle.dumps(InfeasibleProblem("short", {"rattle:defl_front": 0.01})))
    assert (str(err2), err2.shortfalls) == ("short", {"rattle:defl_front": 0.01})
