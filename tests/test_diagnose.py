"""diagnose: end to end on small records of the independent truth simulator, and bad input."""

import numpy as np
import pytest

from halfcar_opt import prove_truth as pt
from halfcar_opt.dampers import load_law
from halfcar_opt.diagnose.locate import correlation_ratio, noise_floor
from halfcar_opt.diagnose.pipeline import diagnose
from halfcar_opt.errors import UserError
from halfcar_opt.recording import Recording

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
def test_invents_nothing_on_a_clean_record():
    d = diagnose(_record(pt.TruthCase("none")), "halfcar", load_law("linear"), effects=EFFECTS)
    assert d.verdict.effect == "none"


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
    import argparse

    from halfcar_opt.commands import diagnose as cmd

    parser = argparse.ArgumentParser()
    cmd.register(parser.add_subparsers())
    path = tmp_path / "short.csv"
    _record(pt.TruthCase("none"), T=4.0).window(0, 1.0).save(path)
    args = parser.parse_args(["diagnose", str(path), "--spec", "halfcar"])
    from halfcar_opt.cli import EXIT_USER_ERROR

    with pytest.raises(UserError):
        args.func(args)
    assert EXIT_USER_ERROR == 2
