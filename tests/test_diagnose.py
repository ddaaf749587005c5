"""diagnose: end to end on small records of the independent truth simulator, and bad input."""

from pathlib import Path

import numpy as np
import pytest

from halfcar_opt.diagnose import pipeline
from halfcar_opt.diagnose import prove_truth as pt
from halfcar_opt.diagnose.locate import correlation_ratio, noise_floor
from halfcar_opt.diagnose.pipeline import diagnose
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
    d = diagnose(_record(pt.TruthCase("coulomb_friction", effect_params={"Fc": 50.0})), "halfcar",
                 load_law("linear"), effects=EFFECTS)
    assert d.verdict.effect == "coulomb_friction"
    assert d.verdict.parameters["Fc_damper_front"]["value"] == pytest.approx(50.0, rel=0.25)
    assert np.mean(d.verdict.after.nrmse(d.data.val)) < np.mean(d.verdict.before.nrmse(d.data.val))


@pytest.mark.slow
def test_invents_nothing_on_a_clean_record(monkeypatch):
    rec = _record(pt.TruthCase("none"))
    d = diagnose(rec, "halfcar", load_law("linear"), effects=EFFECTS)
    assert d.verdict.effect == "none"
    assert d.verdict.fallback is None  # the residual is noise: the fallback does not run
    # forced to run on noise, the sparse regression reports no formula either
    monkeypatch.setattr(pipeline, "FALLBACK_EXCESS", -np.inf)
    d = diagnose(rec, "halfcar", load_law("linear"), effects=EFFECTS)
    assert d.verdict.effect == "none" and d.verdict.confidence == "high"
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


@pytest.mark.slow
def test_sindy_fallback_finds_quadratic_damping():
    """v|v| damping is not in the catalogue: the fallback names the term, its place and size."""
    c2 = 3000.0  # N s^2/m^2 in both dampers of the independent truth simulator
    d = diagnose(_record(pt.TruthCase("quadratic_damping", effect_params={"c2": c2})), "halfcar",
                 load_law("linear"), effects=EFFECTS)
    fb = d.verdict.fallback
    assert fb is not None and fb["formula"], d.verdict.summary
    terms = {(t["location"], t["term"]): t for t in fb["terms"]}
    assert set(terms) == {("spring_front/damper_front", "v|v|"), ("spring_rear/damper_rear", "v|v|")}
    for t in terms.values():
        assert t["coefficient"] == pytest.approx(c2, rel=0.1)
        assert t["unit"] == "N/((m/s)^2)"
    assert d.verdict.effect == "none" and d.verdict.confidence == "low"  # no §3 word has this form
    assert np.mean(d.verdict.after.nrmse(d.data.val)) < 0.5 * np.mean(d.verdict.before.nrmse(d.data.val))


SILVERBOX = Path(__file__).resolve().parents[2] / "shared" / "data" / "silverbox" / "SNLS80mV.csv"


@pytest.mark.slow
@pytest.mark.skipif(not SILVERBOX.exists(), reason="Silverbox data not present")
def test_silverbox_names_the_progressive_spring():
    """Real data (Wigren & Schoukens 2013): the linear oscillator misses the cubic spring."""
    from halfcar_opt.diagnose.report import to_json
    from halfcar_opt.engine.recording import read_recording

    rec = read_recording(SILVERBOX, fs=10**7 / 2**14, rename={"V1": "u", "V2": "y"})
    for c in ("u", "y"):
        rec.channels[c] = rec.channels[c] - rec.channels[c].mean()
    rec = rec.window(66.6, 208.73)
    spec = Path(__file__).resolve().parents[1] / "docs" / "examples" / "oscillator_linear.toml"
    d = diagnose(rec, spec, None, est_window=(66.6, 173.2), val_window=(173.2, 208.73),
                 effects=["progressive_spring", "bump_stop"])
    assert d.verdict.effect == "progressive_spring"
    assert d.location.conditioning["d_spring"]["tail_power_ratio"] > 2  # large amplitudes
    fit = to_json(d)["fit"]
    assert fit["before"]["val_rmse_per_channel"]["y"] > 6e-3  # V: the best linear model, ~7 mV
    assert fit["after"]["val_rmse_per_channel"]["y"] < 1.0e-3  # the cubic model, ~0.9 mV
    assert d.verdict.parameters["k3_spring"]["value"] == pytest.approx(3.79, rel=0.03)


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
