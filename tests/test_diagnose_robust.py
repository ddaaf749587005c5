"""diagnose, issue 13 items 2-3: honest confidence on near ties, verdicts that do not depend on an
unidentifiable mass or on the integration step, and the common-scale parameter error named as the
scale ambiguity.  Records from hand-written truth models (the half-car of ``prove_truth`` and a
one-mass damper rig below), independent of the derivation and of the candidate code."""

import re
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from report_checks import assert_trustworthy

from halfcar_opt.diagnose import pipeline
from halfcar_opt.diagnose import prove_truth as pt
from halfcar_opt.diagnose.decide import (
    LEAD_HIGH,
    flag_inseparable,
    near_tie_text,
    rank_confidence,
    separation,
)
from halfcar_opt.diagnose.fitting import FitData, FreeParam
from halfcar_opt.diagnose.pipeline import diagnose
from halfcar_opt.diagnose.report import confidence_text, to_json
from halfcar_opt.engine.dampers import load_law
from halfcar_opt.engine.recording import Recording

ROOT = Path(__file__).resolve().parents[1]


# -- honest confidence ---------------------------------------------------------------------
def _fits(scores: dict[str, float], n: int = 3000):
    """A one-channel record, a baseline predicting nothing, and one fit per effect whose
    validation MSE is exactly ``1 - score`` of the baseline's in every sample block."""
    rng = np.random.default_rng(0)
    t = np.arange(n) * 0.01
    y = np.sin(2 * np.pi * 0.7 * t) + 0.3 * rng.standard_normal(n)
    val = np.zeros(n, bool)
    val[2 * n // 3 :] = True
    data = FitData(t, {}, ["y"], y[None], ~val, val)
    baseline = SimpleNamespace(Y=np.zeros((1, n)))
    fits = [
        SimpleNamespace(
            effect=e,
            score=s,
            aug=SimpleNamespace(where=["damper_front"]),
            result=SimpleNamespace(Y=(1 - np.sqrt(1 - s)) * data.Y),
        )
        for e, s in scores.items()
    ]
    return data, baseline, fits


def test_confidence_is_not_high_on_a_near_tie():
    # the case: dry friction 0.40, Dahl hysteresis 0.34 -> not "high", both named
    data, baseline, fits = _fits({"coulomb_friction": 0.40, "hysteresis": 0.34})
    level, ties, basis = rank_confidence(fits[0], fits, data, baseline)
    assert level == "low"
    assert [r["effect"] for r in ties] == ["hysteresis"]
    assert ties[0]["lead"] == pytest.approx(0.06 / 0.66, rel=1e-6)
    assert ties[0]["blocks_won"] == ties[0]["blocks"] == 6  # better everywhere, by too little
    assert "low-velocity" in ties[0]["separated_by"]
    assert basis["effect"] == "hysteresis"
    text = near_tie_text("coulomb_friction", ties)
    assert "Near tie: hysteresis" in text and "To separate them: slow reversals" in text
    # a clear winner: 0.97 against 0.40 removes 95 % of the runner-up's error in every block
    data, baseline, fits = _fits({"coulomb_friction": 0.97, "hysteresis": 0.40})
    level, ties, basis = rank_confidence(fits[0], fits, data, baseline)
    assert level == "high" and ties == [] and basis["lead"] >= LEAD_HIGH
    # a winner that explains little of the baseline's error is not "high" either
    data, baseline, fits = _fits({"bump_stop": 0.05})
    assert rank_confidence(fits[0], fits, data, baseline)[0] == "low"


def test_a_winner_that_loses_validation_blocks_is_not_high():
    data, baseline, fits = _fits({"bump_stop": 0.6, "progressive_spring": 0.3})
    val = np.flatnonzero(data.val)
    # the runner-up is better in the last half of the validation samples: low
    fits[1].result.Y[:, val[val.size // 2 :]] = data.Y[:, val[val.size // 2 :]]
    level, ties, _ = rank_confidence(fits[0], fits, data, baseline)
    assert level == "low" and ties[0]["blocks_won"] == 3
    # ... in the last third only: a clear lead overall, won in 4 of 6 blocks: medium
    data, baseline, fits = _fits({"bump_stop": 0.6, "progressive_spring": 0.3})
    fits[1].result.Y[:, val[-val.size // 3 :]] = data.Y[:, val[-val.size // 3 :]]
    level, ties, _ = rank_confidence(fits[0], fits, data, baseline)
    assert level == "medium" and ties[0]["blocks_won"] == 4
    assert separation("progressive_spring", "bump_stop") == ties[0]["separated_by"]
    assert "beyond the fitted gap" in ties[0]["separated_by"]
    v = SimpleNamespace(confidence_basis=ties[0], near_ties=ties)
    assert "4 of 6 validation blocks" in confidence_text(v)


def test_inseparable_pair_gets_its_ratio_not_standard_errors():
    cov = np.array([[1.0, 0.999], [0.999, 1.0]]) * 1e-4
    res = SimpleNamespace(
        covariance=cov,
        free=[FreeParam("a", 1.0, 1.0), FreeParam("b", 2.0, 1.0)],
        values={"a": 3.0, "b": 1.5},
        stderr={"a": 0.01, "b": 0.01},
        stderr_reasons={},
    )
    pairs = flag_inseparable(res)
    assert pairs == [{"a": "a", "b": "b", "correlation": pytest.approx(0.999), "ratio": 2.0}]
    assert res.stderr == {"a": np.inf, "b": np.inf}
    assert (
        "a/b = 2" in res.stderr_reasons["a"] and "not separable from a" in res.stderr_reasons["b"]
    )


# -- the common scale ----------------------------------------------------------------------
def _halfcar_record(params: dict[str, float], T: float = 10.0, fs: float = 200.0, seed: int = 2):
    rng = np.random.default_rng(seed)
    t, f, r, _ = pt.rig_road(T, fs, rng)
    case = pt.TruthCase("parameter_error", params=params)
    meas = pt.measure(pt.simulate_truth(case, t, f, r), case, rng)
    return Recording(t, {"road_front": f, "road_rear": r, **{c: meas[c] for c in pt.CHANNELS}})


def test_common_scale_is_named_as_the_scale_ambiguity():
    """Body mass 1/1.1 of the spec's, everything else nominal: the same response as every other
    mass, stiffness and damping 1.1 times nominal.  M is held (the invariance), so the record
    fixes only ratios to M: the verdict names one common factor, not six parameters."""
    P = dict(pt.NOMINAL)
    P["M"] /= 1.1
    d = diagnose(_halfcar_record(P), "halfcar", load_law("linear"), effects=[])
    v = d.verdict
    assert v.effect == "parameter_error"
    assert "scale ambiguity" in v.summary and "No single one of them can be blamed" in v.summary
    assert list(v.parameters) == ["common_scale"]
    assert v.parameters["common_scale"]["value"] == pytest.approx(1.1, rel=0.005)
    assert v.scale_ambiguity["relative_to"] == ["M"]
    assert set(v.scale_ambiguity["applies_to"]) == {
        "I",
        "M_w",
        "k",
        "k_t",
        "c_damper_front",
        "c_damper_rear",
    }
    assert v.scale_ambiguity["share"] > 0.95
    fixed = d.identifiability["fixed"]
    assert set(fixed) >= {"M", "l_1"} and "relative to it" in fixed["M"]
    js = to_json(d)
    assert js["verdict"]["scale_ambiguity"]["value"] == pytest.approx(1.1, rel=0.005)
    assert_trustworthy(js)


# -- the damper rig: an unidentifiable mass, the step count --------------------------------
FC, C, VEPS = 150.0, 1500.0, 2e-3  # truth: dry friction [N], viscous [N s/m], smoothing [m/s]


def _rig_record(T: float = 1.5, fs: float = 1000.0, seed: int = 0) -> Recording:
    """Displacement-driven friction damper on a stiff rod: ``m y'' = -k y + F_D(s' - y')``,
    ``F_D = C v + FC tanh(v / VEPS)``, load cell ``k y`` with 2 N noise (m 2 kg, k 1e9 N/m);
    classical RK4 at 40 steps per sample, written here from the equation."""
    rng = np.random.default_rng(seed)
    m, k, over = 2.0, 1e9, 40
    fr = np.array([0.3, 0.7, 1.3, 2.1, 3.4, 5.2])
    ph = rng.uniform(0, 2 * np.pi, fr.size)
    amp = 0.006 / (1 + fr)

    def rate(tt: float) -> float:
        return float(np.sum(amp * 2 * np.pi * fr * np.cos(2 * np.pi * fr * tt + ph)))

    def f(tt: float, x: np.ndarray) -> np.ndarray:
        v = rate(tt) - x[1]
        return np.array([x[1], (-k * x[0] + C * v + FC * np.tanh(v / VEPS)) / m])

    t = np.arange(round(T * fs)) / fs
    h, x, lc = 1 / (fs * over), np.zeros(2), np.zeros(t.size)
    for i in range(t.size):
        lc[i] = k * x[0]
        for j in range(over):
            tt = t[i] + j * h
            k1 = f(tt, x)
            k2 = f(tt + h / 2, x + h / 2 * k1)
            k3 = f(tt + h / 2, x + h / 2 * k2)
            k4 = f(tt + h, x + h * k3)
            x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    stroke = np.sin(2 * np.pi * fr[:, None] * t + ph[:, None]).T @ amp
    return Recording(t, {"stroke": stroke, "load_cell": lc + 2.0 * rng.standard_normal(t.size)})


def _rig_spec(folder: Path, m_t: float) -> Path:
    """derive/specs/damper_rig.toml with the user's guess of the top mass and a rod so stiff
    (1e11 N/m) that the rod mode lies above the Nyquist frequency for 10 kg and for 1000 kg."""
    text = (ROOT / "derive" / "specs" / "damper_rig.toml").read_text(encoding="utf-8")
    text = text.replace("bounds = [0.01, 100.0]", "bounds = [0.01, 10000.0]")
    text = text.replace("bounds = [1.0e3, 1.0e9]", "bounds = [1.0e3, 1.0e13]")
    text = re.sub(r"m_t = \{ value = [0-9.e+-]+", f"m_t = {{ value = {m_t!r}", text)
    text = re.sub(r"k_r = \{ value = [0-9.e+-]+", "k_r = { value = 1.0e11", text)
    path = folder / f"damper_rig_{m_t:g}kg.toml"
    path.write_text(text, encoding="utf-8")
    return path


RIG_EFFECTS = ["coulomb_friction", "hysteresis"]


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    return _rig_record(), tmp_path_factory.mktemp("rig")


def _rig_diagnosis(rig, m_t: float, monkeypatch):
    rec, folder = rig
    monkeypatch.setattr(pipeline, "MAX_ROUNDS", 1)  # one effect: the verdict, not the rounds
    return diagnose(
        rec, _rig_spec(folder, m_t), load_law("linear"), channels=["load_cell"], effects=RIG_EFFECTS
    )


@pytest.mark.proof
def test_rig_verdict_does_not_depend_on_an_unidentifiable_mass(rig, monkeypatch):
    """10 kg or 1000 kg on a stiff rod, far above the excited band: the same verdict and the same
    friction force within 15 % of the truth (150 N; measured 144.9 N and 133.3 N)."""
    light, heavy = (_rig_diagnosis(rig, m, monkeypatch) for m in (10.0, 1000.0))
    assert light.verdict.effect == heavy.verdict.effect == "coulomb_friction"
    fc = [d.verdict.parameters["Fc_damper"]["value"] for d in (light, heavy)]
    assert fc == [pytest.approx(FC, rel=0.15)] * 2 and fc[1] == pytest.approx(fc[0], rel=0.1)
    # the light mass makes the model stiff: its step follows (rod 1e11 N/m on 10 kg: 64 RK4
    # substeps per 1 ms sample; on 1000 kg about 21), each fit checked at twice its substeps
    assert light.baseline.plant.substeps > 2 * heavy.baseline.plant.substeps
    assert "m_t" in light.identifiability["fixed"] and "m_t" in heavy.identifiability["fixed"]
    for d in (light, heavy):
        for c in d.candidates:
            assert c.step_check is None or c.step_check["ok"], (c.effect, c.step_check)
        assert_trustworthy(to_json(d))


@pytest.mark.slow
def test_verdict_does_not_depend_on_the_step_count(monkeypatch):
    """The half-car with 50 N dry friction: at least 2 or at least 6 RK4 substeps per sample give
    the same verdict, confidence, winning score (within 0.01) and friction force (within 1 %)."""
    rng = np.random.default_rng(2)
    t, f, r, _ = pt.rig_road(6.0, 200.0, rng)
    case = pt.TruthCase("coulomb_friction", effect_params={"Fc": 50.0})
    meas = pt.measure(pt.simulate_truth(case, t, f, r), case, rng)
    rec = Recording(t, {"road_front": f, "road_rear": r, **{c: meas[c] for c in pt.CHANNELS}})
    monkeypatch.setattr(pipeline, "MAX_ROUNDS", 1)
    runs = []
    for least in (2, 6):
        monkeypatch.setattr(pipeline, "MIN_SUBSTEPS", least)
        runs.append(diagnose(rec, "halfcar", load_law("linear"), effects=RIG_EFFECTS))
    coarse, fine = runs
    assert coarse.baseline.plant.substeps < 6 <= fine.baseline.plant.substeps
    assert coarse.verdict.effect == fine.verdict.effect == "coulomb_friction"
    assert coarse.verdict.confidence == fine.verdict.confidence
    # the scores: the Dahl rival's bounds count sample intervals, not steps (candidates.py), so
    # its score agrees too (before: 0.148 against 0.474)
    a, b = ({c.effect: c.score for c in d.candidates} for d in (coarse, fine))
    assert a["coulomb_friction"] == pytest.approx(b["coulomb_friction"], abs=0.01)
    assert a["hysteresis"] == pytest.approx(b["hysteresis"], abs=0.01)
    assert fine.verdict.parameters["Fc_damper_front"]["value"] == pytest.approx(
        coarse.verdict.parameters["Fc_damper_front"]["value"], rel=0.01
    )


@pytest.mark.proof
def test_in_band_rod_mode_is_not_an_unmodelled_mode(rig, monkeypatch):
    """The guessed 1000 kg on the spec's 1e9 N/m rod puts a spurious 159 Hz mode in the band
    (docs/diagnose.md): the unmodelled-mode candidate adds a mode on the heaviest body and keeps
    its total mass, so it cannot remove it (measured score -0.006); m_t is held as not separable
    from k_r and k_r stays at its bound, so the refit cannot either."""
    rec, folder = rig
    text = (ROOT / "derive" / "specs" / "damper_rig.toml").read_text(encoding="utf-8")
    text = text.replace("bounds = [0.01, 100.0]", "bounds = [0.01, 10000.0]")
    text = re.sub(r"m_t = \{ value = [0-9.e+-]+", "m_t = { value = 1000.0", text)
    text = re.sub(r"k_r = \{ value = [0-9.e+-]+", "k_r = { value = 1.0e9", text)
    path = folder / "damper_rig_in_band.toml"
    path.write_text(text, encoding="utf-8")
    monkeypatch.setattr(pipeline, "MAX_ROUNDS", 1)
    d = diagnose(
        rec,
        path,
        load_law("linear"),
        channels=["load_cell"],
        effects=[*RIG_EFFECTS, "unmodelled_mode"],
    )
    scores = {c.effect: c.score for c in d.candidates}
    assert scores["unmodelled_mode"] < 0.02 < scores["coulomb_friction"] < scores["hysteresis"]
    assert "m_t" in d.identifiability["fixed"] and "k_r" in d.identifiability["fixed"]["m_t"]
    assert d.baseline.values["k_r"] > 0.95e9  # at the spec's bound: the mode cannot rise
    assert d.verdict.effect != "unmodelled_mode"
