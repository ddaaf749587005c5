"""Hostile command-line arguments (findings "Command-line arguments", "Silent NaN/inf", "Other"):
each gives one line ``error: ...`` naming the option, the value and the limit, exit code 2."""

from __future__ import annotations

import io
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from halfcar_opt import limits
from halfcar_opt.cli import main


def _error(argv: list[str], capsys: pytest.CaptureFixture) -> str:
    """Run ``argv``; assert exit 2 with one ``error:`` line on stderr; return that line."""
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1, err
    return err


@pytest.mark.parametrize(
    "args,needles",
    [
        (
            ["--dt", "1e-300"],
            ["--dt 1e-300", "4.86e+300 samples", "PiB", f"{limits.MAX_SAMPLES_PER_RUN:,} samples"],
        ),
        (["--duration", "1e300"], ["--duration 1e+300", "samples", "limit"]),
        (["--duration", "1e9"], ["--duration 1e+09", "1e+12 samples", "TiB"]),
        (["--duration", "1e5"], ["--duration 100000", "1e+08 samples", "29.1 GiB"]),
        (["--duration", "1e7", "--dt", "1"], ["--duration 1e+07", "1e+07 samples"]),
        (["--bump-width", "1e300"], ["--bump-width", "1e+300", "1e+12"]),
        (["--bump-height", "1e300"], ["--bump-height", "1e+300"]),
        (["--speed", "1e300"], ["--speed", "1e+300"]),
        (["--road", "sine", "--phases", "random", "--seed", "-1"], ["--seed -1", "from 0"]),
        (["--plot", "out.xyz"], ["--plot out.xyz", "'.xyz'", ".png", ".pdf"]),
    ],
)
def test_simulate_refuses_with_option_value_and_limit(args, needles, capsys):
    start = time.perf_counter()
    err = _error(["simulate", *args], capsys)
    for needle in needles:
        assert needle in err, (needle, err)
    assert time.perf_counter() - start < 30  # refused up front, not after the work


def test_plot_into_an_existing_folder_is_refused(tmp_path: Path, capsys):
    err = _error(["simulate", "--plot", str(tmp_path)], capsys)
    assert "is a folder" in err and str(tmp_path) in err
    assert not tmp_path.with_suffix(".png").exists()


def test_non_utf8_damper_file(tmp_path: Path, capsys):
    law = tmp_path / "binary.toml"
    law.write_bytes(b"\xff\xfe\x00[damper]\x9c")
    err = _error(["simulate", "--damper", str(law)], capsys)
    assert str(law) in err and "UTF-8" in err


def test_diverging_run_stops_with_time_state_and_ports(tmp_path: Path, capsys):
    """The seed polynomial evaluated by its own formula damps negatively past 0.85 m/s."""
    law = tmp_path / "raw.toml"
    law.write_text(
        '[damper]\ntype = "polynomial"\nname = "raw"\nvelocity_range = [-0.68, 0.68]\n'
        'outside = "formula"\ncoefficients = [-3.032e4, 3.373, 3.154e4, -2.175e-11, '
        "-1.14e4, 3.685e-12, 3135, -1.039e-13]\n"
    )
    err = _error(
        [
            "simulate",
            "--damper",
            str(law),
            "--bump-height",
            "0.05",
            "--bump-width",
            "0.5",
            "--integrator",
            "rk4",
        ],
        capsys,
    )
    assert "non-finite" in err and "near t = 1.05" in err and "y_c=" in err
    assert "port velocities" in err


def test_non_finite_channel_names_the_channel_and_time():
    """A run whose states stay finite but a channel does not (e.g. overflow in a power)."""
    from halfcar_opt.engine.integrators import IntegrationError
    from halfcar_opt.engine.scenario import Scenario, build_simulator

    sim, _, _ = build_simulator(Scenario(duration=0.01, integrator="rk4", speed=5.0))
    x = np.zeros((sim.model.nx, sim.t.size))
    f = np.zeros((sim.model.nf, sim.t.size))
    y = np.zeros((len(sim.model.outputs), sim.t.size))
    y[sim.model.outputs.index("damper_power_rear"), 7:] = np.inf
    with pytest.raises(
        IntegrationError, match=r"channel damper_power_rear not finite at t = 0\.007 s"
    ):
        sim._check_finite(x, f, y, 5.0)


@pytest.mark.parametrize(
    "values,needles",
    [
        (
            "1:2:100000000",
            ["--values '1:2:100000000'", "100,000,000 values", f"{limits.MAX_SWEEP_RUNS:,} runs"],
        ),
        ("1e300", ["1e+300", "1e+12"]),
        ("500,nan", ["nan"]),
    ],
)
def test_study_refuses_huge_or_absurd_grids(values, needles, capsys):
    start = time.perf_counter()
    err = _error(["study", "damping", "--values", values, "--speeds", "5"], capsys)
    for needle in needles:
        assert needle in err, (needle, err)
    assert time.perf_counter() - start < 30


def test_study_refuses_a_grid_product_above_the_limit(capsys):
    err = _error(["study", "damping", "--values", "0:9000:400", "--speeds", "1:30:300"], capsys)
    assert "120,000 runs" in err and f"{limits.MAX_SWEEP_RUNS:,}" in err


def test_blown_up_runs_are_infeasible_and_off_the_pareto_front():
    from halfcar_opt.optimize.sweep import SweepSpec, finish

    sweep = SweepSpec("c", (1000.0, 2000.0, 3000.0, 4000.0), (5.0,), ("bump",))
    df = pd.DataFrame(
        {
            "c": [1000.0, 2000.0, 3000.0, 4000.0],
            "speed": 5.0,
            "road": "bump",
            "comfort": [1.0, np.nan, -np.inf, 2.0],
            "road_holding": [0.2, 0.1, 0.1, 0.1],
            "travel": [0.01, np.nan, 0.01, 0.02],
            "tyre_min": [-0.5, -0.5, -0.5, -0.5],
        }
    )
    out = finish(sweep, df)
    assert out["feasible"].tolist() == [True, False, False, True]
    assert out["pareto"].tolist() == [True, False, False, True]


def test_export_c_with_an_empty_out_is_refused(tmp_path: Path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    err = _error(["export-c", "--out", ""], capsys)
    assert "--out ''" in err
    assert list(tmp_path.iterdir()) == []


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_long_legal_study_shows_progress_with_eta(monkeypatch):
    """On a terminal the sweep's bar shows runs done and the time remaining ("<")."""
    from halfcar_opt.optimize import sweep

    stream = _Terminal()
    monkeypatch.setattr(sweep.sys, "stderr", stream)
    bar = sweep._progress(100, "sweep (threads)")
    bar.update(10)
    bar.refresh()
    bar.close()
    assert "10/100" in stream.getvalue() and "<" in stream.getvalue()


@pytest.mark.parametrize(
    "argv",
    [
        ["optimize", "force", "--duration", "1e9"],
        ["optimize", "damper", "--dt", "1e-9"],
        ["study", "damping", "--dt", "1e-9", "--speeds", "5"],
    ],
)
def test_optimizers_refuse_grids_beyond_the_sample_limit(argv, capsys):
    err = _error(argv, capsys)
    assert "samples" in err and "TiB" in err and f"{limits.MAX_SAMPLES_PER_RUN:,}" in err
