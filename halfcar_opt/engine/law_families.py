"""Damper laws with free parameters: F(v; theta) as CasADi expressions, and the law they make.

The optimiser (``optimize damper``), the sweeps (``study damping``) and the law-coefficient
sensitivities (:mod:`halfcar_opt.engine.sensitivity`) vary the parameters ``theta`` of a family; :meth:`LawFamily.law` turns a numeric ``theta`` into the ordinary
:class:`~halfcar_opt.engine.dampers.DamperLaw` that ``simulate`` runs, and the family's symbolic force
equals that law's ``casadi`` force for the same ``theta`` (tests check it), so an objective
computed here is what a simulation of the saved law reports.

- :class:`LinearFamily`: ``F = c v``, theta = [c] [N s/m];
- :class:`ScaledFamily`: ``F = s F_base(v)``, theta = [s] [-] (for example the seed polynomial);
- :class:`PolynomialFamily`: a polynomial of chosen order over a valid range [lo, hi] m/s,
  continued linearly with the end slopes outside (range rule ``linear``), theta = coefficients
  highest power first [N, m/s];
- :class:`TableFamily`: a piecewise-linear law through (0, 0) on a velocity grid over the valid
  range, theta = the segment slopes [N s/m], bounded below by 0: monotone and passive by
  construction (and outside the range, continued with the end slopes);
- :class:`CoefficientFamily`: one coefficient of a polynomial law, theta = [a_K];
- :class:`FixedFamily`: one given law, no parameters;
- :class:`PerPortFamily`: one law of a base family per damper port, theta = the ports' thetas
  one after another; its :meth:`~PerPortFamily.law` is a mapping port name -> law, which
  :class:`~halfcar_opt.engine.system.ClosedLoop` takes.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from halfcar_opt.engine.dampers import (
    UNBOUNDED,
    DamperLaw,
    LinearDamper,
    PolynomialDamper,
    TableDamper,
    polynomial_force,
)
from halfcar_opt.errors import UserError


class LawFamily(ABC):
    """A damper law with ``n`` free parameters; ``scale`` gives their typical magnitudes."""

    name: str
    n: int

    @abstractmethod
    def casadi(self, v: Any, theta: Any) -> Any:
        """F [N] at deflection velocity v [m/s] for parameters theta (CasADi SX/MX)."""

    @abstractmethod
    def law(self, theta: np.ndarray, name: str = "") -> DamperLaw:
        """The ordinary damper law for numeric parameters theta."""

    def port_casadi(self, j: int, v: Any, theta: Any) -> Any:
        """F [N] of the j-th damper port (every port the same law unless a family says otherwise)."""
        return self.casadi(v, theta)

    @property
    def names(self) -> list[str]:
        """Name of each parameter (``theta_0``, ... unless the family has its own)."""
        return [f"theta_{i}" for i in range(self.n)]

    @property
    def scale(self) -> np.ndarray:
        """Typical magnitude of each parameter (the optimiser works in theta / scale)."""
        return np.ones(self.n)

    @property
    def lower(self) -> np.ndarray:
        """Lower bound of each parameter (-inf: free)."""
        return np.full(self.n, -np.inf)

    def describe(self) -> dict[str, Any]:
        """Family name and parameter count for reports."""
        return {"family": self.name, "parameters": self.n}


@dataclass(frozen=True)
class FixedFamily(LawFamily):
    """One given law (no parameters): the passive references (``linear``, ``paper``)."""

    base: DamperLaw
    n = 0

    @property
    def name(self) -> str:  # type: ignore[override]
        return self.base.name

    def casadi(self, v: Any, theta: Any) -> Any:
        return self.base.casadi(v)

    def law(self, theta: np.ndarray, name: str = "") -> DamperLaw:
        return self.base


@dataclass(frozen=True)
class LinearFamily(LawFamily):
    """``F = c v`` with theta = [c] [N s/m] (unbounded range)."""

    c_ref: float = 2000.0
    name = "linear"
    n = 1

    @property
    def names(self) -> list[str]:
        return ["c"]

    @property
    def scale(self) -> np.ndarray:
        return np.array([self.c_ref])

    def casadi(self, v: Any, theta: Any) -> Any:
        return theta[0] * v

    def law(self, theta: np.ndarray, name: str = "") -> DamperLaw:
        c = float(np.ravel(theta)[0])
        return LinearDamper(
            c, name=name or "linear", description=f"linear damper, c = {c:.6g} N s/m"
        )


@dataclass(frozen=True)
class ScaledFamily(LawFamily):
    """``F = s F_base(v)`` with theta = [s] [-]: the base law's force scaled (range rule kept)."""

    base: DamperLaw
    n = 1

    @property
    def name(self) -> str:  # type: ignore[override]
        return f"scale*{self.base.name}"

    @property
    def names(self) -> list[str]:
        return ["s"]

    def casadi(self, v: Any, theta: Any) -> Any:
        return theta[0] * self.base.casadi(v)

    def law(self, theta: np.ndarray, name: str = "") -> DamperLaw:
        s = float(np.ravel(theta)[0])
        b = self.base
        desc = f"{b.name} scaled by {s:.6g}"
        if isinstance(b, LinearDamper):
            return LinearDamper(
                s * b.c,
                name=name or desc,
                description=desc,
                velocity_range=b.velocity_range,
                outside=b.outside,
            )
        if isinstance(b, PolynomialDamper):
            return PolynomialDamper(
                tuple(s * c for c in b.coefficients),
                name=name or desc,
                description=desc,
                velocity_range=b.velocity_range,
                outside=b.outside,
            )
        raise UserError(
            f"damper law '{b.name}' of type \"{b.type}\": scaling is supported for "
            "linear and polynomial laws"
        )


@dataclass(frozen=True)
class CoefficientFamily(LawFamily):
    """A polynomial base law with its coefficient ``index`` (highest power first) free: theta = [a].

    Every range rule is linear in the coefficients, so F = F_base + (a - a_base) F_monomial with
    the monomial under the base's range and rule: the law :meth:`law` returns, exactly.
    """

    base: PolynomialDamper
    index: int
    n = 1

    @property
    def name(self) -> str:  # type: ignore[override]
        return f"{self.base.name}:a_{self.index + 1}"

    @property
    def scale(self) -> np.ndarray:
        return np.array([abs(self.base.coefficients[self.index]) or 1.0])

    def _monomial(self) -> PolynomialDamper:
        unit = tuple(1.0 if i == self.index else 0.0 for i in range(len(self.base.coefficients)))
        return PolynomialDamper(
            unit, velocity_range=self.base.velocity_range, outside=self.base.outside
        )

    def casadi(self, v: Any, theta: Any) -> Any:
        a0 = self.base.coefficients[self.index]
        return self.base.casadi(v) + (theta[0] - a0) * self._monomial().casadi(v)

    def law(self, theta: np.ndarray, name: str = "") -> DamperLaw:
        coeffs = list(self.base.coefficients)
        coeffs[self.index] = float(np.ravel(theta)[0])
        desc = f"{self.base.name} with a_{self.index + 1} = {coeffs[self.index]:.6g}"
        return PolynomialDamper(
            tuple(coeffs),
            name=name or desc,
            description=desc,
            velocity_range=self.base.velocity_range,
            outside=self.base.outside,
        )


@dataclass(frozen=True)
class PolynomialFamily(LawFamily):
    """Polynomial of ``order`` over ``velocity_range`` [m/s], linear with the end slopes outside.

    theta = the coefficients highest power first [N, m/s], as
    :class:`~halfcar_opt.engine.dampers.PolynomialDamper` with ``outside="linear"``; named
    ``a_1`` (of v^order) ... ``a_{order+1}`` (the constant) as in the seed's Table 2, where
    ``a_7`` is the coefficient of v of the 7th-order law.
    """

    order: int
    velocity_range: tuple[float, float]
    force_ref: float = 1000.0
    name = "polynomial"

    def __post_init__(self) -> None:
        lo, hi = self.velocity_range
        if not (np.isfinite(lo) and np.isfinite(hi) and lo < 0 < hi):
            raise UserError(
                f"polynomial damper: the valid velocity range must satisfy lo < 0 < hi "
                f"(finite, m/s), got [{lo}, {hi}]"
            )
        if not 1 <= int(self.order) <= 15:
            raise UserError(f"polynomial damper: order must be 1..15, got {self.order}")

    @property
    def n(self) -> int:  # type: ignore[override]
        return int(self.order) + 1

    @property
    def names(self) -> list[str]:
        return [f"a_{i + 1}" for i in range(self.n)]

    @property
    def scale(self) -> np.ndarray:
        v_ref = max(-self.velocity_range[0], self.velocity_range[1])
        powers = np.arange(self.order, -1, -1)
        return self.force_ref / v_ref**powers

    def raw(self, v: Any, theta: Any) -> Any:
        """The polynomial itself (no range rule) [N]."""
        return polynomial_force(v, [theta[i] for i in range(self.n)], ca)

    def raw_slope(self, v: Any, theta: Any) -> Any:
        """dF/dv of the polynomial [N s/m]."""
        k = self.order
        return polynomial_force(v, [(k - i) * theta[i] for i in range(k)], ca) if k else 0 * v

    def casadi(self, v: Any, theta: Any) -> Any:
        # the same expression as DamperLaw._evaluate with rule "linear"
        lo, hi = self.velocity_range
        vc = ca.fmin(ca.fmax(v, lo), hi)
        f = self.raw(vc, theta)
        f = f + self.raw_slope(hi, theta) * ca.fmax(v - hi, 0.0)
        return f + self.raw_slope(lo, theta) * ca.fmin(v - lo, 0.0)

    def law(self, theta: np.ndarray, name: str = "") -> DamperLaw:
        return PolynomialDamper(
            tuple(float(c) for c in np.ravel(theta)),
            name=name or "optimal",
            description=f"optimal passive polynomial, order {self.order}",
            velocity_range=self.velocity_range,
            outside="linear",
        )

    def embed(self, law: DamperLaw) -> np.ndarray:
        """theta of a linear or polynomial law of lower or equal order with the same range rule."""
        if isinstance(law, LinearDamper):
            coeffs = [law.c, 0.0]
        elif (
            isinstance(law, PolynomialDamper)
            and law.velocity_range == self.velocity_range
            and law.outside == "linear"
        ):
            coeffs = list(law.coefficients)
        else:
            raise UserError(
                f"damper law '{law.name}' cannot seed a polynomial of order {self.order} "
                f"over {list(self.velocity_range)} m/s (needs a linear law or a "
                "polynomial with the same range and rule 'linear')"
            )
        if len(coeffs) > self.n:
            raise UserError(f"damper law '{law.name}' has order {len(coeffs) - 1} > {self.order}")
        return np.concatenate([np.zeros(self.n - len(coeffs)), coeffs])

    def describe(self) -> dict[str, Any]:
        return {
            "family": self.name,
            "order": int(self.order),
            "velocity_range": list(self.velocity_range),
            "outside": "linear",
        }


@dataclass(frozen=True)
class TableFamily(LawFamily):
    """Piecewise-linear F(v) through (0, 0), ``segments`` segments over ``velocity_range`` [m/s].

    The knots are uniform on each side of 0 (0 is a knot; each side gets segments in proportion
    to its length, at least one). theta = the slopes [N s/m] of the segments from lo to hi, each
    >= 0 (:attr:`lower`), so F is monotone and F v >= 0; the law is the
    :class:`~halfcar_opt.engine.dampers.TableDamper` through the knots (range rule ``linear``: the end
    segments continue outside).
    """

    segments: int
    velocity_range: tuple[float, float]
    c_ref: float = 2000.0
    name = "table"

    def __post_init__(self) -> None:
        lo, hi = self.velocity_range
        if not (np.isfinite(lo) and np.isfinite(hi) and lo < 0 < hi):
            raise UserError(
                f"table damper: the valid velocity range must satisfy lo < 0 < hi "
                f"(finite, m/s), got [{lo}, {hi}]"
            )
        if not 2 <= int(self.segments) <= 200:
            raise UserError(
                f"table damper: the number of segments must be 2..200, got {self.segments}"
            )

    @property
    def n(self) -> int:  # type: ignore[override]
        return int(self.segments)

    @property
    def names(self) -> list[str]:
        return [f"slope_{i}" for i in range(self.n)]

    @property
    def scale(self) -> np.ndarray:
        return np.full(self.n, self.c_ref)

    @property
    def lower(self) -> np.ndarray:
        return np.zeros(self.n)

    @property
    def knots(self) -> np.ndarray:
        """The velocity grid [m/s], lo ... 0 ... hi (segments + 1 points)."""
        lo, hi = self.velocity_range
        n_neg = min(max(round(self.n * -lo / (hi - lo)), 1), self.n - 1)
        return np.concatenate(
            [np.linspace(lo, 0.0, n_neg + 1)[:-1], np.linspace(0.0, hi, self.n - n_neg + 1)]
        )

    @property
    def zero_knot(self) -> int:
        """Index of the knot v = 0."""
        return int(np.flatnonzero(self.knots == 0.0)[0])

    def knot_forces(self, theta: Any) -> Any:
        """F at the knots [N] (numpy or CasADi): cumulative slope x width outward from F(0) = 0."""
        widths, k = np.diff(self.knots), self.zero_knot
        lib = np if isinstance(theta, np.ndarray) else ca
        out = [0 * theta[0]]
        for i in range(k, self.n):
            out.append(out[-1] + theta[i] * widths[i])
        neg = [0 * theta[0]]
        for i in range(k - 1, -1, -1):
            neg.append(neg[-1] - theta[i] * widths[i])
        items = neg[:0:-1] + out
        return np.array(items, dtype=float) if lib is np else ca.vertcat(*items)

    def casadi(self, v: Any, theta: Any) -> Any:
        # TableDamper._evaluate with rule "linear": clamp, hinge formula, end slopes outside
        knots, lo, hi = self.knots, *self.velocity_range
        forces = self.knot_forces(theta)
        vc = ca.fmin(ca.fmax(v, lo), hi)
        f = forces[0] + theta[0] * (vc - knots[0])
        for i in range(1, self.n):
            f = f + (theta[i] - theta[i - 1]) * ca.fmax(vc - knots[i], 0.0)
        f = f + theta[self.n - 1] * ca.fmax(v - hi, 0.0)
        return f + theta[0] * ca.fmin(v - lo, 0.0)

    def law(self, theta: np.ndarray, name: str = "") -> DamperLaw:
        slopes = np.maximum(np.ravel(np.asarray(theta, dtype=float)), 0.0)
        return TableDamper(
            velocity=tuple(self.knots.tolist()),
            forces=tuple(self.knot_forces(slopes).tolist()),
            name=name or "optimal",
            outside="linear",
            description=f"optimal monotone passive table, {self.n} segments",
        )

    def embed(self, law: DamperLaw) -> np.ndarray:
        """Slopes of the chords of ``law`` between the knots, clipped at 0 (a monotone start)."""
        k = self.knots
        f = law.force(k) - law.force(0.0)
        return np.maximum(np.diff(f) / np.diff(k), 0.0)

    def describe(self) -> dict[str, Any]:
        return {
            "family": self.name,
            "segments": self.n,
            "velocity_range": list(self.velocity_range),
            "velocity": self.knots.tolist(),
            "outside": "linear",
        }


@dataclass(frozen=True)
class PerPortFamily(LawFamily):
    """One law of ``base`` per damper port (``ports``, in the model's order): theta stacks them."""

    base: PolynomialFamily | TableFamily
    ports: tuple[str, ...]

    @property
    def name(self) -> str:  # type: ignore[override]
        return f"{self.base.name} per port"

    @property
    def n(self) -> int:  # type: ignore[override]
        return self.base.n * len(self.ports)

    def part(self, j: int, theta: Any) -> Any:
        """theta of the j-th port."""
        return theta[j * self.base.n : (j + 1) * self.base.n]

    def casadi(self, v: Any, theta: Any) -> Any:
        raise TypeError("a per-port family has one law per port: use port_casadi")

    def port_casadi(self, j: int, v: Any, theta: Any) -> Any:
        return self.base.casadi(v, self.part(j, theta))

    @property
    def scale(self) -> np.ndarray:
        return np.tile(self.base.scale, len(self.ports))

    @property
    def lower(self) -> np.ndarray:
        return np.tile(self.base.lower, len(self.ports))

    def law(self, theta: np.ndarray, name: str = "") -> dict[str, DamperLaw]:  # type: ignore[override]
        theta = np.ravel(theta)
        return {
            port: self.base.law(self.part(j, theta), name=f"{name or 'optimal'}_{port}")
            for j, port in enumerate(self.ports)
        }

    def embed(self, law: DamperLaw) -> np.ndarray:
        """The same law on every port."""
        return np.tile(self.base.embed(law), len(self.ports))

    def describe(self) -> dict[str, Any]:
        return self.base.describe() | {"per_port": list(self.ports)}


def family_of(law: DamperLaw) -> tuple[LawFamily, np.ndarray]:
    """The family that reproduces ``law`` exactly, and the law's own parameters theta.

    Linear laws (F = c v, any range: the linear continuation is the same line) and polynomial
    laws with range rule ``linear`` have one; other laws raise a UserError naming the law.
    """
    if isinstance(law, LinearDamper) and (law.outside != "hold" or law.velocity_range == UNBOUNDED):
        return LinearFamily(), np.array([law.c])
    if isinstance(law, PolynomialDamper) and law.outside == "linear":
        family = PolynomialFamily(len(law.coefficients) - 1, law.velocity_range)
        return family, np.array(law.coefficients, dtype=float)
    raise UserError(
        f"damper law '{law.name}' ({law.type}, outside rule '{law.outside}'): "
        "coefficient sensitivities exist for linear laws and for polynomial laws with "
        'outside = "linear"'
    )
