"""Damper force-velocity laws F(v): linear, polynomial and piecewise-linear table.

Conventions (docs/conventions.md §1): ``v`` is the suspension deflection velocity
[m/s], compression positive; ``F`` is the damper force [N], ``F > 0`` for ``v > 0``.

Every law has a valid velocity range and an explicit rule for outside it:

- ``"linear"`` (default): continue with the slope at the range end (continuous F and dF/dv),
- ``"hold"``: constant end force (continuous F, dF/dv = 0 outside),
- ``"formula"``: evaluate the raw formula (a polynomial's own extrapolation).

Evaluating a law never warns by itself; callers pass the velocities of a run to
:func:`warn_if_outside`, which emits a :class:`RangeWarning` saying how much of the run
was outside (fraction of samples, worst velocity). Laws load from and save to a small
TOML file (``[damper]`` table, see docs/dampers.md).
"""

from __future__ import annotations

import math
import tomllib
import warnings
from abc import ABC, abstractmethod
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from itertools import pairwise
from pathlib import Path
from typing import Any, ClassVar, TypeGuard

import casadi as ca
import numpy as np

from derive.spec_writer import toml_table
from halfcar_opt.errors import UserError

OUTSIDE_RULES = ("linear", "hold", "formula")
UNBOUNDED = (-math.inf, math.inf)
PRESET_DIR = Path(__file__).resolve().parents[1] / "presets"


class RangeWarning(UserWarning):
    """A damper law was evaluated outside its valid velocity range."""


def _minmax(lib: Any) -> tuple[Any, Any]:
    """Element-wise (min, max) for numpy (NaN-propagating) or casadi."""
    if lib is np:
        return np.minimum, np.maximum
    return ca.fmin, ca.fmax


def polynomial_force(v: Any, coefficients: Any, lib: Any = np) -> Any:
    """Raw polynomial ``c[0] v^(n-1) + ... + c[n-1]`` by Estrin's scheme [N].

    Estrin's scheme (pairs ``c_i + v c_(i+1)`` from the lowest power, then ``+ v^2 (...)``,
    ``+ v^4 (...)``) is the exported C's evaluation too (operation for operation, so the two give
    the same doubles); its dependency chain is about log2(degree) long instead of Horner's degree.

    ``coefficients`` are highest power first (like ``numpy.polyval``): a sequence of
    numbers or casadi symbols, or a casadi SX/MX vector (symbolic coefficients).
    ``lib`` is ``numpy`` (``v`` becomes a float array) or ``casadi`` (``v`` may be SX/MX).
    """
    terms: list[Any]
    if lib is np:
        v = np.asarray(v, dtype=float)
        terms = [float(c) for c in coefficients]
    elif isinstance(coefficients, ca.SX | ca.MX | ca.DM):
        terms = [coefficients[i] for i in range(coefficients.numel())]
    else:
        terms = list(coefficients)
    if not terms:
        raise ValueError("polynomial_force needs at least one coefficient")
    terms, power = terms[::-1], v
    while len(terms) > 1:
        terms = [
            terms[i] + power * terms[i + 1] if i + 1 < len(terms) else terms[i]
            for i in range(0, len(terms), 2)
        ]
        if len(terms) > 1:
            power = power * power
    return terms[0] + 0 * v


def _derivative_coefficients(coefficients: Sequence[float]) -> tuple[float, ...]:
    """Coefficients of dF/dv, highest power first (``(0.0,)`` for a constant)."""
    n = len(coefficients) - 1
    return tuple(c * (n - i) for i, c in enumerate(coefficients[:-1])) or (0.0,)


@dataclass(frozen=True)
class RangeReport:
    """How much of a run's velocity samples fell outside a law's valid range.

    ``worst_velocity`` [m/s] is the sample lying furthest outside the range, or the
    sample of largest magnitude when none is outside (NaN for no finite samples).
    Non-finite samples (a diverged run) count as outside.
    """

    fraction_outside: float
    worst_velocity: float
    n_samples: int
    law_name: str
    velocity_range: tuple[float, float] = UNBOUNDED
    rule: str = "linear"
    n_nonfinite: int = 0

    @property
    def outside_any(self) -> bool:
        """True when at least one sample was outside the valid range."""
        return self.fraction_outside > 0.0

    def message(self) -> str:
        """One sentence for a warning or a log."""
        lo, hi = self.velocity_range
        where = f"its valid range [{lo:g}, {hi:g}] m/s"
        if not self.outside_any:
            return (
                f"damper law '{self.law_name}': all {self.n_samples} samples inside {where} "
                f"(largest |v| {abs(self.worst_velocity):.3g} m/s)"
            )
        pct = 100.0 * self.fraction_outside
        pct_text = f"{pct:.1f}%" if pct >= 0.1 else f"{pct:.2g}%"
        text = (
            f"damper law '{self.law_name}': {pct_text} of {self.n_samples} samples outside "
            f"{where} (worst {self.worst_velocity:.3g} m/s); extended by rule '{self.rule}'"
        )
        if self.n_nonfinite:
            text += f"; {self.n_nonfinite} samples are not finite (NaN/inf)"
        return text


@dataclass(frozen=True, kw_only=True)
class DamperLaw(ABC):
    """A damper force-velocity law with a valid range and a rule for outside it.

    Laws are immutable. Subclasses implement the raw formula (``_formula``) and its
    slope (``_formula_slope``); the range rule is applied here, once, for numpy and
    casadi alike.
    """

    type: ClassVar[str]
    name: str = ""
    description: str = ""
    velocity_range: tuple[float, float] = UNBOUNDED
    outside: str = "linear"

    def __post_init__(self) -> None:
        if not self.name:
            object.__setattr__(self, "name", self.type)
        lo, hi = (float(x) for x in self.velocity_range)
        if not lo < hi:
            raise ValueError(f"velocity_range must have lo < hi, got [{lo}, {hi}]")
        object.__setattr__(self, "velocity_range", (lo, hi))
        if self.outside not in OUTSIDE_RULES:
            raise ValueError(f"outside must be one of {OUTSIDE_RULES}, got {self.outside!r}")

    @abstractmethod
    def _formula(self, v: Any, lib: Any) -> Any:
        """Raw formula F(v) [N] without the range rule, for numpy or casadi ``lib``."""

    @abstractmethod
    def _formula_slope(self, v: np.ndarray) -> np.ndarray:
        """Raw dF/dv [N s/m] without the range rule (numpy)."""

    @abstractmethod
    def _data(self) -> dict[str, Any]:
        """The type-specific keys of the TOML ``[damper]`` table."""

    def _evaluate(self, v: Any, lib: Any) -> Any:
        """F(v) with the range rule applied (one expression for numpy and casadi)."""
        if self.outside == "formula":
            return self._formula(v, lib)
        fmin, fmax = _minmax(lib)
        lo, hi = self.velocity_range
        vc = v
        if math.isfinite(lo):
            vc = fmax(vc, lo)
        if math.isfinite(hi):
            vc = fmin(vc, hi)
        f = self._formula(vc, lib)
        if self.outside == "linear":
            if math.isfinite(hi):
                f = f + float(self._formula_slope(np.asarray(hi))) * fmax(v - hi, 0.0)
            if math.isfinite(lo):
                f = f + float(self._formula_slope(np.asarray(lo))) * fmin(v - lo, 0.0)
        return f

    def force(self, v: np.ndarray | float) -> np.ndarray:
        """Damper force [N] at deflection velocity ``v`` [m/s], range rule applied."""
        return np.asarray(self._evaluate(np.asarray(v, dtype=float), np))

    def raw_force(self, v: np.ndarray | float) -> np.ndarray:
        """The raw formula [N] at ``v`` [m/s], ignoring the range (for plots and checks)."""
        return np.asarray(self._formula(np.asarray(v, dtype=float), np))

    def casadi(self, v: Any) -> Any:
        """The same law as :meth:`force` on a casadi SX/MX/DM expression ``v`` [m/s]."""
        return self._evaluate(v, ca)

    def slope(self, v: np.ndarray | float) -> np.ndarray:
        """dF/dv [N s/m] at ``v`` [m/s], range rule applied (left slope at table kinks)."""
        v = np.asarray(v, dtype=float)
        if self.outside == "formula":
            return np.asarray(self._formula_slope(v))
        lo, hi = self.velocity_range
        s = np.asarray(self._formula_slope(np.clip(v, lo, hi)))
        if self.outside == "hold":
            s = np.where((v < lo) | (v > hi), 0.0, s)
        return s

    def linear_equivalent(self) -> float:
        """Slope at v = 0 [N s/m], the damping coefficient of the linearised law."""
        return float(self.slope(0.0))

    def range_report(self, v: np.ndarray) -> RangeReport:
        """Fraction of samples of ``v`` [m/s] outside the valid range and the worst one."""
        v = np.asarray(v, dtype=float).ravel()
        lo, hi = self.velocity_range
        finite = np.isfinite(v)
        vf = v[finite]
        excess = np.maximum(lo - vf, vf - hi)  # > 0 outside, distance beyond the range
        n_out = int(np.count_nonzero(excess > 0)) + int(np.count_nonzero(~finite))
        if vf.size == 0:
            worst = math.nan
        elif np.any(excess > 0):
            worst = float(vf[np.argmax(excess)])
        else:
            worst = float(vf[np.argmax(np.abs(vf))])
        return RangeReport(
            fraction_outside=n_out / v.size if v.size else 0.0,
            worst_velocity=worst,
            n_samples=int(v.size),
            law_name=self.name,
            velocity_range=self.velocity_range,
            rule=self.outside,
            n_nonfinite=int(np.count_nonzero(~finite)),
        )

    def to_dict(self) -> dict[str, Any]:
        """The contents of the TOML ``[damper]`` table (an unbounded range is omitted)."""
        out: dict[str, Any] = {"type": self.type, "name": self.name}
        if self.description:
            out["description"] = self.description
        if self.velocity_range != UNBOUNDED and self.type != "table":
            out["velocity_range"] = list(self.velocity_range)
        out["outside"] = self.outside
        out.update(self._data())
        return out

    def save(self, path: str | Path, meta: Mapping[str, Any] | None = None) -> None:
        """Write the law as a TOML file; ``meta`` (flat: scalars, strings, lists) goes to ``[meta]``."""
        text = "[damper]\n" + toml_table(self.to_dict())
        if meta:
            text += "\n[meta]\n" + toml_table(dict(meta))
        Path(path).write_text(text, encoding="utf-8")


@dataclass(frozen=True)
class LinearDamper(DamperLaw):
    """F = c v with damping coefficient ``c`` [N s/m] (unbounded range by default)."""

    type: ClassVar[str] = "linear"
    c: float

    def __post_init__(self) -> None:
        object.__setattr__(self, "c", float(self.c))
        super().__post_init__()

    def _formula(self, v: Any, lib: Any) -> Any:
        return self.c * v

    def _formula_slope(self, v: np.ndarray) -> np.ndarray:
        return np.full_like(v, self.c, dtype=float)

    def _data(self) -> dict[str, Any]:
        return {"c": self.c}


@dataclass(frozen=True)
class PolynomialDamper(DamperLaw):
    """F = a_1 v^(n-1) + ... + a_n; ``coefficients`` highest power first [N, m/s]."""

    type: ClassVar[str] = "polynomial"
    coefficients: tuple[float, ...]

    def __post_init__(self) -> None:
        coeffs = tuple(float(c) for c in self.coefficients)
        if not coeffs:
            raise ValueError("a polynomial damper needs at least one coefficient")
        object.__setattr__(self, "coefficients", coeffs)
        super().__post_init__()

    def _formula(self, v: Any, lib: Any) -> Any:
        return polynomial_force(v, self.coefficients, lib)

    def _formula_slope(self, v: np.ndarray) -> np.ndarray:
        return polynomial_force(v, _derivative_coefficients(self.coefficients), np)

    def _data(self) -> dict[str, Any]:
        return {"coefficients": list(self.coefficients)}


@dataclass(frozen=True)
class TableDamper(DamperLaw):
    """Piecewise-linear F(v) through the points (``velocity`` [m/s], ``force`` [N]).

    The valid range is the table's ends. The raw formula continues the end segments,
    so the rules ``"formula"`` and ``"linear"`` coincide for a table.
    """

    type: ClassVar[str] = "table"
    velocity: tuple[float, ...]
    forces: tuple[float, ...]

    def __post_init__(self) -> None:
        vel = tuple(float(x) for x in self.velocity)
        frc = tuple(float(x) for x in self.forces)
        if len(vel) < 2 or len(vel) != len(frc):
            raise ValueError("a table damper needs >= 2 velocities and as many forces")
        if any(b <= a for a, b in pairwise(vel)):
            raise ValueError("table velocities must be strictly increasing")
        if self.velocity_range not in (UNBOUNDED, (vel[0], vel[-1])):
            raise ValueError("a table's valid range is its end velocities; omit velocity_range")
        object.__setattr__(self, "velocity", vel)
        object.__setattr__(self, "forces", frc)
        object.__setattr__(self, "velocity_range", (vel[0], vel[-1]))
        super().__post_init__()

    def _segment_slopes(self) -> np.ndarray:
        return np.diff(self.forces) / np.diff(self.velocity)

    def _formula(self, v: Any, lib: Any) -> Any:
        # hinge form: F0 + s0 (v - v0) + sum_i (s_i - s_{i-1}) max(v - v_i, 0); SX-friendly
        _, fmax = _minmax(lib)
        s = self._segment_slopes()
        f = self.forces[0] + float(s[0]) * (v - self.velocity[0])
        for vi, ds in zip(self.velocity[1:-1], np.diff(s), strict=True):
            f = f + float(ds) * fmax(v - vi, 0.0)
        return f

    def _formula_slope(self, v: np.ndarray) -> np.ndarray:
        s = self._segment_slopes()
        out = np.full_like(v, s[0], dtype=float)
        for vi, ds in zip(self.velocity[1:-1], np.diff(s), strict=True):
            out = out + ds * (v > vi)
        return out

    def _data(self) -> dict[str, Any]:
        return {"velocity": list(self.velocity), "force": list(self.forces)}


LAW_TYPES: dict[str, type[DamperLaw]] = {
    cls.type: cls for cls in (LinearDamper, PolynomialDamper, TableDamper)
}


def is_passive(law: DamperLaw, v_grid: np.ndarray, atol: float = 1e-9) -> bool:
    """True when the law absorbs power, F(v) v >= -atol [W], at every ``v_grid`` point."""
    v = np.asarray(v_grid, dtype=float)
    return bool(np.all(law.force(v) * v >= -atol))


def warn_if_outside(law: DamperLaw, v: np.ndarray, where: str = "") -> RangeReport:
    """Report ``v`` [m/s] against the law's range; emit a :class:`RangeWarning` if outside."""
    report = law.range_report(v)
    if report.outside_any:
        prefix = f"{where}: " if where else ""
        warnings.warn(RangeWarning(prefix + report.message()), stacklevel=2)
    return report


# ---------------------------------------------------------------------------- TOML I/O

_COMMON_KEYS = ("type", "name", "description", "outside")
_TYPE_KEYS = {
    "linear": ("c", "velocity_range"),
    "polynomial": ("coefficients", "velocity_range"),
    "table": ("velocity", "force"),
}
_REQUIRED = {
    "linear": ("c",),
    "polynomial": ("coefficients", "velocity_range"),
    "table": ("velocity", "force"),
}


def _is_number(x: Any) -> TypeGuard[float]:
    return isinstance(x, int | float) and not isinstance(x, bool)


class _Checker:
    """Type checks of one ``[damper]`` table that name the source and the key."""

    def __init__(self, table: Mapping[str, Any], source: str) -> None:
        self.table = table
        self.source = source

    def fail(self, key: str, expected: str) -> UserError:
        got = f", got {self.table[key]!r}" if key in self.table else ""
        return UserError(f"{self.source}: [damper] key '{key}': expected {expected}{got}")

    def string(self, key: str, default: str, choices: Sequence[str] = ()) -> str:
        value = self.table.get(key, default)
        if not isinstance(value, str) or (choices and value not in choices):
            expected = ("one of " + ", ".join(f'"{c}"' for c in choices)) if choices else "a string"
            raise self.fail(key, expected)
        return value

    def number(self, key: str) -> float:
        value = self.table.get(key)
        if not _is_number(value) or not math.isfinite(value):
            raise self.fail(key, "a finite number")
        return float(value)

    def numbers(self, key: str, min_len: int, what: str = "") -> list[float]:
        value = self.table.get(key)
        if (
            not isinstance(value, list)
            or len(value) < min_len
            or not all(_is_number(x) for x in value)
        ):
            raise self.fail(key, what or f"a list of at least {min_len} numbers")
        return [float(x) for x in value]


def law_from_dict(table: Mapping[str, Any], source: str = "<dict>") -> DamperLaw:
    """Build a law from the contents of a ``[damper]`` table; errors name ``source`` and key."""
    chk = _Checker(table, source)
    kind = chk.string("type", "", choices=tuple(LAW_TYPES))
    allowed = _COMMON_KEYS + _TYPE_KEYS[kind]
    for key in table:
        if key not in allowed:
            raise UserError(
                f"{source}: [damper] key '{key}' is not known for type \"{kind}\"; "
                f"expected keys: {', '.join(allowed)}"
            )
    for key in _REQUIRED[kind]:
        if key not in table:
            raise UserError(
                f"{source}: [damper] key '{key}' is missing (required for type \"{kind}\")"
            )
    common: dict[str, Any] = {
        "name": chk.string("name", kind),
        "description": chk.string("description", ""),
        "outside": chk.string("outside", "linear", choices=OUTSIDE_RULES),
    }
    if "velocity_range" in table:
        bounds = chk.numbers("velocity_range", 2, "a list [lo, hi] of two numbers in m/s")
        if len(bounds) != 2 or not bounds[0] < bounds[1]:
            raise chk.fail("velocity_range", "a list [lo, hi] of two numbers with lo < hi, m/s")
        common["velocity_range"] = (bounds[0], bounds[1])
    if kind == "linear":
        return LinearDamper(chk.number("c"), **common)
    if kind == "polynomial":
        coeffs = chk.numbers(
            "coefficients", 1, "a non-empty list of numbers (highest power first, N and m/s)"
        )
        if not all(math.isfinite(c) for c in coeffs):
            raise chk.fail("coefficients", "finite numbers")
        return PolynomialDamper(tuple(coeffs), **common)
    vel = chk.numbers("velocity", 2)
    frc = chk.numbers("force", 2)
    if not all(math.isfinite(x) for x in vel + frc):
        raise chk.fail("velocity", "finite velocities and forces")
    if any(b <= a for a, b in pairwise(vel)):
        raise chk.fail("velocity", "strictly increasing velocities [m/s]")
    if len(frc) != len(vel):
        raise chk.fail("force", f"{len(vel)} forces [N], one per velocity")
    return TableDamper(tuple(vel), tuple(frc), **common)


def read_law_file(path: str | Path) -> DamperLaw:
    """Read a damper TOML file; every problem is a :class:`UserError` naming the file."""
    path = Path(path)
    try:
        with path.open("rb") as fh:
            doc = tomllib.load(fh)
    except FileNotFoundError:
        raise UserError(f"{path}: damper law file not found") from None
    except OSError as exc:
        raise UserError(f"{path}: cannot read damper law file ({exc.strerror})") from None
    except tomllib.TOMLDecodeError as exc:
        raise UserError(f"{path}: not valid TOML ({exc})") from None
    except UnicodeDecodeError as exc:
        raise UserError(
            f"{path}: not a UTF-8 text file (byte {exc.start}: {exc.reason}); a damper "
            "law file is TOML text"
        ) from None
    for key in doc:
        if key not in ("damper", "meta"):
            raise UserError(
                f"{path}: top-level key '{key}' is not known; expected a "
                "[damper] table (and optionally [meta])"
            )
    if not isinstance(doc.get("damper"), dict):
        raise UserError(f"{path}: key 'damper': expected a [damper] table")
    return law_from_dict(doc["damper"], source=str(path))


PRESET_FILES: dict[str, Path] = {
    "linear": PRESET_DIR / "linear.toml",
    "paper": PRESET_DIR / "paper.toml",
    "none": PRESET_DIR / "none.toml",
}
#: The shipped laws: "linear" (c = 2417.42 N s/m), "paper" (seed Table 2 polynomial) and "none"
#: (zero force, for an optional damper port).
PRESETS: dict[str, DamperLaw] = {name: read_law_file(p) for name, p in PRESET_FILES.items()}


def load_law(name_or_path: str, c: float | None = None) -> DamperLaw:
    """A preset ("linear", "paper") or a TOML file; ``c`` [N s/m] overrides a linear law's c."""
    if name_or_path in PRESETS:
        law = PRESETS[name_or_path]
    elif Path(name_or_path).is_file():
        law = read_law_file(name_or_path)
    else:
        raise UserError(
            f"{name_or_path}: damper law is neither a preset "
            f"({', '.join(PRESETS)}) nor an existing TOML file"
        )
    if c is None:
        return law
    if not isinstance(law, LinearDamper):
        raise UserError(
            f"{name_or_path}: a damping coefficient c applies only to a linear "
            f'damper law, but this law is of type "{law.type}"'
        )
    if not math.isfinite(c):
        raise UserError(f"{name_or_path}: c must be a finite number in N s/m, got {c}")
    return LinearDamper(
        c,
        name=law.name,
        description=f"linear damper, c = {c:g} N s/m",
        velocity_range=law.velocity_range,
        outside=law.outside,
    )
