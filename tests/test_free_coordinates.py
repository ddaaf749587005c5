"""Free coordinates (no restoring force) and clear errors for singular structures (issue 11 §1).

References: the springless stage's equation written by hand, m x'' = g u - offset - c x' -
F_c tanh(x'/v_s), integrated with SciPy; synthetic records whose parameters ``fit model``
recovers within two standard errors.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.signal import butter, lfilter

from derive.errors import SpecError
from derive.lagrange import derive
from derive.spec import load_spec
from halfcar_opt.engine.estimation import Estimator, FitOptions
from halfcar_opt.engine.excitation import SampledExcitation
from halfcar_opt.engine.integrators import Simulator
from halfcar_opt.engine.model import load_model
from halfcar_opt.engine.recording import Recording
from halfcar_opt.engine.system import ClosedLoop

STAGE = Path(__file__).resolve().parents[1] / "derive" / "specs" / "friction_stage.toml"


def _stage():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return load_model("friction_stage")


def _stage_by_hand(p: dict[str, float], u_of_t):
    def f(t: float, x: np.ndarray) -> list[float]:
        force = (
            p["g"] * u_of_t(t) - p["offset"] - p["c"] * x[1] - p["F_c"] * np.tanh(x[1] / p["v_s"])
        )
        return [x[1], force / p["m"]]

    return f


def _command(t: np.ndarray, seed: int) -> np.ndarray:
    """Motor command [V]: filtered noise plus a slow sine, so the stage goes back and forth."""
    rng = np.random.default_rng(seed)
    fs = 1 / (t[1] - t[0])
    return 0.3 * np.sin(2 * np.pi * 0.4 * t) + 0.4 * lfilter(
        *butter(2, 3 / (fs / 2)), rng.normal(size=t.size)
    )


def test_springless_stage_derives_with_a_free_coordinate_and_no_fictitious_equilibrium():
    model = _stage()
    assert model.free == ["x"]
    for offset in (0.0, 0.5, -40.0):
        p = model.params(offset=offset)
        np.testing.assert_array_equal(model.x_equilibrium(p), [0.0, 0.0])
        np.testing.assert_array_equal(model.rest_state(p, [2.0]), [0.0, 0.0])
    assert (
        "Free coordinates"
        in (STAGE.parents[2] / "generated" / "friction_stage" / "equations.md").read_text()
    )


@pytest.mark.parametrize("friction", [0.0, 2.0])
def test_stage_matches_scipy_integration_of_the_hand_written_equation(friction):
    model = _stage()
    p = model.params(F_c=friction)
    named = dict(zip(model.param_names, p, strict=True))
    t = np.arange(0, 3.0, 0.002)
    u = _command(t, seed=3)
    x0 = np.array([0.01, 0.05])
    sim = Simulator(
        ClosedLoop(model, None),
        SampledExcitation(model, t, {"u": u}),
        t,
        "cvodes",
        rtol=1e-10,
        atol=1e-12,
    )
    run = sim.run(p, x0=x0)
    ref = solve_ivp(
        _stage_by_hand(named, lambda s: np.interp(s, t, u)),
        (t[0], t[-1]),
        x0,
        t_eval=t,
        rtol=1e-11,
        atol=1e-13,
        method="DOP853",
        max_step=0.002,
    )
    assert np.max(np.abs(run.channel("position") - ref.y[0])) < 1e-7 * (
        1 + np.max(np.abs(ref.y[0]))
    )
    np.testing.assert_allclose(
        run.channel("motor_force"), named["g"] * u - named["offset"], rtol=1e-12
    )


def _stage_record(truth: dict[str, float], seed: int, sigma: float) -> Recording:
    model = _stage()
    t = np.arange(0, 8.0, 1 / 200)
    u = _command(t, seed)
    sim = Simulator(
        ClosedLoop(model, None),
        SampledExcitation(model, t, {"u": u}),
        t,
        "cvodes",
        rtol=1e-10,
        atol=1e-12,
    )
    x = sim.run(model.params(truth), x0=np.array([0.02, 0.0])).channel("position")
    rng = np.random.default_rng(seed + 100)
    return Recording(t, {"u": u, "position": x + sigma * rng.normal(size=t.size)})


@pytest.mark.parametrize(
    "truth,start",
    [
        ({"m": 3.0, "c": 12.0, "offset": 0.8}, {"m": 2.0, "c": 15.0, "offset": 0.0}),
        (
            {"m": 3.0, "c": 12.0, "offset": 0.8, "F_c": 1.5},
            {"m": 2.0, "c": 15.0, "offset": 0.0, "F_c": 0.5},
        ),
    ],
    ids=["viscous", "dry-friction"],
)
def test_fit_model_recovers_mass_damping_offset_and_friction(truth, start):
    """The initial state is estimated with the parameters (multiple shooting nodes)."""
    model = _stage()
    rec = _stage_record(truth, seed=5, sigma=2e-5)
    est = Estimator(ClosedLoop(model, None), ["position"], list(truth), FitOptions(substeps=2))
    result = est.fit(rec, (0, rec.t.size), p=model.params(start))
    z = (result.values - np.array(list(truth.values()))) / result.stderr
    assert np.all(np.abs(z) < 2), dict(zip(truth, z, strict=True))
    assert np.all(result.stderr < 0.05 * np.abs(np.array(list(truth.values()))))
    assert result.train.x0[0] == pytest.approx(0.02, abs=5e-4)


# -- singular structures: clear errors naming the coordinate ------------------------------------------
BASE = """
[model]
name = "broken"
[parameters]
m = { value = 1.0 }
k = { value = 10.0 }
g = { value = 9.81 }
[coordinates]
a = { unit = "m" }
b = { unit = "m" }
"""


@pytest.mark.parametrize(
    "body,expected",
    [
        (
            """[bodies.one]\nmass = "m"\nz = "a"\n[bodies.two]\nmass = "m"\nz = "b"\n[gravity]\ng = "g"
[elements.s]\ntype = "spring"\ntop = "b"\nbottom = "ground"\nforce = "k*d"\n""",
            r"\[coordinates.a\] coordinate 'a' is held by nothing .* gravity pulls it",
        ),
        (
            """[bodies.one]\nmass = "m"\nz = "a"\n[bodies.two]\nmass = "m"\nz = "b"
[elements.s]\ntype = "spring"\ntop = "a"\nbottom = "b"\nforce = "k*d"\n""",
            r"\[coordinates.a\] no static equilibrium: a motion of coordinate\(s\) 'a', 'b' is resisted by no element",
        ),
        (
            """[bodies.one]\nmass = "m"\nz = "a + b"
[elements.s]\ntype = "spring"\ntop = "a"\nbottom = "ground"\nforce = "k*d"\n""",
            r"\[coordinates.a\] coordinates 'a', 'b' are not independent: the mass matrix is singular",
        ),
    ],
    ids=["floating-under-gravity", "unheld-pair", "no-mass"],
)
def test_singular_structure_is_a_spec_error_naming_the_coordinate(tmp_path, body, expected):
    path = tmp_path / "broken.toml"
    path.write_text(BASE + body)
    with pytest.raises(SpecError, match=expected) as info:
        derive(load_spec(path))
    assert str(info.value).startswith(f"{path}:")


def test_declared_free_body_under_gravity_derives(tmp_path):
    path = tmp_path / "falling.toml"
    path.write_text(
        BASE.replace('a = { unit = "m" }', 'a = { unit = "m", free = true }')
        + """[bodies.one]
mass = "m"\nz = "a"\n[bodies.two]\nmass = "m"\nz = "b"\n[gravity]\ng = "g"
[elements.s]\ntype = "spring"\ntop = "b"\nbottom = "ground"\nforce = "k*d"\n"""
    )
    spec = load_spec(path)
    d = derive(spec)
    assert d.free == ["a"]
    assert d.equilibrium[0] == 0
    assert float(d.equilibrium[1].subs(spec.defaults())) == pytest.approx(
        -9.81 * 1.0 / 10.0, rel=1e-12
    )


def test_derive_command_exits_2_with_one_line_naming_the_coordinate(tmp_path, capsys):
    from halfcar_opt import cli

    path = tmp_path / "floating.toml"
    path.write_text(
        BASE
        + """[bodies.one]\nmass = "m"\nz = "a"\n[bodies.two]\nmass = "m"\nz = "b"\n[gravity]\ng = "g"
[elements.s]\ntype = "spring"\ntop = "b"\nbottom = "ground"\nforce = "k*d"\n"""
    )
    assert cli.main(["derive", "--out", str(tmp_path / "gen"), str(path)]) == 2
    err = capsys.readouterr().err
    assert (
        "coordinate 'a' is held by nothing" in err
        and "Traceback" not in err
        and "DMNotAField" not in err
    )
