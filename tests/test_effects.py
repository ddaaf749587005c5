"""The registry of diagnosis effects: every entry complete, every word of docs/conventions.md §3, every
truth switch really switching physics on in the independent simulator."""

import re
from dataclasses import fields
from pathlib import Path

import numpy as np
import pytest

from halfcar_opt.diagnose import candidates as cands
from halfcar_opt.diagnose import prove
from halfcar_opt.diagnose import prove_truth as pt
from halfcar_opt.diagnose.decide import evidence
from halfcar_opt.diagnose.locate import ResidualAnalysis
from halfcar_opt.engine.dampers import load_law
from halfcar_opt.engine.specedit import read_spec_data, two_point_elements


def _section_3_words() -> list[str]:
    """The verdict words of docs/conventions.md §3 (its table's first column): the reference the
    registry is checked against."""
    text = (Path(__file__).resolve().parents[1] / "docs" / "conventions.md").read_text(
        encoding="utf-8"
    )
    section = text[text.index("\n## 3.") :]
    section = section[: section.index("\n## ", 1)]
    return re.findall(r"^\| `(\w+)` \|", section, flags=re.M)


WORDS_3 = _section_3_words()


@pytest.fixture(scope="module")
def base():
    data, _ = cands.baseline_spec(read_spec_data("halfcar")[0], load_law("linear"))
    return data


def _context(base) -> cands.Context:
    stats = {e: cands.ElementStats(0.01, 0.005, 0.02, -0.02, 0.1, 300.0) for e in base["elements"]}
    values = {n: p["value"] for n, p in base["parameters"].items()}
    return cands.Context(
        values, stats, list(pt.CHANNELS), {c: 1.0 for c in pt.CHANNELS}, 10.0, 0.002, 5.0, "body"
    )


def _analysis(base, hot: str) -> ResidualAnalysis:
    """A residual analysis where only the variable ``hot`` explains the residual."""
    cond = {}
    for e in base["elements"]:
        for pre in ("d_", "v_", "sign_v_", "load_"):
            k = pre + e
            cond[k] = {
                "eta2": 0.6 if k == hot else 0.01,
                "channel": 1,
                "tail_power_ratio": 8.0 if k == hot else 1.1,
            }
    cond["time"] = {"eta2": 0.0, "channel": 0, "tail_power_ratio": 1.0}
    chans = list(pt.CHANNELS)
    return ResidualAnalysis(
        analysed=chans,
        noise_std=dict.fromkeys(chans, 1.0),
        excess={},
        channels=[],
        windows=[],
        window_score=(np.zeros(0), np.zeros(0)),
        bands=[],
        coherence={},
        peak_frequency=2.0,
        conditioning=cond,
        whiteness={},
        input_correlation={"road_front": {"channel": "defl_front", "max_abs_rho": 0.4, "lag": 3}},
    )


def test_registry_covers_the_vocabulary_and_every_entry_is_complete(base):
    assert len(WORDS_3) == 16 and "free_play" in WORDS_3 and "other" in WORDS_3
    assert set(cands.VERDICT_WORDS) == set(WORDS_3) and len(cands.VERDICT_WORDS) == len(WORDS_3)
    assert set(cands.EFFECTS) == set(WORDS_3) - {"none", "parameter_error", *cands.UNBUILT_WORDS}
    for name, effect in cands.REGISTRY.items():
        assert effect.name == name
        optional = ("acts_on", "needs", "separates_from")
        required = [f.name for f in fields(effect) if f.name not in optional]
        assert all(getattr(effect, f) for f in required), f"{name} lacks a part"
        for other, text in effect.separates_from.items():
            assert other in WORDS_3 and other != name and len(text) > 40, (name, other)
        assert callable(effect.build) and callable(effect.evidence) and callable(effect.truth), name
        assert effect.acts_on in (None, "damper", "spring", "tyre"), name


def test_each_entry_builds_an_augmentation_at_its_elements(base):
    ctx = _context(base)
    for name, effect in cands.REGISTRY.items():
        assert effect.applies(base), name
        aug = effect.build(base, ctx)
        assert aug.effect == name and aug.where, name
        if effect.acts_on:
            assert set(aug.where) <= set(two_point_elements(base, effect.acts_on)), name
    spring_only = {
        **base,
        "elements": {k: v for k, v in base["elements"].items() if v["type"] == "spring"},
    }
    assert not cands.REGISTRY["coulomb_friction"].applies(spring_only)
    assert cands.REGISTRY["progressive_spring"].applies(spring_only)


@pytest.mark.parametrize(
    ("effect", "hot", "words"),
    [
        ("coulomb_friction", "sign_v_damper_rear", "sign of the deflection rate of damper_rear"),
        ("asymmetric_damping", "v_damper_front", "deflection rate of damper_front"),
        ("progressive_spring", "d_spring_rear", "largest deflections of spring_rear"),
        ("bump_stop", "d_spring_front", "largest deflections of spring_front"),
        ("tyre_liftoff", "load_tyre_front", "tyre loads of tyre_front"),
    ],
)
def test_evidence_names_the_element_and_variable_of_the_spec(base, effect, hot, words):
    where = cands.REGISTRY[effect].build(base, _context(base)).where
    # a spring's deflection rate equals its damper's, but damper evidence names the damper only
    loc = _analysis(base, hot.replace("damper", "spring") if effect == "coulomb_friction" else hot)
    if effect == "coulomb_friction":
        assert "spring" not in evidence(effect, loc, where)["signature"]
        loc = _analysis(base, hot)
    ev = evidence(effect, loc, where)
    assert words in ev["signature"], ev
    assert "body_acc_rear" in ev["signature"]  # the channel whose residual shows it
    assert ev["strength"] > 0.5


def test_every_truth_switch_changes_the_simulated_record():
    t = np.arange(600) / 200.0
    front = 0.06 * np.sin(2 * np.pi * 1.2 * t) + 0.02 * np.sin(2 * np.pi * 11 * t)
    rear = np.roll(front, 40)
    nominal = pt.simulate_truth(pt.TruthCase("none"), t, front, rear, oversample=4)
    v = np.gradient(nominal["defl_front"], t)
    energy = float(np.trapezoid(pt.NOMINAL["c_f"] * v**2, t))
    base_meas = pt.measure(nominal, pt.TruthCase("none"), np.random.default_rng(0))
    made = {c.name: c for c in prove.cases(np.random.default_rng(0), energy)}
    assert set(made) == {"none", "parameter_error", *cands.EFFECTS}
    # every switch names parameters the independent simulator knows (free_play's play_rear too)
    known = set(pt.EFFECT_DEFAULTS)
    unknown = [n for n in cands.EFFECTS if not set(made[n].truth.effect_params) <= known]
    assert not unknown, unknown
    for name in cands.EFFECTS:
        case = made[name].truth
        meas = pt.measure(
            pt.simulate_truth(case, t, front, rear, oversample=4), case, np.random.default_rng(0)
        )
        change = max(np.max(np.abs(meas[c] - base_meas[c])) / pt.NOISE[c] for c in pt.CHANNELS)
        assert change > 3, f"{name}: the truth switch changes no channel beyond 3 noise levels"


def test_recipe_new_diagnosis_effect(monkeypatch, base):
    """docs/architecture.md, "New diagnosis effect", followed with a throwaway dead-band damper."""
    import argparse

    from halfcar_opt.commands import diagnose as cmd
    from halfcar_opt.diagnose.fitting import FreeParam
    from halfcar_opt.engine.specedit import add_parameter, clone
    from halfcar_opt.errors import UserError

    def dead_band(base_data, ctx):  # step 1: the builder
        data, free, where = clone(base_data), [], []
        for e in two_point_elements(base_data, "damper"):
            add_parameter(data, f"vb_{e}", 0.01, "m/s", f"dead band of {e}")
            cands.add_parallel(
                data, e, f"band_{e}", f"-c_{e}*(v - max(v - vb_{e}, 0) - min(v + vb_{e}, 0))"
            )
            free.append(FreeParam(f"vb_{e}", 0.01, 0.01, 0.0, 1.0))
            where.append(e)
        return cands.Augmentation("free_play", data, free, where=where)

    # step 3 for a throwaway: an existing truth parameter stands in for hand-written physics
    entry = cands.Effect(
        "free_play",
        "damper",
        dead_band,
        cands._eta("sign_v_", "steps with"),  # steps 2, 4
        lambda nom, E: cands.TruthSwitch({"Fc": 20.0}, recover=("vb_damper_front", 0.0)),
    )
    # every §3 word has its entry now: the throwaway stands in for the registered free_play
    monkeypatch.setitem(cands.REGISTRY, "free_play", entry)
    # step 5: the registry tests accept it
    test_registry_covers_the_vocabulary_and_every_entry_is_complete(base)
    test_each_entry_builds_an_augmentation_at_its_elements(base)
    aug = entry.build(base, _context(base))
    assert aug.where == ["damper_front", "damper_rear"]
    ev = evidence("free_play", _analysis(base, "sign_v_damper_front"), aug.where)
    assert "sign of the deflection rate of damper_front" in ev["signature"]
    # the command line and prove read the registry
    parser = argparse.ArgumentParser()
    cmd.register(parser.add_subparsers())
    args = parser.parse_args(
        ["diagnose", "missing.csv", "--spec", "halfcar", "--effects", "free_play"]
    )
    with pytest.raises(
        UserError, match=r"missing\.csv"
    ):  # past the --effects check, at reading the file
        args.func(args)
    args.effects = "free_plays"
    with pytest.raises(
        UserError, match=r"--effects: unknown effect\(s\) \['free_plays'\].*free_play"
    ):
        args.func(args)
    assert "free_play" in {c.name for c in prove.cases(np.random.default_rng(0), 1.0)}


def test_spring_effects_build_on_top_of_each_other(base):
    """A later diagnosis round builds a candidate on an accepted one: the spring effects share
    their fixed static deflection instead of clashing on it."""
    ctx = _context(base)
    cubic = cands.REGISTRY["progressive_spring"].build(base, ctx).data
    both = cands.REGISTRY["bump_stop"].build(cubic, ctx).data
    for e in two_point_elements(base, "spring"):
        assert f"cubic_{e}" in both["elements"] and f"stop_{e}" in both["elements"]
        assert both["parameters"][f"d0_{e}"] == cubic["parameters"][f"d0_{e}"]
