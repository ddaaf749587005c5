"""Tests of ``fit damper``: known laws recovered from synthetic bench data, constraints met,
hysteresis told apart, the CLI's outputs, and the real MR-damper records."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from report_checks import assert_trustworthy
from scipy import signal
from scipy.integrate import solve_ivp

from halfcar_opt.commands.fit_damper import register_damper
from halfcar_opt.engine.dampers import load_law
from halfcar_opt.errors import UserError
from halfcar_opt.fit import damper as dfit
from halfcar_opt.fit import damper_report as report
from halfcar_opt.results import validate

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "mr_damper_dyke"
#: The seed's polynomial (docs/conventions.md §1), highest power first, N and m/s.
SEED = np.array([-3.032e4, 3.373, 3.154e4, -2.175e-11, -1.14e4, 3.685e-12, 3135, -1.039e-13])


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser()
    register_damper(parser.add_subparsers())
    return parser


def _run(*argv: str) -> int:
    args = _parser().parse_args(["damper", *map(str, argv)])
    return args.func(args)


def _noise_motion(
    fs: float = 2000.0, seconds: float = 10.0, rms: float = 0.004, band: float = 15.0, seed: int = 1
) -> tuple[np.ndarray, np.ndarray]:
    """Band-limited random displacement [m] and its time base [s]."""
    rng = np.random.default_rng(seed)
    n = int(seconds * fs)
    x = signal.sosfiltfilt(signal.butter(4, band, fs=fs, output="sos"), rng.standard_normal(n))
    return np.arange(n) / fs, x * rms / x.std()


def _series(t: np.ndarray, x: np.ndarray, force: np.ndarray | None = None) -> dfit.BenchData:
    fs = 1.0 / (t[1] - t[0])
    v = np.gradient(x, 1 / fs)
    return dfit.BenchData(
        v,
        np.zeros_like(v) if force is None else force,
        "synthetic",
        t=t,
        displacement=x,
        acceleration=np.gradient(v, 1 / fs),
    )


def test_recovers_seed_polynomial_from_bench_time_series(tmp_path: Path) -> None:
    # bench record: time [s], displacement [mm], force [kN]; velocity by the differentiator
    fs = 1000.0
    t = np.arange(0, 20, 1 / fs)
    amp = np.linspace(0.002, 0.02, t.size)  # m, slowly growing 5 Hz sinusoid
    x = amp * np.sin(2 * np.pi * 5 * t)
    v_true = np.gradient(x, t, edge_order=2)
    f = np.polyval(SEED, v_true) + np.random.default_rng(0).normal(0, 5.0, t.size)
    pd.DataFrame({"time": t, "disp": x * 1e3, "force": f / 1e3}).to_csv(
        tmp_path / "bench.csv", index=False
    )
    bench = dfit.load_bench(
        tmp_path / "bench.csv", displacement_unit="mm", force_unit="kN", cutoff=50.0
    )
    assert bench.is_series and "d/dt of column 'disp'" in " ".join(bench.notes)
    inner = slice(200, -200)  # filter edge transients
    assert np.max(np.abs(bench.velocity - v_true)[inner]) < 2e-3 * np.max(np.abs(v_true))
    coef = dfit.fit_polynomial(bench.velocity[inner], bench.force[inner], 7)
    grid = np.linspace(-0.6, 0.6, 121)
    err = np.abs(np.polyval(coef, grid) - np.polyval(SEED, grid))
    assert err.max() < 0.01 * np.abs(np.polyval(SEED, grid)).max()
    np.testing.assert_allclose(coef[[0, 2, 4, 6]], SEED[[0, 2, 4, 6]], rtol=0.05)


def test_pairs_exact_and_linear_average_by_hand(tmp_path: Path) -> None:
    v = np.linspace(-0.5, 0.5, 41)
    pd.DataFrame({"V": v * 100, "F": np.polyval(SEED, v)}).to_csv(tmp_path / "p.csv", index=False)
    bench = dfit.load_bench(tmp_path / "p.csv", velocity_unit="cm/s")
    assert not bench.is_series
    np.testing.assert_allclose(
        dfit.fit_polynomial(bench.velocity, bench.force, 7), SEED, rtol=1e-6, atol=1e-6
    )
    # mean of F/v over |v| >= 0.1 max|v|: the 0.01 m/s point is skipped
    vv, ff = np.array([0.1, 0.2, -0.4, 0.01]), np.array([250.0, 400.0, -1200.0, 90.0])
    assert dfit.linear_average(vv, ff) == pytest.approx((2500 + 2000 + 3000) / 3)
    assert dfit.linear_ls(vv, ff) == pytest.approx(np.dot(vv, ff) / np.dot(vv, vv))


def test_constrained_fits_satisfy_their_constraints() -> None:
    # the seed polynomial over |v| <= 1 m/s: negative damping beyond 0.83 m/s, decreasing
    v = np.linspace(-1.0, 1.0, 400)
    f = np.polyval(SEED, v) + np.random.default_rng(3).normal(0, 20, v.size)
    fine = np.linspace(-1.0, 1.0, 20001)
    scale = np.ptp(f)
    free = dfit.fit_polynomial(v, f, 7)
    assert np.min(np.polyval(free, fine) * fine) < -100  # unconstrained: not passive
    passive = dfit.fit_polynomial(v, f, 7, "passive")
    assert np.min(np.polyval(passive, fine) * fine) > -1e-4 * scale
    # up to 0.8 m/s the seed law is nearly monotone: it peaks near 0.7 m/s
    vm = np.linspace(-0.8, 0.8, 400)
    fm = np.polyval(SEED, vm) + np.random.default_rng(4).normal(0, 20, vm.size)
    finem = np.linspace(-0.8, 0.8, 20001)
    assert np.min(np.diff(np.polyval(dfit.fit_polynomial(vm, fm, 7), finem))) < 0
    monotone = dfit.fit_polynomial(vm, fm, 7, "monotone")
    assert np.min(np.polyval(np.polyder(monotone), finem)) > -1e-3 * np.ptp(fm)
    assert np.sqrt(np.mean((np.polyval(monotone, vm) - fm) ** 2)) < 0.1 * np.std(fm)
    # split: different compression and rebound damping, continuous at v = 0
    vs = np.linspace(-0.5, 0.5, 201)
    fs_ = np.where(vs >= 0, 1000 * vs + 500 * vs**2, 3000 * vs) + 40.0
    comp, reb = dfit.fit_polynomial(vs, fs_, 2, "split")
    np.testing.assert_allclose(comp, [500, 1000, 40], atol=1e-6)
    np.testing.assert_allclose(reb, [0, 3000, 40], atol=1e-6)


def test_cross_validation_picks_the_true_order() -> None:
    rng = np.random.default_rng(7)
    v = rng.uniform(-0.6, 0.6, 400)
    f = 2000 * v + 4000 * v**3 + rng.normal(0, 15, v.size)
    choice = dfit.cross_validate_order(dfit.BenchData(v, f, "pairs"))
    assert choice.order == 3
    t, x = _noise_motion(seed=4)
    bench = _series(t, x)
    bench.force = np.polyval([3e4, 0, 1500, 0, 0], bench.velocity) + rng.normal(0, 5, t.size)
    assert dfit.cross_validate_order(bench).order == 4


def test_cycle_peaks_of_sinusoidal_steps() -> None:
    fs = 1000.0
    t = np.arange(0, 12, 1 / fs)
    amp = 0.005 * (1 + np.floor(t / 2))  # six 2-s blocks of 2 Hz sine, growing amplitude
    x = amp * np.sin(2 * np.pi * 2 * t)
    bench = _series(t, x)
    law = [-3e3, 0, 1800, 0.0]  # memoryless, monotone on the range
    bench.force = np.polyval(law, bench.velocity)
    peaks = dfit.cycle_peaks(bench)
    assert peaks.velocity.size >= 40 and not peaks.is_series
    np.testing.assert_allclose(peaks.force, np.polyval(law, peaks.velocity), rtol=1e-9, atol=1e-9)


def test_bouc_wen_state_matches_an_ode_solver() -> None:
    t = np.arange(0, 1, 1 / 2000)

    def vel(s: np.ndarray | float) -> np.ndarray:
        return 0.04 * np.pi * np.cos(4 * np.pi * s) + 0.042 * np.pi * np.cos(14 * np.pi * s)

    bench = dfit.BenchData(
        vel(t),
        np.zeros_like(t),
        "s",
        t=t,
        displacement=np.zeros_like(t),
        acceleration=np.zeros_like(t),
    )
    for rho, sigma in [(300.0, 1.0), (1000.0, 0.5), (500.0, 3.0)]:

        def rhs(s: float, w: np.ndarray, rho: float = rho, sigma: float = sigma) -> np.ndarray:
            v = vel(s)
            return rho * (v - sigma * abs(v) * abs(w) * w + (sigma - 1) * v * w * w)

        ref = solve_ivp(rhs, (0, t[-1]), [0.0], t_eval=t, rtol=1e-9, atol=1e-12, max_step=2.5e-4).y[
            0
        ]
        assert np.max(np.abs(dfit.simulate_w(bench, rho, sigma) - ref)) < 1e-3


def test_hysteresis_no_on_memoryless_yes_on_bouc_wen_and_parameters_recovered() -> None:
    t, x = _noise_motion()
    rng = np.random.default_rng(2)
    memoryless = _series(t, x)
    memoryless.force = 1500 * memoryless.velocity + 600 * np.tanh(memoryless.velocity / 0.05)
    memoryless.force += rng.normal(0, 10, t.size)
    check = dfit.detect_hysteresis(memoryless, 7)
    assert check.detected is False, check.reason
    true = dfit.BoucWen(c0=1500.0, k0=4000.0, alpha=700.0, f0=-80.0, rho=400.0, sigma=1.5)
    hyst = _series(t, x)
    hyst.force = true.force(hyst) + rng.normal(0, 10, t.size)
    check = dfit.detect_hysteresis(hyst, 7)
    assert check.detected is True, check.reason
    assert check.loop_area_ratio > 3 * check.loop_area_ratio_null
    fit = dfit.fit_bouc_wen(hyst)
    for name in ("c0", "k0", "alpha", "f0", "rho", "sigma"):
        assert getattr(fit, name) == pytest.approx(getattr(true, name), rel=0.1), name


def test_non_physical_bouc_wen_is_flagged_and_a_passive_one_offered() -> None:
    """A record whose best Bouc-Wen law has negative stiffness: flagged in the notes, and the
    constrained law (c0, k0 >= 0) fitted next to it, no better than the unconstrained one."""
    t, x = _noise_motion(seconds=4.0)
    rng = np.random.default_rng(3)
    true = dfit.BoucWen(c0=1200.0, k0=-6000.0, alpha=700.0, f0=0.0, rho=400.0, sigma=1.5)
    bench = _series(t, x)
    bench.force = true.force(bench) + rng.normal(0, 10, t.size)
    result = dfit.fit_damper(bench, order=5)
    models = {m.name: m for m in result.models}
    assert models["bouc_wen"].dynamic.k0 == pytest.approx(-6000.0, rel=0.1)
    assert dfit.non_physical(models["bouc_wen"].dynamic) == [
        f"stiffness k0 = {models['bouc_wen'].dynamic.k0:.5g} N/m < 0"
    ]
    passive = models["bouc_wen_passive"].dynamic
    assert passive.c0 >= 0 and passive.k0 >= 0 and dfit.non_physical(passive) == []
    assert models["bouc_wen_passive"].rmse >= models["bouc_wen"].rmse
    assert any("bouc_wen is not physical" in n and "k0 = " in n for n in result.notes)
    # a physical law is not flagged: no constrained twin
    ok = _series(t, x)
    ok.force = dfit.BoucWen(1200.0, 4000.0, 700.0, 0.0, 400.0, 1.5).force(ok) + rng.normal(
        0, 10, t.size
    )
    assert "bouc_wen_passive" not in [m.name for m in dfit.fit_damper(ok, order=5).models]


def test_cli_outputs_and_law_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    v = np.linspace(-0.5, 0.5, 101)
    pd.DataFrame({"v": v, "F": np.polyval(SEED, v)}).to_csv(tmp_path / "p.csv", index=False)
    out = tmp_path / "o"
    assert (
        _run(
            tmp_path / "p.csv",
            "--constraint",
            "monotone",
            "--out-law",
            f"{out}.toml",
            "--json",
            f"{out}.json",
            "--table",
            f"{out}.csv",
            "--plot",
            f"{out}.png",
        )
        == 0
    )
    printed = capsys.readouterr().out
    assert "polynomial_7_monotone" in printed and "not testable" in printed
    doc = json.loads(Path(f"{out}.json").read_text())
    validate(doc)  # against halfcar_opt/schemas/fit_damper.schema.json
    names = [m["name"] for m in doc["models"]]
    assert names == ["linear_average", "linear_ls", "polynomial_7", "polynomial_7_monotone"]
    poly = doc["models"][2]
    np.testing.assert_allclose(poly["coefficients"], SEED, rtol=1e-5, atol=1e-5)
    assert poly["r2"] == pytest.approx(1.0) and poly["velocity_range"] == [-0.5, 0.5]
    assert doc["hysteresis"]["detected"] is None
    law = load_law(f"{out}.toml")
    assert law.name == "polynomial_7_monotone" and law.velocity_range == (-0.5, 0.5)
    assert np.all(np.diff(law.force(np.linspace(-0.5, 0.5, 1001))) > -1e-6)
    assert len(pd.read_csv(f"{out}.csv")) == 4
    assert Path(f"{out}.png").stat().st_size > 10_000


def test_bad_input_is_a_user_error(tmp_path: Path) -> None:
    pd.DataFrame({"v": [0.1, np.nan, 0.3, 0.4], "F": [1.0, 2, 3, 4]}).to_csv(
        tmp_path / "nan.csv", index=False
    )
    with pytest.raises(UserError, match=r"column 'v' has an empty sample at line 3"):
        _run(tmp_path / "nan.csv")
    pd.DataFrame({"v": np.linspace(-1, 1, 5), "F": np.arange(5.0)}).to_csv(
        tmp_path / "few.csv", index=False
    )
    with pytest.raises(UserError, match=r"order 7 needs at least 9 points.*the data have 5"):
        _run(tmp_path / "few.csv")
    with pytest.raises(UserError, match=r"no column 'speed' for the velocity"):
        _run(tmp_path / "few.csv", "--velocity", "speed")
    pd.DataFrame({"a": [1.0, 2], "b": [3.0, 4]}).to_csv(tmp_path / "cols.csv", index=False)
    with pytest.raises(UserError, match=r"no force column found"):
        _run(tmp_path / "cols.csv")
    with pytest.raises(SystemExit):
        _parser().parse_args(["damper", "x.csv", "--order", "seven"])


@pytest.mark.slow
@pytest.mark.skipif(not DATA.is_dir(), reason="MR-damper data not present")
def test_real_mr_damper_cross_record(tmp_path: Path) -> None:
    opts = {"velocity_unit": "cm/s", "displacement_unit": "cm"}
    train = dfit.load_bench(DATA / "ranran_50_converted.csv", voltage="Y", **opts)
    test = dfit.load_bench(DATA / "ransim_u_converted.csv", voltage="Y", **opts)
    result = dfit.fit_damper(train, order=7)
    assert result.hysteresis.detected is True
    assert result.force_offset < -50.0  # N: the damper pushes about -100 N at rest
    dfit.validate(result, test)
    models = {m.name: m for m in result.models}
    assert models["bouc_wen"].rmse < models["polynomial_7"].rmse
    assert result.validation["bouc_wen"]["rmse"] < result.validation["polynomial_7"]["rmse"]
    assert models["polynomial_7"].r2 > 0.75
    # its best Bouc-Wen law has a negative k0: flagged, and the passive law costs < 1 % RMSE
    assert models["bouc_wen"].dynamic.k0 < 0 and models["bouc_wen_passive"].dynamic.k0 >= 0
    assert models["bouc_wen_passive"].rmse < 1.01 * models["bouc_wen"].rmse
    # the voltage-dependent law (--voltage Y) beats the plain one on both records
    # (measured: 137.7 N against 280.5 N on ranran_50, 412.3 N against 472.7 N on ransim_u)
    assert models["bouc_wen_voltage"].rmse < 0.6 * models["bouc_wen"].rmse
    assert (
        result.validation["bouc_wen_voltage"]["rmse"] < 0.95 * result.validation["bouc_wen"]["rmse"]
    )
    assert_trustworthy(report.to_json(result))


def test_progress_hears_of_every_bouc_wen_run(monkeypatch: pytest.MonkeyPatch) -> None:
    """``fit damper``'s progress bar: the memoryless laws, the hysteresis check, then one step per
    run of the hysteresis state in the Bouc-Wen fit (counted against the real runs), the first
    announcing the grid plus the expected refinement."""
    t, x = _noise_motion(seconds=2.0)
    bench = _series(t, x)
    bench.force = dfit.BoucWen(1200.0, 4000.0, 700.0, 0.0, 400.0, 1.5).force(bench)
    runs = [0]
    real = dfit._bouc_wen_linear

    def counted(*args, **kwargs):
        runs[0] += 1
        return real(*args, **kwargs)

    monkeypatch.setattr(dfit, "_bouc_wen_linear", counted)
    steps: list[tuple[str, int]] = []
    result = dfit.fit_damper(
        bench, order=5, progress=lambda text, planned=0: steps.append((text, planned))
    )
    assert "bouc_wen" in [m.name for m in result.models]
    assert steps[:2] == [("memoryless laws", 2), ("hysteresis check", 0)]
    bw = [s for s in steps[2:] if s[0].startswith("Bouc-Wen, run")]
    assert len(bw) == len(steps) - 2 == runs[0] - 1  # every state run but the final coefficients'
    assert bw[0][1] == 15 + dfit.REFINE_EVALS and all(p == 0 for _, p in bw[1:])


def test_progress_is_quiet_off_a_terminal(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    """In a log (stderr not a terminal) the command writes no progress-bar text, even when the
    bar's delay has passed (here 0 s)."""
    from halfcar_opt.engine import progress

    monkeypatch.setattr(progress, "DELAY", 0.0)
    t, x = _noise_motion(seconds=2.0)
    bench = _series(t, x)
    f = dfit.BoucWen(1200.0, 4000.0, 700.0, 0.0, 400.0, 1.5).force(bench)
    path = tmp_path / "rig.csv"
    pd.DataFrame({"t": t, "D": x, "F": f}).to_csv(path, index=False)
    assert _run(path, "--order", "5") == 0
    captured = capsys.readouterr()
    assert (
        "bouc_wen" in captured.out and "\r" not in captured.err and "fit damper" not in captured.err
    )
