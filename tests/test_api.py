"""The public API: every name resolves, the notebook example gives what `simulate` prints, its
law-coefficient derivative matches finite differences, and no physical quantity has a silent
default (a road run without a speed is an error)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import halfcar_opt as hc
from halfcar_opt import cli

BUMP_10 = hc.Scenario(road="bump", speed=10.0, damper="paper")


def test_every_public_name_resolves():
    assert sorted(hc.__all__) == hc.__all__ and set(hc.__all__) <= set(dir(hc))
    for name in hc.__all__:
        assert getattr(hc, name) is not None, name
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        _ = hc.nope


def test_notebook_example_matches_the_command_line(capsys):
    df = hc.simulate(BUMP_10)
    assert list(df.columns[:1]) == ["t"] and df.attrs["units"]["body_acc"] == "m/s^2"
    assert df.attrs["units"]["t"] == "s" and set(df.attrs["units"]) == set(df.columns)
    rms = hc.rms(df["body_acc"])
    assert cli.main(["simulate", "--road", "bump", "--speed", "10", "--damper", "paper"]) == 0
    printed = dict(
        line.split(": ")
        for line in capsys.readouterr().out.splitlines()
        if line.startswith("rms_body_acc_m_s2")
    )
    assert f"{rms:.4g}" == printed["rms_body_acc_m_s2"] == "0.4179"
    value, grad = hc.sensitivity(BUMP_10, ["a_7"])
    assert value == pytest.approx(rms, rel=1e-12)
    assert grad["a_7"] == pytest.approx(_central_difference(BUMP_10, 6, 3.0), rel=2e-3)


def _central_difference(sc: hc.Scenario, k: int, h: float) -> float:
    """d RMS(body_acc) / d coefficient k of the scenario's polynomial law, from two runs."""
    sim, p, law = hc.build_simulator(sc)
    out = []
    for step in (h, -h):
        coefficients = list(law.coefficients)
        coefficients[k] += step
        moved = dataclasses.replace(law, coefficients=tuple(coefficients))
        run = hc.Simulator(hc.ClosedLoop(sim.model, moved), sim.excitation, sim.t, sim.method).run(
            p, speed=sc.speed
        )
        out.append(hc.rms(run.channel("body_acc")))
    return (out[0] - out[1]) / (2 * h)


@pytest.mark.parametrize("integrator", ["rk4", "cvodes"])
def test_joint_gradient_of_parameters_and_coefficients(integrator):
    """Spec parameters and law coefficients together, forward = adjoint = finite differences;
    the spec-parameter part equals Simulator.sensitivity's."""
    sc = hc.Scenario(
        road="bump", speed=10.0, damper="paper", duration=1.2, dt=2e-3, integrator=integrator
    )
    names = ["a_1", "a_7", "M"]
    _, fwd = hc.sensitivity(sc, names)
    _, adj = hc.sensitivity(sc, names, mode="adjoint")
    sim, p, _ = hc.build_simulator(sc)
    _, only_m = sim.sensitivity(hc.rms_metric(sim.model, "body_acc"), p, ["M"], sc.speed)
    assert fwd["M"] == pytest.approx(float(only_m[0]), rel=1e-8)
    tol = 1e-5 if integrator == "rk4" else 2e-3  # CVODES: integration tolerance, not AD
    for name in names:
        assert adj[name] == pytest.approx(fwd[name], rel=1e-9 if integrator == "rk4" else 1e-4)
    assert fwd["a_1"] == pytest.approx(_central_difference(sc, 0, 50.0), rel=tol)
    assert fwd["a_7"] == pytest.approx(_central_difference(sc, 6, 3.0), rel=tol)
    h = 1.0
    m_fd = (
        hc.rms(
            sim.run(sim.model.params(M=p[sim.model.index("params", "M")] + h), speed=10.0).channel(
                "body_acc"
            )
        )
        - hc.rms(
            sim.run(sim.model.params(M=p[sim.model.index("params", "M")] - h), speed=10.0).channel(
                "body_acc"
            )
        )
    ) / (2 * h)
    assert fwd["M"] == pytest.approx(m_fd, rel=tol)


def test_linear_law_coefficient_and_bad_names():
    sc = hc.Scenario(
        road="bump", speed=5.0, damper="linear", duration=1.0, dt=2e-3, integrator="rk4"
    )
    _, grad = hc.sensitivity(sc, ["c"])
    sim, p, law = hc.build_simulator(sc)
    runs = [
        hc.Simulator(
            hc.ClosedLoop(sim.model, dataclasses.replace(law, c=law.c + s)),
            sim.excitation,
            sim.t,
            "rk4",
        ).run(p, speed=5.0)
        for s in (2.0, -2.0)
    ]
    fd = (hc.rms(runs[0].channel("body_acc")) - hc.rms(runs[1].channel("body_acc"))) / 4.0
    assert grad["c"] == pytest.approx(fd, rel=1e-5)
    with pytest.raises(
        hc.UserError, match=r"neither a parameter of model 'halfcar'.*coefficient of damper law"
    ):
        hc.sensitivity(sc, ["a_7"])


def test_no_silent_speed():
    """A road run needs its speed: the Scenario has no default, Simulator.run none either."""
    with pytest.raises(TypeError, match="speed"):
        hc.Scenario(road="bump")  # type: ignore[call-arg]
    sim, p, _ = hc.build_simulator(hc.Scenario(road="bump", speed=5.0, duration=0.5))
    for call in (
        lambda: sim.run(p),
        lambda: sim.run_many(p, [5.0, None]),  # type: ignore[list-item]
        lambda: sim.sensitivity(hc.rms_metric(sim.model, "body_acc"), p, ["M"]),
        lambda: sim.rk4_inputs(None, p),
    ):
        with pytest.raises(hc.UserError, match="forward speed in m/s"):
            call()
    with pytest.raises(hc.UserError, match="positive number of m/s"):
        sim.run(p, speed=-1.0)
    # a recording does not use the speed
    m = sim.model
    t = np.arange(0.0, 0.2, 1e-3)
    sampled = hc.SampledExcitation(m, t, {n: np.zeros_like(t) for n in m.inputs})
    still = hc.Simulator(hc.ClosedLoop(m, hc.load_law("linear")), sampled, t, "rk4").run(p)
    assert np.max(np.abs(still.channel("body_acc"))) < 1e-9


def test_force_problem_beats_its_passive_references():
    """hc.force_problem: the optimum is no worse than the passive laws it starts from, and the
    passive objectives are those of the engine's runs of the laws."""
    model = hc.load_model("halfcar")
    p = model.param_defaults
    sc = hc.make_ride_scenario(model, p, "bump", 10.0, dt=0.01, t_end=1.5)
    problem = hc.force_problem(model, p, sc, hc.RideSpec(force_max=3000.0))
    assert problem.warm.source == min(problem.passive, key=lambda n: problem.passive[n][1])
    run, objective = problem.passive["paper"]
    assert objective == pytest.approx(
        hc.rms(run.channel("body_acc")), rel=1e-12
    )  # plain, no pitch weight
    best = problem.solve()
    assert best.objective < min(j for _, j in problem.passive.values())
