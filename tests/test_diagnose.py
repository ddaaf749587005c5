"""diagnose: end to end on small records of the independent truth simulator, and bad input."""

from pathlib import Path

import numpy as np
import pytest
from report_checks import assert_trustworthy

from halfcar_opt.diagnose import pipeline
from halfcar_opt.diagnose import prove_truth as pt
from halfcar_opt.diagnose.locate import correlation_ratio, noise_floor
from halfcar_opt.diagnose.pipeline import diagnose
from halfcar_opt.diagnose.report import to_json
from halfcar_opt.diagnose.sindy import Term, coefficient_unit, stlsq
from halfcar_opt.engine.dampers import load_law
from halfcar_opt.engine.recording import Recording
from halfcar_opt.errors import UserError

EFFECTS = ["coulomb_friction", "progressive_spring", "tyre_liftoff"]


def _record(case, T=10.0, fs=200.0, seed=2):
    rng = np.random.default_rng(seed)
    t, f, r, _ = pt.rig_road(T, fs, rng)
    meas = pt.measure(pt.simulate_truth(case, t, f, r), case, rng)
    return Recording(t, {"road_front": f, "road_rear": r, **{c: meas[c] for c in pt.CHANNELS}})


def test_noise_floor_and_correlation_ratio():
    rng = np.random.default_rng(0)
    x = 0.3 * rng.standard_normal(20000)
    assert noise_floor(x, 500.0) == pytest.approx(0.3, rel=0.05)
    v = rng.standard_normal(20000)
    assert correlation_ratio(np.sign(v) + 0.1 * rng.standard_normal(v.size), v) > 0.9
    assert correlation_ratio(rng.standard_normal(v.size), v) < 0.01


@pytest.mark.slow
def test_names_friction_and_recovers_its_size():
    d = diagnose(
        _record(pt.TruthCase("coulomb_friction", effect_params={"Fc": 50.0})),
        "halfcar",
        load_law("linear"),
        effects=EFFECTS,
    )
    assert d.verdict.effect == "coulomb_friction"
    assert_trustworthy(to_json(d))
    assert d.verdict.parameters["Fc_damper_front"]["value"] == pytest.approx(50.0, rel=0.25)
    assert np.mean(d.verdict.after.nrmse(d.data.val)) < np.mean(d.verdict.before.nrmse(d.data.val))


@pytest.mark.slow
def test_invents_nothing_on_a_clean_record(monkeypatch):
    from halfcar_opt.diagnose.decide import unexplained

    rec = _record(pt.TruthCase("none"))
    threshold = pipeline.FALLBACK_EXCESS
    # one diagnosis with the fallback forced to run (the verdict before it is the same)
    monkeypatch.setattr(pipeline, "FALLBACK_EXCESS", -np.inf)
    d = diagnose(rec, "halfcar", load_law("linear"), effects=EFFECTS)
    assert d.verdict.effect == "none" and d.verdict.confidence == "high"
    assert_trustworthy(to_json(d))
    # the residual is noise: unforced, the fallback would not run ...
    assert unexplained(d.data, d.baseline, d.location) < threshold
    # ... and forced to run on noise, the sparse regression reports no formula either
    assert d.verdict.fallback is not None and d.verdict.fallback["formula"] is None


def test_stlsq_recovers_a_sparse_support():
    rng = np.random.default_rng(1)
    A = rng.standard_normal((400, 8))
    x = np.array([0, 2.0, 0, 0, -0.7, 0, 0, 0.3])
    b = A @ x + 0.01 * rng.standard_normal(400)
    keep = np.zeros(8, bool)
    keep[-1] = True  # never thresholded, however small
    got = stlsq(A, b, keep, 0.5)
    assert np.flatnonzero(got).tolist() == [1, 4, 7]
    assert got[[1, 4, 7]] == pytest.approx(x[[1, 4, 7]], abs=0.01)
    assert coefficient_unit(Term("v|v|", "v*abs(v)", 0, 2, None), ("m", "N")) == "N/((m/s)^2)"
    assert coefficient_unit(Term("d^3", "D^3", 3, 0, None), ("V", "V")) == "V/(V^3)"


@pytest.mark.proof
def test_sindy_fallback_finds_quadratic_damping():
    """v|v| damping is not in the catalogue: the fallback names the term, its place and size."""
    c2 = 3000.0  # N s^2/m^2 in both dampers of the independent truth simulator
    d = diagnose(
        _record(pt.TruthCase("quadratic_damping", effect_params={"c2": c2})),
        "halfcar",
        load_law("linear"),
        effects=EFFECTS,
    )
    fb = d.verdict.fallback
    assert fb is not None and fb["formula"], d.verdict.summary
    assert_trustworthy(to_json(d))
    terms = {(t["location"], t["term"]): t for t in fb["terms"]}
    assert set(terms) == {
        ("spring_front/damper_front", "v|v|"),
        ("spring_rear/damper_rear", "v|v|"),
    }
    for t in terms.values():
        assert t["coefficient"] == pytest.approx(c2, rel=0.1)
        assert t["unit"] == "N/((m/s)^2)"
    assert (
        d.verdict.effect == "other"
    )  # no named §3 effect has this form: docs/conventions.md §3 "other"
    assert np.mean(d.verdict.after.nrmse(d.data.val)) < 0.5 * np.mean(
        d.verdict.before.nrmse(d.data.val)
    )


SILVERBOX = Path(__file__).resolve().parents[2] / "shared" / "data" / "silverbox" / "SNLS80mV.csv"


@pytest.mark.proof
@pytest.mark.skipif(not SILVERBOX.exists(), reason="Silverbox data not present")
def test_silverbox_names_the_progressive_spring():
    """Real data (Wigren & Schoukens 2013): the linear oscillator misses the cubic spring."""
    from halfcar_opt.engine.recording import read_recording

    rec = read_recording(SILVERBOX, fs=10**7 / 2**14, rename={"V1": "u", "V2": "y"})
    for c in ("u", "y"):
        rec.channels[c] = rec.channels[c] - rec.channels[c].mean()
    rec = rec.window(66.6, 208.73)
    spec = Path(__file__).resolve().parents[1] / "docs" / "examples" / "oscillator_linear.toml"
    d = diagnose(
        rec,
        spec,
        None,
        est_window=(66.6, 173.2),
        val_window=(173.2, 208.73),
        effects=["progressive_spring", "bump_stop"],
    )
    assert d.verdict.effect == "progressive_spring"
    assert_trustworthy(to_json(d))
    assert d.location.conditioning["d_spring"]["tail_power_ratio"] > 2  # large amplitudes
    fit = to_json(d)["fit"]
    assert fit["before"]["val_rmse_per_channel"]["y"] > 6e-3  # V: the best linear model, ~7 mV
    assert fit["after"]["val_rmse_per_channel"]["y"] < 1.0e-3  # the cubic model, ~0.9 mV
    assert d.verdict.parameters["k3_spring"]["value"] == pytest.approx(3.79, rel=0.03)


@pytest.mark.proof
@pytest.mark.skipif(not SILVERBOX.exists(), reason="Silverbox data not present")
def test_silverbox_with_raw_means_names_both_effects(tmp_path):
    """Two effects at once (issue 13): without the means removed the first round names the sensor
    offset; the next round, on its residual, the hardening spring."""
    from halfcar_opt.diagnose.report import write_report
    from halfcar_opt.engine.recording import read_recording

    rec = read_recording(SILVERBOX, fs=10**7 / 2**14, rename={"V1": "u", "V2": "y"}).window(
        66.6, 208.73
    )
    spec = Path(__file__).resolve().parents[1] / "docs" / "examples" / "oscillator_linear.toml"
    d = diagnose(
        rec,
        spec,
        None,
        est_window=(66.6, 173.2),
        val_window=(173.2, 208.73),
        effects=["sensor_offset", "progressive_spring"],
    )
    js = to_json(d)
    assert_trustworthy(js)
    words = [e["effect"] for e in js["verdict"]["effects"]]
    assert sorted(words[:2]) == ["progressive_spring", "sensor_offset"]
    assert js["verdict"]["effect"] == words[0]
    removed = [e["error_removed"] for e in js["verdict"]["effects"]]
    assert removed == sorted(removed, reverse=True) and min(removed[:2]) > 0.05
    # what the two leave, the sparse regression may still explain in part (measured: a formula
    # in d^2, d|v|, v|v|, v^3 removing 0.4 % more): only as `other`, with its formula
    assert all(e["effect"] == "other" and e["formula"] for e in js["verdict"]["effects"][2:])
    spring = next(e for e in js["verdict"]["effects"] if e["effect"] == "progressive_spring")
    assert spring["parameters"]["k3_spring"]["value"] == pytest.approx(3.79, rel=0.05)
    assert (
        js["fit"]["after"]["val_rmse_per_channel"]["y"] < 1.2e-3
    )  # both effects: ~1.0 mV (the linear fit ~7)
    write_report(d, tmp_path)
    text = (tmp_path / "augmented_spec.toml").read_text()
    assert "k3_spring" in text and "bias_y" in text  # the model and the sensor term, fitted


@pytest.mark.slow
@pytest.mark.skipif(not SILVERBOX.exists(), reason="Silverbox data not present")
def test_silverbox_parameter_from_zero_is_named_with_its_share(monkeypatch):
    """The shipped oscillator spec (k3 = 0 by default): the refit moves k3 from zero to the cubic
    stiffness, and the summary names it by value, standard error and share of the improvement."""
    from halfcar_opt.engine.recording import read_recording

    rec = read_recording(SILVERBOX, fs=10**7 / 2**14, rename={"V1": "u", "V2": "y"})
    for c in ("u", "y"):
        rec.channels[c] = rec.channels[c] - rec.channels[c].mean()
    rec = rec.window(66.6, 208.73)
    monkeypatch.setattr(pipeline, "FALLBACK_EXCESS", np.inf)  # the verdict of the refit alone
    d = diagnose(
        rec, "oscillator", None, est_window=(66.6, 173.2), val_window=(173.2, 208.73), effects=[]
    )
    assert d.verdict.effect == "parameter_error"
    assert_trustworthy(to_json(d))
    k3 = to_json(d)["verdict"]["parameters"]["k3"]
    assert k3["nominal"] == 0 and k3["relative_change"] is None
    assert k3["value"] == pytest.approx(3.79, rel=0.02)  # fit model with the cubic spec: 3.7906
    assert 0 < k3["stderr"] < 0.01 * k3["value"] and k3["stderr_status"] == "ok"
    assert 0.2 < k3["share"] < 1 and k3["val_nrmse_reset"] > 10 * np.mean(
        d.baseline.nrmse(d.data.val)
    )
    shares = [p["share"] for p in d.verdict.parameters.values()]
    assert shares == sorted(shares, reverse=True) and sum(shares) <= 1 + 1e-9
    assert f"k3 0 -> {k3['value']:.4g} ± {k3['stderr']:.2g} V/V^3 (from zero" in d.verdict.summary
    assert f"{100 * k3['share']:.0f}% of the improvement" in d.verdict.summary


def test_bad_input_messages():
    long = _record(pt.TruthCase("none"), T=4.0)
    with pytest.raises(UserError, match="too short"):
        diagnose(long.window(0, 1.0), "halfcar", load_law("linear"), effects=EFFECTS)
    flat = Recording(long.t, {**long.channels, "road_front": 0 * long.t, "road_rear": 0 * long.t})
    with pytest.raises(UserError, match="do not excite"):
        diagnose(flat, "halfcar", load_law("linear"), effects=EFFECTS)
    odd = Recording(long.t, {**long.channels, "strain_gauge": long.t})
    with pytest.raises(UserError, match="cannot predict"):
        diagnose(odd, "halfcar", load_law("linear"), effects=EFFECTS)


def test_cli_exit_code_2(tmp_path, capsys):
    from halfcar_opt.cli import main

    path = tmp_path / "short.csv"
    _record(pt.TruthCase("none"), T=4.0).window(0, 1.0).save(path)
    assert main(["diagnose", str(path), "--spec", "halfcar"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and str(path) in err


def test_quantised_encoder_channel_gets_its_rounding_floor():
    """A position encoder with a 1 um step on a slow motion: the residual's white level is near
    zero, the floor is the rounding noise q/sqrt(12) and the window scores stay finite."""
    from halfcar_opt.diagnose.locate import locate
    from halfcar_opt.engine.recording import quantisation_step

    q, fs = 1e-6, 500.0
    t = np.arange(5000) / fs
    x = (
        3e-6 * np.sin(2 * np.pi * 0.1 * t) + 0.1234567
    )  # m, at most 2 um/s: a step every 0.5 s or more
    y = np.round(x / q) * q
    assert quantisation_step(y) == pytest.approx(q, rel=1e-6)
    assert (
        quantisation_step(x) == 0.0
        and quantisation_step(np.random.default_rng(0).normal(size=999)) == 0.0
    )
    r = y - x
    assert noise_floor(r - r.mean(), fs) < 0.2 * q / np.sqrt(
        12
    )  # the white estimate alone: scores > 25
    mask = np.ones(t.size, bool)
    loc = locate(t, y[None], x[None], ["defl_front"], mask, {"road_front": np.sin(t)}, {})
    assert loc.noise_std["defl_front"] == pytest.approx(q / np.sqrt(12), rel=1e-9)
    scores = loc.window_score[1]
    assert np.all(np.isfinite(scores)) and np.max(scores) < 3  # rounding noise is q^2/12 on average


def test_numerical_warnings_become_one_report_line_and_others_pass():
    import warnings

    from halfcar_opt.errors import numerical_warnings

    notes: list[str] = []
    with pytest.warns(UserWarning, match="kept"), numerical_warnings(notes):
        big = np.full((2, 2), 1e200)
        _ = big @ big  # overflow encountered in matmul, twice would count twice
        _ = big @ big
        warnings.warn("kept", UserWarning, stacklevel=1)
    assert len(notes) == 1 and "overflow" in notes[0] and notes[0].endswith("(x2)")


def test_derived_quantity_gets_a_delta_method_standard_error():
    """A mount stiffness k_m = c / tau from fitted c and tau: first-order error from their
    covariance (was ± nan), none when tau itself has no valid error."""
    from halfcar_opt.diagnose.fitting import FreeParam, PlantFit

    c, tau = 2400.0, 0.016
    C = np.array([[30.0**2, 0.5 * 30 * 0.001], [0.5 * 30 * 0.001, 0.001**2]])
    free = [FreeParam("c", c, c), FreeParam("tau", tau, tau)]
    fit = PlantFit(
        None,
        np.zeros(2),
        free,
        {"c": c, "tau": tau},
        {"c": 30.0, "tau": 0.001},
        None,
        0.0,
        1,
        True,
        {},
        C,
    )
    km = fit.derived_estimates(lambda v: {"km": v["c"] / v["tau"]})["km"]
    g = np.array([1 / tau, -c / tau**2])
    assert km["value"] == pytest.approx(c / tau)
    assert km["stderr"] == pytest.approx(np.sqrt(g @ C @ g), rel=1e-4) and km["derived"]
    fit.stderr_reasons = {"tau": "at bound (0.01, 0.5): ..."}
    km = fit.derived_estimates(lambda v: {"km": v["c"] / v["tau"]})["km"]
    assert km["stderr"] is None and "tau" in km["stderr_status"]
