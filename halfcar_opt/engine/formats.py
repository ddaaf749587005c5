"""Measurement file formats of recordings: Parquet, MATLAB ``.mat`` (v5 and v7.3) and ASAM MDF4.

:func:`halfcar_opt.engine.recording.read_recording` reads CSV itself and hands every other file to
:func:`read_table`, which picks the reader by extension (:data:`SUFFIXES`) and returns the same
thing for every format: a table of float columns (``t`` first when the file has a time base), the
units the file carries, and notes on what was done to the data (resampling).

* **Parquet** (pyarrow): one table, one column per channel; a field's metadata key ``unit`` or a
  column name ``name [unit]`` gives its unit.
* **MATLAB** (scipy.io for v5/v7, h5py for v7.3 = HDF5): one numeric vector per channel at the top
  level (``t`` for time); other variables (structs, text, matrices) are ignored.  No units.
* **MDF4** (asammdf): channels with their own time bases (channel groups) and units.  When the
  groups' time bases differ, every channel is **linearly interpolated** (``numpy.interp``) onto the
  time base of the fastest group, cut to the span all groups cover; the note says which channels,
  from which rate, onto which grid.

Headers ``name [unit]`` (written by :func:`halfcar_opt.results.join_unit`) are split into name and
unit for every format, CSV included (docs/results.md).  Every problem is a :class:`UserError` naming the file, the
channel and what was expected.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from halfcar_opt.errors import UserError

if TYPE_CHECKING:
    import pandas as pd

#: Extension -> format name; ``read_recording`` reads ``.csv`` and anything not listed as CSV.
SUFFIXES = {
    ".parquet": "Parquet",
    ".pq": "Parquet",
    ".mat": "MATLAB",
    ".mf4": "MDF4",
    ".mdf": "MDF4",
}
#: Relative tolerance on a uniform time base (as recording.TIME_RTOL) plus rounding of ``t``.
TIME_RTOL = 1e-6
_UNIT = re.compile(r"^\s*(.*?)\s*\[([^\[\]]*)\]\s*$")


@dataclass
class Table:
    """Float columns (``t`` first if the file has a time base), their units and notes."""

    frame: pd.DataFrame
    units: dict[str, str] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)


def split_unit(header: str) -> tuple[str, str]:
    """``"body_acc [m/s^2]"`` -> ``("body_acc", "m/s^2")``; a header without ``[unit]`` -> ``(header, "")``."""
    m = _UNIT.match(str(header))
    return (m.group(1), m.group(2).strip()) if m and m.group(1) else (str(header).strip(), "")


def is_other_format(path: str | Path) -> bool:
    """True when ``path`` names a Parquet, MATLAB or MDF4 file (by extension)."""
    return Path(path).suffix.lower() in SUFFIXES


def _table(
    path: str,
    columns: dict[str, np.ndarray],
    units: dict[str, str],
    notes: list[str] | None = None,
    what: str = "sample",
) -> Table:
    """Validate numeric, finite, equally long columns; ``t`` strictly increasing and uniform."""
    import pandas as pd  # lazy: about 0.4 s of every command's start-up

    names: dict[str, str] = {}
    clean: dict[str, np.ndarray] = {}
    out_units: dict[str, str] = {}
    for raw_name, values in columns.items():
        name, unit = split_unit(raw_name)
        if name in names:
            raise UserError(
                f"{path}: channel {name!r} occurs twice ({names[name]!r} and {raw_name!r})"
            )
        names[name] = raw_name
        arr = np.asarray(values)
        if arr.dtype.kind not in "biuf":
            raise UserError(
                f"{path}: channel {name!r} is not numeric (type {arr.dtype}); expected numbers"
            )
        arr = arr.astype(float)
        bad = np.flatnonzero(~np.isfinite(arr))
        if bad.size:
            raise UserError(
                f"{path}: channel {name!r} has a non-finite value ({arr[bad[0]]}) at {what} "
                f"{int(bad[0])} ({bad.size} such samples); expected finite numbers"
            )
        clean[name] = arr
        if units.get(raw_name) or unit:
            out_units[name] = units.get(raw_name) or unit
    lengths = {n: a.size for n, a in clean.items()}
    if len(set(lengths.values())) > 1:
        raise UserError(
            f"{path}: channels have different lengths {lengths}; expected one sample count "
            "(a multi-rate recording needs a format with time bases per channel, e.g. MDF4)"
        )
    if "t" in clean:
        _check_uniform(path, clean["t"], what)
        clean = {"t": clean["t"], **{n: a for n, a in clean.items() if n != "t"}}
    return Table(pd.DataFrame(clean), out_units, notes or [])


def _check_uniform(path: str, t: np.ndarray, what: str, channel: str = "t") -> None:
    """UserError unless ``t`` [s] increases strictly and uniformly (tolerance 1e-6 dt + rounding)."""
    if t.size < 2:
        raise UserError(f"{path}: {channel!r} has {t.size} sample(s); at least two are needed")
    steps = np.diff(t)
    bad = np.flatnonzero(~(steps > 0))
    if bad.size:
        i = int(bad[0]) + 1
        raise UserError(
            f"{path}: time {channel!r} does not increase at {what} {i} (t = {t[i - 1]:g} then "
            f"{t[i]:g} s)"
        )
    dt = (t[-1] - t[0]) / (t.size - 1)
    tol = TIME_RTOL * dt + 8 * np.finfo(float).eps * float(np.max(np.abs(t)))
    off = np.flatnonzero(np.abs(t - (t[0] + dt * np.arange(t.size))) > tol)
    if off.size:
        i = int(off[0])
        raise UserError(
            f"{path}: time {channel!r} is not uniformly sampled: at {what} {i} t = {t[i]:.9g} s, "
            f"expected {t[0] + dt * i:.9g} s for dt = {dt:.6g} s (tolerance {tol:.3g} s)"
        )


def _parquet(path: str) -> Table:
    try:
        import pyarrow.parquet as pq
    except ImportError:
        raise UserError(
            f"{path}: reading Parquet needs pyarrow: pip install 'halfcar_opt[formats]'"
        ) from None
    try:
        table = pq.read_table(path)
    except Exception as exc:  # pyarrow raises several types for a damaged file
        raise UserError(f"{path}: not a readable Parquet file ({exc})") from None
    units = {}
    for f in table.schema:
        meta = f.metadata or {}
        if b"unit" in meta:
            units[f.name] = meta[b"unit"].decode("utf-8", "replace")
    return _table(path, {name: table.column(name).to_numpy() for name in table.column_names}, units)


def _mat(path: str) -> Table:
    import scipy.io

    try:
        data = scipy.io.loadmat(path, squeeze_me=True)
        variables = {k: v for k, v in data.items() if not k.startswith("__")}
        version = "v5"
    except NotImplementedError:  # MATLAB v7.3 files are HDF5
        variables, version = _mat73(path), "v7.3"
    except (ValueError, TypeError, OSError) as exc:
        raise UserError(f"{path}: not a readable MATLAB .mat file ({exc})") from None
    columns = {}
    for name, value in variables.items():
        arr = np.asarray(value)
        if (
            arr.dtype.kind in "biuf"
            and arr.size >= 2
            and arr.ndim >= 1
            and max(arr.shape) == arr.size
        ):
            columns[name] = arr.reshape(-1)
    if not columns:
        raise UserError(
            f"{path}: MATLAB {version} file has no numeric vector variables; expected one "
            f"vector per channel (and t) at the top level, found {sorted(variables)}"
        )
    return _table(path, columns, {})


def _mat73(path: str) -> dict[str, np.ndarray]:
    try:
        import h5py
    except ImportError:
        raise UserError(
            f"{path}: reading MATLAB v7.3 needs h5py: pip install 'halfcar_opt[formats]'"
        ) from None
    out = {}
    try:
        with h5py.File(path, "r") as f:
            for name, item in f.items():
                if isinstance(item, h5py.Dataset) and not name.startswith("#"):
                    out[name] = np.array(item)
    except OSError as exc:
        raise UserError(f"{path}: not a readable MATLAB v7.3 (HDF5) file ({exc})") from None
    return out


def _mdf(path: str) -> Table:
    try:
        from asammdf import MDF
    except ImportError:
        raise UserError(
            f"{path}: reading MDF4 needs asammdf: pip install 'halfcar_opt[formats]'"
        ) from None
    try:
        mdf = MDF(path)
    except Exception as exc:  # asammdf raises several types for a damaged file
        raise UserError(f"{path}: not a readable MDF file ({exc})") from None
    signals = [s for s in mdf.iter_channels() if s.samples.size]
    mdf.close()
    if not signals:
        raise UserError(f"{path}: MDF file has no channels with samples")
    units = {s.name: s.unit for s in signals if s.unit}
    bases: list[np.ndarray] = []
    for s in signals:
        ts = np.asarray(s.timestamps, dtype=float)
        _check_uniform(path, ts, "sample", f"time of {s.name}")
        if not any(b.size == ts.size and np.array_equal(b, ts) for b in bases):
            bases.append(ts)
    if len(bases) == 1:
        return _table(path, {"t": bases[0], **{s.name: s.samples for s in signals}}, units)
    fastest = min(bases, key=lambda b: (b[-1] - b[0]) / (b.size - 1))
    lo, hi = max(b[0] for b in bases), min(b[-1] for b in bases)
    eps = 1e-9 * (fastest[1] - fastest[0])
    grid = fastest[(fastest >= lo - eps) & (fastest <= hi + eps)]
    if grid.size < 2:
        raise UserError(
            f"{path}: the channel groups' time spans do not overlap (common span {lo:g}..{hi:g} s)"
        )
    columns: dict[str, np.ndarray] = {"t": grid}
    moved: list[str] = []
    for s in signals:
        ts = np.asarray(s.timestamps, dtype=float)
        if ts.size == fastest.size and np.array_equal(ts, fastest):
            columns[s.name] = np.asarray(s.samples)[(fastest >= lo - eps) & (fastest <= hi + eps)]
        else:
            columns[s.name] = np.interp(grid, ts, np.asarray(s.samples, dtype=float))
            moved.append(f"{s.name} ({(ts.size - 1) / (ts[-1] - ts[0]):.6g} Hz)")
    fs = (fastest.size - 1) / (fastest[-1] - fastest[0])
    note = (
        f"{path}: {len(bases)} time bases: resampled {', '.join(moved)} onto the fastest grid "
        f"({fs:.6g} Hz) by linear interpolation, over the span all channels cover, "
        f"{grid[0]:g}..{grid[-1]:g} s"
    )
    return _table(path, columns, units, [note])


_READERS = {"Parquet": _parquet, "MATLAB": _mat, "MDF4": _mdf}


def read_table(path: str | Path) -> Table:
    """Read a Parquet, MATLAB or MDF4 recording (see the module docstring); UserError if unreadable."""
    path = str(path)
    kind = SUFFIXES.get(Path(path).suffix.lower())
    if kind is None:
        raise UserError(
            f"{path}: unknown recording format; expected .csv or one of {', '.join(SUFFIXES)}"
        )
    if not Path(path).is_file():
        raise UserError(f"{path}: no such file")
    return _READERS[kind](path)
