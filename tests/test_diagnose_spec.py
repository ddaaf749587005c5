"""The augmented spec that diagnose writes is the model it fitted: ``simulate`` on it, driven by
the record's inputs, gives the validation error diagnose printed (issue 11 item 4)."""

import re

import numpy as np
import pytest

from halfcar_opt.cli import main
from halfcar_opt.diagnose import prove_truth as pt
from halfcar_opt.engine.recording import Recording, read_recording


def _record(case, T=6.0, fs=200.0, seed=3):
    rng = np.random.default_rng(seed)
    t, f, r, _ = pt.rig_road(T, fs, rng)
    meas = pt.measure(pt.simulate_truth(case, t, f, r), case, rng)
    return Recording(t, {"road_front": f, "road_rear": r, **{c: meas[c] for c in pt.CHANNELS}})


@pytest.mark.proof
@pytest.mark.parametrize(
    ("case", "effect"),
    [
        (pt.TruthCase("mount_compliance", effect_params={"k_m": 1.5e5}), "mount_compliance"),
        (pt.TruthCase("coulomb_friction", effect_params={"Fc": 50.0}), "coulomb_friction"),
    ],
)
def test_simulate_on_the_written_spec_reproduces_the_after_error(tmp_path, capsys, case, effect):
    import json

    rec_path, out = tmp_path / "rec.csv", tmp_path / "report"
    _record(case).save(rec_path)
    assert (
        main(
            [
                "diagnose",
                str(rec_path),
                "--spec",
                "halfcar",
                "--damper",
                "linear",
                "--effects",
                f"{effect},progressive_spring",
                "--json",
                str(tmp_path / "d.json"),
                "--report",
                str(out),
            ]
        )
        == 0
    )
    js = json.loads((tmp_path / "d.json").read_text())
    assert js["verdict"]["effect"] == effect
    spec = out / "augmented_spec.toml"
    text = spec.read_text()
    if effect == "mount_compliance":  # the internal state is in the spec, not a side channel
        assert "states" in text and "rate" in text
    initial = re.findall(r"--initial (\S+)", text)
    sim = tmp_path / "sim.csv"
    capsys.readouterr()
    assert (
        main(
            [
                "simulate",
                "--spec",
                str(spec),
                "--inputs",
                str(rec_path),
                "--integrator",
                "cvodes",
                "--dt",
                str(1 / 200.0),
                "--out",
                str(sim),
                *[a for i in initial for a in ("--initial", i)],
            ]
        )
        == 0
    )
    rec, y = (
        read_recording(rec_path).channels,
        read_recording(sim).channels,
    )  # headers may carry units
    n = min(len(rec["road_front"]), len(y["road_front"]))
    after = js["fit"]["after"]["val_nrmse_per_channel"]
    # the validation samples: the pipeline's interleaved blocks (every third of nine)
    edges = np.linspace(0, len(rec["road_front"]), 10).astype(int)
    val = np.zeros(len(rec["road_front"]), bool)
    for b in range(2, 9, 3):
        val[edges[b] : edges[b + 1]] = True
    val = val[:n]
    got = []
    for c in after:
        m, s = rec[c][:n], y[c][:n]
        got.append(np.sqrt(np.mean((m - s)[val] ** 2)) / np.std(m[val]))  # NRMSE as diagnose's
    assert np.mean(got) == pytest.approx(js["fit"]["after"]["val_nrmse"], rel=0.01)
