"""diagnose, issue 13 items 2-3 leftovers: every accepted effect carries the confidence of its own
round (its lead over that round's next candidate, on that round's residual, with the near-tie
rival and the excitation that separates them), and candidate bounds follow the record's sample
interval, not the integration step (so a different step count gives the same candidates)."""

import json
from pathlib import Path
from types import SimpleNamespace

import jsonschema
import numpy as np
import pytest

from halfcar_opt.diagnose import candidates as cands
from halfcar_opt.diagnose import pipeline
from halfcar_opt.diagnose import prove_truth as pt
from halfcar_opt.diagnose.decide import Verdict, rank_confidence
from halfcar_opt.diagnose.fitting import FitData
from halfcar_opt.diagnose.report import effects_lines
from halfcar_opt.engine.dampers import load_law
from halfcar_opt.engine.specedit import read_spec_data

ROOT = Path(__file__).resolve().parents[1]


def _record(n: int = 3000):
    rng = np.random.default_rng(0)
    t = np.arange(n) * 0.01
    y = np.sin(2 * np.pi * 0.7 * t) + 0.3 * rng.standard_normal(n)
    val = np.zeros(n, bool)
    val[2 * n // 3 :] = True
    return FitData(t, {}, ["y"], y[None], ~val, val)


def _model(data: FitData, removed: float):
    """A fit whose validation MSE is ``1 - removed`` of the zero prediction's, in every block."""
    Y = (1 - np.sqrt(1 - removed)) * data.Y
    return SimpleNamespace(Y=Y, nrmse=lambda m, Y=Y: np.sqrt(np.mean((data.Y - Y)[:, m] ** 2)))


def _cand(effect: str, where: str, res, data: FitData, score: float):
    return SimpleNamespace(
        effect=effect,
        score=score,
        result=res,
        val_mse=np.mean((data.Y - res.Y)[:, data.val] ** 2, axis=1),
        val_nrmse=np.array([res.nrmse(data.val)]),
        aug=SimpleNamespace(where=[where], free=[], derived_values=None),
    )


def test_every_effect_gets_the_confidence_of_its_own_round(monkeypatch):
    data = _record()
    base = _model(data, 0.0)
    # round 1: a bump stop far ahead of the rest (high)
    r1 = _model(data, 0.8)
    first = _cand("bump_stop", "spring_front", r1, data, 0.8)
    level1, ties1, basis1 = rank_confidence(first, [first], data, base)
    verdict = Verdict(
        "bump_stop", "stop.", {}, first, base, r1, level1, near_ties=ties1, confidence_basis=basis1
    )
    # round 2, on the stop's residual: dry friction just ahead of Dahl hysteresis (low)
    r2, r2b = _model(data, 0.9), _model(data, 0.89)
    second = _cand("coulomb_friction", "damper_rear", r2, data, 0.5)
    rival = _cand("hysteresis", "damper_rear", r2b, data, 0.45)
    level2, ties2, basis2 = rank_confidence(second, [second, rival], data, r1)
    round2 = Verdict(
        "coulomb_friction",
        "friction.",
        {},
        second,
        r1,
        r2,
        level2,
        near_ties=ties2,
        confidence_basis=basis2,
    )
    decisions = iter([round2, Verdict("none", "nothing")])
    monkeypatch.setattr(pipeline, "_accepted_model", lambda c, f: ({}, [], [], {}))
    monkeypatch.setattr(pipeline, "locate", lambda *a, **k: None)
    monkeypatch.setattr(pipeline, "unexplained", lambda *a: 10.0)
    monkeypatch.setattr(pipeline, "_fit_all", lambda *a, **k: [second, rival])
    monkeypatch.setattr(pipeline, "decide", lambda *a, **k: next(decisions))
    model = SimpleNamespace(inputs=[])
    names = ["bump_stop", "coulomb_friction", "hysteresis", "sensor_offset"]
    pipeline._more_effects(verdict, names, [], {}, None, data, 2, model, {}, [], lambda *a: None)
    by = {e["effect"]: e for e in verdict.effects}
    assert list(by) == ["bump_stop", "coulomb_friction"]
    assert level1 == "high" and by["bump_stop"]["confidence"] == "high"
    assert by["bump_stop"]["near_ties"] == []
    # the second effect is judged against its own round's rival, not the first round's
    assert level2 == "low" and by["coulomb_friction"]["confidence"] == "low"
    tie = by["coulomb_friction"]["near_ties"][0]
    assert tie["effect"] == "hysteresis" and by["coulomb_friction"]["confidence_basis"] is basis2
    assert tie["lead"] == pytest.approx((0.5 - 0.45) / 0.55)
    assert tie["separated_by"] == cands.REGISTRY["coulomb_friction"].separates_from["hysteresis"]
    assert "Near tie: hysteresis" in verdict.summary and "confidence low" in verdict.summary
    lines = effects_lines(verdict)
    assert "confidence high" in lines[0] and "confidence low" in lines[1]
    assert "to separate them: slow reversals" in lines[1]
    # the JSON entries follow the shipped schema
    schema = json.loads((ROOT / "halfcar_opt/schemas/diagnose.schema.json").read_text())
    sub = {"$defs": schema["$defs"], **schema["properties"]["verdict"]["properties"]["effects"]}
    jsonschema.validate(json.loads(json.dumps(verdict.effects, default=float)), sub)
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate([{**verdict.effects[0], "confidence": "sure"}], sub)


def _context(base, dt: float, sub: int):
    stats = {e: cands.ElementStats(0.01, 0.005, 0.02, -0.02, 0.1, 300.0) for e in base["elements"]}
    values = {n: p["value"] for n, p in base["parameters"].items()}
    ctx = cands.Context(
        values, stats, list(pt.CHANNELS), {c: 1.0 for c in pt.CHANNELS}, 10.0, dt, 5.0, "body"
    )
    return ctx, dt / sub  # the step a baseline with ``sub`` substeps would integrate with


@pytest.mark.parametrize("effect", ["hysteresis", "mount_compliance", "sensor_delay", "free_play"])
def test_candidate_bounds_follow_the_sample_interval_not_the_step(effect):
    base, _ = cands.baseline_spec(read_spec_data("halfcar")[0], load_law("linear"))
    build = cands.REGISTRY[effect].build
    fast, _ = _context(base, 0.002, 2)
    slow, _ = _context(base, 0.002, 8)
    a, b = build(base, fast), build(base, slow)
    assert [(f.name, f.init, f.scale, f.lower, f.upper) for f in a.free] == [
        (f.name, f.init, f.scale, f.lower, f.upper) for f in b.free
    ]
    assert a.data["parameters"] == b.data["parameters"]
    # ... and they are physics of the record: twice the sample interval, twice the time scales
    coarse = build(base, _context(base, 0.004, 2)[0])
    for f, g in zip(a.free, coarse.free, strict=True):
        if effect == "hysteresis" and f.name.startswith("dh_"):
            assert g.lower == pytest.approx(2 * f.lower)  # the travel of 5 samples
            assert f.lower == pytest.approx(cands.DAHL_MIN_SAMPLES * 0.002 * 0.1)
        if effect == "mount_compliance":
            assert (f.init, f.lower) == pytest.approx((1.5 * 0.002, cands.MOUNT_TAU_MIN * 0.002))
            assert g.lower == pytest.approx(2 * f.lower)
        if effect == "sensor_delay":
            assert g.scale == pytest.approx(2 * f.scale) == pytest.approx(0.004)
    if effect == "free_play":
        taus = {n: p["value"] for n, p in a.data["parameters"].items() if n.startswith("taup_")}
        assert taus and all(v == pytest.approx(cands.PLAY_TAU * 0.002) for v in taus.values())


def test_records_give_each_effect_the_confidence_of_its_round():
    from halfcar_opt.diagnose.records import _effect_confidence

    effects = [
        {"effect": "bump_stop", "confidence": "high"},
        {"effect": "coulomb_friction", "confidence": "low"},
    ]
    d = SimpleNamespace(
        verdict=SimpleNamespace(effect="bump_stop", confidence="high", effects=effects)
    )
    assert _effect_confidence(d, "coulomb_friction") == "low"
    assert _effect_confidence(d, "bump_stop") == "high"
    assert _effect_confidence(d, "hysteresis") is None


def test_friction_smoothing_is_a_share_of_the_rate_spread():
    s = cands.ElementStats(0.0, 1e-3, 2e-3, -2e-3, 0.05, 10.0)
    assert cands.smoothing_velocity(s) == pytest.approx(cands.SMOOTHING_SHARE * 0.05)
    base, _ = cands.baseline_spec(read_spec_data("halfcar")[0], load_law("linear"))
    ctx, _ = _context(base, 0.002, 2)
    aug = cands.REGISTRY["coulomb_friction"].build(base, ctx)
    veps = {n: p["value"] for n, p in aug.data["parameters"].items() if n.startswith("veps_")}
    assert veps and all(v == pytest.approx(0.02 * 0.1) for v in veps.values())
