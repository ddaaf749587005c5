"""Tests of ``fit model``: parameter recovery from simulated records (within the reported
standard errors, whose calibration is checked by Monte Carlo), bad input, the JSON document,
and (slow) the Silverbox benchmark with the published reference RMSE values."""

from __future__ import annotations

import argparse
import json
import warnings
from pathlib import Path

import numpy as np
import pytest
from report_checks import assert_trustworthy
from scipy.signal import butter, lfilter

from halfcar_opt import cli
from halfcar_opt.commands import fit
from halfcar_opt.engine.dampers import load_law
from halfcar_opt.engine.estimation import Estimator, FitNotConverged, FitOptions, noise_level
from halfcar_opt.engine.excitation import RoadExcitation, SampledExcitation
from halfcar_opt.engine.integrators import Simulator
from halfcar_opt.engine.model import load_model
from halfcar_opt.engine.recording import Recording
from halfcar_opt.engine.roads import parse_road
from halfcar_opt.engine.system import ClosedLoop
from halfcar_opt.errors import UserError
from halfcar_opt.results import validate

SILVERBOX = Path(__file__).resolve().parents[2] / "shared" / "data" / "silverbox" / "SNLS80mV.csv"
FS_SILVERBOX = 1e7 / 2**14


def _model(name: str):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return load_model(name)


def _oscillator_record(
    n: int, seed: int, sigma: float, k3: float = 2.0
) -> tuple[Recording, np.ndarray]:
    """Silverbox-like record: filtered-noise input, CVODES output (tight tolerances) + noise."""
    m = _model("oscillator")
    t = np.arange(n) / FS_SILVERBOX
    rng = np.random.default_rng(seed)
    u = 0.1 * lfilter(*butter(4, 150 / (FS_SILVERBOX / 2)), rng.normal(size=n))
    p = m.params(k3=k3)
    sim = Simulator(ClosedLoop(m, None), SampledExcitation(m, t, {"u": u}), t, "cvodes")
    y = sim.run(p).channel("y") + sigma * rng.normal(size=n)
    return Recording(t, {"u": u, "y": y}), p


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser()
    fit.register(parser.add_subparsers())
    return parser


def _run(argv: list[str]) -> int:
    args = _parser().parse_args(argv)
    return args.func(args)


def test_oscillator_spec_has_the_cubic_spring() -> None:
    """x'' = (u - c y' - k y - k3 y^3) / m (the estimates below assume exactly this model)."""
    m = _model("oscillator")
    p = m.params(m=2.0, c=0.3, k=1.5, k3=4.0)
    y, v, u = 0.7, -0.2, 0.9
    acc = m.rhs(np.array([[y], [v]]), np.array([[u]]), np.zeros((0, 1)), p)[1, 0]
    assert acc == pytest.approx((u - 0.3 * v - 1.5 * y - 4.0 * y**3) / 2.0, rel=1e-12)


def test_noise_level_of_white_noise_and_of_a_smooth_signal() -> None:
    rng = np.random.default_rng(0)
    e = 0.3 * rng.normal(size=20000)
    assert noise_level(e) == pytest.approx(0.3, rel=0.03)
    t = np.arange(20000) / 1000.0
    assert noise_level(np.sin(2 * np.pi * 2 * t) + e) == pytest.approx(0.3, rel=0.05)


def test_recovers_cubic_oscillator_within_standard_errors() -> None:
    rec, p_true = _oscillator_record(3000, seed=1, sigma=1e-3)
    m = _model("oscillator")
    est = Estimator(ClosedLoop(m, None), ["y"], ["m", "c", "k", "k3"], FitOptions(substeps=4))
    result = est.fit(rec, (0, 2400), (2400, 3000), p=m.params(m=5.5e-6, c=3e-4, k=0.9))
    z = (result.values - p_true) / result.stderr
    assert np.all(np.abs(z) < 3), z
    assert np.all(result.stderr / np.abs(p_true) < 0.01)
    # the model is right: the free-run error is the added noise
    assert result.test.rmse["y"] == pytest.approx(1e-3, rel=0.1)
    assert result.train.rmse["y"] == pytest.approx(1e-3, rel=0.1)
    assert result.residual_scale * result.noise["y"] == pytest.approx(1e-3, rel=0.1)
    assert result.correlation.shape == (4, 4)
    np.testing.assert_allclose(np.diag(result.correlation), 1.0)


def test_standard_errors_match_the_scatter_of_repeated_fits() -> None:
    """Monte Carlo: the reported stderr equals the spread of estimates over noise draws."""
    m = _model("oscillator")
    est = Estimator(ClosedLoop(m, None), ["y"], ["m", "c", "k"], FitOptions(substeps=4))
    clean, p_true = _oscillator_record(800, seed=3, sigma=0.0, k3=0.0)
    rng = np.random.default_rng(11)
    values, errors = [], []
    for _ in range(16):
        y = clean.channels["y"] + 2e-3 * rng.normal(size=clean.t.size)
        rec = Recording(clean.t, {"u": clean.channels["u"], "y": y})
        result = est.fit(rec, (0, 800))
        values.append(result.values)
        errors.append(result.stderr)
    ratio = np.std(values, axis=0, ddof=1) / np.mean(errors, axis=0)
    assert np.all((ratio > 0.6) & (ratio < 1.5)), ratio
    # unbiased: the mean of 16 estimates lies within 3 standard errors of a mean (stderr / 4)
    bias = np.abs(np.mean(values, axis=0) - p_true[:3])
    assert np.all(bias < 3 * np.mean(errors, axis=0) / 4), bias


def test_recovers_five_halfcar_parameters_within_standard_errors() -> None:
    m = _model("halfcar")
    system = ClosedLoop(m, load_law("linear"))
    fs, duration = 500.0, 6.0
    t = np.arange(int(duration * fs) + 1) / fs
    p_true = m.params(M=900.0, I=1250.0, M_w=45.0, k=48000.0, k_t=130000.0)
    road = RoadExcitation(m, parse_road("iso8608:C", seed=3)).values(t, 20.0, p_true)
    inputs = {"road_front": road[0], "road_rear": road[1]}
    sim = Simulator(system, SampledExcitation(m, t, inputs), t, "cvodes")
    run = sim.run(p_true)
    channels = [
        "body_acc",
        "pitch_acc",
        "defl_front",
        "defl_rear",
        "wheel_acc_front",
        "wheel_acc_rear",
    ]
    rng = np.random.default_rng(2)
    data = {
        c: run.channel(c) + 0.02 * np.std(run.channel(c)) * rng.normal(size=t.size)
        for c in channels
    }
    rec = Recording(t, {**inputs, **data})
    free = ["M", "I", "M_w", "k", "k_t"]
    est = Estimator(system, channels, free)
    result = est.fit(rec, (0, 2400), (2400, t.size))  # starts from the spec defaults
    z = (result.values - p_true[[m.index("params", n) for n in free]]) / result.stderr
    assert np.all(np.abs(z) < 3), z
    for c in channels:  # re-weighted by residuals: noise levels found, 2 % of the channel's std
        assert result.noise[c] == pytest.approx(0.02 * np.std(run.channel(c)), rel=0.1)
        assert result.test.nrmse[c] < 0.05


def _write_csv(path: Path, rec: Recording) -> Path:
    rec.save(path)
    return path


def test_cli_writes_json_parameters_and_plot(tmp_path: Path) -> None:
    rec, p_true = _oscillator_record(1200, seed=4, sigma=1e-3)
    frame = rec.to_frame().drop(columns="t").rename(columns={"u": "V1", "y": "V2"})
    path = tmp_path / "osc.csv"
    frame.to_csv(path, index=False, float_format="%.10g")
    out_json, out_toml, out_png = tmp_path / "fit.json", tmp_path / "p.toml", tmp_path / "fit.png"
    code = _run(
        [
            "fit",
            "model",
            str(path),
            "--spec",
            "oscillator",
            "--fs",
            str(FS_SILVERBOX),
            "--map",
            "V1=u,V2=y",
            "--free",
            "m,c,k,k3",
            "--train-samples",
            "0:900",
            "--test-samples",
            "900:1200",
            "--substeps",
            "4",
            "--json",
            str(out_json),
            "--out",
            str(out_toml),
            "--plot",
            str(out_png),
        ]
    )
    assert code == 0
    doc = json.loads(out_json.read_text())
    assert_trustworthy(doc)
    validate(doc)  # against halfcar_opt/schemas/fit_model.schema.json
    assert doc["converged"] is True and doc["stop_reason"] is None
    assert set(doc["parameters"]) == {"m", "c", "k", "k3"}
    for name, d in doc["parameters"].items():
        assert abs(d["value"] - p_true[["m", "c", "k", "k3"].index(name)]) < 3 * d["stderr"]
    assert set(doc["train"]) >= {"rmse", "nrmse"} and set(doc["test"]) >= {"rmse", "nrmse"}
    assert doc["test"]["rmse"]["y"] == pytest.approx(1e-3, rel=0.15)
    assert doc["test"]["samples"] == [900, 1200] and doc["test"]["scored_from_sample"] == 950
    text = out_toml.read_text()
    assert "[parameters]" in text and f"k3 = {doc['parameters']['k3']['value']!r}" in text
    assert out_png.stat().st_size > 10000


def test_window_in_seconds_selects_the_same_samples(tmp_path: Path) -> None:
    rec, _ = _oscillator_record(600, seed=5, sigma=1e-3)
    path = _write_csv(tmp_path / "r.csv", rec)
    a, b = 100, 500
    args = ["fit", "model", str(path), "--spec", "oscillator", "--free", "k", "--json"]
    _run([*args, str(tmp_path / "s.json"), "--train-samples", f"{a}:{b}"])
    _run(
        [
            *args,
            str(tmp_path / "t.json"),
            "--train-window",
            f"{a / FS_SILVERBOX!r}:{(b - 1) / FS_SILVERBOX!r}",
        ]
    )
    s, t = (json.loads((tmp_path / f).read_text()) for f in ("s.json", "t.json"))
    assert s["train"]["samples"] == t["train"]["samples"] == [a, b]
    assert s["parameters"]["k"]["value"] == t["parameters"]["k"]["value"]


@pytest.fixture
def osc_csv(tmp_path: Path) -> Path:
    rec, _ = _oscillator_record(400, seed=6, sigma=1e-3)
    return _write_csv(tmp_path / "osc.csv", rec)


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--outputs", "z"], r"no output 'z'"),
        (["--map", "y=V2"], r"no column is an output of model 'oscillator'"),
        (["--map", "u=V1"], r"no channel 'u' .*--map OLD=NEW"),
        (["--train-samples", "0:401"], r"outside the record"),
        (["--test-window", "0.1:5"], r"outside the record"),
        (["--train-samples", "0:12"], r"too short"),
        (["--bounds", "k=2:3"], r"outside its bounds"),
        (["--noise", "q=0.1"], r"not fitted channels"),
        (["--start", "c=1"], r"not in --free"),
    ],
)
def test_bad_options_give_clear_errors(osc_csv: Path, extra: list[str], message: str) -> None:
    with pytest.raises(UserError, match=message):
        _run(["fit", "model", str(osc_csv), "--spec", "oscillator", "--free", "m,k", *extra])


def test_bad_records_give_clear_errors(tmp_path: Path) -> None:
    lines = ["t,u,y", *(f"{i * 0.01:.2f},{np.sin(i):.6f},{np.cos(i):.6f}" for i in range(100))]
    nan_file = tmp_path / "nan.csv"
    nan_file.write_text("\n".join([*lines[:40], "0.39,0.1,", *lines[41:]]) + "\n")
    with pytest.raises(UserError, match=r"column 'y' has an empty sample at line 41"):
        _run(["fit", "model", str(nan_file), "--spec", "oscillator", "--free", "k"])
    jitter = tmp_path / "jitter.csv"
    jitter.write_text("\n".join([*lines[:30], "0.2905,0.1,0.2", *lines[31:]]) + "\n")
    with pytest.raises(UserError, match=r"uniform"):
        _run(["fit", "model", str(jitter), "--spec", "oscillator", "--free", "k"])
    back = tmp_path / "back.csv"
    back.write_text("\n".join([*lines[:30], "0.27,0.1,0.2", *lines[31:]]) + "\n")
    with pytest.raises(UserError, match=r"does not increase"):
        _run(["fit", "model", str(back), "--spec", "oscillator", "--free", "k"])
    nan_mem = Recording(
        np.arange(100) * 0.01, {"u": np.zeros(100), "y": np.r_[np.nan, np.ones(99)]}
    )
    est = Estimator(ClosedLoop(_model("oscillator"), None), ["y"], ["k"])
    with pytest.raises(UserError, match=r"'y' has 1 missing or non-finite"):
        est.fit(nan_mem, (0, 100))


def test_non_convergence_reports_best_point_and_exit_code_2(
    osc_csv: Path, monkeypatch, capsys
) -> None:
    out = osc_csv.parent / "stopped.json"
    argv = [
        "fit",
        "model",
        str(osc_csv),
        "--spec",
        "oscillator",
        "--free",
        "m,c,k,k3",
        "--start",
        "k=0.5,m=1e-5",
        "--max-iter",
        "2",
        "--json",
        str(out),
    ]
    with pytest.raises(FitNotConverged, match=r"Best point found \(lowest merit\): m=.*Try:"):
        _run(argv)
    # the stopped fit still reports: its best point, its scores, and that it did not converge
    doc = json.loads(out.read_text())
    assert doc["converged"] is False and "iteration limit (2)" in doc["stop_reason"]
    assert doc["iterations"] == 2 and set(doc["parameters"]) == {"m", "c", "k", "k3"}
    assert doc["parameters"]["k"]["value"] != 0.5  # moved from the start
    assert doc["train"]["rmse"]["y"] > 0 and doc["train"]["nrmse"]["y"] > 0
    assert_trustworthy(doc)
    assert "NOT CONVERGED" in capsys.readouterr().out
    if "halfcar_opt.commands.fit" not in cli.COMMAND_MODULES:
        monkeypatch.setattr(
            cli, "COMMAND_MODULES", [*cli.COMMAND_MODULES, "halfcar_opt.commands.fit"]
        )
    assert cli.main([*argv, "--force"]) == 2  # the JSON of the first run exists
    assert "iteration limit (2)" in capsys.readouterr().err


def _silverbox(free: str, tmp_path: Path) -> dict:
    out = tmp_path / "sb.json"
    code = _run(
        [
            "fit",
            "model",
            str(SILVERBOX),
            "--spec",
            "oscillator",
            "--fs",
            str(FS_SILVERBOX),
            "--map",
            "V1=u,V2=y",
            "--remove-mean",
            "u,y",
            "--free",
            free,
            "--train-samples",
            "40650:105712",
            "--test-samples",
            "105712:127400",
            "--substeps",
            "2",
            "--json",
            str(out),
        ]
    )
    assert code == 0
    doc = json.loads(out.read_text())
    assert_trustworthy(doc)
    return doc


@pytest.mark.slow
def test_silverbox_linear_matches_published_linear_rmse(tmp_path: Path) -> None:
    doc = _silverbox("m,c,k", tmp_path)
    rmse_mv = doc["test"]["rmse"]["y"] * 1e3
    assert 6.5 < rmse_mv < 7.5  # Wigren & Schoukens reference: about 7.0 mV for a linear OE model
    f0 = np.sqrt(doc["parameters"]["k"]["value"] / doc["parameters"]["m"]["value"]) / (2 * np.pi)
    assert 65 < f0 < 75


@pytest.mark.slow
def test_silverbox_cubic_reaches_one_millivolt(tmp_path: Path) -> None:
    doc = _silverbox("m,c,k,k3", tmp_path)
    assert doc["test"]["rmse"]["y"] * 1e3 <= 1.0
    assert doc["parameters"]["k3"]["value"] > 10 * doc["parameters"]["k3"]["stderr"] > 0


def test_autocorrelation_time_of_white_and_ar1_noise() -> None:
    """The whiteness check of the standard errors: tau = 1 for white noise and (1 + phi)/(1 - phi)
    for an AR(1) residual (19 for phi = 0.9)."""
    from scipy.signal import lfilter

    from halfcar_opt.engine.estimation import WHITE_TAU_MAX, autocorrelation_time

    e = np.random.default_rng(0).standard_normal(200_000)
    assert autocorrelation_time(e) == pytest.approx(1.0, abs=0.1)
    assert autocorrelation_time(e) < WHITE_TAU_MAX
    assert autocorrelation_time(lfilter([1.0], [1.0, -0.9], e)) == pytest.approx(19.0, rel=0.1)


def test_several_records_share_parameters_with_their_own_start_and_sensor_bias() -> None:
    """Two records of one oscillator (different inputs, each starting away from rest, each with
    its own sensor bias): one fit of the shared m, c, k, k3 recovers them within their standard
    errors, and each record gets its own initial state and bias back (plain reference: the
    values the records were made with)."""
    from halfcar_opt.engine.estimation import FitData, FreeParam, MeasurementTerm, Plant, fit

    m = _model("oscillator")
    records, x0s, biases = [], [(0.02, -1.0), (-0.03, 2.0)], [0.004, -0.006]
    for seed, x0, bias in zip((5, 6), x0s, biases, strict=True):
        rec, p_true = _oscillator_record(1500, seed=seed, sigma=0.0)
        sim = Simulator(
            ClosedLoop(m, None),
            SampledExcitation(m, rec.t, {"u": rec.channels["u"]}),
            rec.t,
            "cvodes",
        )
        y = sim.run(p_true, x0=np.array(x0)).channel("y")
        y = y + bias + 1e-3 * np.random.default_rng(seed).normal(size=y.size)
        est = np.ones(y.size, bool)
        records.append(FitData(rec.t, {"u": rec.channels["u"]}, ["y"], y[None], est, ~est))
    plant = Plant(
        m,
        records,
        measurement=[MeasurementTerm("bias", "y")],
        substeps=4,
        per_record_measurement=True,
    )
    assert plant.x0_names == ["x0_y__rec0", "x0_y_dot__rec0", "x0_y__rec1", "x0_y_dot__rec1"]
    start = m.params(m=5.5e-6, c=3e-4, k=0.9)
    p0 = plant.parameters(dict(zip(m.param_names, start.tolist(), strict=True)))
    names = ["m", "c", "k", "k3"]
    free = [
        FreeParam(n, p0[plant.param_names.index(n)], abs(p0[plant.param_names.index(n)]) or 1.0)
        for n in names
    ]
    free += [FreeParam(n, 0.0, 0.01) for n in ["bias_y__rec0", "bias_y__rec1", *plant.x0_names]]
    res = fit(plant, p0, free, [r.est for r in records])
    assert res.converged
    for n in names:
        z = (res.values[n] - p_true[m.param_names.index(n)]) / res.stderr[n]
        assert abs(z) < 4, (n, res.values[n], z)
    for k, (x0, bias) in enumerate(zip(x0s, biases, strict=True)):
        assert res.values[f"bias_y__rec{k}"] == pytest.approx(bias, abs=3e-4)
        # the oscillator rests at 0, so the offsets are the initial state itself
        for name, truth in zip(plant.x0_names_by_record[k], x0, strict=True):
            assert abs(res.values[name] - truth) < 4 * res.stderr[name], (name, res.values[name])
    scores = res.per_record()
    assert len(scores) == 2 and all(s["est_nrmse"][0] < 0.05 for s in scores)
    # the free run of each record is its own: residual at the added noise level
    for rec, Y in zip(records, res.Ys, strict=True):
        assert np.std(rec.Y - Y) == pytest.approx(1e-3, rel=0.15)


def test_fit_advances_a_progress_bar_to_its_end() -> None:
    """``fit model``'s bar: total = the iteration limit per pass (an upper bound, for the ETA),
    advanced per iteration, set to its end when the fit is done."""

    class Bar:
        def __init__(self) -> None:
            self.total, self.n, self.updates, self.stages = None, 0, 0, []

        def update(self, k: int) -> None:
            self.n += k
            self.updates += k

        def refresh(self) -> None:
            pass

        def set_description(self, text: str) -> None:
            self.stages.append(text)

    rec, _ = _oscillator_record(1200, seed=1, sigma=1e-3)
    m = _model("oscillator")
    est = Estimator(
        ClosedLoop(m, None), ["y"], ["m", "c", "k"], FitOptions(substeps=4, max_iter=30)
    )
    bar = Bar()
    result = est.fit(
        rec, (0, 1000), (1000, 1200), p=m.params(m=5.5e-6, c=3e-4, k=0.9), progress=bar
    )
    assert bar.total == 60  # one pass (one channel) plus the test window's initial state
    assert bar.n == bar.total and 0 < bar.updates < result.iterations + 30
    assert any("pass 1" in s for s in bar.stages)
