"""Measurement formats: the same recording as CSV, Parquet, MATLAB v5 / v7.3 and MDF4 gives the same
``fit model`` result to 1e-10; a two-rate MDF4 file is resampled onto the fastest grid and says so;
units are kept; every format gives clear errors.  The files are written here (tmp_path)."""

from __future__ import annotations

import argparse
import json
import warnings
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from halfcar_opt.commands import fit
from halfcar_opt.engine.excitation import SampledExcitation
from halfcar_opt.engine.formats import split_unit
from halfcar_opt.engine.integrators import Simulator
from halfcar_opt.engine.model import load_model
from halfcar_opt.engine.recording import read_recording
from halfcar_opt.engine.system import ClosedLoop
from halfcar_opt.errors import UserError

pa = pytest.importorskip("pyarrow")
pq = pytest.importorskip("pyarrow.parquet")
h5py = pytest.importorskip("h5py")
asammdf = pytest.importorskip("asammdf")
scipy_io = pytest.importorskip("scipy.io")

FS = 2000.0


def _record(n: int = 1000, seed: int = 3) -> dict[str, np.ndarray]:
    """The oscillator spec (defaults) driven by a smooth random input, output with noise: t [s], u, y [V]."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        m = load_model("oscillator")
    rng = np.random.default_rng(seed)
    t = np.arange(n) / FS
    u = np.convolve(rng.normal(size=n + 20), np.ones(20) / 20, mode="valid")[:n]
    y = (
        Simulator(ClosedLoop(m, None), SampledExcitation(m, t, {"u": u}), t, "cvodes")
        .run(m.params())
        .channel("y")
    )
    return {"t": t, "u": u, "y": y + 1e-4 * np.max(np.abs(y)) * rng.normal(size=n)}


def write_csv(path: Path, data: dict[str, np.ndarray]) -> None:
    pd.DataFrame(data).to_csv(path, index=False, float_format="%.17g")


def write_parquet(path: Path, data: dict[str, np.ndarray], units: dict[str, str]) -> None:
    fields = [
        pa.field(k, pa.float64(), metadata={"unit": units[k]} if k in units else None) for k in data
    ]
    pq.write_table(pa.table(list(data.values()), schema=pa.schema(fields)), path)


def write_mat73(path: Path, data: dict[str, np.ndarray]) -> None:
    """MATLAB v7.3 as MATLAB writes it: an HDF5 file with a 512-byte header block, column vectors."""
    with h5py.File(path, "w", userblock_size=512) as f:
        for k, v in data.items():
            f.create_dataset(
                k, data=v.reshape(1, -1)
            )  # MATLAB stores an n x 1 vector as 1 x n in HDF5
    with open(path, "r+b") as f:
        f.write(
            b"MATLAB 7.3 MAT-file, written by halfcar_opt tests".ljust(116)
            + b"\0" * 8
            + b"\x00\x02IM"
        )


def write_mdf(
    path: Path, groups: list[tuple[np.ndarray, dict[str, np.ndarray]]], units: dict[str, str]
) -> None:
    """MDF4 with one channel group (own time base) per entry of ``groups``."""
    mdf = asammdf.MDF(version="4.10")
    for t, channels in groups:
        mdf.append(
            [asammdf.Signal(v, t, name=k, unit=units.get(k, "")) for k, v in channels.items()]
        )
    mdf.save(path, overwrite=True)
    mdf.close()


def _run(argv: list[str]) -> int:
    parser = argparse.ArgumentParser()
    fit.register(parser.add_subparsers())
    args = parser.parse_args(argv)
    return args.func(args)


def _fit(path: Path, tmp_path: Path, *extra: str) -> dict:
    out = tmp_path / f"{path.name}.json"
    assert (
        _run(
            [
                "fit",
                "model",
                str(path),
                "--spec",
                "oscillator",
                "--free",
                "c,k",
                "--json",
                str(out),
                *extra,
            ]
        )
        == 0
    )
    return json.loads(out.read_text())


def test_every_format_gives_the_same_fit(tmp_path, capsys):
    data = _record()
    units = {"t": "s", "u": "V", "y": "V"}
    files = {
        "csv": tmp_path / "rec.csv",
        "parquet": tmp_path / "rec.parquet",
        "mat5": tmp_path / "rec5.mat",
        "mat73": tmp_path / "rec73.mat",
        "mdf4": tmp_path / "rec.mf4",
    }
    write_csv(files["csv"], data)
    write_parquet(files["parquet"], data, units)
    scipy_io.savemat(files["mat5"], {k: v.reshape(-1, 1) for k, v in data.items()})
    write_mat73(files["mat73"], data)
    write_mdf(files["mdf4"], [(data["t"], {"u": data["u"], "y": data["y"]})], units)
    with pytest.raises(NotImplementedError):  # the v7.3 file is the HDF5 kind scipy cannot read
        scipy_io.loadmat(files["mat73"])

    recs = {k: read_recording(p) for k, p in files.items()}
    for k, rec in recs.items():
        np.testing.assert_array_equal(rec.t, data["t"], err_msg=k)
        np.testing.assert_array_equal(rec.channels["y"], data["y"], err_msg=k)
    assert recs["parquet"].units == units and recs["mdf4"].units == {"u": "V", "y": "V"}

    results = {k: _fit(p, tmp_path) for k, p in files.items()}
    ref = results["csv"]["parameters"]
    assert (
        abs(ref["k"]["value"] / 1.019 - 1) < 1e-3 and ref["k"]["stderr"] > 0
    )  # the truth, recovered
    for k, res in results.items():
        for name in ("c", "k"):
            got, want = res["parameters"][name]["value"], ref[name]["value"]
            assert abs(got - want) <= 1e-10 * abs(want), (k, name, got, want)
    assert "note:" not in capsys.readouterr().out  # one time base: nothing resampled


def test_two_rate_mdf4_is_resampled_onto_the_fastest_grid_and_says_so(tmp_path, capsys):
    data = _record()
    slow = data["t"][::4]  # the input logged at 500 Hz, the output at 2000 Hz
    path = tmp_path / "two_rate.mf4"
    write_mdf(
        path, [(slow, {"u": data["u"][::4]}), (data["t"], {"y": data["y"]})], {"u": "V", "y": "V"}
    )
    rec = read_recording(path)
    keep = data["t"] <= slow[-1] + 1e-12
    np.testing.assert_array_equal(rec.t, data["t"][keep])
    np.testing.assert_array_equal(rec.channels["y"], data["y"][keep])
    np.testing.assert_allclose(
        rec.channels["u"], np.interp(rec.t, slow, data["u"][::4]), rtol=0, atol=0
    )
    assert len(rec.notes) == 1
    note = rec.notes[0]
    assert "resampled u (500 Hz) onto the fastest grid (2000 Hz) by linear interpolation" in note
    _fit(path, tmp_path)
    assert "note: " in capsys.readouterr().out


def test_map_renames_channels_of_every_format(tmp_path):
    data = _record(200)
    other = {"time": data["t"], "force_in": data["u"], "pos": data["y"]}
    path = tmp_path / "named.parquet"
    write_parquet(path, other, {})
    rec = read_recording(path, rename={"time": "t", "force_in": "u", "pos": "y"})
    assert list(rec.channels) == ["u", "y"]
    with pytest.raises(UserError, match=r"cannot rename column\(s\) \['nope'\]"):
        read_recording(path, rename={"nope": "u"})


def test_unit_headers_are_read_with_or_without_units(tmp_path):
    assert split_unit("body_acc [m/s^2]") == ("body_acc", "m/s^2")
    assert split_unit("body_acc") == ("body_acc", "")
    assert split_unit(" t [s] ") == ("t", "s")
    path = tmp_path / "units.csv"
    path.write_text("t [s],u [N],y\n0,1,2\n0.005,1,2\n0.01,1,2\n")
    rec = read_recording(path)
    assert list(rec.channels) == ["u", "y"] and rec.units == {"t": "s", "u": "N"}


def test_clear_errors_for_every_format(tmp_path):
    data = _record(50)
    bad = dict(data)
    bad["y"] = data["y"].copy()
    bad["y"][7] = np.nan
    write_parquet(tmp_path / "nan.parquet", bad, {})
    with pytest.raises(
        UserError, match=r"nan.parquet: channel 'y' has a non-finite value \(nan\) at sample 7"
    ):
        read_recording(tmp_path / "nan.parquet")
    jitter = dict(data)
    jitter["t"] = data["t"].copy()
    jitter["t"][10] += 0.3 / FS
    scipy_io.savemat(tmp_path / "jitter.mat", jitter)
    with pytest.raises(
        UserError, match=r"jitter.mat: time 't' is not uniformly sampled: at sample 10"
    ):
        read_recording(tmp_path / "jitter.mat")
    scipy_io.savemat(tmp_path / "short.mat", {"t": data["t"], "u": data["u"][:-3]})
    with pytest.raises(UserError, match="different lengths"):
        read_recording(tmp_path / "short.mat")
    (tmp_path / "junk.mf4").write_bytes(b"not an MDF file")
    with pytest.raises(UserError, match=r"junk\.mf4: not a readable MDF file"):
        read_recording(tmp_path / "junk.mf4")
    (tmp_path / "junk.parquet").write_bytes(b"nope")
    with pytest.raises(UserError, match=r"junk\.parquet: not a readable Parquet file"):
        read_recording(tmp_path / "junk.parquet")
    write_mdf(tmp_path / "rec.mf4", [(data["t"], {"u": data["u"]})], {})
    with pytest.raises(UserError, match=r"no column\(s\) \['y'\]"):
        read_recording(tmp_path / "rec.mf4", columns=["u", "y"])
    with pytest.raises(UserError, match=r"rec\.parquet: no such file"):
        read_recording(tmp_path / "rec.parquet")


def test_fit_damper_reads_other_formats_with_map(tmp_path):
    """``fit damper`` bench data from MDF4 with German channel names mapped, equal to the CSV."""
    from halfcar_opt.fit.damper import load_bench

    t = np.arange(2000) / 1000.0
    v = 0.5 * np.sin(2 * np.pi * 1.5 * t)
    force = 2000.0 * v + 300.0 * v**3
    write_csv(tmp_path / "bench.csv", {"t": t, "v": v, "F": force})
    write_mdf(
        tmp_path / "bench.mf4",
        [(t, {"Geschw": v, "Kraft": force})],
        {"Geschw": "m/s", "Kraft": "N"},
    )
    ref = load_bench(tmp_path / "bench.csv")
    got = load_bench(tmp_path / "bench.mf4", rename={"Geschw": "v", "Kraft": "F"})
    np.testing.assert_array_equal(got.velocity, ref.velocity)
    np.testing.assert_array_equal(got.force, ref.force)
    np.testing.assert_array_equal(got.t, ref.t)


def test_simulate_road_file_in_other_formats_with_map(tmp_path):
    """``simulate --road FILE --map``: a measured road as MATLAB v5 with its own names = the CSV road."""
    from halfcar_opt.engine.roads import parse_road

    x = np.linspace(0.0, 20.0, 401)
    w = 0.02 * np.sin(0.7 * x) + 0.005 * np.cos(3.1 * x)
    pd.DataFrame({"x [m]": x, "w [m]": w}).to_csv(
        tmp_path / "road.csv", index=False, float_format="%.17g"
    )
    scipy_io.savemat(tmp_path / "road.mat", {"distance": x, "height": w})
    probe = np.linspace(-1.0, 21.0, 997)
    ref = parse_road(str(tmp_path / "road.csv")).height(probe)
    np.testing.assert_array_equal(
        parse_road(str(tmp_path / "road.mat"), rename="distance=x,height=w").height(probe), ref
    )
    with pytest.raises(UserError, match=r"cannot rename column\(s\) \['dist'\]"):
        parse_road(str(tmp_path / "road.mat"), rename="dist=x")
    with pytest.raises(UserError, match="is not a file"):
        parse_road("bump", rename="a=x")


def test_a_unit_that_differs_from_the_spec_is_reported(tmp_path, capsys):
    data = _record(400)
    write_mdf(
        tmp_path / "mV.mf4",
        [(data["t"], {"u": data["u"], "y": 1e3 * data["y"]})],
        {"u": "V", "y": "mV"},
    )
    rec = read_recording(tmp_path / "mV.mf4")
    assert rec.unit_warnings({"y": "V", "u": "V"}) == [
        f"{tmp_path / 'mV.mf4'}: channel 'y' is in [mV] in the file, but the model expects [V]; the values are "
        "used as they are (convert them, or check the channel map)"
    ]
    assert rec.unit_warnings({"y": "mV", "u": " V"}) == []
    capsys.readouterr()
    _fit(tmp_path / "mV.mf4", tmp_path)
    assert "warning: " + rec.unit_warnings({"y": "V"})[0] in capsys.readouterr().out


def test_simulate_inputs_from_a_recording(tmp_path, capsys):
    """``simulate --inputs REC --map``: the model driven by recorded inputs equals the engine's run on them."""
    from halfcar_opt import cli
    from halfcar_opt.engine.dampers import load_law

    t = np.arange(1501) * 1e-3
    road = 0.02 * np.exp(-(((t - 0.5) / 0.05) ** 2))
    write_parquet(tmp_path / "rig.parquet", {"t": t, "actuator": road}, {"t": "s", "actuator": "m"})
    out = tmp_path / "run.csv"
    assert (
        cli.main(
            [
                "simulate",
                "--spec",
                "quartercar",
                "--damper",
                "linear",
                "--inputs",
                str(tmp_path / "rig.parquet"),
                "--map",
                "actuator=road",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    assert "quartercar: inputs " in capsys.readouterr().out
    got = read_recording(out)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        m = load_model("quartercar")
    grid = t  # the recording's time base
    ref = (
        Simulator(
            ClosedLoop(m, load_law("linear")),
            SampledExcitation(m, t, {"road": road}),
            grid,
            "cvodes",
        )
        .run(m.params(), x0=m.rest_state(m.params(), np.array([road[0]])))
        .frame()
    )
    np.testing.assert_allclose(got.t, grid, atol=1e-12)
    np.testing.assert_allclose(got.channels["body_acc"], ref["body_acc"], rtol=1e-8, atol=1e-9)
    for argv, message in (([], "needs input(s) ['road']"),):
        assert (
            cli.main(
                [
                    "simulate",
                    "--spec",
                    "quartercar",
                    "--inputs",
                    str(tmp_path / "rig.parquet"),
                    *argv,
                ]
            )
            == 2
        )
        assert message in capsys.readouterr().err
