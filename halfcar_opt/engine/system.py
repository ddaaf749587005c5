"""A model closed with its port laws: x' = f(x, u, F(d, v), p), the system an integrator runs.

Damper ports take a :class:`~halfcar_opt.engine.dampers.DamperLaw` of their deflection velocity;
point-force ports (actuators) default to zero force.  The same object gives the CasADi
expressions (for CVODES, RK4 and optimisation) and the NumPy evaluation of port forces and
output channels on a simulated trajectory.
"""

from __future__ import annotations

from collections.abc import Mapping
from functools import cached_property

import casadi as ca
import numpy as np

from halfcar_opt.engine.dampers import DamperLaw, RangeReport, warn_if_outside
from halfcar_opt.engine.model import Model, Sym
from halfcar_opt.errors import UserError


class ClosedLoop:
    """``model`` with a law per damper port (one law for all, or a mapping port name -> law)."""

    def __init__(self, model: Model, laws: DamperLaw | Mapping[str, DamperLaw | None] | None):
        self.model = model
        if laws is None or isinstance(laws, DamperLaw):
            self.laws = {
                name: (laws if kind == "damper" else None)
                for name, kind in zip(model.ports, model.port_types, strict=True)
            }
        else:
            unknown = set(laws) - set(model.ports)
            if unknown:
                raise UserError(
                    f"model '{model.name}' has no port(s) {sorted(unknown)} (ports: {model.ports})"
                )
            self.laws = {name: laws.get(name) for name in model.ports}

    def describe(self) -> str:
        """``port=law`` pairs for reports."""
        return ", ".join(f"{k}={v.name if v else 'zero'}" for k, v in self.laws.items())

    def port_forces_casadi(self, dv: ca.SX | ca.MX) -> list:
        """Port forces [N] from port kinematics (d0, v0, d1, v1, ...), symbolic."""
        return [
            law.casadi(dv[2 * i + 1]) if law is not None else 0 * dv[2 * i + 1]
            for i, law in enumerate(self.laws.values())
        ]

    def port_forces(self, dv: np.ndarray) -> np.ndarray:
        """Port forces [N], shape (nf, N), from port kinematics (2 nf, N)."""
        n = dv.shape[1:]
        return (
            np.stack(
                [
                    law.force(dv[2 * i + 1]) if law is not None else np.zeros(n)
                    for i, law in enumerate(self.laws.values())
                ]
            )
            if self.laws
            else np.zeros((0, *n))
        )

    def expressions(self, x: Sym, u: Sym, p: Sym) -> dict[str, Sym]:
        """Symbolic closed-loop ``rhs``, ``outputs`` (absolute) and port ``forces``."""
        m = self.model
        dv = ca.vertcat(*m.module.port_kinematics(x, u, p, ca)) if m.nf else type(x)(0, 1)
        forces = ca.vertcat(*self.port_forces_casadi(dv)) if m.nf else type(x)(0, 1)
        e = m.casadi_expressions(x, u, forces, p)
        return {"rhs": e["rhs"], "outputs": e["outputs"], "forces": forces, "ports": dv}

    @cached_property
    def functions(self) -> dict[str, ca.Function]:
        """SX Functions ``rhs(x, u, p)`` and ``outputs(x, u, p)`` (absolute outputs)."""
        m = self.model
        x, u, p = ca.SX.sym("x", m.nx), ca.SX.sym("u", m.nu), ca.SX.sym("p", m.np)
        e = self.expressions(x, u, p)
        return {
            "rhs": ca.Function("closed_loop_rhs", [x, u, p], [e["rhs"]], ["x", "u", "p"], ["xdot"]),
            "outputs": ca.Function(
                "closed_loop_outputs", [x, u, p], [e["outputs"]], ["x", "u", "p"], ["y"]
            ),
        }

    def rhs_numpy(self, x: np.ndarray, u: np.ndarray, p: np.ndarray) -> np.ndarray:
        """Closed-loop x' with NumPy (for SciPy integrators)."""
        m = self.model
        xs = np.asarray(x, dtype=float).reshape(m.nx, -1)
        us = np.asarray(u, dtype=float).reshape(m.nu, -1)
        F = self.port_forces(m.port_kinematics(xs, us, p))
        return m.rhs(xs, us, F, p).reshape(np.shape(x))

    def trajectory(
        self, X: np.ndarray, U: np.ndarray, p: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Port forces (nf, N) and reported output channels (ny, N) along a trajectory."""
        m = self.model
        F = self.port_forces(m.port_kinematics(X, U, p))
        return F, m.output_values(X, U, F, p)

    def range_reports(
        self,
        X: np.ndarray,
        U: np.ndarray,
        p: np.ndarray,
        where: str = "",
        rates: np.ndarray | None = None,
    ) -> list[RangeReport]:
        """Warn (and report) where a damper law was used outside its valid velocity range.

        ``rates`` (nf, N) [m/s]: the port rates along the run when known (the compiled kernel
        returns them), else computed from the states ``X`` and inputs ``U``.
        """
        if rates is None:
            rates = self.model.port_kinematics(X, U, p)[1::2]
        return [
            warn_if_outside(law, rates[i], where=f"{where}{' ' if where else ''}port {name}")
            for i, (name, law) in enumerate(self.laws.items())
            if law is not None
        ]
