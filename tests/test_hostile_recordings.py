"""Hostile recordings through every command that reads a CSV (simulate's road CSV, fit model, fit
damper, diagnose): one clear error naming file, column and line, exit code 2, refused up front."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from halfcar_opt.cli import main
from halfcar_opt.engine import recording
from halfcar_opt.limits import MAX_ABS_VALUE, MAX_RECORDING_BYTES

N = 400
FS = 200.0


def _rig(path: Path, scale: float = 1.0) -> Path:
    """A small half-car rig record (t, both roads, two measured channels)."""
    t = np.arange(N) / FS
    road = 0.01 * np.sin(2 * np.pi * 1.3 * t) * scale
    rows = ["t,road_front,road_rear,body_acc,pitch_acc"]
    rows += [
        f"{a:.6g},{b:.6g},{b:.6g},{0.1 * b:.6g},{0.05 * b:.6g}"
        for a, b in zip(t, road, strict=True)
    ]
    path.write_text("\n".join(rows) + "\n")
    return path


def _bench(path: Path, v_const: bool = False) -> Path:
    """Velocity/force pairs for fit damper."""
    v = np.full(60, 0.3) if v_const else np.linspace(-0.6, 0.6, 60)
    path.write_text("v,F\n" + "".join(f"{a:.6g},{2400 * a:.6g}\n" for a in v))
    return path


def _road(path: Path) -> Path:
    path.write_text("x,w\n" + "".join(f"{x:g},{0.01 * np.sin(x):.6g}\n" for x in range(0, 60)))
    return path


def _commands(path: Path) -> dict[str, list[str]]:
    """The command line reading ``path`` for each reader."""
    return {
        "road": ["simulate", "--road", str(path), "--duration", "0.5"],
        "fit_model": ["fit", "model", str(path), "--spec", "halfcar", "--free", "k"],
        "diagnose": ["diagnose", str(path), "--spec", "halfcar"],
        "fit_damper": ["fit", "damper", str(path)],
    }


MAKERS = {"road": _road, "fit_model": _rig, "diagnose": _rig, "fit_damper": _bench}


def _error(argv: list[str], capsys: pytest.CaptureFixture) -> str:
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1, err
    return err


def _edit_cell(path: Path, line: int, column: int, text: str) -> None:
    lines = path.read_text().splitlines()
    cells = lines[line - 1].split(",")
    cells[column] = text
    lines[line - 1] = ",".join(cells)
    path.write_text("\n".join(lines) + "\n")


@pytest.mark.parametrize("reader", list(MAKERS))
def test_duplicate_column_names_are_refused_naming_both(reader, tmp_path, capsys):
    path = MAKERS[reader](tmp_path / "dup.csv")
    lines = path.read_text().splitlines()
    header = lines[0].split(",")
    dup = header[1]
    lines[0] = ",".join([*header, dup])
    lines[1:] = [f"{row},{row.split(',')[1]}" for row in lines[1:]]
    path.write_text("\n".join(lines) + "\n")
    err = _error(_commands(path)[reader], capsys)
    assert f"column '{dup}' occurs twice" in err
    assert f"columns 2 and {len(header) + 1}" in err


@pytest.mark.parametrize("reader", list(MAKERS))
@pytest.mark.parametrize("cell", ["1e300", "inf", "-inf", "nan", "2e12"])
def test_non_finite_or_absurd_values_name_column_and_line(reader, cell, tmp_path, capsys):
    path = MAKERS[reader](tmp_path / "bad.csv")
    _edit_cell(path, 7, 1, cell)
    name = path.read_text().splitlines()[0].split(",")[1]
    err = _error(_commands(path)[reader], capsys)
    assert str(path) in err and "line 7" in err and repr(name) in err
    assert f"{MAX_ABS_VALUE:g}" in err or "non-finite" in err or "not a finite" in err


def test_diagnose_with_a_road_scaled_by_1e150(tmp_path, capsys):
    path = _rig(tmp_path / "scaled.csv", scale=1e150)
    err = _error(["diagnose", str(path), "--spec", "halfcar"], capsys)
    assert "'road_front'" in err and "line 3" in err and "1e+12" in err


def test_fit_damper_constant_velocity(tmp_path, capsys):
    path = _bench(tmp_path / "const.csv", v_const=True)
    law = tmp_path / "law.toml"
    err = _error(["fit", "damper", str(path), "--out-law", str(law)], capsys)
    assert "velocity is constant (0.3 m/s" in err and "lo < hi" not in err
    assert not law.exists()


def test_fit_damper_writes_no_law_from_1e300(tmp_path, capsys):
    path = _bench(tmp_path / "huge.csv")
    _edit_cell(path, 10, 1, "1e300")
    law = tmp_path / "law.toml"
    err = _error(["fit", "damper", str(path), "--out-law", str(law)], capsys)
    assert "'F'" in err and "line 10" in err
    assert not law.exists()


def test_fit_damper_non_finite_fit_is_not_written(tmp_path, capsys, monkeypatch):
    """Even if a fit goes non-finite (here: forced), no law file with NaN is written."""
    from halfcar_opt.fit import damper as damper_fit

    real = damper_fit.fit_polynomial

    def broken(*args, **kwargs):
        return np.full_like(np.asarray(real(*args, **kwargs)), np.nan)

    monkeypatch.setattr(damper_fit, "fit_polynomial", broken)
    law = tmp_path / "law.toml"
    err = _error(
        [
            "fit",
            "damper",
            str(_bench(tmp_path / "b.csv")),
            "--order",
            "3",
            "--constraint",
            "none",
            "--no-dynamic",
            "--out-law",
            str(law),
        ],
        capsys,
    )
    assert "not finite" in err and "nothing written" in err
    assert not law.exists()


def test_utf8_bom_and_non_utf8_recordings(tmp_path, capsys):
    bom = _rig(tmp_path / "bom.csv")
    bom.write_bytes(b"\xef\xbb\xbf" + bom.read_bytes())
    rec = recording.read_recording(bom)
    assert "road_front" in rec.channels and rec.t.size == N
    binary = tmp_path / "binary.csv"
    binary.write_bytes(b"t,x\n\xff\xfe,\x00\x9c\n")
    err = _error(["diagnose", str(binary), "--spec", "halfcar"], capsys)
    assert "UTF-8" in err and str(binary) in err


@pytest.mark.parametrize("reader", list(MAKERS))
def test_too_large_file_is_refused_up_front(reader, tmp_path):
    """A 200 MB recording (sparse file: no disk used) is refused in seconds with its size."""
    path = tmp_path / "huge.csv"
    with path.open("wb") as fh:
        fh.write(b"t,v,F,x,w,road_front\n")
        fh.truncate(200 * 1024**2)
    start = time.perf_counter()
    proc = subprocess.run(
        [sys.executable, "-m", "halfcar_opt", *_commands(path)[reader]],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2, proc.stderr
    assert "200 MiB" in proc.stderr and f"{MAX_RECORDING_BYTES // 1024**2} MiB" in proc.stderr
    assert proc.stderr.count("\n") == 1
    assert time.perf_counter() - start < 60


def test_too_many_rows_is_refused(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(recording, "MAX_RECORDING_ROWS", 100)
    err = _error(["diagnose", str(_rig(tmp_path / "long.csv")), "--spec", "halfcar"], capsys)
    assert f"{N:,} data rows" in err and "limit of 100" in err
