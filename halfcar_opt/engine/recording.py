"""The shared tabular format of simulations and measurements (docs/conventions.md §2).

A recording is a CSV file with a header row, a time column ``t`` [s] first, then one column per
channel in SI units, sampled uniformly. Files without a time column (the Silverbox records) are
read with a given sampling frequency, ``t = n / fs``.

Reading rules:

* fully empty columns (the trailing comma of the Silverbox and MR-damper CSVs) are dropped;
* partly filled columns (the Schroeder file's ``Ovld1``/``Ovld2``, the MR file's ``fs``, filled
  in the first row only) are metadata: they are dropped from the channels and their first value
  is kept in :attr:`Recording.metadata`, unless the caller asks for them, which is an error;
* any other empty, non-numeric, non-finite or absurd sample (magnitude above
  :data:`~halfcar_opt.limits.MAX_ABS_VALUE`, e.g. 1e300) is an error naming the file, column and
  line; two columns of the same name are an error naming both;
* files above :data:`~halfcar_opt.limits.MAX_RECORDING_BYTES` or
  :data:`~halfcar_opt.limits.MAX_RECORDING_ROWS` are refused before any work, with the size and
  the limit;
* time must increase and be uniform: with ``tol = max(1e-3 dt, 1e-6 dt + one unit of the
  typical last printed decimal of t)`` (files round their time stamps; loggers jitter, e.g.
  24 ns on a 1 ms grid), every sample lies within ``tol`` of the least-squares grid
  ``t0 + n dt`` and every step within ``2 tol`` of the median step.  Time stamps off the grid by
  more than their printed precision (jitter) are replaced by the grid; the tolerance and the
  largest deviation are kept in :attr:`Recording.time_grid`.
"""

from __future__ import annotations

import csv
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from halfcar_opt.engine import formats
from halfcar_opt.errors import UserError
from halfcar_opt.limits import (
    MAX_ABS_VALUE,
    MAX_RECORDING_BYTES,
    MAX_RECORDING_ROWS,
    human_bytes,
)
from halfcar_opt.results import join_unit

if TYPE_CHECKING:
    import pandas as pd

#: Relative tolerance on the sampling grid (on top of the printed precision of ``t``).
TIME_RTOL = 1e-6
#: Largest accepted time-stamp jitter about the uniform grid, relative to the step.
TIME_JITTER = 1e-3
#: A column with at least this share of empty samples is metadata, not a channel.
SPARSE_SHARE = 0.5


@dataclass
class Recording:
    """Uniformly sampled channels: ``t`` [s] and ``channels[name]`` in SI units."""

    t: np.ndarray
    channels: dict[str, np.ndarray]
    source: str = "<memory>"
    metadata: dict[str, float] = field(default_factory=dict)
    #: how the file's time column sits on its uniform grid (a file with a ``t`` column):
    #: ``dt_s``, ``max_deviation_s``, ``tolerance_s``, ``regridded`` (jitter replaced by the grid)
    time_grid: dict[str, float | bool] = field(default_factory=dict)
    #: Units the file gave (``name [unit]`` headers, Parquet/MDF4 metadata); channel -> unit.
    units: dict[str, str] = field(default_factory=dict)
    #: What the reader did to the data (e.g. resampling of a multi-rate MDF4 file), for the user.
    notes: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.t = np.asarray(self.t, dtype=float)
        if self.t.ndim != 1 or self.t.size < 2:
            raise UserError(f"{self.source}: a recording needs at least two samples")
        for name, values in self.channels.items():
            values = np.asarray(values, dtype=float)
            if values.shape != self.t.shape:
                raise UserError(
                    f"{self.source}: channel {name!r} has {values.size} samples, t has {self.t.size}"
                )
            self.channels[name] = values

    @property
    def dt(self) -> float:
        """Sampling interval [s]."""
        return float((self.t[-1] - self.t[0]) / (self.t.size - 1))

    @property
    def fs(self) -> float:
        """Sampling frequency [Hz]."""
        return 1.0 / self.dt

    def window(self, t0: float, t1: float) -> Recording:
        """The samples with ``t0 <= t <= t1`` [s]; UserError if the window leaves the record."""
        lo, hi = float(self.t[0]), float(self.t[-1])
        slack = 0.5 * self.dt
        if not t0 < t1:
            raise UserError(f"{self.source}: window {t0}:{t1} is empty (need T0 < T1)")
        if t0 < lo - slack or t1 > hi + slack:
            raise UserError(
                f"{self.source}: window {t0}:{t1} s is outside the record, which spans "
                f"{lo:g}:{hi:g} s"
            )
        keep = (self.t >= t0 - 1e-9 * self.dt) & (self.t <= t1 + 1e-9 * self.dt)
        if keep.sum() < 2:
            raise UserError(f"{self.source}: window {t0}:{t1} s holds fewer than two samples")
        return Recording(
            t=self.t[keep],
            channels={k: v[keep] for k, v in self.channels.items()},
            source=f"{self.source}[{t0:g}:{t1:g}]",
            metadata=dict(self.metadata),
            time_grid=dict(self.time_grid),
            units=dict(self.units),
            notes=list(self.notes),
        )

    def unit_warnings(self, expected: dict[str, str]) -> list[str]:
        """One message per channel whose unit in the file differs from ``expected[channel]`` (the
        spec's unit); channels the file gives no unit for are not checked.  Spelling is normalised
        (spaces, ``*``, ``·``, ``²``/``³``), the units themselves are not converted."""

        def norm(unit: str) -> str:
            return (
                unit.replace("²", "^2")
                .replace("³", "^3")
                .replace("·", "")
                .replace("*", "")
                .replace(" ", "")
            )

        return [
            f"{self.source}: channel {name!r} is in [{self.units[name]}] in the file, but the model "
            f"expects [{unit}]; the values are used as they are (convert them, or check the channel map)"
            for name, unit in expected.items()
            if self.units.get(name) and unit and norm(self.units[name]) != norm(unit)
        ]

    def to_frame(self) -> pd.DataFrame:
        """A DataFrame with ``t`` first, then the channels in order."""
        import pandas as pd  # lazy: about 0.4 s of every command's start-up

        return pd.DataFrame({"t": self.t, **self.channels})

    def save(self, path: str | Path) -> None:
        """Write the recording as CSV (header row ``name [unit]`` where the unit is known, ``t [s]``
        first, 10 significant digits)."""
        frame = self.to_frame()
        frame.columns = [
            join_unit(c, "s" if c == "t" else self.units.get(c)) for c in frame.columns
        ]
        frame.to_csv(path, index=False, float_format="%.10g")


def quantisation_step(y: np.ndarray) -> float:
    """The resolution ``q`` of a quantised channel (an encoder, an ADC, a file's printed decimals),
    in the channel's unit, or 0 when its values do not lie on a grid.

    Detected from the distinct levels: ``q`` is the smallest step between them, and every
    level must be an integer number of steps (within 1 %) from the lowest.  The white noise of
    rounding to a grid of step ``q`` has the standard deviation ``q / sqrt(12)``.
    """
    levels = np.unique(np.asarray(y, dtype=float)[np.isfinite(y)])
    if levels.size < 3:
        return 0.0
    q = float(np.min(np.diff(levels)))
    if not q > 8 * np.finfo(float).eps * max(float(np.max(np.abs(levels))), 1e-300):
        return 0.0
    k = (levels - levels[0]) / q
    return q if float(np.max(np.abs(k - np.round(k)))) <= 0.01 else 0.0


def parse_map(text: str) -> dict[str, str]:
    """Parse ``"V1=u,V2=y"`` into ``{"V1": "u", "V2": "y"}``; UserError if malformed."""
    out: dict[str, str] = {}
    for item in text.split(","):
        parts = item.split("=")
        if len(parts) != 2 or not parts[0].strip() or not parts[1].strip():
            raise UserError(f"rename map {text!r}: item {item!r} is not OLD=NEW")
        old, new = parts[0].strip(), parts[1].strip()
        if old in out:
            raise UserError(f"rename map {text!r}: column {old!r} is renamed twice")
        out[old] = new
    return out


def parse_window(text: str) -> tuple[float, float]:
    """Parse ``"T0:T1"`` [s] into ``(T0, T1)``; UserError if malformed or empty."""
    parts = text.split(":")
    try:
        if len(parts) != 2:
            raise ValueError
        t0, t1 = float(parts[0]), float(parts[1])
    except ValueError:
        raise UserError(f"window {text!r}: expected T0:T1 in seconds, e.g. 2.5:10") from None
    if not (np.isfinite(t0) and np.isfinite(t1) and t0 < t1):
        raise UserError(f"window {text!r}: need finite T0 < T1")
    return t0, t1


_NUMBER = re.compile(r"^\s*[+-]?\d*\.?(\d*)(?:[eE]([+-]?\d+))?\s*$")


def _printed_unit(texts: pd.Series) -> float:
    """One unit of the typical (median) last printed decimal of the numbers in ``texts``."""
    decimals = []
    for text in texts:
        m = _NUMBER.match(str(text))
        if m:
            decimals.append(len(m.group(1)) - int(m.group(2) or 0))
    return float(10.0 ** -np.median(decimals)) if decimals else 0.0


def _line(row: int) -> int:
    """The file line of data row ``row`` (0-based; the header is line 1)."""
    return row + 2


def _check_time(
    path: str, t_text: pd.Series, t: np.ndarray
) -> tuple[np.ndarray, dict[str, float | bool]]:
    """The uniform time base of ``t`` and how ``t`` sits on it; UserError unless ``t`` increases
    strictly and lies within the tolerance of a uniform grid (see module docstring)."""
    steps = np.diff(t)
    bad = np.flatnonzero(~(steps > 0))
    if bad.size:
        i = int(bad[0]) + 1
        raise UserError(
            f"{path}: column 't' does not increase at line {_line(i)} "
            f"(t = {t[i - 1]:g} then {t[i]:g} s)"
        )
    n = np.arange(t.size)
    dt, t0 = np.polyfit(n, t, 1)  # the grid (robust to rounded time stamps)
    printed = TIME_RTOL * dt + _printed_unit(t_text)
    tol = max(TIME_JITTER * dt, printed)
    what = (
        f"tolerance {tol:.3g} s: the larger of {TIME_JITTER:g} dt (time-stamp jitter) and "
        "1e-6 dt + the printed precision"
    )
    # steps against the median step, so the first odd step is the one reported
    step_off = np.flatnonzero(np.abs(steps - np.median(steps)) > 2 * tol)
    deviation = np.abs(t - (t0 + dt * n))
    grid_off = np.flatnonzero(deviation > tol)
    if step_off.size:
        i = int(step_off[0]) + 1
        raise UserError(
            f"{path}: column 't' is not uniformly sampled: at line {_line(i)} the step is "
            f"{t[i] - t[i - 1]:.6g} s (t = {t[i - 1]:.9g} then {t[i]:.9g} s), the usual step is "
            f"{np.median(steps):.6g} s ({what}; a step may differ by twice that)"
        )
    if grid_off.size:
        i = int(grid_off[0])
        raise UserError(
            f"{path}: column 't' drifts off a uniform grid: at line {_line(i)} t = {t[i]:.9g} s, "
            f"expected {t0 + dt * i:.9g} s for dt = {dt:.6g} s ({what})"
        )
    worst = float(deviation.max())
    regrid = worst > printed
    info: dict[str, float | bool] = {
        "dt_s": float(dt),
        "max_deviation_s": worst,
        "tolerance_s": float(tol),
        "regridded": bool(regrid),
    }
    return (t0 + dt * n if regrid else t), info


def one_line(exc: BaseException) -> str:
    """An exception's message on one line (parsers end theirs with line breaks)."""
    return " ".join(str(exc).split())


def check_csv_file(path: str | Path) -> list[str]:
    """Size limits and header of a CSV file before it is parsed; returns the column names.

    UserError when the file is missing, above :data:`MAX_RECORDING_BYTES`, not UTF-8 text, or has
    two columns of the same name (naming both, by position).
    """
    p = Path(path)
    if not p.is_file():
        raise UserError(f"{path}: no such file")
    size = p.stat().st_size
    if size > MAX_RECORDING_BYTES:
        raise UserError(
            f"{path}: {human_bytes(size)} is larger than the limit of "
            f"{human_bytes(MAX_RECORDING_BYTES)} per recording (halfcar_opt.limits); "
            "cut the record (a time window, fewer channels) before reading it"
        )
    try:
        with p.open(encoding="utf-8-sig", newline="") as fh:
            header = next(csv.reader(fh), [])
    except UnicodeDecodeError as exc:
        raise UserError(
            f"{path}: not a UTF-8 text CSV file (byte {exc.start}: {exc.reason})"
        ) from None
    except csv.Error as exc:
        raise UserError(f"{path}: not a readable CSV file ({one_line(exc)})") from None
    names = [h.strip() for h in header]
    seen: dict[str, int] = {}
    for i, name in enumerate(names):
        if name and name in seen:
            raise UserError(
                f"{path}: column {name!r} occurs twice in the header (columns "
                f"{seen[name] + 1} and {i + 1}); rename one of them"
            )
        seen[name] = i
    return names


def check_rows(path: str, rows: int) -> None:
    """UserError when a recording has more than :data:`MAX_RECORDING_ROWS` data rows."""
    if rows > MAX_RECORDING_ROWS:
        raise UserError(
            f"{path}: {rows:,} data rows is more than the limit of "
            f"{MAX_RECORDING_ROWS:,} per recording (halfcar_opt.limits)"
        )


def _numeric(path: str, name: str, raw: pd.Series) -> np.ndarray:
    """Column ``raw`` (strings) as floats; UserError naming the first empty, non-numeric,
    non-finite or absurd (above :data:`MAX_ABS_VALUE` in magnitude) line."""
    import pandas as pd  # lazy: about 0.4 s of every command's start-up

    values = pd.to_numeric(raw, errors="coerce").to_numpy(dtype=float)
    with np.errstate(invalid="ignore"):
        bad = np.flatnonzero(~(np.abs(values) <= MAX_ABS_VALUE))
    if bad.size:
        i = int(bad[0])
        text = "" if pd.isna(raw.iloc[i]) else str(raw.iloc[i]).strip()
        if not text:
            what = "an empty"
        elif np.isnan(values[i]) and text.lower() not in ("nan", "+nan", "-nan"):
            what = f"a non-numeric ({text!r})"
        else:
            what = (
                f"a non-finite or absurd ({text!r}; the limit is |value| <= "
                f"{MAX_ABS_VALUE:g}, halfcar_opt.limits)"
            )
        raise UserError(
            f"{path}: column {name!r} has {what} sample at line {_line(i)} "
            f"({bad.size} bad samples in this column)"
        )
    return values


def read_recording(
    path: str | Path,
    *,
    fs: float | None = None,
    rename: dict[str, str] | None = None,
    columns: list[str] | None = None,
) -> Recording:
    """Read a recording: CSV, or Parquet, MATLAB ``.mat`` or MDF4 by extension (:mod:`.formats`).

    Headers ``name [unit]`` are read as channel ``name`` with its unit (:attr:`Recording.units`).
    ``fs`` [Hz] gives the time base of a file without a ``t`` column (``t = n / fs``); with a
    ``t`` column it must agree with it (0.1 %). ``rename`` maps file names to new names before
    ``columns`` (new names) selects the channels to keep; ``None`` keeps every data column.
    """
    import pandas as pd  # lazy: about 0.4 s of every command's start-up

    path = str(path)
    if formats.is_other_format(path):
        table = formats.read_table(path)
    else:
        check_csv_file(path)
        table = _read_csv(path)
    raw = table.frame
    check_rows(path, len(raw))
    empty = [c for c in raw.columns if raw[c].isna().all() and str(c).startswith("Unnamed")]
    raw = raw.drop(columns=empty)
    units = dict(table.units)
    rename = dict(rename or {})
    unknown = [old for old in rename if old not in raw.columns]
    if unknown:
        raise UserError(
            f"{path}: cannot rename column(s) {unknown}: the file has {list(raw.columns)}"
        )
    raw = raw.rename(columns=rename)
    units = {rename.get(k, k): v for k, v in units.items()}
    if raw.columns.duplicated().any():
        dup = sorted({c for c in raw.columns if list(raw.columns).count(c) > 1})
        raise UserError(f"{path}: column name(s) {dup} occur twice (after renaming)")
    if len(raw) < 2:
        raise UserError(f"{path}: needs at least two data rows, found {len(raw)}")
    available = [c for c in raw.columns if c != "t"]
    if columns is not None:
        missing = [c for c in columns if c != "t" and c not in raw.columns]
        if missing:
            raise UserError(
                f"{path}: no column(s) {missing}; the file has {available}"
                + (" (after renaming)" if rename else "")
            )
        wanted = [c for c in columns if c != "t"]
    else:
        wanted = available

    time_grid: dict[str, float | bool] = {}
    if "t" in raw.columns:
        t = _numeric(path, "t", raw["t"])
        t, time_grid = _check_time(path, raw["t"], t)
        if fs is not None and abs((t.size - 1) / (t[-1] - t[0]) / fs - 1) > 1e-3:
            raise UserError(
                f"{path}: --fs {fs:g} Hz disagrees with column 't' "
                f"({(t.size - 1) / (t[-1] - t[0]):.6g} Hz)"
            )
    elif fs is not None:
        if not 0 < fs <= MAX_ABS_VALUE:
            raise UserError(
                f"{path}: --fs must be a positive number of Hz, at most "
                f"{MAX_ABS_VALUE:g}, got {fs:g}"
            )
        t = np.arange(len(raw)) / fs
    else:
        raise UserError(
            f"{path}: no time column 't' (columns: {list(raw.columns)}); give --fs HZ, or "
            "rename the time column to t"
        )

    channels: dict[str, np.ndarray] = {}
    metadata: dict[str, float] = {}
    for name in raw.columns:
        if name == "t":
            continue
        col = raw[name]
        share_empty = float(col.isna().mean())
        if name not in wanted:
            continue
        if columns is None and share_empty >= SPARSE_SHARE:
            first = pd.to_numeric(col.dropna(), errors="coerce").dropna()
            if first.size:
                metadata[str(name)] = float(first.iloc[0])
            continue
        channels[str(name)] = _numeric(path, str(name), col)
    return Recording(
        t=t,
        channels=channels,
        source=path,
        metadata=metadata,
        units={k: v for k, v in units.items() if k in channels or k == "t"},
        notes=list(table.notes),
        time_grid=time_grid,
    )


def _read_csv(path: str) -> formats.Table:
    """The CSV as text columns, ``name [unit]`` headers split into names and units."""
    import pandas as pd  # lazy: about 0.4 s of every command's start-up

    try:
        raw = pd.read_csv(
            path,
            dtype=str,
            skipinitialspace=True,
            keep_default_na=False,
            na_values=[""],
            encoding="utf-8-sig",
        )
    except (pd.errors.ParserError, UnicodeDecodeError, pd.errors.EmptyDataError) as exc:
        raise UserError(f"{path}: not a readable CSV file ({one_line(exc)})") from None
    headers = [
        formats.split_unit(c) if not str(c).startswith("Unnamed") else (str(c), "")
        for c in raw.columns
    ]
    raw.columns = [name for name, _ in headers]
    return formats.Table(raw, {name: unit for name, unit in headers if unit})
