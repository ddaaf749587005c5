"""``fit damper --out-spec``: the fitted Bouc-Wen law as a bench spec that simulate and export-c run.

Reference: the force ``fit damper`` reports for its Bouc-Wen model (``BoucWen.force``, its own
exact displacement-step update of w), against the spec's force replayed on the recorded motion by
the derived model (CVODES) and by the exported C (RK4).
"""

from __future__ import annotations

import argparse
import re
import warnings
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from test_export_c import (
    SANITIZE,
    assert_same_channels,
    build,
    python_rk4,
    run_example,
    write_inputs,
)

from halfcar_opt import cli
from halfcar_opt.commands.fit_damper import register_damper
from halfcar_opt.engine.excitation import SampledExcitation
from halfcar_opt.engine.formats import split_unit
from halfcar_opt.engine.integrators import Simulator
from halfcar_opt.engine.metrics import rms
from halfcar_opt.engine.model import load_model
from halfcar_opt.engine.system import ClosedLoop
from halfcar_opt.errors import UserError
from halfcar_opt.export_c import export_c
from halfcar_opt.fit import damper as dfit

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "mr_damper_dyke"


def _fit(tmp_path: Path, *extra: str) -> int:
    parser = argparse.ArgumentParser()
    register_damper(parser.add_subparsers())
    args = parser.parse_args(
        [
            "damper",
            str(DATA / "ranran_50_converted.csv"),
            "--velocity-unit",
            "cm/s",
            "--displacement-unit",
            "cm",
            *extra,
        ]
    )
    return args.func(args)


@pytest.mark.proof
@pytest.mark.skipif(not DATA.is_dir(), reason="MR-damper data not present")
def test_fitted_bouc_wen_spec_replays_the_reported_force(tmp_path, capsys):
    spec = tmp_path / "mr_bouc_wen.toml"
    assert _fit(tmp_path, "--out-spec", str(spec)) == 0
    report = capsys.readouterr().out
    assert f"wrote {spec}" in report
    bench = dfit.load_bench(
        DATA / "ranran_50_converted.csv", velocity_unit="cm/s", displacement_unit="cm"
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        model = load_model(spec)
    # the law fit damper reported: its printed RMSE, its parameters as written into the spec
    reported_rmse = float(re.search(r"^\s*bouc_wen\s+([0-9.]+)", report, re.M).group(1))
    named = dict(zip(model.param_names, model.param_defaults, strict=True))
    law = dfit.BoucWen(**{k: named[k] for k in ("c0", "k0", "alpha", "f0", "rho", "sigma")})
    assert model.states == ["damper_w"] and model.coordinates == []
    t = bench.t
    exc = SampledExcitation(model, t, {"stroke": bench.displacement, "stroke_dot": bench.velocity})
    run = Simulator(ClosedLoop(model, None), exc, t, "cvodes", rtol=1e-9, atol=1e-12).run()
    replay, reported = run.channel("damper_force"), law.force(bench)
    assert rms(bench.force - reported) == pytest.approx(reported_rmse, abs=0.05)
    # the replayed model scores what the fit reported (measured: 281.0 N against 280.5 N)
    assert rms(bench.force - replay) == pytest.approx(reported_rmse, rel=0.01)
    # and follows the fit's force closely (measured: 24 N RMS, 3 % of the force RMS).  Not exactly:
    # the fit updates w per sample as if the motion kept one direction within a step, while the
    # spec integrates w' on the linearly interpolated motion; with rho = 1.8e4 /m, w saturates
    # within about one sample (rho dx ~ 1), so reversals between samples differ.
    assert rms(replay - reported) < 0.05 * rms(bench.force)
    assert np.corrcoef(replay, reported)[0, 1] > 0.998

    # the exported C replays it too, equal to Python's RK4 to 1e-9.  The fitted w is stiff
    # (|dw'/dw| up to 2 sigma rho |v| = 3e5 /s), so the fixed-step RK4 needs DT well below the
    # record's 0.33 ms: DT = 2 us here (at the record's step it diverges, and says so)
    n, dt = 600, 2e-6
    signals = {"stroke": bench.displacement[:n], "stroke_dot": bench.velocity[:n]}
    export_c(spec, "linear", tmp_path / "c")
    t_c = (
        np.arange(n) / 3004.8
    )  # the record's t is rounded to 4 digits; the C example wants uniform
    write_inputs(tmp_path / "c" / "in.csv", t_c, signals)
    exe = build(tmp_path / "c", model.name, SANITIZE, "example_asan")
    out = run_example(exe, tmp_path / "c" / "in.csv", tmp_path / "c" / "out.csv", dt)
    assert out.returncode == 0 and "Sanitizer" not in out.stderr, out.stderr
    grid = dt * np.arange(int(t_c[-1] / dt * (1 + 1e-12)) + 1)
    assert_same_channels(tmp_path / "c" / "out.csv", python_rk4(spec, None, t_c, signals, grid))


@pytest.mark.proof
@pytest.mark.skipif(not DATA.is_dir(), reason="MR-damper data not present")
def test_voltage_bouc_wen_spec_replays_the_reported_force_through_simulate(tmp_path, capsys):
    """``--voltage Y``: the voltage-dependent law is fitted, beats the plain one on the training
    record, and its spec (voltage a signal input, u a state) run by ``simulate --spec --inputs``
    and by the exported C gives the force ``fit damper`` reported."""
    spec = tmp_path / "mr_voltage.toml"
    assert _fit(tmp_path, "--voltage", "Y", "--out-spec", str(spec)) == 0
    report = capsys.readouterr().out
    rmse = {
        name: float(re.search(rf"^\s*{name}\s+([0-9.]+)", report, re.M).group(1))
        for name in ("bouc_wen", "bouc_wen_voltage")
    }
    assert rmse["bouc_wen_voltage"] < 0.6 * rmse["bouc_wen"]  # measured: 137.7 N against 280.5 N
    bench = dfit.load_bench(
        DATA / "ranran_50_converted.csv", velocity_unit="cm/s", displacement_unit="cm", voltage="Y"
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        model = load_model(spec)
    assert sorted(model.states) == ["damper_u", "damper_w"] and model.coordinates == []
    named = dict(zip(model.param_names, model.param_defaults, strict=True))
    law = dfit.VoltageBoucWen(
        **{
            k: named[k]
            for k in ("c0", "c0_u", "k0", "alpha", "alpha_u", "f0", "rho", "sigma", "eta")
        }
    )
    reported = law.force(bench)
    assert rms(bench.force - reported) == pytest.approx(rmse["bouc_wen_voltage"], abs=0.05)
    # the effective voltage: the exact step of u' = -eta (u - Y) against an independent ODE solve
    from scipy.integrate import solve_ivp

    n, h = 3000, float((bench.t[-1] - bench.t[0]) / (bench.t.size - 1))
    t_u = h * np.arange(
        bench.t.size
    )  # the fit's uniform step (the record's t is rounded to 4 digits)
    ref = solve_ivp(
        lambda s, u: -law.eta * (u - np.interp(s, t_u[:n], bench.voltage[:n])),
        (0.0, t_u[n - 1]),
        [0.0],
        t_eval=t_u[:n],
        rtol=1e-10,
        atol=1e-12,
        max_step=h,
    )
    np.testing.assert_allclose(dfit.effective_voltage(bench, law.eta)[:n], ref.y[0], atol=1e-6)

    inputs = tmp_path / "rec.csv"
    pd.DataFrame(
        {
            "t": t_u,
            "stroke": bench.displacement,
            "stroke_dot": bench.velocity,
            "voltage": bench.voltage,
        }
    ).to_csv(inputs, index=False, float_format="%.17g")
    out = tmp_path / "replay.csv"
    assert (
        cli.main(["simulate", "--spec", str(spec), "--inputs", str(inputs), "--out", str(out)]) == 0
    )
    run = pd.read_csv(out)
    run.columns = [split_unit(c)[0] for c in run.columns]  # headers carry units (docs/results.md)
    np.testing.assert_allclose(run["t"], t_u, rtol=0, atol=1e-8)  # written to 10 digits
    replay = run["damper_force"].to_numpy()
    err = rms(replay - reported)
    print(
        f"replay: RMSE {rms(bench.force - replay):.1f} N, reported {rmse['bouc_wen_voltage']:.1f} N, "
        f"replay - reported {err:.1f} N RMS"
    )
    # measured: replay RMSE 136.9 N against the reported 137.7 N; the two forces differ by 6.0 N RMS
    # (0.8 % of the force RMS, correlation 0.99997): w per sample vs w' on the interpolated motion
    assert rms(bench.force - replay) == pytest.approx(rmse["bouc_wen_voltage"], rel=0.02)
    assert err < 0.02 * rms(bench.force)
    assert np.corrcoef(replay, reported)[0, 1] > 0.9999

    n, dt = 600, 2e-6  # the exported C (RK4, stiff w: DT well below the record's step, as above)
    signals = {
        "stroke": bench.displacement[:n],
        "stroke_dot": bench.velocity[:n],
        "voltage": bench.voltage[:n],
    }
    export_c(spec, "linear", tmp_path / "c")
    t_c = np.arange(n) / 3004.8
    write_inputs(tmp_path / "c" / "in.csv", t_c, signals)
    exe = build(tmp_path / "c", model.name, SANITIZE, "example_asan")
    res = run_example(exe, tmp_path / "c" / "in.csv", tmp_path / "c" / "out.csv", dt)
    assert res.returncode == 0 and "Sanitizer" not in res.stderr, res.stderr
    grid = dt * np.arange(int(t_c[-1] / dt * (1 + 1e-12)) + 1)
    assert_same_channels(tmp_path / "c" / "out.csv", python_rk4(spec, None, t_c, signals, grid))


def test_voltage_option_errors_name_the_column_and_the_data(tmp_path, capsys):
    """``--voltage`` with a column the file lacks, or on velocity/force pairs: a clear UserError."""
    with pytest.raises(
        UserError, match=r"no column 'U' for the voltage; the file has \['A', 'D', 'Y'"
    ):
        dfit.load_bench(DATA / "ranran_50_converted.csv", voltage="U")
    pairs = tmp_path / "pairs.csv"
    pairs.write_text("v,F,Y\n0.1,100,1\n0.2,210,1\n-0.1,-90,0\n", encoding="utf-8")
    with pytest.raises(UserError, match="--voltage needs a time series"):
        dfit.load_bench(pairs, voltage="Y")
