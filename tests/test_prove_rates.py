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
    assert prove.top1(rows) == {"n": 5, "hits": 3, "rate": 0.6}


def test_false_positives_are_clean_records_with_any_word():
    rows = [row("clean", "none", []) for _ in range(17)]
    rows += [row("clean", "none", ["parameter_error"]), row("clean", "none", ["sensor_offset"])]
    rows += [row("catalogue", "bump_stop", [])]  # a missed effect is not a false positive
    fp = prove.false_positives(rows)
    assert fp == {"n": 19, "hits": 2, "rate": 2 / 19}
    assert prove.false_positives([row("catalogue", "bump_stop", [])])["rate"] is None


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
    assert s["by_group"]["ladder"] == {"n": 2, "hits": 1, "rate": 0.5}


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


@pytest.mark.parametrize(
    "argv, match",
    [
        (["--ladder", "1,x"], "--ladder '1,x': expected sizes"),
        (["--ladder", "0,1"], "every size must be > 0"),
        (["--only", "bump_stops"], r"--only 'bump_stops': unknown effect\(s\) \['bump_stops'\]"),
        (["--clean", "-1"], "--clean -1: expected an integer >= 0"),
        (["--duration", "1"], "--duration >= 3 s"),
        (["--workers", "0"], "--workers 0"),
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
    # never overwrite: a second run goes elsewhere or is refused
    assert cli.main(["prove", "--quick", "--out", str(out)]) == 2
