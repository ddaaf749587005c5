"""diagnose in the open world (issue 13): free play, physics outside the catalogue (`other`),
several records of one machine together, a springless friction stage with a logger's jittered
time column.  Every record comes from hand-written equations integrated by SciPy (solve_ivp),
independent of the derivation and of the candidate code."""

import io
import json
from pathlib import Path

import numpy as np
import pytest
from report_checks import assert_trustworthy
from scipy.integrate import solve_ivp
from scipy.signal import butter, sosfiltfilt

from halfcar_opt.diagnose.pipeline import diagnose
from halfcar_opt.diagnose.records import check_records, combine, diagnose_records
from halfcar_opt.diagnose.records import to_json as records_json
from halfcar_opt.diagnose.report import to_json
from halfcar_opt.engine.progress import Steps
from halfcar_opt.engine.recording import Recording, read_recording
from halfcar_opt.errors import UserError
from halfcar_opt.results import validate

SPECS = Path(__file__).resolve().parent / "specs"
MSD = SPECS / "mass_spring_damper.toml"  # m = 1 kg, c = 20 N s/m, k = 1000 N/m
STAGE = SPECS / "stage.toml"  # springless: m = 2 kg, c, k_f, offset


def _multisine(t: np.ndarray, rng, f: np.ndarray, rms: float) -> np.ndarray:
    u = sum(np.sin(2 * np.pi * fi * t + rng.uniform(0, 2 * np.pi)) for fi in f)
    return rms * u / np.std(u)


def _oscillator(extra, seed=0, T=16.0, fs=500.0, states=0):
    """m x'' + c x' + k x = u - extra(x, v, z), ``z`` the extra force's own states (rates from
    ``extra``, which returns (force, rates)); position with 10 um noise."""
    rng = np.random.default_rng(seed)
    t = np.arange(int(T * fs) + 1) / fs
    u = _multisine(t, rng, np.arange(1, 80) * 0.125, 10.0)

    def rhs(s, y):
        x, v, z = y[0], y[1], y[2:]
        f, dz = extra(x, v, z)
        return [v, np.interp(s, t, u) - 1000.0 * x - 20.0 * v - f, *dz]

    y = solve_ivp(
        rhs,
        (0, T),
        np.zeros(2 + states),
        t_eval=t,
        method="LSODA",
        rtol=1e-8,
        atol=1e-11,
        max_step=2e-3,
    ).y
    return Recording(t, {"u": u, "position": y[0] + 1e-5 * rng.standard_normal(t.size)})


def _backlash(gap: float, tau: float = 2e-4):
    """The damper (c = 20 N s/m) behind a clearance of half-width ``gap`` [m]: the rod's position
    e in the clearance, a contact much stiffer than the candidate's (time constant ``tau``)."""

    def extra(x, v, z):
        dz = max(z[0] - gap, 0.0) + min(z[0] + gap, 0.0)
        return 20.0 * dz / tau - 20.0 * v, [v - dz / tau]  # replaces the plain damper

    return extra


@pytest.mark.slow
def test_free_play_is_named_with_its_clearance():
    """A 1 mm backlash in series with the damper of a mass-spring-damper: free_play, not the series
    compliance or friction it resembles, and the clearance to 15 %."""
    rec = _oscillator(_backlash(1e-3), states=1)
    d = diagnose(
        rec,
        MSD,
        None,
        effects=["free_play", "mount_compliance", "coulomb_friction", "hysteresis"],
    )
    assert d.verdict.effect == "free_play", d.verdict.summary
    assert_trustworthy(to_json(d))
    assert d.verdict.parameters["gp_damper"]["value"] == pytest.approx(1e-3, rel=0.15)
    scores = {c.effect: c.score for c in d.candidates}
    assert scores["free_play"] > 0.95 and scores["mount_compliance"] < scores["free_play"] - 0.1


@pytest.mark.slow
def test_other_names_a_formula_outside_the_catalogue():
    """A force 3000 x |v| (N) is no word of docs/conventions.md §3: the verdict is `other` with the
    formula, its location and its improvement; the cubic spring that first stands in for it is
    dropped."""
    rec = _oscillator(lambda x, v, z: (3000.0 * x * abs(v), []))
    d = diagnose(
        rec,
        MSD,
        None,
        effects=["coulomb_friction", "progressive_spring", "asymmetric_damping", "free_play"],
    )
    js = to_json(d)
    assert_trustworthy(js)
    v = js["verdict"]
    assert v["effect"] == "other", v["summary"]
    assert [e["effect"] for e in v["effects"]] == ["other"]
    assert v["effects"][0]["formula"] == v["sindy"]["formula"]
    (term,) = v["sindy"]["terms"]
    assert term["location"] == "spring/damper" and term["term"] == "d|v|"
    assert term["coefficient"] == pytest.approx(3000.0, rel=0.05)
    assert term["unit"] == "N/(m (m/s))"
    assert v["sindy"]["val_nrmse"] < 0.05 * v["effects"][0]["val_nrmse_before"]
    assert "other" in v["summary"] and "d|v|" in v["summary"]


def test_records_diagnosed_together_must_measure_the_same_channels(tmp_path, capsys):
    from halfcar_opt.cli import main

    t = np.arange(400) / 100.0
    a = Recording(t, {"u": np.sin(t), "position": np.cos(t)}, source="a.csv")
    b = Recording(t, {"u": np.sin(t), "pos": np.cos(t)}, source="b.csv")
    with pytest.raises(UserError, match=r"b\.csv: its columns differ from a\.csv.*'position'"):
        check_records([a, b], None)
    with pytest.raises(UserError, match=r"b\.csv: no column\(s\) \['position'\]"):
        check_records([a, b], ["position"])
    with pytest.raises(UserError, match="at least two"):
        check_records([a], None)
    b.channels["position"] = b.channels.pop("pos")
    b.units = {"position": "mm"}
    a.units = {"position": "m"}
    with pytest.raises(UserError, match=r"b\.csv: column 'position' is in mm"):
        check_records([a, b], None)
    pa, pb = tmp_path / "a.csv", tmp_path / "b.csv"
    a.units = b.units = {}
    a.save(pa)
    Recording(t, {"u": np.sin(t), "y": np.cos(t)}).save(pb)
    assert main(["diagnose", str(pa), str(pb), "--spec", str(MSD)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and str(pb) in err and "columns differ" in err
    assert main(["diagnose", str(pa), str(pa), "--spec", str(MSD)]) == 2
    assert "given twice" in capsys.readouterr().err


def test_combined_parameter_and_agreement():
    """Inverse-variance mean of per-record estimates; agreement from the spread in standard
    errors (a reference computed by hand)."""
    c = combine([2.8, 3.0], [0.1, 0.1])
    assert c["value"] == pytest.approx(2.9) and c["stderr"] == pytest.approx(0.1 / np.sqrt(2))
    assert c["spread_in_stderr"] == pytest.approx(np.sqrt(2 * 0.1**2 / 0.1**2)) and c["agree"]
    far = combine([2.0, 3.0], [0.01, 0.01])
    assert not far["agree"] and far["relative_spread"] == pytest.approx(
        np.std([2, 3], ddof=1) / 2.5
    )
    assert combine([1.0, 1.2], [None, 0.1])["agree"] is None


def test_progress_steps_show_the_remaining_time():
    out = io.StringIO()
    with Steps("diagnose", delay=0, file=out, tty_only=False) as s:
        s("baseline", 3)
        s("candidate a")
        s("candidate b")
        s("one more than announced")
    text = out.getvalue()
    assert "4/4" in text and "<" in text  # steps done / total and the remaining-time field


@pytest.mark.slow
def test_two_records_on_the_command_line(tmp_path, capsys):
    """diagnose A.csv B.csv: one verdict, per-record scores and initial states, JSON that
    validates against its schema, a report per record."""
    from halfcar_opt.cli import main

    paths = []
    for seed in (0, 1):
        p = tmp_path / f"play{seed}.csv"
        _oscillator(_backlash(1e-3), seed=seed, T=10.0, states=1).save(p)
        paths.append(str(p))
    out = tmp_path / "d.json"
    code = main(
        [
            "diagnose",
            *paths,
            "--spec",
            str(MSD),
            "--effects",
            "free_play,mount_compliance",
            "--json",
            str(out),
            "--report",
            str(tmp_path / "rep"),
        ]
    )
    assert code == 0, capsys.readouterr()
    doc = json.loads(out.read_text())
    validate(doc)  # against halfcar_opt/schemas/diagnose_records.schema.json
    v = doc["verdict"]
    assert v["effect"] == "free_play" and v["confidence"] == "high"
    assert [r["source"] for r in v["records"]] == paths
    for r in v["records"]:
        assert r["effect"] == "free_play" and r["scores"]["free_play"] > 0.9
        assert set(r["initial_state"]) == {"x0_x", "x0_x_dot"}
    gp = v["effects"][0]["parameters"]["gp_damper"]
    assert len(gp["per_record"]) == 2 and gp["value"] == pytest.approx(1e-3, rel=0.15)
    joint = v["joint_fit"]  # one clearance for both records, each its own start
    assert joint["parameters"]["gp_damper"]["value"] == pytest.approx(1e-3, rel=0.15)
    assert [r["source"] for r in joint["records"]] == paths
    assert all(r["val_nrmse"] < 0.01 and "x0_x" in r["initial_state"] for r in joint["records"])
    assert (tmp_path / "rep" / "report.md").read_text().count("free_play") >= 3
    assert (tmp_path / "rep" / "record_2_play1" / "report.md").exists()
    shown = capsys.readouterr().out
    assert "verdict: free_play (confidence high, 2 records)" in shown and "record 2:" in shown


# -- the done-when stage: springless, dry friction and a force offset, jittered time column --
STAGE_TRUTH = {"m": 2.0, "c": 15.0, "k_f": 10.0, "offset": 0.5, "F_c": 3.0, "v_s": 1e-3}


def _stage_record(path: Path, kind: str, seed: int, T: float = 8.0, fs: float = 1000.0) -> Path:
    """The stage m x'' = k_f u - offset - c x' - F_c tanh(x'/v_s) by solve_ivp, position and
    velocity measured, written with a logger's time column: +-24 ns jitter on the 1 ms grid."""
    P = STAGE_TRUTH
    rng = np.random.default_rng(seed)
    t = np.arange(int(T * fs) + 1) / fs
    if kind == "multisine":
        u = _multisine(t, rng, np.arange(1, 40) * 0.1, 1.0)
    else:  # low-pass noise: a different excitation
        u = sosfiltfilt(butter(2, 2.0, fs=fs, output="sos"), rng.standard_normal(t.size))
        u *= 1.2 / np.std(u)

    def rhs(s, y):
        v = y[1]
        f = P["k_f"] * np.interp(s, t, u) - P["offset"] - P["c"] * v
        return [v, (f - P["F_c"] * np.tanh(v / P["v_s"])) / P["m"]]

    y = solve_ivp(
        rhs, (0, T), [0.0, 0.0], t_eval=t, method="LSODA", rtol=1e-9, atol=1e-12, max_step=1e-3
    ).y
    Recording(
        t + rng.uniform(-24e-9, 24e-9, t.size),
        {
            "u": u,
            "position": y[0] + 2e-6 * rng.standard_normal(t.size),
            "velocity": y[1] + 1e-3 * rng.standard_normal(t.size),
        },
    ).save(path)
    return path


@pytest.mark.proof
def test_friction_stage_two_records_and_together(tmp_path):
    """Issue 13, done when: the stage as a user writes it (tests/specs/stage.toml, no friction),
    two records with different excitations and jittered time stamps: coulomb_friction on each,
    the friction force within 15 %, and the same verdict for both together."""
    recs = [
        read_recording(_stage_record(tmp_path / f"{kind}.csv", kind, seed))
        for kind, seed in (("multisine", 1), ("noise", 2))
    ]
    for rec in recs:
        assert rec.time_grid["regridded"] and rec.time_grid["max_deviation_s"] < 3e-8
    calls = []
    r = diagnose_records(recs, STAGE, None, progress=lambda s, n=0: calls.append((s, n)))
    for d in r.diagnoses:
        assert d.verdict.effect == "coulomb_friction", d.verdict.summary
        assert_trustworthy(to_json(d))
        assert d.verdict.parameters["Fc_drag"]["value"] == pytest.approx(3.0, rel=0.15)
    v = records_json(r)["verdict"]
    assert v["effect"] == "coulomb_friction" and v["confidence"] in ("high", "medium")
    fc = v["effects"][0]["parameters"]["Fc_drag"]
    assert fc["value"] == pytest.approx(3.0, rel=0.15) and len(fc["per_record"]) == 2
    joint = v["joint_fit"]  # one friction force for both records, each its own start
    assert joint["parameters"]["Fc_drag"]["value"] == pytest.approx(3.0, rel=0.15)
    assert len(joint["records"]) == 2
    assert all(set(rec["initial_state"]) == {"x0_x", "x0_x_dot"} for rec in v["records"])
    # progress: every step announced before it begins (the ETA's total), per record
    assert calls[0][0].startswith("[1/2 multisine.csv]") and calls[0][1] > 2
    assert any(s.startswith("[2/2 noise.csv]") for s, _ in calls)
