"""Damper laws with free parameters: F(v; theta) as CasADi expressions, and the law they make.

The optimiser (``optimize damper``) and the sweeps (``study damping``) vary the parameters
``theta`` of a family; :meth:`LawFamily.law` turns a numeric ``theta`` into the ordinary
:class:`~halfcar_opt.dampers.DamperLaw` that ``simulate`` runs, and the family's symbolic force
equals that law's ``casadi`` force for the same ``theta`` (tests check it), so an objective
computed here is what a simulation of the saved law reports.

- :class:`LinearFamily`: ``F = c v``, theta = [c] [N s/m];
- :class:`ScaledFamily`: ``F = s F_base(v)``, theta = [s] [-] (for example the seed polynomial);
- :class:`PolynomialFamily`: a polynomial of chosen order over a valid range [lo, hi] m/s,
  continued linearly with the end slopes outside (range rule ``linear``), theta = coefficients
  highest power first [N, m/s];
- :class:`FixedFamily`: one given law, no parameters.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from halfcar_opt.dampers import DamperLaw, LinearDamper, PolynomialDamper, polynomial_force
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

    @property
    def scale(self) -> np.ndarray:
        """Typical magnitude of each parameter (the optimiser works in theta / scale)."""
        return np.ones(self.n)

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
    def scale(self) -> np.ndarray:
        return np.array([self.c_ref])

    def casadi(self, v: Any, theta: Any) -> Any:
        return theta[0] * v

    def law(self, theta: np.ndarray, name: str = "") -> DamperLaw:
        c = float(np.ravel(theta)[0])
        return LinearDamper(c, name=name or "linear", description=f"linear damper, c = {c:.6g} N s/m")


@dataclass(frozen=True)
class ScaledFamily(LawFamily):
    """``F = s F_base(v)`` with theta = [s] [-]: the base law's force scaled (range rule kept)."""

    base: DamperLaw
    n = 1

    @property
    def name(self) -> str:  # type: ignore[override]
        return f"scale*{self.base.name}"

    def casadi(self, v: Any, theta: Any) -> Any:
        return theta[0] * self.base.casadi(v)

    def law(self, theta: np.ndarray, name: str = "") -> DamperLaw:
        s = float(np.ravel(theta)[0])
        b = self.base
        desc = f"{b.name} scaled by {s:.6g}"
        if isinstance(b, LinearDamper):
            return LinearDamper(s * b.c, name=name or desc, description=desc,
                                velocity_range=b.velocity_range, outside=b.outside)
        if isinstance(b, PolynomialDamper):
            return PolynomialDamper(tuple(s * c for c in b.coefficients), name=name or desc,
                                    description=desc, velocity_range=b.velocity_range,
                                    outside=b.outside)
        raise UserError(f"damper law '{b.name}' of type \"{b.type}\": scaling is supported for "
                        "linear and polynomial laws")


@dataclass(frozen=True)
class PolynomialFamily(LawFamily):
    """Polynomial of ``order`` over ``velocity_range`` [m/s], linear with the end slopes outside.

    theta = [a_order, ..., a_1, a_0] (highest power first, N and m/s), as
    :class:`~halfcar_opt.dampers.PolynomialDamper` with ``outside="linear"``.
    """

    order: int
    velocity_range: tuple[float, float]
    force_ref: float = 1000.0
    name = "polynomial"

    def __post_init__(self) -> None:
        lo, hi = self.velocity_range
        if not (np.isfinite(lo) and np.isfinite(hi) and lo < 0 < hi):
            raise UserError(f"polynomial damper: the valid velocity range must satisfy lo < 0 < hi "
                            f"(finite, m/s), got [{lo}, {hi}]")
        if not 1 <= int(self.order) <= 15:
            raise UserError(f"polynomial damper: order must be 1..15, got {self.order}")

    @property
    def n(self) -> int:  # type: ignore[override]
        return int(self.order) + 1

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
        return PolynomialDamper(tuple(float(c) for c in np.ravel(theta)), name=name or "optimal",
                                description=f"optimal passive polynomial, order {self.order}",
                                velocity_range=self.velocity_range, outside="linear")

    def embed(self, law: DamperLaw) -> np.ndarray:
        """theta of a linear or polynomial law of lower or equal order with the same range rule."""
        if isinstance(law, LinearDamper):
            coeffs = [law.c, 0.0]
        elif isinstance(law, PolynomialDamper) and law.velocity_range == self.velocity_range \
                and law.outside == "linear":
            coeffs = list(law.coefficients)
        else:
            raise UserError(f"damper law '{law.name}' cannot seed a polynomial of order {self.order} "
                            f"over {list(self.velocity_range)} m/s (needs a linear law or a "
                            "polynomial with the same range and rule 'linear')")
        if len(coeffs) > self.n:
            raise UserError(f"damper law '{law.name}' has order {len(coeffs) - 1} > {self.order}")
        return np.concatenate([np.zeros(self.n - len(coeffs)), coeffs])

    def describe(self) -> dict[str, Any]:
        return {"family": self.name, "order": int(self.order),
                "velocity_range": list(self.velocity_range), "outside": "linear"}
