"""Tests of the shared recording format (docs/conventions.md §2) on hand-made and real files."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from halfcar_opt.engine.recording import Recording, parse_map, parse_window, read_recording
from halfcar_opt.errors import UserError

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


def _write(tmp_path: Path, text: str, name: str = "rec.csv") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def test_save_and_read_round_trip(tmp_path: Path) -> None:
    t = np.arange(50) * 0.01
    rec = Recording(
        t=t,
        channels={"body_acc": np.sin(t), "defl_front": t**2},
        source="x",
        units={"body_acc": "m/s^2"},
    )
    rec.save(tmp_path / "r.csv")
    back = read_recording(tmp_path / "r.csv")
    assert list(back.channels) == ["body_acc", "defl_front"]
    np.testing.assert_allclose(back.channels["body_acc"], np.sin(t), rtol=1e-9)
    assert back.fs == pytest.approx(100.0)
    assert back.dt == pytest.approx(0.01)
    # units in the header where known (docs/results.md), read back
    assert (tmp_path / "r.csv").read_text().splitlines()[0] == "t [s],body_acc [m/s^2],defl_front"
    assert back.units == {"t": "s", "body_acc": "m/s^2"}


def test_fs_without_time_column_and_rename(tmp_path: Path) -> None:
    path = _write(tmp_path, "V1,V2,\n1,2,\n3,4,\n5,6,\n")  # trailing empty column
    rec = read_recording(path, fs=10.0, rename=parse_map("V1=u,V2=y"))
    assert list(rec.channels) == ["u", "y"]
    np.testing.assert_allclose(rec.t, [0.0, 0.1, 0.2])
    np.testing.assert_allclose(rec.channels["y"], [2, 4, 6])
    with pytest.raises(UserError, match=r"give --fs HZ"):
        read_recording(path)
    with pytest.raises(UserError, match=r"disagrees"):
        read_recording(_write(tmp_path, "t,a\n0,1\n0.1,2\n0.2,3\n", "t.csv"), fs=20.0)


def test_missing_file_and_unknown_columns(tmp_path: Path) -> None:
    with pytest.raises(UserError, match="no such file"):
        read_recording(tmp_path / "nope.csv")
    path = _write(tmp_path, "t,a,b\n0,1,2\n1,2,3\n")
    with pytest.raises(UserError, match=r"cannot rename column\(s\) \['c'\].*\['t', 'a', 'b'\]"):
        read_recording(path, rename={"c": "d"})
    with pytest.raises(UserError, match=r"no column\(s\) \['z'\]; the file has \['a', 'b'\]"):
        read_recording(path, columns=["z"])
    assert list(read_recording(path, columns=["b"]).channels) == ["b"]


def test_empty_and_bad_samples_name_line_and_column(tmp_path: Path) -> None:
    path = _write(tmp_path, "t,a,b\n0,1,2\n1,,3\n2,3,4\n3,4,5\n")
    with pytest.raises(UserError, match=r"column 'a' has an empty sample at line 3"):
        read_recording(path)
    path = _write(tmp_path, "t,a\n0,1\n1,oops\n2,3\n", "bad.csv")
    with pytest.raises(
        UserError, match=r"column 'a' has a non-numeric \('oops'\) sample at line 3"
    ):
        read_recording(path)


def test_sparse_metadata_column(tmp_path: Path) -> None:
    path = _write(tmp_path, "t,fs,a\n0,10,1\n0.1,,2\n0.2,,3\n0.3,,4\n")
    rec = read_recording(path)
    assert list(rec.channels) == ["a"] and rec.metadata == {"fs": 10.0}
    with pytest.raises(UserError, match=r"column 'fs' has an empty sample at line 3"):
        read_recording(path, columns=["fs"])


def test_time_must_increase_uniformly(tmp_path: Path) -> None:
    path = _write(tmp_path, "t,a\n0,1\n0.1,2\n0.1,3\n0.3,4\n")
    with pytest.raises(UserError, match=r"does not increase at line 4"):
        read_recording(path)
    rows = "".join(f"{0.01 * i:.3f},{i}\n" for i in range(40) if i != 17)  # one sample lost
    with pytest.raises(
        UserError,
        match=r"not uniformly sampled: at line 19 the step is 0.02 s.*usual step is 0.01 s",
    ):
        read_recording(_write(tmp_path, "t,a\n" + rows, "gap.csv"))
    # rounding to the printed precision is not an error
    rows = "".join(f"{i / 3.0:.3f},{i}\n" for i in range(200))
    assert read_recording(_write(tmp_path, "t,a\n" + rows, "round.csv")).fs == pytest.approx(
        3.0, rel=1e-4
    )


def test_jittered_time_stamps_are_accepted_within_the_tolerance(tmp_path: Path) -> None:
    """A logger's 24 ns jitter on a 1 ms grid is accepted (and regridded, with the deviation
    reported); jitter above 1e-3 dt is refused."""
    rng = np.random.default_rng(0)
    n = 2000
    jitter = rng.uniform(-24e-9, 24e-9, n)
    jitter[777] = 24e-9
    rows = "".join(f"{1e-3 * i + jitter[i]:.12f},{np.sin(i / 50)}\n" for i in range(n))
    rec = read_recording(_write(tmp_path, "t,a\n" + rows, "jitter.csv"))
    g = rec.time_grid
    assert g["regridded"] and g["tolerance_s"] == pytest.approx(1e-6)
    assert 20e-9 < g["max_deviation_s"] < 26e-9  # the largest jitter, about the fitted grid
    assert np.ptp(np.diff(rec.t)) < 1e-15 and rec.dt == pytest.approx(
        1e-3, rel=1e-7
    )  # the grid replaces it
    rows = "".join(f"{1e-3 * i + (3e-6 if i == 500 else 0.0):.12f},{i}\n" for i in range(n))
    with pytest.raises(UserError, match=r"line 502 .*tolerance 1e-06 s"):
        read_recording(_write(tmp_path, "t,a\n" + rows, "late.csv"))
    # a rounded, uniform column is not regridded (its values are kept as read)
    rows = "".join(f"{i / 3.0:.3f},{i}\n" for i in range(200))
    rec = read_recording(_write(tmp_path, "t,a\n" + rows, "round.csv"))
    assert not rec.time_grid["regridded"] and rec.t[1] == 0.333


def test_window_and_parsers() -> None:
    rec = Recording(t=np.arange(11) * 0.1, channels={"a": np.arange(11.0)}, source="r.csv")
    w = rec.window(0.2, 0.5)
    np.testing.assert_allclose(w.channels["a"], [2, 3, 4, 5])
    with pytest.raises(UserError, match=r"outside the record, which spans 0:1 s"):
        rec.window(0.5, 3.0)
    assert parse_window("2.5:10") == (2.5, 10.0)
    for bad in ("2.5", "a:b", "3:1"):
        with pytest.raises(UserError):
            parse_window(bad)
    for bad in ("V1", "V1=", "=u", "V1=u,V1=y"):
        with pytest.raises(UserError):
            parse_map(bad)


@pytest.mark.skipif(not DATA.is_dir(), reason="shared data not present")
def test_real_files() -> None:
    mr = read_recording(DATA / "mr_damper_dyke" / "ranran_50_converted.csv")
    assert list(mr.channels) == ["A", "D", "Y", "V", "F"]
    assert mr.metadata == {"fs": 3004.8}
    assert mr.fs == pytest.approx(3004.8, rel=1e-5)
    sb = read_recording(DATA / "silverbox" / "Schroeder80mV.csv", fs=1e7 / 2**14)
    assert list(sb.channels) == ["V1", "V2"] and sb.t.size == 131072
    assert set(sb.metadata) == {"Ovld1", "Ovld2"}
