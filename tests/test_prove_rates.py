"""``prove``'s rates from outcome tables whose right answers are known by hand, the size ladder,
the plan and the command's options; one real ``--quick`` run (slow)."""

import json

import numpy as np
import pytest

from halfcar_opt import cli
from halfcar_opt.diagnose import prove
from halfcar_opt.diagnose import prove_truth as pt
from halfcar_opt.diagnose.candidates import REGISTRY, TruthSwitch
from halfcar_opt.diagnose.prove_settings import Settings


def row(group, truth, named, size=None, rung=None, words=None, parameter=None):
    r = {
        "group": group,
        "truth": (words or [truth])[0],
        "truth_words": words or [truth],
        "verdict": named[0] if named else "none",
        "named": named,
        "size": size,
        "rung": rung,
    }
    if parameter is not None:
        r["parameter"] = parameter
    return r


def test_top1_counts_the_first_word_on_single_effect_groups_only():
    rows = [
        row("catalogue", "bump_stop", ["bump_stop"]),
        row("catalogue", "hysteresis", ["coulomb_friction", "hysteresis"]),  # second: a miss
        row("form", "coulomb_friction", ["coulomb_friction"]),
        row("corner", "bump_stop", []),  # nothing named: a miss
        row("detuned", "sensor_delay", ["sensor_delay"]),
        row("ladder", "bump_stop", []),  # ladder and clean do not count
        row("clean", "none", ["bump_stop"]),
        row("pair", "bump_stop", ["bump_stop"], words=["bump_stop", "sensor_offset"]),
    ]
    got = prove.top1(rows)
    assert (got["n"], got["hits"], got["rate"]) == (5, 3, 0.6)
    assert got["ci95"] == pytest.approx(prove.wilson(3, 5))


def test_false_positives_are_clean_records_with_any_word():
    rows = [row("clean", "none", []) for _ in range(17)]
    rows += [row("clean", "none", ["parameter_error"]), row("clean", "none", ["sensor_offset"])]
    rows += [row("catalogue", "bump_stop", [])]  # a missed effect is not a false positive
    fp = prove.false_positives(rows)
    assert (fp["n"], fp["hits"], fp["rate"]) == (19, 2, 2 / 19)
    none = prove.false_positives([row("catalogue", "bump_stop", [])])
    assert none["rate"] is None and none["ci95"] is None


def test_all_effects_needs_both_words_and_exact_needs_nothing_more():
    w = ["coulomb_friction", "sensor_offset"]
    rows = [
        row("pair", None, ["sensor_offset", "coulomb_friction"], words=w),  # both, any order
        row("pair", None, ["coulomb_friction", "sensor_offset", "hysteresis"], words=w),  # extra
        row("pair", None, ["coulomb_friction"], words=w),  # one missing
        row("pair", None, ["hysteresis", "sensor_offset"], words=w),
    ]
    got = prove.all_effects(rows)
    assert (got["n"], got["hits"], got["rate"], got["exact"]) == (4, 2, 0.5, 0.25)


def test_detection_curve_and_the_smallest_size_found_90_percent():
    def rung(effect, r, size, hits, n):
        return [
            row("ladder" if r else "catalogue", effect, [effect] if i < hits else [], size, r)
            for i in range(n)
        ]

    rows = (
        rung("bump_stop", 0.3, 0.31, 1, 10)
        + rung("bump_stop", 1.0, 1.1, 9, 10)
        + rung("bump_stop", 3.0, 2.9, 10, 10)
        + rung("bump_stop", None, 11.0, 10, 10)
        # found at 1 but not at 3: the smallest size found from there up is 10
        + rung("hysteresis", 1.0, 1.0, 10, 10)
        + rung("hysteresis", 3.0, 3.0, 8, 10)
        + rung("hysteresis", None, 10.0, 10, 10)
        + rung("sensor_delay", 1.0, 1.0, 2, 4)
        + rung("sensor_delay", None, 100.0, 3, 4)
        + [row("ladder", "bump_stop", ["sensor_offset"], 1.2, 1.0)]  # another word: not found
    )
    curves = prove.detection_curves(rows)
    bs = curves["bump_stop"]
    assert [(p["size"], p["hits"], p["n"]) for p in bs["points"]] == [
        (0.31, 1, 10),
        (pytest.approx(1.1), 9, 11),
        (2.9, 10, 10),
        (11.0, 10, 10),
    ]
    assert bs["found_90_size"] == 2.9  # 9/11 < 90 % at size 1.1
    assert curves["hysteresis"]["found_90_size"] == 10.0
    assert curves["sensor_delay"]["found_90_size"] is None
    assert curves["sensor_delay"]["points"][-1]["rate"] == 0.75


@pytest.mark.parametrize("hits, n", [(0, 6), (0, 40), (3, 5), (17, 18), (20, 20), (1, 1)])
def test_wilson_interval_matches_scipy(hits, n):
    from scipy.stats import binomtest

    ref = binomtest(hits, n).proportion_ci(confidence_level=0.95, method="wilson")
    assert prove.wilson(hits, n) == pytest.approx((ref.low, ref.high), abs=1e-12)


def test_wilson_bounds_by_hand():
    """0 of n: the upper bound is z^2 / (n + z^2) (0 of 6: 39 %, the old docs' 'below 40 %')."""
    z2 = prove.Z95**2
    assert prove.wilson(0, 6) == pytest.approx((0.0, z2 / (6 + z2)))
    assert prove.wilson(0, 6)[1] == pytest.approx(0.390, abs=1e-3)
    assert prove.wilson(0, 0) is None


def test_confusion_rows_are_truths_columns_first_words():
    labels = ["none", "bump_stop", "hysteresis", "other"]
    rows = [
        row("clean", "none", []),
        row("clean", "none", ["hysteresis"]),
        row("catalogue", "bump_stop", ["bump_stop"]),
        row("form", "hysteresis", ["bump_stop", "hysteresis"]),
        row("open", "other", ["sindy_word"]),  # unknown word -> other
        row("pair", "bump_stop", ["hysteresis"], words=["bump_stop", "hysteresis"]),  # left out
    ]
    m = prove.confusion(rows, labels)
    expect = np.zeros((4, 4), int)
    expect[0, 0] = expect[0, 2] = expect[1, 1] = expect[2, 1] = expect[3, 3] = 1
    np.testing.assert_array_equal(m, expect)


def test_score_recovery_uses_only_records_where_the_effect_was_named():
    p = lambda e: {"name": "Fc", "true": 30.0, "fitted": 30 * (1 + e), "relative_error": e}  # noqa: E731
    rows = [
        row("catalogue", "coulomb_friction", ["coulomb_friction"], 10.0, parameter=p(0.02)),
        row("ladder", "coulomb_friction", ["coulomb_friction"], 1.0, 1.0, parameter=p(-0.10)),
        row("ladder", "coulomb_friction", [], 0.3, 0.3, parameter=p(0.9)),  # not named
        row("clean", "none", []),
    ]
    s = prove.score(rows)
    assert s["recovery"]["Fc"] == {"n": 2, "median_abs": pytest.approx(0.06), "max_abs": 0.1}
    assert s["by_group"]["clean"]["rate"] == 1.0
    assert (s["by_group"]["ladder"]["hits"], s["by_group"]["ladder"]["n"]) == (1, 2)


def test_scaled_switch_scales_amounts_keeps_shapes_and_inverts_series_stiffness():
    sw = TruthSwitch(
        {"Fc": 30.0, "veps": 0.002, "k_m": 1.5e5, "gap": 0.035, "m_e": 60.0},
        delay={"body_acc_front": 0.006},
        bias={"defl_rear": 0.0015},
        gain={"body_acc_rear": 1.06},
        recover=("km_damper_front", 1.5e5),
    )
    s = prove.scaled(sw, 0.5)
    assert s.effect_params == {"Fc": 15.0, "veps": 0.002, "k_m": 3e5, "gap": 0.035, "m_e": 30.0}
    assert s.delay == {"body_acc_front": 0.003} and s.bias == {"defl_rear": 0.00075}
    assert s.gain["body_acc_rear"] == pytest.approx(1.03)
    assert s.recover == ("km_damper_front", 3e5)
    assert prove.scaled(
        TruthSwitch({"gap": 0.035}, recover=("gc_spring_front", 0.035)), 0.1
    ).recover == (
        "gc_spring_front",
        0.035,
    )


def test_ladder_record_is_resized_to_its_rung_and_reproducible():
    case = prove.effect_case("coulomb_friction", dict(pt.NOMINAL), 1.0, group="ladder", rung=1.5)
    case.seed = 11
    a, ch_a = prove.simulate_case(case, 4.0, 100.0)
    _, ch_b = prove.simulate_case(case, 4.0, 100.0)
    assert a.size == pytest.approx(1.5, rel=0.05)  # measured, not assumed
    assert a.scale < 1 and a.recover[1] == pytest.approx(30.0 * a.scale)
    np.testing.assert_array_equal(ch_a["defl_front"], ch_b["defl_front"])


def test_plan_covers_every_group_and_every_effect():
    cases = prove.plan(Settings(clean=3, ladder=(0.5, 2.0), pairs=2))
    groups = {c.group for c in cases}
    assert groups == {"clean", "catalogue", "ladder", "pair", "form", "corner", "detuned", "open"}
    catalogue = {c.truth.effect for c in cases if c.group == "catalogue"}
    assert catalogue == {"parameter_error", *REGISTRY}
    ladder = [c for c in cases if c.group == "ladder"]
    assert len(ladder) == 2 * (len(REGISTRY) + 1 - 1)  # lift-off has no size to scale
    assert len({c.seed for c in cases}) == len(cases)  # every record its own road and noise
    assert len({c.name for c in cases}) == len(cases)
    pairs = [c for c in cases if c.group == "pair"]
    assert all(len(c.expected()) == 2 for c in pairs)
    assert {c.expected()[0] for c in cases if c.group == "form"} == {
        "coulomb_friction",
        "hysteresis",
        "progressive_spring",
        "bump_stop",
    }


def test_plan_seeds_give_several_records_per_rung_each_its_own_seed():
    cases = prove.plan(Settings(clean=2, ladder=(1.0, 3.0), seeds=3, pairs=0, forms=False,
                                extras=False, only=("bump_stop",)))  # fmt: skip
    ladder = [c for c in cases if c.group == "ladder"]
    assert sorted(c.name for c in ladder) == sorted(
        f"bump_stop_at_{r}_{k}" for r in (1, 3) for k in (1, 2, 3)
    )
    assert len({c.seed for c in cases}) == len(cases) == 2 + 1 + 6


def test_schedule_lets_groups_take_turns_and_keeps_every_record():
    cases = prove.plan(Settings(clean=3, ladder=(1.0,), pairs=2))
    order = prove.schedule(cases)
    assert sorted(c.name for c in order) == sorted(c.name for c in cases)
    first = [c.group for c in order[:8]]
    assert first == list(prove.GROUP_ORDER)  # one of each group in the first turn
    # the small, costly groups are done early: the end belongs to the two most numerous
    assert {c.group for c in order[-6:]} == {"catalogue", "ladder"}


def test_plan_table_counts_records_per_rate_and_their_intervals(capsys):
    s = Settings(clean=4, ladder=(1.0, 3.0), seeds=2, pairs=2)
    text = prove.plan_table(s)
    cases = prove.plan(s)
    assert text.startswith(f"{len(cases)} records (8 s at 200 Hz): clean 4, catalogue 14")
    lines = {ln[:50].strip(): ln[50:].split() for ln in text.splitlines()[2:]}
    lo, hi = prove.wilson(0, 4)
    assert lines["false-positive rate (clean records)"][:3] == [
        "4",
        f"{100 * lo:.0f}-{100 * hi:.0f}",
        "%",
    ]
    assert lines["top-1 accuracy (catalogue, form, corner, detuned)"][0] == "23"
    assert lines["detection rate per effect and ladder rung"][0] == "2"
    assert cli.main(["prove", "--plan", "--clean", "4", "--ladder", "1,3", "--seeds", "2",
                     "--pairs", "2"]) == 0  # fmt: skip
    assert capsys.readouterr().out.startswith(text)


class _Inline:
    """An executor that runs each job at once, in this process."""

    def __init__(self, max_workers=1, mp_context=None):
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False

    def submit(self, fn, *args):
        from concurrent.futures import Future

        fut = Future()
        fut.set_result(fn(*args))
        return fut


def _fake_run(tmp_path, monkeypatch, budget_s, fail=()):
    """prove.run on three clean records whose jobs report 100 s each and name nothing."""
    cases = [
        prove.Case(f"clean_{i}", pt.TruthCase("none"), group="clean", size=0.0) for i in range(3)
    ]
    res = {"verdict": {"effect": "none", "effects": []}, "seconds": 100.0,
           "fit": {"before": {"val_nrmse": 1.0}, "after": {"val_nrmse": 1.0}},
           "numerical_warnings": ["overflow encountered in matmul (x3)"]}  # fmt: skip

    def job(case, out, settings):
        t = {"simulate_s": 1.0, "diagnose_s": 99.0, "simulate_cpu_s": 1.0, "diagnose_cpu_s": 98.0}
        err = "RuntimeError: broke" if case.name in fail else None
        return {"case": case, "path": out / f"{case.name}.csv", "result": None if err else res,
                "error": err, "time": t, "warnings": ["UserWarning: w (x1)"]}  # fmt: skip

    monkeypatch.setattr(prove, "plan", lambda settings: cases)
    monkeypatch.setattr(prove, "_record_job", job)
    monkeypatch.setattr(prove, "ProcessPoolExecutor", _Inline)
    lines = []
    summary = prove.run(tmp_path, Settings(), workers=2, say=lines.append, budget_s=budget_s)
    return summary, lines


def test_budget_starts_only_records_expected_to_end_in_time_and_lists_the_rest(
    tmp_path, monkeypatch
):
    # the first two start unestimated; then a record is expected to take 100 s > 50 s of budget
    summary, lines = _fake_run(tmp_path, monkeypatch, budget_s=50.0)
    assert [r["record"] for r in summary["records"]] == ["clean_0.csv", "clean_1.csv"]
    assert summary["dropped"] == [{"record": "clean_2", "group": "clean"}]
    assert summary["false_positives"]["n"] == 2  # dropped records are in no rate
    assert summary["planned"] == 3
    text = prove.format_summary(summary)
    assert "not run (budget): clean_2 (clean)" in text
    assert any("budget of 0.8 min reached; 1 record(s) not run" in x for x in lines)
    # each record's time split and the run's sums
    assert summary["records"][0]["time"]["diagnose_s"] == 99.0
    assert (
        summary["timing"]["diagnose_s"] == 198.0 and summary["timing"]["record_median_s"] == 100.0
    )
    # the worker's warnings and diagnose's numerical notes, with the records they came from
    assert summary["warnings"] == {
        "overflow encountered in matmul": ["clean_0.csv", "clean_1.csv"],
        "UserWarning: w": ["clean_0.csv", "clean_1.csv"],
    }
    assert "warning on 2 record(s): UserWarning: w" in text


def test_without_budget_every_record_runs_and_a_failed_one_is_reported(tmp_path, monkeypatch):
    summary, lines = _fake_run(tmp_path, monkeypatch, budget_s=None, fail=("clean_1",))
    assert [r["record"] for r in summary["records"]] == ["clean_0.csv", "clean_2.csv"]
    assert summary["failed"] == [
        {"record": "clean_1", "group": "clean", "error": "RuntimeError: broke"}
    ]
    assert summary["dropped"] == []
    assert "FAILED: clean_1 (clean): RuntimeError: broke" in prove.format_summary(summary)
    assert lines[-1].startswith("[3/3] clean_2: none (100 s, 99 s CPU; elapsed")


def test_worker_warnings_are_counted_by_category_and_message():
    import warnings

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        for _ in range(3):
            warnings.warn("overflow in exp", RuntimeWarning, stacklevel=1)
        warnings.warn("rest load", UserWarning, stacklevel=1)
    assert prove._counted(caught) == [
        "RuntimeWarning: overflow in exp (x3)",
        "UserWarning: rest load (x1)",
    ]


@pytest.mark.parametrize(
    "argv, match",
    [
        (["--ladder", "1,x"], "--ladder '1,x': expected sizes"),
        (["--ladder", "0,1"], "every size must be > 0"),
        (["--only", "bump_stops"], r"--only 'bump_stops': unknown effect\(s\) \['bump_stops'\]"),
        (["--clean", "-1"], "--clean -1: expected an integer >= 0"),
        (["--duration", "1"], "--duration >= 3 s"),
        (["--workers", "0"], "--workers 0"),
        (["--seeds", "0"], "--seeds 0: expected an integer >= 1"),
        (["--budget", "0"], "--budget 0: expected minutes > 0"),
    ],
)
def test_bad_options_exit_2_with_the_option_named(tmp_path, capsys, argv, match):
    import re

    assert cli.main(["prove", "--out", str(tmp_path / "o"), *argv]) == 2
    assert re.search(match, capsys.readouterr().err)
    assert not (tmp_path / "o").exists()


@pytest.mark.slow
def test_quick_run_end_to_end(tmp_path, capsys):
    """The real machinery on the --quick records (a clean one, friction, friction + offset)."""
    out = tmp_path / "q"
    assert cli.main(["prove", "--quick", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "top-1 accuracy" in text and "false positives on clean records" in text
    summary = json.loads((out / "prove.json").read_text())
    assert [r["group"] for r in summary["records"]] == ["clean", "catalogue", "pair"]
    assert summary["false_positives"]["n"] == 1 and summary["all_effects"]["n"] == 1
    for name in ("confusion.png", "detection.png", "clean_1.csv", "clean_1.diagnosis.json"):
        assert (out / name).stat().st_size > 0
    # the rates are those of the outcome table
    assert summary["top1"] == prove.top1(summary["records"])
    # each record's time split, measured in its worker; the run's sums
    for r in summary["records"]:
        assert 0 < r["time"]["simulate_s"] < r["time"]["diagnose_s"]
        assert r["time"]["diagnose_cpu_s"] > 0 and isinstance(r["warnings"], list)
    assert summary["timing"]["diagnose_s"] == pytest.approx(
        sum(r["time"]["diagnose_s"] for r in summary["records"])
    )
    assert summary["dropped"] == [] and summary["failed"] == []
    # never overwrite: a second run goes elsewhere or is refused
    assert cli.main(["prove", "--quick", "--out", str(out)]) == 2
