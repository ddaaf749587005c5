"""Road profiles w(x) [m] along the distance x [m], and the inputs they give the two wheels.

Every road evaluates with ``lib=numpy`` (arrays) and with ``lib=casadi`` (an SX or MX scalar),
so the same profile feeds a vectorised post-processing step and a CasADi/CVODES integration.
Conventions: docs/conventions.md §1 (front wheel at ``V t``, rear a wheelbase behind).
"""

from __future__ import annotations

import math
import re
from abc import ABC, abstractmethod
from collections.abc import Sequence
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy
from numpy.typing import ArrayLike

from halfcar_opt.errors import UserError
from halfcar_opt.limits import MAX_ABS_VALUE, check_magnitude

#: Seed Eq. (9): amplitudes [m] and spatial frequencies [cycles/m] (the seed's "Hz" is a typo).
SINE_AMPLITUDES = (0.005, 0.003, 0.002, 0.001, 0.0005)
SINE_FREQUENCIES = (0.1, 0.5, 1.0, 2.0, 10.0)

#: ISO 8608 reference spatial frequency n0 [cycles/m].
ISO_N0 = 0.1
#: ISO 8608 geometric-mean displacement PSD Gd(n0) [m^3] per class (each class is 4x the previous).
ISO_CLASS_GD = {c: 16e-6 * 4.0**i for i, c in enumerate("ABCDEFGH")}
#: ISO 8608 spatial band [cycles/m] over which the standard classifies roads.
ISO_BAND = (0.011, 2.83)
#: Default number of harmonics in the ISO 8608 superposition (log-spaced over ISO_BAND).
ISO_COMPONENTS = 200
#: Default fade-in length of an ISO 8608 road [m]: flat up to x = 0, full roughness from here on.
ISO_FADE_IN = 10.0


class Road(ABC):
    """A road profile: height w(x) [m] and slope dw/dx [m/m] at distance x [m]."""

    name: str
    description: str

    @abstractmethod
    def height(self, x: Any, lib: ModuleType = numpy) -> Any:
        """Road height w [m] at distance x [m] (numpy array or casadi SX/MX scalar)."""

    @abstractmethod
    def slope(self, x: Any, lib: ModuleType = numpy) -> Any:
        """Road slope dw/dx [m/m] at distance x [m] (numpy array or casadi SX/MX scalar)."""

    @abstractmethod
    def describe(self) -> dict[str, Any]:
        """The road's parameters, JSON-serialisable, for reports."""


class BumpRoad(Road):
    """Seed Eq. (8): a Gaussian bump ``w = bh exp(-(x - bp)^2 / (2 (bw/2)^2))``."""

    name = "bump"

    def __init__(self, height: float = 0.03, width: float = 1.0, position: float = 5.0) -> None:
        """height bh [m], width bw [m] (= 2 standard deviations), position bp [m]."""
        for label, value in (
            ("bump_height", height),
            ("bump_width", width),
            ("bump_position", position),
        ):
            check_magnitude(value, f"road 'bump': {label} (--{label.replace('_', '-')})", "m")
        if width <= 0:
            raise UserError(f"road 'bump': bump_width must be > 0 m, got {width!r}")
        self.bump_height = float(height)
        self.bump_width = float(width)
        self.bump_position = float(position)
        self.description = (
            f"Gaussian bump (seed Eq. 8), {self.bump_height} m high, "
            f"{self.bump_width} m wide, at x = {self.bump_position} m"
        )

    def _sigma2(self) -> float:
        return (self.bump_width / 2.0) ** 2

    def height(self, x: Any, lib: ModuleType = numpy) -> Any:
        return self.bump_height * lib.exp(-((x - self.bump_position) ** 2) / (2.0 * self._sigma2()))

    def slope(self, x: Any, lib: ModuleType = numpy) -> Any:
        return -(x - self.bump_position) / self._sigma2() * self.height(x, lib)

    def describe(self) -> dict[str, Any]:
        return {
            "road": self.name,
            "bump_height_m": self.bump_height,
            "bump_width_m": self.bump_width,
            "bump_position_m": self.bump_position,
        }


class HarmonicRoad(Road):
    """A finite sum of sinusoids ``w = sum_i A_i sin(2 pi n_i x + phi_i)`` (n_i in cycles/m).

    With a fade-in length L > 0 [m] the sum is multiplied by ``h(x) = (1 - cos(pi s)) / 2``,
    ``s = clip(x / L, 0, 1)``: the road is flat (0) up to x = 0, rises smoothly (h and dh/dx
    continuous) over 0..L, and is the plain sum from L on.  Every wheel then starts on w = 0
    (the rear one is at x = -wheelbase at t = 0), so the static equilibrium start has no step.
    """

    name = "harmonic"
    description = "sum of sinusoids"

    def __init__(
        self, amplitudes: ArrayLike, frequencies: ArrayLike, phases: ArrayLike, fade_in: float = 0.0
    ) -> None:
        """amplitudes A_i [m], spatial frequencies n_i [cycles/m], phases phi_i [rad], fade-in [m]."""
        self.amplitudes = numpy.asarray(amplitudes, dtype=float)
        self.frequencies = numpy.asarray(frequencies, dtype=float)
        self.phases = numpy.asarray(phases, dtype=float)
        if not (math.isfinite(fade_in) and fade_in >= 0):
            raise UserError(f"road fade-in length must be a finite number >= 0 m, got {fade_in!r}")
        self.fade_in = float(fade_in)

    def _terms(self):
        return zip(
            self.amplitudes.tolist(),
            (2.0 * math.pi * self.frequencies).tolist(),
            self.phases.tolist(),
            strict=True,
        )

    def _sum(self, x: Any, lib: ModuleType) -> Any:
        # One term at a time: works for casadi scalars and keeps numpy memory at O(len(x)).
        total = 0.0
        for amp, k, phi in self._terms():
            total = total + amp * lib.sin(k * x + phi)
        return total

    def _sum_slope(self, x: Any, lib: ModuleType) -> Any:
        total = 0.0
        for amp, k, phi in self._terms():
            total = total + amp * k * lib.cos(k * x + phi)
        return total

    def _ramp(self, x: Any, lib: ModuleType) -> tuple[Any, Any]:
        """h(x) and dh/dx of the fade-in."""
        s = lib.fmin(lib.fmax(x / self.fade_in, 0.0), 1.0)
        return 0.5 * (1.0 - lib.cos(math.pi * s)), 0.5 * math.pi / self.fade_in * lib.sin(
            math.pi * s
        )

    def height(self, x: Any, lib: ModuleType = numpy) -> Any:
        if not self.fade_in:
            return self._sum(x, lib)
        return self._ramp(x, lib)[0] * self._sum(x, lib)

    def slope(self, x: Any, lib: ModuleType = numpy) -> Any:
        if not self.fade_in:
            return self._sum_slope(x, lib)
        h, dh = self._ramp(x, lib)
        return h * self._sum_slope(x, lib) + dh * self._sum(x, lib)

    def describe(self) -> dict[str, Any]:
        return {
            "road": self.name,
            "amplitudes_m": self.amplitudes.tolist(),
            "spatial_frequencies_cycles_per_m": self.frequencies.tolist(),
            "phases_rad": self.phases.tolist(),
            "fade_in_m": self.fade_in,
        }


class SineRoad(HarmonicRoad):
    """Seed Eq. (9): the irregular sinusoid, five components with spatial frequencies [cycles/m]."""

    name = "sine"

    def __init__(self, phases: ArrayLike | None = None) -> None:
        """phases phi_i [rad], one per component; None means all zero (the documented default)."""
        super().__init__(
            SINE_AMPLITUDES,
            SINE_FREQUENCIES,
            numpy.zeros(len(SINE_AMPLITUDES)) if phases is None else phases,
        )
        self.description = (
            "irregular sinusoid (seed Eq. 9), spatial frequencies "
            f"{list(SINE_FREQUENCIES)} cycles/m"
        )

    def describe(self) -> dict[str, Any]:
        return {
            "road": self.name,
            "amplitudes_m": self.amplitudes.tolist(),
            "spatial_frequencies_cycles_per_m": self.frequencies.tolist(),
            "phases_rad": self.phases.tolist(),
        }


class ISO8608Road(HarmonicRoad):
    """ISO 8608 random road of a class A..H by harmonic superposition with seeded random phases.

    Displacement PSD (one-sided, spatial) ``Gd(n) = Gd(n0) (n / n0)^-2`` with n0 = 0.1 cycles/m.
    The band [n_min, n_max] is split into ``components`` log-spaced sub-bands; each contributes one
    sinusoid at the sub-band's geometric centre whose variance A^2/2 equals the exact integral of
    Gd over the sub-band, so the profile's variance is ``Gd(n0) n0^2 (1/n_min - 1/n_max)``.
    """

    name = "iso8608"

    def __init__(
        self,
        road_class: str = "C",
        seed: int = 0,
        *,
        band: tuple[float, float] = ISO_BAND,
        components: int = ISO_COMPONENTS,
        fade_in: float = ISO_FADE_IN,
        track_width: float | None = None,
    ) -> None:
        """road_class 'A'..'H'; seed for the phases; band [cycles/m]; number of components;
        fade-in length [m] (0: none); track width [m] of the second track (None: the vehicle's)."""
        letter = str(road_class).strip().upper()
        if letter not in ISO_CLASS_GD:
            raise UserError(
                f"road 'iso8608:{road_class}': class must be one letter A..H, got {road_class!r}"
            )
        n_min, n_max = (float(v) for v in band)
        if not 0 < n_min < n_max:
            raise UserError(f"road 'iso8608': band must satisfy 0 < n_min < n_max, got {band!r}")
        if int(components) < 1:
            raise UserError(f"road 'iso8608': components must be >= 1, got {components!r}")
        self.road_class = letter
        self.seed = int(seed)
        self.band = (n_min, n_max)
        self.gd_n0 = ISO_CLASS_GD[letter]
        edges = numpy.geomspace(n_min, n_max, int(components) + 1)
        centres = numpy.sqrt(edges[:-1] * edges[1:])
        variance = self.gd_n0 * ISO_N0**2 * (1.0 / edges[:-1] - 1.0 / edges[1:])
        phases = numpy.random.default_rng(self.seed).uniform(0.0, 2.0 * math.pi, centres.size)
        super().__init__(numpy.sqrt(2.0 * variance), centres, phases, fade_in)
        if track_width is not None and not (math.isfinite(track_width) and track_width > 0):
            raise UserError(
                f"road 'iso8608:{letter}': track width must be > 0 m, got {track_width!r}"
            )
        self.track_width = track_width
        self.description = (
            f"ISO 8608 class {letter} random road, Gd(n0) = {self.gd_n0:.4g} m^3, "
            f"{centres.size} harmonics over {n_min}..{n_max} cycles/m, seed {seed}"
            + (f", faded in over {self.fade_in:g} m" if self.fade_in else "")
        )

    def psd(self, n: Any) -> numpy.ndarray:
        """Target one-sided displacement PSD Gd(n) [m^3] at spatial frequency n [cycles/m]."""
        return self.gd_n0 * (numpy.asarray(n, dtype=float) / ISO_N0) ** -2

    def variance(self) -> float:
        """Variance of the generated profile [m^2] (sum of A_i^2 / 2)."""
        return float(numpy.sum(self.amplitudes**2) / 2.0)

    def describe(self) -> dict[str, Any]:
        return {
            "road": f"{self.name}:{self.road_class}",
            "gd_n0_m3": self.gd_n0,
            "n0_cycles_per_m": ISO_N0,
            "band_cycles_per_m": list(self.band),
            "components": int(self.frequencies.size),
            "seed": self.seed,
            "rms_m": math.sqrt(self.variance()),
            "fade_in_m": self.fade_in,
            "track_width_m": self.track_width,
        }


class CsvRoad(Road):
    """A measured road from a CSV with columns ``x`` [m] (strictly increasing) and ``w`` [m].

    Or a time-based profile: columns ``t`` [s] and ``w`` [m], the height under the front wheel
    against time whatever the speed (a rig's actuator record); ``time_based`` is then True, the
    "distance" and "slope" of the methods below are time [s] and dw/dt [m/s], and the rear
    wheel sees the profile a wheelbase / speed later.

    Linear interpolation between samples; outside the x range the end heights are held (slope 0).
    At a sample point the slope is that of the segment to its right.
    With ``lib=casadi`` the road is a ``casadi.interpolant('linear')`` on a clamped x; in CasADi 3.8
    this evaluates on both SX (as a call node) and MX, and CVODES integrates through it. The kinks at
    the samples are not smooth: expect the integrator to take short steps there.
    """

    name = "csv"

    def __init__(self, path: str | Path, rename: dict[str, str] | None = None) -> None:
        """path to the road file (CSV with a header row, or Parquet / MATLAB / MDF4 as recordings)
        with at least ``x`` and ``w`` (``name [unit]`` headers allowed); ``rename`` maps its column
        names first."""
        import casadi
        import pandas

        from halfcar_opt.engine import formats
        from halfcar_opt.engine.recording import check_csv_file, check_rows, one_line

        self.path = Path(path)
        if not self.path.is_file():
            raise UserError(f"road file '{self.path}': no such file")
        if formats.is_other_format(self.path):
            frame = formats.read_table(self.path).frame
        else:
            check_csv_file(self.path)
            try:
                frame = pandas.read_csv(self.path, encoding="utf-8-sig", dtype=str)
            except (
                pandas.errors.ParserError,
                pandas.errors.EmptyDataError,
                UnicodeDecodeError,
            ) as exc:
                raise UserError(
                    f"road file '{self.path}': cannot read as CSV ({one_line(exc)})"
                ) from None
        check_rows(str(self.path), len(frame))
        frame.columns = [formats.split_unit(c)[0] for c in frame.columns]
        unknown = [old for old in (rename or {}) if old not in frame.columns]
        if unknown:
            raise UserError(
                f"road file '{self.path}': cannot rename column(s) {unknown}: the file has "
                f"{list(frame.columns)}"
            )
        frame = frame.rename(columns=rename or {})
        self.time_based = "x" not in frame.columns and "t" in frame.columns
        along = "t" if self.time_based else "x"
        missing = [c for c in (along, "w") if c not in frame.columns]
        if missing:
            raise UserError(
                f"road file '{self.path}': missing column(s) {missing}; expected a header "
                f"with 'x' [m] (or 't' [s], a time-based profile) and 'w' [m], found "
                f"{list(frame.columns)}"
            )
        columns = {}
        frame = frame.rename(columns={along: "x"})
        for col in ("x", "w"):
            values = pandas.to_numeric(frame[col], errors="coerce").to_numpy(dtype=float)
            with numpy.errstate(invalid="ignore"):
                bad = numpy.flatnonzero(~(numpy.abs(values) <= MAX_ABS_VALUE))
            if bad.size:
                line = int(bad[0]) + 2  # header is line 1
                raise UserError(
                    f"road file '{self.path}': line {line}, column "
                    f"'{along if col == 'x' else col}': value "
                    f"{frame[col].iloc[bad[0]]!r} is not a finite number of magnitude "
                    f"<= {MAX_ABS_VALUE:g} m (halfcar_opt.limits)"
                )
            columns[col] = values
        x, w = columns["x"], columns["w"]
        if x.size < 2:
            raise UserError(f"road file '{self.path}': need at least 2 data rows, found {x.size}")
        step = numpy.diff(x)
        if numpy.any(step <= 0):
            i = int(numpy.flatnonzero(step <= 0)[0]) + 1
            raise UserError(
                f"road file '{self.path}': line {i + 2}, column '{along}': {x[i]} "
                f"does not increase (previous {x[i - 1]}); '{along}' must be strictly "
                "increasing"
            )
        self.x, self.w = x, w
        self._slope_knots = numpy.append(numpy.diff(w) / step, 0.0)
        sym = casadi.MX.sym("x")
        clamped = casadi.fmin(casadi.fmax(sym, x[0]), x[-1])
        interp = casadi.interpolant("road_csv", "linear", [x.tolist()], w.tolist())
        self._cas_height = casadi.Function("road_csv_w", [sym], [interp(clamped)])
        self._cas_slope = casadi.Function(
            "road_csv_dw", [sym], [casadi.jacobian(interp(clamped), sym)]
        )
        unit = "s (time-based)" if self.time_based else "m"
        self.description = (
            f"measured road from {self.path.name}: {x.size} samples, "
            f"{along} = {x[0]}..{x[-1]} {unit}, linear interpolation, ends held"
        )

    def height(self, x: Any, lib: ModuleType = numpy) -> Any:
        if lib is numpy:
            return numpy.interp(x, self.x, self.w)
        return self._cas_height(x)

    def slope(self, x: Any, lib: ModuleType = numpy) -> Any:
        if lib is numpy:
            xa = numpy.asarray(x, dtype=float)
            idx = numpy.clip(numpy.searchsorted(self.x, xa, side="right") - 1, 0, self.x.size - 1)
            inside = (xa >= self.x[0]) & (xa < self.x[-1])
            return numpy.where(inside, self._slope_knots[idx], 0.0)
        return self._cas_slope(x)

    def describe(self) -> dict[str, Any]:
        key = "t_range_s" if self.time_based else "x_range_m"
        return {
            "road": self.name,
            "path": str(self.path),
            "samples": int(self.x.size),
            key: [float(self.x[0]), float(self.x[-1])],
            "time_based": self.time_based,
            "interpolation": "linear",
            "outside_range": "hold end values",
        }


class TwoTrackRoad(Road):
    """Two measured tracks (road files): ``left`` under the left wheels, ``right`` under the right.

    Inputs without a side (a half car's ``road_front``) take the left track.  Both files must be
    of the same kind (both distance-based or both time-based).
    """

    name = "two tracks"

    def __init__(self, left: CsvRoad, right: CsvRoad) -> None:
        if left.time_based != right.time_based:
            raise UserError(
                f"road files '{left.path}' and '{right.path}': one is time-based (t, w) and the "
                "other distance-based (x, w); give both tracks the same kind"
            )
        self.left, self.right = left, right
        self.time_based = left.time_based
        self.description = f"two tracks: left {left.description}; right {right.description}"

    def height(self, x: Any, lib: ModuleType = numpy) -> Any:
        return self.left.height(x, lib)

    def slope(self, x: Any, lib: ModuleType = numpy) -> Any:
        return self.left.slope(x, lib)

    def describe(self) -> dict[str, Any]:
        return {"road": self.name, "left": self.left.describe(), "right": self.right.describe()}


def _iso_options(spec: str, options: Sequence[str]) -> dict[str, float]:
    """``fade=M`` and ``track=M`` of an ISO road text (metres)."""
    names = {"fade": "fade_in", "track": "track_width"}
    out: dict[str, float] = {}
    for item in options:
        key, eq, value = item.partition("=")
        try:
            number = float(value)
        except ValueError:
            number = math.nan
        if key.strip() not in names or not eq or not math.isfinite(number):
            raise UserError(
                f"road '{spec}': option '{item}' is not fade=METRES or track=METRES "
                "(e.g. iso8608:C:fade=20:track=1.5)"
            )
        out[names[key.strip()]] = number
    return out


def _parse_phases(phases: str | Sequence[float] | None, seed: int) -> numpy.ndarray:
    count = len(SINE_AMPLITUDES)
    if phases is None:
        return numpy.zeros(count)
    if isinstance(phases, str):
        if phases.strip().lower() == "random":
            return numpy.random.default_rng(seed).uniform(0.0, 2.0 * math.pi, count)
        parts = [p for p in re.split(r"[,\s]+", phases.strip()) if p]
    else:
        parts = list(phases)
    try:
        values = numpy.array([float(p) for p in parts], dtype=float)
    except (TypeError, ValueError) as exc:
        raise UserError(
            f"road 'sine': phases must be 'random' or {count} numbers [rad], got {phases!r}"
        ) from exc
    if values.size != count or not numpy.all(numpy.isfinite(values)):
        raise UserError(
            f"road 'sine': phases must be 'random' or {count} finite numbers [rad] "
            f"(one per component, f = {list(SINE_FREQUENCIES)} cycles/m), got {phases!r}"
        )
    return values


def _rename(rename: str | None) -> dict[str, str] | None:
    """The column renaming of ``--map`` text (None: none)."""
    from halfcar_opt.engine.recording import parse_map

    return parse_map(rename) if rename else None


def parse_road(
    text: str,
    *,
    bump_height: float = 0.03,
    bump_width: float = 1.0,
    bump_position: float = 5.0,
    phases: str | Sequence[float] | None = None,
    seed: int = 0,
    rename: str | None = None,
) -> Road:
    """Build a road from ``"bump" | "sine" | "iso8608:<A..H>[:fade=M][:track=M]" | <path to a road
    file> | "tracks:<left file>:<right file>"`` (two measured tracks, :class:`TwoTrackRoad`).

    ISO roads fade in over ``fade`` m (default :data:`ISO_FADE_IN`, 0: none) and give a second,
    coherent track ``track`` m to the side (default: the vehicle's track width) to vehicles
    with left and right wheels (:mod:`halfcar_opt.engine.tracks`).

    bump_* in metres; phases for "sine": None (zeros), "random" (seeded uniform [0, 2 pi)) or five
    numbers [rad]; seed drives random sine phases and the ISO 8608 phases; rename (``"a=x,b=w"``,
    ``--map``) renames a road file's columns.
    """
    spec = str(text).strip()
    key = spec.lower()
    if not 0 <= seed < 2**63:
        raise UserError(f"--seed {seed}: expected an integer from 0 to 2^63 - 1")
    if rename is not None and not Path(spec).is_file() and not key.startswith("tracks:"):
        raise UserError(
            f"--map renames the columns of a road file (or of simulate --inputs), but road "
            f"'{spec}' is not a file"
        )
    if key == "bump":
        return BumpRoad(bump_height, bump_width, bump_position)
    if key == "sine":
        return SineRoad(_parse_phases(phases, seed))
    if key.startswith("iso8608"):
        _, _, rest = spec.partition(":")
        letter, *options = rest.split(":")
        if not letter:
            raise UserError(
                f"road '{spec}': give the ISO 8608 class as 'iso8608:<A..H>', "
                "for example 'iso8608:C'"
            )
        opts = _iso_options(spec, options)
        return ISO8608Road(
            letter,
            seed,
            fade_in=opts.get("fade_in", ISO_FADE_IN),
            track_width=opts.get("track_width"),
        )
    if key.startswith("tracks:"):
        _, left, right = [*spec.split(":", 2), "", ""][:3]
        for side, name in (("left", left), ("right", right)):
            if not name or not Path(name).is_file():
                raise UserError(
                    f"road '{spec}': expected tracks:LEFT_FILE:RIGHT_FILE with two road files; "
                    f"the {side} track '{name}' is not a file"
                )
        columns = _rename(rename)
        return TwoTrackRoad(CsvRoad(left, columns), CsvRoad(right, columns))
    path = Path(spec)
    if path.is_file():
        return CsvRoad(path, _rename(rename))
    raise UserError(
        f"road '{spec}': not a known road ('bump', 'sine', 'iso8608:<A..H>', "
        "'tracks:LEFT:RIGHT') and no such CSV file"
    )
