"""Fuzz: mutated recordings through the CSV readers and the commands that read them.

Mutations: NaN/inf/1e300/empty/text cells, duplicate or renamed headers, missing columns,
non-uniform, jittered or decreasing time, a UTF-8 byte-order mark, binary junk, truncated and empty
files. Property: no traceback (only :class:`UserError`), exit code 0 or 2, no case beyond its time
budget. Quick by default (well under 60 s); ``HALFCAR_FUZZ_LONG=1`` runs the long mode (more cases,
``diagnose`` end to end as well). Figures and the commands: docs/fuzz_recordings.md.
"""

from __future__ import annotations

import os
import signal
import tempfile
from collections import Counter
from collections.abc import Callable, Iterator
from contextlib import contextmanager, suppress
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from halfcar_opt.cli import main
from halfcar_opt.errors import UserError

LONG = os.environ.get("HALFCAR_FUZZ_LONG") == "1"
#: Cases per test (quick / long mode).
READER_CASES = 1500 if LONG else 120
COMMAND_CASES = 400 if LONG else 25
#: Wall-clock budget per case [s]: a reader, a quick command, diagnose end to end.
READER_BUDGET, COMMAND_BUDGET, DIAGNOSE_BUDGET = 10.0, 60.0, 300.0

FUZZ = settings(
    max_examples=READER_CASES,
    deadline=None,
    database=None,
    derandomize=not LONG,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)


#: Outcomes per test (printed with ``pytest -s``; the figures in docs/fuzz_recordings.md).
OUTCOMES: Counter[str] = Counter()


class Hang(Exception):
    """A case ran past its budget."""


@contextmanager
def budget(seconds: float) -> Iterator[None]:
    """Raise :class:`Hang` if the block runs longer than ``seconds`` (SIGALRM, main thread)."""

    def on_alarm(signum: int, frame: object) -> None:
        raise Hang(f"case ran past its budget of {seconds:g} s")

    previous = signal.signal(signal.SIGALRM, on_alarm)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


# -- base records -------------------------------------------------------------------------------


def _rig_rows(n: int) -> list[list[str]]:
    t = np.arange(n) / 200.0
    road = 0.01 * np.sin(2 * np.pi * 1.3 * t)
    return [["t", "road_front", "road_rear", "body_acc", "pitch_acc"]] + [
        [f"{a:.6g}", f"{b:.6g}", f"{b:.6g}", f"{0.1 * b:.6g}", f"{0.05 * b:.6g}"]
        for a, b in zip(t, road, strict=True)
    ]


def _bench_rows(n: int) -> list[list[str]]:
    t = np.arange(n) / 100.0
    v = 0.5 * np.sin(2 * np.pi * 1.0 * t)
    return [["t", "v", "F"]] + [
        [f"{a:.6g}", f"{b:.6g}", f"{2400 * b:.6g}"] for a, b in zip(t, v, strict=True)
    ]


def _road_rows(n: int) -> list[list[str]]:
    x = np.arange(n) * 0.5
    return [["x", "w"]] + [[f"{a:g}", f"{0.01 * np.sin(a):.6g}"] for a in x]


BASES: dict[str, Callable[[int], list[list[str]]]] = {
    "rig": _rig_rows,
    "bench": _bench_rows,
    "road": _road_rows,
}

CELLS = st.sampled_from(
    [
        "nan",
        "NaN",
        "inf",
        "-inf",
        "1e300",
        "-1e300",
        "1e150",
        "",
        " ",
        "abc",
        "0x10",
        "1,5",
        "1e-320",
        "--1",
        "\x00",
        "1e308",
        "9" * 400,
    ]
)


@st.composite
def mutated(draw: st.DrawFn, kind: str, rows_max: int = 120, rows_min: int = 0) -> bytes:
    """A base record of ``kind`` (``rows_min``..``rows_max`` rows) with a few random mutations,
    as file bytes."""
    rows = [list(r) for r in BASES[kind](draw(st.integers(rows_min, rows_max)))]
    for _ in range(draw(st.integers(0, 3))):
        op = draw(
            st.sampled_from(
                [
                    "cell",
                    "dup_header",
                    "drop_column",
                    "rename",
                    "jitter_time",
                    "decrease_time",
                    "repeat_row",
                    "ragged",
                    "scale",
                ]
            )
        )
        header, body = rows[0], rows[1:]
        if op == "cell" and body:
            r = draw(st.integers(0, len(body) - 1))
            c = draw(st.integers(0, len(body[r]) - 1))
            body[r][c] = draw(CELLS)
        elif op == "dup_header" and header:
            c = draw(st.integers(0, len(header) - 1))
            header.append(header[c])
            for row in body:
                row.append(row[c] if c < len(row) else "")
        elif op == "drop_column" and len(header) > 1:
            c = draw(st.integers(0, len(header) - 1))
            for row in rows:
                if c < len(row):
                    del row[c]
        elif op == "rename" and header:
            header[draw(st.integers(0, len(header) - 1))] = draw(
                st.sampled_from(["", "t", "x", "v", "F", "w", "road_front", "tíme", "a b"])
            )
        elif op == "jitter_time" and len(body) > 2:
            r = draw(st.integers(1, len(body) - 1))
            shift = draw(st.floats(-0.01, 0.01))
            with suppress(ValueError, IndexError):
                body[r][0] = f"{float(body[r][0]) + shift:.9g}"
        elif op == "decrease_time" and len(body) > 2:
            r = draw(st.integers(1, len(body) - 1))
            body[r][0], body[r - 1][0] = body[r - 1][0], body[r][0]
        elif op == "repeat_row" and body:
            r = draw(st.integers(0, len(body) - 1))
            body.insert(r, list(body[r]))
        elif op == "ragged" and body:
            r = draw(st.integers(0, len(body) - 1))
            body[r] = body[r][: draw(st.integers(0, len(body[r])))] + ["1"] * draw(
                st.integers(0, 2)
            )
        elif op == "scale" and body:
            factor = draw(st.sampled_from([1e150, 1e-300, -1.0, 0.0]))
            c = draw(st.integers(0, len(header) - 1))
            for row in body:
                if c < len(row):
                    with suppress(ValueError):
                        row[c] = f"{float(row[c]) * factor:.6g}"
    data = ("\n".join(",".join(r) for r in rows) + "\n").encode()
    wrap = draw(st.sampled_from(["none", "none", "bom", "junk", "truncate", "empty", "crlf"]))
    if wrap == "bom":
        data = b"\xef\xbb\xbf" + data
    elif wrap == "junk":
        at = draw(st.integers(0, len(data)))
        data = data[:at] + draw(st.binary(min_size=1, max_size=64)) + data[at:]
    elif wrap == "truncate":
        data = data[: draw(st.integers(0, len(data)))]
    elif wrap == "empty":
        data = b""
    elif wrap == "crlf":
        data = data.replace(b"\n", b"\r\n")
    return data


def _write(data: bytes, folder: str) -> Path:
    path = Path(folder) / "rec.csv"
    path.write_bytes(data)
    return path


# -- readers ------------------------------------------------------------------------------------


def _read(kind: str, path: Path) -> None:
    from halfcar_opt.engine.recording import read_recording
    from halfcar_opt.engine.roads import CsvRoad
    from halfcar_opt.fit.damper import load_bench

    if kind == "rig":
        rec = read_recording(path)
        assert all(np.all(np.isfinite(v)) for v in rec.channels.values())
        assert np.all(np.diff(rec.t) > 0)
    elif kind == "bench":
        bench = load_bench(path)
        assert np.all(np.isfinite(bench.velocity)) and np.all(np.isfinite(bench.force))
    else:
        road = CsvRoad(path)
        assert np.all(np.isfinite(road.w)) and np.all(np.diff(road.x) > 0)


@pytest.mark.parametrize("kind", list(BASES))
def test_readers_accept_or_refuse_cleanly(kind: str) -> None:
    """Every mutated file is read into finite, increasing data, or refused with a UserError."""
    with tempfile.TemporaryDirectory() as folder:

        @FUZZ
        @given(data=mutated(kind))
        def case(data: bytes) -> None:
            path = _write(data, folder)
            with budget(READER_BUDGET):
                try:
                    _read(kind, path)
                    OUTCOMES[f"reader {kind}: read"] += 1
                except UserError as exc:
                    assert str(exc).strip() and "\n" not in str(exc).strip()
                    OUTCOMES[f"reader {kind}: refused"] += 1

        case()
        print(dict(OUTCOMES))


# -- commands -----------------------------------------------------------------------------------


def _argv(kind: str, path: Path, out: Path) -> list[str]:
    if kind == "bench":
        return [
            "fit",
            "damper",
            str(path),
            "--order",
            "3",
            "--no-dynamic",
            "--out-law",
            str(out / "law.toml"),
            "--overwrite",
        ]
    if kind == "road":
        return [
            "simulate",
            "--road",
            str(path),
            "--duration",
            "0.3",
            "--integrator",
            "rk4",
            "--out",
            str(out / "run.csv"),
            "--overwrite",
        ]
    return [
        "fit",
        "model",
        str(path),
        "--spec",
        "halfcar",
        "--free",
        "k",
        "--max-iter",
        "3",
        "--json",
        str(out / "fit.json"),
        "--overwrite",
    ]


def _check_outputs_finite(out: Path) -> None:
    """A law written is finite (coefficients, table); a channel CSV has only finite cells."""
    import tomllib

    import pandas as pd

    law = out / "law.toml"
    if law.exists():
        damper = tomllib.loads(law.read_text())["damper"]
        numbers = [
            *damper.get("coefficients", []),
            *damper.get("velocity", []),
            *damper.get("force", []),
            *damper.get("velocity_range", []),
        ]
        numbers += [damper["c"]] if "c" in damper else []
        assert numbers and np.all(np.isfinite(numbers)), damper
    run = out / "run.csv"
    if run.exists():
        assert np.all(np.isfinite(pd.read_csv(run).to_numpy(dtype=float)))


@pytest.mark.parametrize("kind", list(BASES))
def test_commands_exit_0_or_2_without_traceback(kind: str, capsys: pytest.CaptureFixture) -> None:
    """The command reading each mutated file exits 0 or 2; an exit 0 wrote finite outputs."""
    with tempfile.TemporaryDirectory() as folder:
        out = Path(folder) / "out"
        out.mkdir()

        @settings(FUZZ, max_examples=COMMAND_CASES)
        @given(data=mutated(kind))
        def case(data: bytes) -> None:
            for old in out.iterdir():
                old.unlink()
            path = _write(data, folder)
            with budget(COMMAND_BUDGET):
                code = main(_argv(kind, path, out))
            err = capsys.readouterr().err
            assert code in (0, 2), err
            assert "Traceback" not in err
            if code == 2:
                assert err.startswith("error: ")
            else:
                _check_outputs_finite(out)
            OUTCOMES[f"command {kind}: exit {code}"] += 1

        case()
        print(dict(OUTCOMES))


@pytest.mark.skipif(not LONG, reason="long mode only (HALFCAR_FUZZ_LONG=1): ~15 s per case")
def test_diagnose_exits_0_or_2_without_traceback(capsys: pytest.CaptureFixture) -> None:
    with tempfile.TemporaryDirectory() as folder:

        @settings(FUZZ, max_examples=40)
        @given(data=mutated("rig", rows_max=500, rows_min=300))
        def case(data: bytes) -> None:
            path = _write(data, folder)
            with budget(DIAGNOSE_BUDGET):
                code = main(
                    ["diagnose", str(path), "--spec", "halfcar", "--effects", "coulomb_friction"]
                )
            err = capsys.readouterr().err
            assert code in (0, 2), err
            assert "Traceback" not in err
            OUTCOMES[f"diagnose: exit {code}"] += 1

        case()
        print(dict(OUTCOMES))
