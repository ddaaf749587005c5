"""The ``simulate`` and ``paper`` commands: outputs, and one clear error (exit 2) for bad input."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest

from halfcar_opt.cli import main
from halfcar_opt.engine.formats import split_unit

ROOT = Path(__file__).resolve().parents[1]


def _run(args: list[str]) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "halfcar_opt", *args], capture_output=True, text=True, timeout=300
    )


def test_simulate_writes_conventions_csv_and_plot(tmp_path: Path):
    out, png = tmp_path / "run.csv", tmp_path / "run.png"
    assert (
        main(
            [
                "simulate",
                "--road",
                "sine",
                "--speed",
                "12.5",
                "--duration",
                "2",
                "--integrator",
                "rk4",
                "--out",
                str(out),
                "--plot",
                str(png),
            ]
        )
        == 0
    )
    frame = pd.read_csv(out)
    assert frame.columns[0] == "t [s]"  # units in the header (docs/results.md)
    assert {
        "body_acc [m/s^2]",
        "defl_front [m]",
        "damper_force_rear [N]",
        "tyre_force_front [N]",
    } <= set(frame.columns)
    assert frame["t [s]"].iloc[-1] == pytest.approx(2.0)
    assert png.stat().st_size > 10_000


def test_range_warning_is_printed_for_a_sharp_bump(capsys):
    assert main(["simulate", "--bump-height", "0.05", "--bump-width", "0.5", "--speed", "5"]) == 0
    out = capsys.readouterr().out
    assert "outside its valid range" in out and "worst" in out
    assert "wk_rms_body_acc_m_s2" in out and "settling_time_s" in out


@pytest.mark.parametrize(
    "args,needle",
    [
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
    ],
)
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
    law.write_text(
        '[damper]\ntype = "polynomial"\nname = "raw"\nvelocity_range = [-0.68, 0.68]\n'
        'outside = "formula"\ncoefficients = [-3.032e4, 3.373, 3.154e4, -2.175e-11, -1.14e4, '
        "3.685e-12, 3135, -1.039e-13]\n"
    )
    assert (
        main(
            [
                "simulate",
                "--damper",
                str(law),
                "--bump-height",
                "0.08",
                "--bump-width",
                "0.3",
                "--speed",
                "8",
                "--integrator",
                "rk4",
            ]
        )
        == 2
    )
    err = capsys.readouterr().err
    assert "near t =" in err and "state there" in err and "Try:" in err


@pytest.mark.slow
def test_paper_study_end_to_end(tmp_path: Path):
    """The main job with its default output, twice: the second run keeps the first's results."""

    def paper() -> subprocess.CompletedProcess:
        proc = subprocess.run(
            [sys.executable, "-m", "halfcar_opt", "paper"],
            cwd=tmp_path,
            capture_output=True,
            text=True,
            timeout=600,
            env={**os.environ, "PYTHONPATH": str(ROOT)},
        )
        assert proc.returncode == 0, proc.stderr
        return proc

    def files(folder: Path) -> dict[str, bytes]:
        return {p.name: p.read_bytes() for p in folder.iterdir()}

    runs = [paper()]
    first = files(tmp_path / "paper_out")
    runs.append(paper())
    assert "writing into paper_out-2/" in runs[1].stdout
    assert sorted(p.name for p in tmp_path.iterdir()) == ["paper_out", "paper_out-2"]
    assert files(tmp_path / "paper_out") == first
    assert sorted(files(tmp_path / "paper_out-2")) == sorted(first)
    proc, out = runs[0], tmp_path / "paper_out"
    report = (out / "report.md").read_text()
    for name in (
        "road_profiles.png",
        "damper_laws.png",
        "bump_time_histories.png",
        "irregular_time_histories.png",
        "rms_vs_speed.png",
        "psd_body_acc.png",
        "rms_vs_speed.csv",
        "bump_summary.csv",
    ):
        assert (out / name).exists(), name
    assert "12.5 m/s" in report and "assumption" in report
    sweep = _read_table(out / "rms_vs_speed.csv")
    assert len(sweep) == 2 * 26
    # the body modes (~1.5 Hz) meet the 0.1 cycles/m road component near 15 m/s
    lin = sweep[sweep.damper == "linear"]
    assert 13.0 <= lin.speed.iloc[lin.rms_body_disp.argmax()] <= 16.0
    _check_headline_numbers(sweep, _read_table(out / "bump_summary.csv"), proc.stdout)
    # the report's verdicts follow its numbers: lower displacement at resonance, faster decay at 4 of 4
    rows = {
        line.split("|")[1].strip(): line.split("|")[-2].strip()
        for line in report.splitlines()
        if line.startswith("| ") and line.count("|") == 4
    }
    assert rows["the nonlinear damper gives lower RMS body displacement at resonance"] == "yes"
    assert rows["faster decay after the bump with the nonlinear damper"] == "yes"


def _read_table(path: Path) -> pd.DataFrame:
    """A paper table: its header carries units (docs/results.md), stripped here to the names."""
    table = pd.read_csv(path)
    assert list(table.columns[:2]) == ["damper", "speed [m/s]"], list(table.columns)
    table.columns = [split_unit(c)[0] for c in table.columns]
    return table


#: The seed study's headline numbers as documented (README, docs/paper.md), with tolerances: a
#: sign flip, a changed damper or a shifted resonance fails.
HEADLINE = {
    "resonance_speed": 15.0,
    "disp_at_resonance_pct": -11.4,
    "acc_at_30_pct": 9.3,
    "faster_settling": 4,
}
PCT_TOL = 0.3


def _check_headline_numbers(sweep: pd.DataFrame, bump: pd.DataFrame, stdout: str) -> None:
    """Recompute the headline numbers from the written tables, independently of paper_report."""
    table = sweep.pivot(index="speed", columns="damper")
    resonance = float(table["rms_body_disp"]["linear"].idxmax())
    assert resonance == HEADLINE["resonance_speed"]
    disp = table["rms_body_disp"].loc[resonance]
    assert 100 * (disp["paper"] / disp["linear"] - 1) == pytest.approx(
        HEADLINE["disp_at_resonance_pct"], abs=PCT_TOL
    )
    acc = table["rms_body_acc"].loc[30.0]
    assert 100 * (acc["paper"] / acc["linear"] - 1) == pytest.approx(
        HEADLINE["acc_at_30_pct"], abs=PCT_TOL
    )
    settle = bump.pivot(index="speed", columns="damper", values="settling_time")
    assert len(settle) == 4
    assert int((settle["paper"] < settle["linear"]).sum()) == HEADLINE["faster_settling"]
    # the command prints the same numbers
    assert f"{HEADLINE['disp_at_resonance_pct']:+.1f} %" in stdout
    assert f"at {HEADLINE['faster_settling']} of 4 speeds" in stdout
