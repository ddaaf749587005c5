"""The ``simulate`` and ``paper`` commands: outputs, and one clear error (exit 2) for bad input."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest

from halfcar_opt.cli import main


def _run(args: list[str]) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "halfcar_opt", *args], capture_output=True, text=True,
                          timeout=300)


def test_simulate_writes_conventions_csv_and_plot(tmp_path: Path):
    out, png = tmp_path / "run.csv", tmp_path / "run.png"
    assert main(["simulate", "--road", "sine", "--speed", "12.5", "--duration", "2", "--integrator", "rk4",
                 "--out", str(out), "--plot", str(png)]) == 0
    frame = pd.read_csv(out)
    assert frame.columns[0] == "t"
    assert {"body_acc", "defl_front", "damper_force_rear", "tyre_force_front"} <= set(frame.columns)
    assert frame["t"].iloc[-1] == pytest.approx(2.0)
    assert png.stat().st_size > 10_000


def test_range_warning_is_printed_for_a_sharp_bump(capsys):
    assert main(["simulate", "--bump-height", "0.05", "--bump-width", "0.5", "--speed", "5"]) == 0
    out = capsys.readouterr().out
    assert "outside its valid range" in out and "worst" in out
    assert "wk_rms_body_acc_m_s2" in out and "settling_time_s" in out


@pytest.mark.parametrize("args,needle", [
    (["--road", "gravel"], "road 'gravel'"),
    (["--damper", "magic"], "magic"),
    (["--road", "/nonexistent/road.csv"], "road.csv"),
    (["--speed", "0"], "--speed"),
    (["--speed", "-3"], "--speed"),
    (["--dt", "2", "--duration", "1"], "--dt"),
    (["--param", "Q=3"], "no parameter 'Q'"),
    (["--road", "iso8608:Z"], "Z"),
    (["--param", "I=-5"], "outside the spec's bounds"),
    (["--phases", "1,2,3,4,5"], "--phases applies to the sine road only"),
    (["--out", "/proc/halfcar-test/run.csv", "--duration", "0.5"], "/proc/halfcar-test"),
])
def test_bad_input_gives_one_clear_error(args, needle, capsys):
    assert main(["simulate", *args]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1
    assert needle in err


def test_liftoff_and_active_law_are_reported(tmp_path: Path, capsys):
    assert main(["simulate", "--bump-height", "0.1", "--bump-width", "0.3", "--speed", "10"]) == 0
    out = capsys.readouterr().out
    assert "tyre_force_front: the tyre would lift off" in out and "tyre_liftoff" in out
    active = tmp_path / "active.toml"
    active.write_text('[damper]\ntype = "linear"\nc = -100\n')
    assert main(["simulate", "--damper", str(active), "--duration", "1"]) == 0
    assert "is not passive" in capsys.readouterr().out


def test_malformed_damper_file_and_nan_road(tmp_path: Path, capsys):
    bad_law = tmp_path / "law.toml"
    bad_law.write_text('[damper]\ntype = "polynomial"\ncoefficients = "not a list"\n')
    assert main(["simulate", "--damper", str(bad_law)]) == 2
    assert "law.toml" in capsys.readouterr().err
    road = tmp_path / "road.csv"
    road.write_text("x,w\n0,0\n1,nan\n2,0\n")
    assert main(["simulate", "--road", str(road)]) == 2
    assert "road.csv" in capsys.readouterr().err


def test_no_traceback_from_the_real_command_line():
    proc = _run(["simulate", "--speed", "-3"])
    assert proc.returncode == 2
    assert proc.stderr.startswith("error: --speed") and "Traceback" not in proc.stderr


def test_integrator_failure_says_when_and_where(tmp_path: Path, capsys):
    """The raw polynomial (rule 'formula') damps negatively beyond 0.85 m/s: the run diverges."""
    law = tmp_path / "raw.toml"
    law.write_text("[damper]\ntype = \"polynomial\"\nname = \"raw\"\nvelocity_range = [-0.68, 0.68]\n"
                   "outside = \"formula\"\ncoefficients = [-3.032e4, 3.373, 3.154e4, -2.175e-11, -1.14e4, "
                   "3.685e-12, 3135, -1.039e-13]\n")
    assert main(["simulate", "--damper", str(law), "--bump-height", "0.08", "--bump-width", "0.3",
                 "--speed", "8", "--integrator", "rk4"]) == 2
    err = capsys.readouterr().err
    assert "near t =" in err and "state there" in err and "Try:" in err


@pytest.mark.slow
def test_paper_study_end_to_end(tmp_path: Path):
    proc = _run(["paper", "--out", str(tmp_path)])
    assert proc.returncode == 0, proc.stderr
    report = (tmp_path / "report.md").read_text()
    for name in ("road_profiles.png", "damper_laws.png", "bump_time_histories.png",
                 "irregular_time_histories.png",
                 "rms_vs_speed.png", "psd_body_acc.png", "rms_vs_speed.csv", "bump_summary.csv"):
        assert (tmp_path / name).exists(), name
    assert "12.5 m/s" in report and "assumption" in report
    sweep = pd.read_csv(tmp_path / "rms_vs_speed.csv")
    assert len(sweep) == 2 * 26
    # the body modes (~1.5 Hz) meet the 0.1 cycles/m road component near 15 m/s
    lin = sweep[sweep.damper == "linear"]
    assert 13.0 <= lin.speed_m_s.iloc[lin.rms_body_disp.argmax()] <= 16.0
