"""The exported C example program never loses a file and refuses input it cannot run (issue 16).

Each case is a row of /work/shared/findings/README.md ("Exported C example program"): OUT equal
to IN, an existing OUT and a bad IN, an OUT that cannot be written, a DT that cannot finish, hex
numbers and non-uniform time.  The program is built from ``export-c`` with the strict flags and,
once, under AddressSanitizer and UndefinedBehaviorSanitizer.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from halfcar_opt.cli import main

CC = shutil.which("gcc") or shutil.which("cc")
pytestmark = pytest.mark.skipif(CC is None, reason="no C compiler on PATH")
STRICT = ["-std=c99", "-Wall", "-Wextra", "-Werror", "-pedantic", "-O2"]
SANITIZE = [
    "-std=c99",
    "-Wall",
    "-Wextra",
    "-Werror",
    "-pedantic",
    "-O1",
    "-g",
    "-fno-omit-frame-pointer",
    "-fsanitize=address,undefined",
    "-fno-sanitize-recover=all",
]


def _csv(path: Path, t: np.ndarray, front: np.ndarray, rear: np.ndarray) -> Path:
    rows = "\n".join(f"{a:.17g},{b:.17g},{c:.17g}" for a, b, c in zip(t, front, rear, strict=True))
    path.write_text("t,road_front,road_rear\n" + rows + "\n")
    return path


@pytest.fixture(scope="module")
def example(tmp_path_factory):
    """The half-car exported with the paper damper, built strict and with sanitizers; a 20 s input."""
    folder = tmp_path_factory.mktemp("example")
    assert main(["export-c", "--spec", "halfcar", "--out", str(folder / "c")]) == 0
    exes = {}
    for name, flags in (("strict", STRICT), ("asan", SANITIZE)):
        exe = folder / f"example_{name}"
        proc = subprocess.run(
            [CC, *flags, "-o", str(exe), "example.c", "halfcar_sim.c", "halfcar.c", "-lm"],
            cwd=folder / "c",
            capture_output=True,
            text=True,
        )
        assert proc.returncode == 0, proc.stderr
        exes[name] = exe
    t = np.round(np.arange(0.0, 20.0 + 5e-4, 1e-3), 12)
    bump = 0.01 * np.exp(-(((t - 1.0) / 0.1) ** 2))
    good = _csv(folder / "good.csv", t, bump, np.zeros_like(t))
    return {"dir": folder, "exe": exes, "good": good, "t": t}


def _run(exe: Path, *args: object, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run(
        [str(exe), *map(str, args)], capture_output=True, text=True, timeout=timeout
    )


def _no_temporary_left(folder: Path) -> None:
    assert not [p.name for p in folder.iterdir() if ".tmp" in p.name]


def test_good_run_writes_out_atomically(example, tmp_path):
    out = tmp_path / "out.csv"
    out.write_text("old results\n")
    result = _run(example["exe"]["strict"], example["good"], out)
    assert result.returncode == 0, result.stderr
    lines = out.read_text().splitlines()
    assert lines[0].startswith("t,") and len(lines) == len(example["t"]) + 1
    _no_temporary_left(tmp_path)
    umask = os.umask(0)
    os.umask(umask)
    assert (
        out.stat().st_mode & 0o777 == 0o666 & ~umask
    )  # as fopen would create it, not mkstemp's 0600


def test_out_equal_to_in_is_refused_and_in_survives(example, tmp_path):
    src = tmp_path / "in.csv"
    shutil.copy(example["good"], src)
    before = src.read_bytes()
    link = tmp_path / "hard_link.csv"
    os.link(src, link)
    for out in (src, link, tmp_path / "." / "in.csv"):
        result = _run(example["exe"]["strict"], src, out)
        assert result.returncode == 2, result.stderr
        assert "is the input file" in result.stderr, result.stderr
        assert src.read_bytes() == before
    _no_temporary_left(tmp_path)


@pytest.mark.parametrize(
    ("cell", "message"),
    [
        ("nan", "line 3, column 2 ('road_front'): expected a finite number, got 'nan'"),
        ("0x10", "line 3, column 2 ('road_front'): expected a finite number, got '0x10'"),
        ("inf", "expected a finite number, got 'inf'"),
        ("1e999", "expected a finite number, got '1e999'"),
        ("1,2", "line 3: 4 field(s), expected 3"),
    ],
)
def test_existing_out_survives_a_bad_in(example, tmp_path, cell, message):
    bad = tmp_path / "bad.csv"
    bad.write_text(f"t,road_front,road_rear\n0,0,0\n0.001,{cell},0\n0.002,0,0\n")
    out = tmp_path / "out.csv"
    out.write_text("earlier results\n")
    result = _run(example["exe"]["strict"], bad, out)
    assert result.returncode == 2, result.stderr
    assert message in result.stderr and "bad.csv" in result.stderr, result.stderr
    assert out.read_text() == "earlier results\n"
    _no_temporary_left(tmp_path)


def test_non_uniform_time_is_refused_naming_the_line(example, tmp_path):
    bad = tmp_path / "jitter.csv"
    bad.write_text("t,road_front,road_rear\n0,0,0\n0.001,0,0\n0.002,0,0\n0.0035,0,0\n0.0045,0,0\n")
    result = _run(example["exe"]["strict"], bad, tmp_path / "out.csv")
    assert result.returncode == 2
    assert "line 5: time step 0.0015" in result.stderr and "must be uniform" in result.stderr, (
        result.stderr
    )
    assert not (tmp_path / "out.csv").exists()


def test_rounded_but_uniform_time_is_accepted(example, tmp_path):
    """Times printed with 6 significant digits are uniform within the 1 % tolerance."""
    t = np.arange(0, 2001) * 1e-3 + 123.0
    path = tmp_path / "rounded.csv"
    path.write_text("t,road_front,road_rear\n" + "\n".join(f"{x:.6g},0,0" for x in t) + "\n")
    result = _run(example["exe"]["strict"], path, tmp_path / "out.csv")
    assert result.returncode == 0, result.stderr


@pytest.mark.parametrize("dt", ["1e-7", "1e-300", "4.9e-324"])
def test_dt_that_cannot_finish_is_refused_quickly(example, tmp_path, dt):
    start = time.perf_counter()
    result = _run(example["exe"]["strict"], example["good"], tmp_path / "out.csv", dt, timeout=20)
    assert time.perf_counter() - start < 5
    assert result.returncode == 2, result.stderr
    assert "at most 10000000 (MAX_STEPS)" in result.stderr, result.stderr
    assert not (tmp_path / "out.csv").exists()


@pytest.mark.parametrize("dt", ["0", "-1", "nan", "inf", "0x1p-3", ""])
def test_dt_must_be_a_finite_positive_decimal(example, tmp_path, dt):
    result = _run(example["exe"]["strict"], example["good"], tmp_path / "out.csv", dt)
    assert result.returncode == 2 and "DT: expected a positive step" in result.stderr, result.stderr


def test_out_that_is_not_a_regular_file_is_refused_and_kept(example, tmp_path):
    folder = tmp_path / "a_folder"
    folder.mkdir()
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    for target in (folder, fifo):
        result = _run(example["exe"]["strict"], example["good"], target, timeout=20)
        assert result.returncode == 2 and "not a regular file" in result.stderr, result.stderr
        assert target.exists()
    _no_temporary_left(tmp_path)


@pytest.mark.skipif(os.geteuid() == 0, reason="root may write a read-only file")
def test_read_only_out_is_refused_and_kept(example, tmp_path):
    out = tmp_path / "locked.csv"
    out.write_text("keep me\n")
    out.chmod(0o444)
    result = _run(example["exe"]["strict"], example["good"], out)
    assert result.returncode == 2 and "cannot write output file" in result.stderr, result.stderr
    assert out.read_text() == "keep me\n"


def test_unwritable_folder_leaves_nothing(example, tmp_path):
    result = _run(example["exe"]["strict"], example["good"], tmp_path / "missing" / "out.csv")
    assert result.returncode == 2 and "cannot write output file" in result.stderr, result.stderr
    assert not (tmp_path / "missing").exists()


def test_diverging_run_stops_at_the_first_non_finite_state(example, tmp_path):
    t = np.round(np.arange(0.0, 1.0 + 5e-4, 1e-3), 12)
    road = np.where(t > 0.1, 1e308, 0.0)
    src = _csv(tmp_path / "huge.csv", t, road, road)
    out = tmp_path / "out.csv"
    result = _run(example["exe"]["strict"], src, out)
    assert result.returncode == 1, result.stderr
    assert "the run diverged:" in result.stderr and "is not finite at t = 0.101" in result.stderr, (
        result.stderr
    )
    rows = out.read_text().splitlines()[1:]
    assert 100 <= len(rows) < len(t)
    assert all("nan" not in r and "inf" not in r for r in rows)
    _no_temporary_left(tmp_path)


def test_sanitizers_clean_on_the_refusals(example, tmp_path):
    exe = example["exe"]["asan"]
    src = tmp_path / "in.csv"
    shutil.copy(example["good"], src)
    bad = tmp_path / "bad.csv"
    bad.write_text("t,road_front,road_rear\n0,0,0\n0.001,0x10,0\n")
    out = tmp_path / "out.csv"
    out.write_text("keep\n")
    cases = [
        ((src, tmp_path / "ok.csv"), 0),
        ((src, src), 2),
        ((bad, out), 2),
        ((src, out, "1e-300"), 2),
        ((src, tmp_path / "ok_dt.csv", "0.004"), 0),
    ]
    for args, code in cases:
        result = _run(exe, *args, timeout=120)
        assert result.returncode == code, (args, result.stderr)
        assert "Sanitizer" not in result.stderr and "runtime error" not in result.stderr, (
            result.stderr
        )
    assert out.read_text() == "keep\n" and src.read_bytes() == example["good"].read_bytes()
    _no_temporary_left(tmp_path)
