"""Damper laws: presets against the seed numbers, range rules, numpy/casadi agreement,
TOML round trips, range reports and warnings, and user errors for bad files."""

from __future__ import annotations

import math
import warnings
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from halfcar_opt.engine.dampers import (
    PRESETS,
    LinearDamper,
    PolynomialDamper,
    RangeWarning,
    TableDamper,
    is_passive,
    law_from_dict,
    load_law,
    polynomial_force,
    read_law_file,
    warn_if_outside,
)
from halfcar_opt.errors import UserError

# docs/conventions.md §1, seed Table 2, highest power first
SEED_A = [-3.032e4, 3.373, 3.154e4, -2.175e-11, -1.14e4, 3.685e-12, 3135, -1.039e-13]
SEED_C = 2417.42

TABLE = TableDamper((-1.0, -0.2, 0.0, 0.3, 1.2), (-900.0, -400.0, 0.0, 700.0, 1500.0), name="bench")


def _with_rule(law, rule):
    """The same law with another outside rule (via its dict, as a file would give)."""
    return law_from_dict(law.to_dict() | {"outside": rule})


LAWS = {
    "paper": PRESETS["paper"],
    "linear": PRESETS["linear"],
    "linear_bounded": LinearDamper(1500.0, velocity_range=(-0.5, 0.4)),
    "table": TABLE,
}
RULES = ("linear", "hold", "formula")


def test_paper_preset_is_seed_table_2():
    paper = PRESETS["paper"]
    assert paper.coefficients == tuple(SEED_A)
    assert paper.velocity_range == (-0.68, 0.68)
    assert paper.outside == "linear"
    v = np.linspace(-0.68, 0.68, 301)
    np.testing.assert_allclose(paper.force(v), np.polyval(SEED_A, v), rtol=1e-12, atol=1e-9)


def test_paper_range_is_the_monotone_part():
    """The assumed range ends just inside the peaks of the polynomial (dF/dv = 0)."""
    d = np.polyder(np.poly1d(SEED_A))
    peaks = sorted(r.real for r in d.r if abs(r.imag) < 1e-12)
    lo, hi = PRESETS["paper"].velocity_range
    assert peaks[0] < lo < 0 < hi < peaks[-1]
    assert peaks[-1] - hi < 0.01 and lo - peaks[0] < 0.01
    inside = np.linspace(lo, hi, 2001)
    assert np.all(np.polyval(d, inside) > 0)


def test_linear_preset():
    lin = PRESETS["linear"]
    assert lin.c == SEED_C
    assert lin.velocity_range == (-math.inf, math.inf)
    np.testing.assert_allclose(lin.force([-2.0, 0.1, 3.0]), SEED_C * np.array([-2.0, 0.1, 3.0]))


def test_linear_equivalent():
    assert PRESETS["linear"].linear_equivalent() == pytest.approx(SEED_C, rel=1e-15)
    assert PRESETS["paper"].linear_equivalent() == pytest.approx(SEED_A[6], rel=1e-12)
    assert LinearDamper(900.0).linear_equivalent() == 900.0
    # v = 0 is a table kink: the slope there is the left segment's, (0 - -400)/0.2
    assert TABLE.linear_equivalent() == pytest.approx(2000.0)
    assert TABLE.slope(1e-9) == pytest.approx(700.0 / 0.3)


@pytest.mark.parametrize("key", list(LAWS))
@pytest.mark.parametrize("rule", RULES)
def test_continuity_at_range_ends(key, rule):
    law = _with_rule(LAWS[key], rule)
    h = 1e-7
    for end in law.velocity_range:
        if not math.isfinite(end):
            continue
        f_in, f_out = law.force(end - math.copysign(h, end)), law.force(end + math.copysign(h, end))
        scale = 1.0 + abs(float(law.force(end)))
        assert abs(f_out - f_in) < 1e-3 * scale
        if rule == "linear":
            s_end = float(law._formula_slope(np.asarray(end)))
            assert law.slope(end + math.copysign(0.3, end)) == pytest.approx(s_end)
            # finite difference just outside the end equals the end slope
            fd = (law.force(end + math.copysign(2e-6, end)) - law.force(end)) / math.copysign(
                2e-6, end
            )
            assert fd == pytest.approx(s_end, rel=1e-5, abs=1e-3)


def test_rules_outside_range():
    paper = PRESETS["paper"]
    lo, hi = paper.velocity_range
    s_hi = float(np.polyval(np.polyder(SEED_A), hi))
    assert paper.force(0.9) == pytest.approx(np.polyval(SEED_A, hi) + s_hi * (0.9 - hi))
    hold = _with_rule(paper, "hold")
    assert hold.force(0.95) == pytest.approx(np.polyval(SEED_A, hi))
    assert hold.force(-3.0) == pytest.approx(np.polyval(SEED_A, lo))
    assert hold.slope(0.95) == 0.0
    raw = _with_rule(paper, "formula")
    assert raw.force(0.9) == pytest.approx(np.polyval(SEED_A, 0.9))
    assert raw.force(0.9) < 0  # the raw polynomial damps negatively there


def test_passivity():
    grid = np.linspace(-1.0, 1.0, 2001)
    assert is_passive(PRESETS["paper"], grid)
    assert is_passive(PRESETS["linear"], grid)
    assert is_passive(TABLE, np.linspace(-3, 3, 601))
    assert not is_passive(_with_rule(PRESETS["paper"], "formula"), grid)
    assert not is_passive(LinearDamper(-10.0), grid)


def test_table_matches_interp_inside_and_extends_linearly():
    v = np.linspace(-1.0, 1.2, 441)
    np.testing.assert_allclose(
        TABLE.force(v), np.interp(v, TABLE.velocity, TABLE.forces), atol=1e-9
    )
    s_end = (1500.0 - 700.0) / 0.9
    assert TABLE.force(2.0) == pytest.approx(1500.0 + s_end * 0.8)
    assert TABLE.slope(2.0) == pytest.approx(s_end)
    assert TABLE.slope(-5.0) == pytest.approx(500.0 / 0.8)


@pytest.mark.parametrize("key", list(LAWS))
@pytest.mark.parametrize("rule", RULES)
@pytest.mark.parametrize("sym", [ca.SX, ca.MX])
def test_numpy_and_casadi_agree(key, rule, sym):
    law = _with_rule(LAWS[key], rule)
    x = sym.sym("v")
    fun = ca.Function("F", [x], [law.casadi(x)])
    dfun = ca.Function("dF", [x], [ca.jacobian(law.casadi(x), x)])
    v = np.concatenate([np.linspace(-1.5, 1.5, 301), [-0.68, 0.68, -0.2, 0.3]])
    got = np.array(fun.map(v.size)(v.reshape(1, -1))).ravel()
    np.testing.assert_allclose(got, law.force(v), rtol=1e-12, atol=1e-8)
    # AD slope agrees away from kinks / range ends
    ends = np.array(
        [e for e in law.velocity_range if math.isfinite(e)] + list(getattr(law, "velocity", ()))
    )
    smooth = v[np.all(np.abs(v[:, None] - ends[None, :]) > 1e-6, axis=1)] if ends.size else v
    dgot = np.array(dfun.map(smooth.size)(smooth.reshape(1, -1))).ravel()
    np.testing.assert_allclose(dgot, law.slope(smooth), rtol=1e-10, atol=1e-6)


def test_polynomial_force_symbolic_coefficients():
    a = ca.SX.sym("a", 3)
    v = ca.SX.sym("v")
    f = polynomial_force(v, a, ca)
    grad = ca.Function("g", [a, v], [ca.jacobian(f, a)])
    np.testing.assert_allclose(np.array(grad([1, 2, 3], 0.5)).ravel(), [0.25, 0.5, 1.0])
    np.testing.assert_allclose(
        polynomial_force(np.array([0.3, -2.0]), SEED_A, np),
        np.polyval(SEED_A, [0.3, -2.0]),
        rtol=1e-13,
    )


@pytest.mark.parametrize(
    "law",
    [
        PRESETS["paper"],
        PRESETS["linear"],
        LinearDamper(1200.5, name="soft", velocity_range=(-0.5, 0.7), outside="hold"),
        LinearDamper(800.0, velocity_range=(-math.inf, 0.9)),
        PolynomialDamper(
            (12.0, 1500.0, 0.0),
            name='fit "q"',
            description="line\nbreak ü",
            velocity_range=(-0.3, 0.4),
            outside="formula",
        ),
        TABLE,
    ],
    ids=lambda law: law.name,
)
def test_save_load_round_trip(tmp_path, law):
    path = tmp_path / "law.toml"
    law.save(path, meta={"source": "test", "rms": 0.12})
    back = load_law(str(path))
    assert back == law
    assert type(back) is type(law)
    v = np.linspace(-2, 2, 41)
    np.testing.assert_array_equal(back.force(v), law.force(v))


def test_preset_files_are_the_format():
    for name in ("paper", "linear"):
        assert (
            read_law_file(Path(__file__).parents[1] / "halfcar_opt/presets" / f"{name}.toml")
            == PRESETS[name]
            == load_law(name)
        )


def test_load_law_c_override():
    law = load_law("linear", c=3000.0)
    assert isinstance(law, LinearDamper) and law.c == 3000.0
    with pytest.raises(UserError, match=r"paper.*linear"):
        load_law("paper", c=3000.0)


def test_range_report_known_sample():
    paper = PRESETS["paper"]
    v = np.array([-1.0, -0.5, 0.0, 0.5, 0.7, 0.9, 0.68, -0.68])
    rep = paper.range_report(v)
    assert rep.n_samples == 8
    assert rep.fraction_outside == pytest.approx(3 / 8)
    assert rep.worst_velocity == -1.0
    assert rep.outside_any
    msg = rep.message()
    assert "'paper'" in msg and "37.5%" in msg and "[-0.68, 0.68]" in msg
    assert "worst -1 m/s" in msg and "'linear'" in msg
    inside = paper.range_report(np.array([0.1, -0.6, 0.3]))
    assert not inside.outside_any and inside.fraction_outside == 0.0
    assert inside.worst_velocity == -0.6
    diverged = paper.range_report(np.array([0.1, np.nan, 0.2, 0.95]))
    assert diverged.fraction_outside == 0.5 and diverged.worst_velocity == 0.95
    assert "not finite" in diverged.message()


def test_warning_emitted_only_when_outside():
    paper = PRESETS["paper"]
    with pytest.warns(RangeWarning, match=r"front: damper law 'paper': 25.0% .*worst 0.91 m/s"):
        rep = warn_if_outside(paper, np.array([0.1, 0.2, 0.91, -0.3]), where="front")
    assert rep.outside_any
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert not warn_if_outside(paper, np.array([0.1, -0.5])).outside_any
        assert not warn_if_outside(PRESETS["linear"], np.array([50.0])).outside_any


GOOD_POLY = 'type = "polynomial"\nvelocity_range = [-0.5, 0.5]\ncoefficients = [1.0, 2.0]\n'

BAD_FILES = {
    "syntax": ("[damper\ntype = 1", "not valid TOML"),
    "no_table": ('type = "linear"\n', "'type'"),
    "damper_not_table": ("damper = 3\n", "'damper'"),
    "unknown_top": ("[damper]\n" + GOOD_POLY + "[extra]\nx = 1\n", "'extra'"),
    "missing_type": ("[damper]\nc = 3.0\n", "'type'"),
    "unknown_type": ('[damper]\ntype = "spline"\n', "'type'"),
    "type_not_string": ("[damper]\ntype = 3\n", "'type'"),
    "unknown_key": ("[damper]\n" + GOOD_POLY + "coeffs = [1]\n", "'coeffs'"),
    "missing_c": ('[damper]\ntype = "linear"\n', "'c'"),
    "c_string": ('[damper]\ntype = "linear"\nc = "2417"\n', "'c'"),
    "c_bool": ('[damper]\ntype = "linear"\nc = true\n', "'c'"),
    "c_inf": ('[damper]\ntype = "linear"\nc = inf\n', "'c'"),
    "missing_range": ('[damper]\ntype = "polynomial"\ncoefficients = [1.0]\n', "'velocity_range'"),
    "range_len": (
        '[damper]\ntype = "polynomial"\ncoefficients = [1.0]\nvelocity_range = [0, 1, 2]\n',
        "'velocity_range'",
    ),
    "range_order": (
        '[damper]\ntype = "polynomial"\ncoefficients = [1.0]\nvelocity_range = [0.5, -0.5]\n',
        "'velocity_range'",
    ),
    "range_strings": (
        '[damper]\ntype = "polynomial"\ncoefficients = [1.0]\nvelocity_range = ["a", "b"]\n',
        "'velocity_range'",
    ),
    "coeff_empty": (
        '[damper]\ntype = "polynomial"\ncoefficients = []\nvelocity_range = [-1, 1]\n',
        "'coefficients'",
    ),
    "coeff_string": (
        '[damper]\ntype = "polynomial"\ncoefficients = [1.0, "x"]\nvelocity_range = [-1, 1]\n',
        "'coefficients'",
    ),
    "coeff_nan": (
        '[damper]\ntype = "polynomial"\ncoefficients = [1.0, nan]\nvelocity_range = [-1, 1]\n',
        "'coefficients'",
    ),
    "outside_bad": ("[damper]\n" + GOOD_POLY + 'outside = "clip"\n', "'outside'"),
    "name_not_string": ("[damper]\n" + GOOD_POLY + "name = 5\n", "'name'"),
    "table_not_increasing": (
        '[damper]\ntype = "table"\nvelocity = [-1, 0.5, 0.5, 1]\nforce = [-1, 0, 1, 2]\n',
        "'velocity'",
    ),
    "table_decreasing": (
        '[damper]\ntype = "table"\nvelocity = [1, 0, -1]\nforce = [1, 0, -1]\n',
        "'velocity'",
    ),
    "table_len": ('[damper]\ntype = "table"\nvelocity = [-1, 0, 1]\nforce = [1, 0]\n', "'force'"),
    "table_one_point": ('[damper]\ntype = "table"\nvelocity = [0]\nforce = [0]\n', "'velocity'"),
    "table_missing_force": ('[damper]\ntype = "table"\nvelocity = [-1, 1]\n', "'force'"),
    "table_with_range": (
        '[damper]\ntype = "table"\nvelocity = [-1, 1]\nforce = [-1, 1]\nvelocity_range = [-1, 1]\n',
        "'velocity_range'",
    ),
}


@pytest.mark.parametrize("case", list(BAD_FILES))
def test_bad_file_gives_user_error_naming_file_and_key(tmp_path, case):
    text, key = BAD_FILES[case]
    path = tmp_path / f"bad_{case}.toml"
    path.write_text(text, encoding="utf-8")
    with pytest.raises(UserError) as info:
        load_law(str(path))
    msg = str(info.value)
    assert str(path) in msg
    assert key in msg


def test_missing_file_and_unknown_name(tmp_path):
    missing = tmp_path / "nope.toml"
    with pytest.raises(UserError, match=r"nope\.toml"):
        load_law(str(missing))
    with pytest.raises(UserError, match=r"nope\.toml.*not found"):
        read_law_file(missing)
    with pytest.raises(UserError, match=r"papr.*preset.*linear, paper"):
        load_law("papr")


def test_plot_laws(tmp_path):
    from halfcar_opt.plots.damper import plot_laws

    out = plot_laws([PRESETS["linear"], PRESETS["paper"], TABLE], tmp_path / "f" / "d.png", 1.0)
    assert out.stat().st_size > 10_000
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
