"""diagnose, issue 13 item 3 leftover: one experiment sampled at 1 kHz and at 200 Hz gives the same
dry-friction force within its standard errors (the friction candidates' smoothing velocity,
candidates.smoothing_velocity, must not tie F_c to the sample rate).  Records from the
springless stage of tests/test_diagnose_open.py (hand-written equations, solve_ivp)."""

import numpy as np
import pytest
from test_diagnose_open import STAGE, STAGE_TRUTH, _stage_record

from halfcar_opt.diagnose import pipeline
from halfcar_opt.diagnose.pipeline import diagnose
from halfcar_opt.engine.recording import read_recording


@pytest.mark.proof
def test_friction_force_does_not_depend_on_the_sample_rate(tmp_path, monkeypatch):
    """The stage's multisine experiment (F_c = 3 N, truth smoothing 1 mm/s) logged at 1 kHz and
    at 200 Hz: coulomb_friction on both, F_c within 15 % of the truth and within two combined
    standard errors of each other."""
    monkeypatch.setattr(pipeline, "MAX_ROUNDS", 1)
    out = {}
    for fs in (1000.0, 200.0):
        rec = read_recording(_stage_record(tmp_path / f"stage_{fs:g}.csv", "multisine", 1, fs=fs))
        d = diagnose(rec, STAGE, None, effects=["coulomb_friction"])
        assert d.verdict.effect == "coulomb_friction", d.verdict.summary
        out[fs] = d.verdict.parameters["Fc_drag"]
        veps = d.verdict.chosen.result.value("veps_drag")
        print(fs, out[fs]["value"], out[fs]["stderr"], veps)
    (a, b) = out.values()
    assert a["stderr"] is not None and b["stderr"] is not None
    assert a["value"] == pytest.approx(STAGE_TRUTH["F_c"], rel=0.15)
    assert b["value"] == pytest.approx(STAGE_TRUTH["F_c"], rel=0.15)
    assert abs(a["value"] - b["value"]) <= 2 * np.hypot(a["stderr"], b["stderr"])
