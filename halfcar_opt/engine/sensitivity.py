"""Exact gradients of a run's metric with respect to spec parameters and damper-law coefficients.

:func:`sensitivity` differentiates a metric of the reported channels through the discretisation
the :class:`~halfcar_opt.engine.integrators.Simulator` itself uses: CVODES or CasADi's ``rk``
(forward or adjoint integrator sensitivities) or the fixed-step RK4 rollout (algorithmic
differentiation of the steps). Spec parameters are named as in the spec (``M``, ``k_t``, ...);
the coefficients of the damper law of a run are named by the law's family
(:func:`~halfcar_opt.engine.law_families.family_of`): ``a_1`` ... ``a_8`` for the seed's
7th-order polynomial (``a_7`` multiplies v, as in the seed's Table 2), ``c`` for a linear law.
A coefficient is shared by every port the law drives (both dampers of the half-car), so its
derivative is that of editing the law file.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import casadi as ca
import numpy as np

from halfcar_opt.engine.dampers import DamperLaw
from halfcar_opt.engine.integrators import Simulator, gradient_expression, rk4_step
from halfcar_opt.engine.law_families import LawFamily, family_of
from halfcar_opt.errors import UserError

Metric = Callable[[ca.MX], ca.MX]


def law_of(sim: Simulator) -> DamperLaw:
    """The one damper law the simulator's damper ports share (UserError when there is none or several)."""
    laws = {id(law): law for law in sim.system.laws.values() if law is not None}
    if len(laws) != 1:
        raise UserError(
            f"law-coefficient sensitivities need one damper law shared by the damper ports; "
            f"this run has {sim.system.describe() or 'no ports'}"
        )
    return next(iter(laws.values()))


def _law_functions(
    sim: Simulator, law: DamperLaw, family: LawFamily
) -> tuple[ca.Function, ca.Function]:
    """Closed-loop ``rhs(x, u, z)`` and absolute ``outputs(x, u, z)`` with z = [p; theta]."""
    m = sim.model
    x, u, z = ca.SX.sym("x", m.nx), ca.SX.sym("u", m.nu), ca.SX.sym("z", m.np + family.n)
    p, theta = z[: m.np], z[m.np :]
    dv = ca.vertcat(*m.module.port_kinematics(x, u, p, ca))
    forces = []
    for i, port_law in enumerate(sim.system.laws.values()):
        v = dv[2 * i + 1]
        forces.append(
            family.casadi(v, theta)
            if port_law is law
            else (port_law.casadi(v) if port_law is not None else 0 * v)
        )
    e = m.casadi_expressions(x, u, ca.vertcat(*forces), p)
    return (
        ca.Function("law_rhs", [x, u, z], [e["rhs"]], ["x", "u", "p"], ["xdot"]),
        ca.Function("law_outputs", [x, u, z], [e["outputs"]], ["x", "u", "p"], ["y"]),
    )


def law_channels(
    sim: Simulator,
    law: DamperLaw,
    family: LawFamily,
    z: ca.MX,
    speed: float | None,
    p_value: np.ndarray,
) -> ca.MX:
    """Reported channels (ny, N+1) on ``sim``'s grid as an MX expression of z = [p; theta].

    ``law`` (on the ports it drives) is replaced by ``family`` at parameters theta; ``p_value``
    fixes what does not depend on z here, as in :meth:`Simulator.symbolic_channels`.
    """
    m = sim.model
    speed = sim.forward_speed(speed)
    p = z[: m.np]
    rhs, outputs = _law_functions(sim, law, family)
    x0 = sim.initial_state(p, p_value)
    if sim.method in ("cvodes", "rk"):
        xs, zs, vs, ts = (
            ca.SX.sym("x", m.nx),
            ca.SX.sym("z", z.numel()),
            ca.SX.sym("V"),
            ca.SX.sym("t"),
        )
        dae = {
            "x": xs,
            "p": ca.vertcat(zs, vs),
            "t": ts,
            "ode": rhs(xs, sim.excitation.casadi(ts, vs, zs[: m.np]), zs),
        }
        integrator = ca.integrator(
            "law_sim", sim.method, dae, float(sim.t[0]), sim.t[1:].tolist(), sim.integrator_options
        )
        X = ca.horzcat(x0, integrator(x0=x0, p=ca.vertcat(z, speed))["xf"])
    elif sim.method == "rk4":
        fine, mid = sim.stage_times()
        u_fine = sim.excitation.symbolic_values(fine, speed, p, p_value)
        u_mid = sim.excitation.symbolic_values(mid, speed, p, p_value)
        steps = rk4_step(rhs, "law_rk4_step").mapaccum(fine.size - 1)
        X_fine = steps(x0, u_fine[:, :-1], u_mid, u_fine[:, 1:], z, np.diff(fine)[None, :])
        X = ca.horzcat(x0, X_fine[:, list(range(sim.substeps - 1, fine.size - 1, sim.substeps))])
    else:
        raise UserError("sensitivities need the cvodes, rk4 or rk integrator")
    U = sim.excitation.symbolic_values(sim.t, speed, p, p_value)
    Y = outputs.map(sim.t.size)(X, U, z)
    # reported about the static equilibrium with zero port forces, as Simulator.run reports
    offset = m.casadi["outputs"](x0, np.zeros(m.nu), np.zeros(m.nf), p) * ca.DM(
        m.from_equilibrium.astype(float)
    )
    return Y - ca.repmat(offset, 1, sim.t.size)


def sensitivity(
    sim: Simulator,
    metric: Metric,
    p: np.ndarray,
    wrt: Sequence[str],
    speed: float | None = None,
    mode: str = "forward",
) -> tuple[float, np.ndarray]:
    """``metric(Y)`` of a run and its gradient w.r.t. ``wrt``: spec parameters and/or coefficients
    of the run's damper law (see the module docstring for the names).

    ``mode``: ``forward`` (one direction at a time; CVODES forward sensitivities of three or more
    joint directions are wrong, casadi issue 4383) or ``adjoint``.
    """
    m = sim.model
    p = np.asarray(p, dtype=float)
    wrt = list(wrt)
    if all(name in m.param_names for name in wrt):
        return sim.sensitivity(metric, p, wrt, speed, mode)
    law = law_of(sim)
    family, theta = family_of(law)
    idx = []
    for name in wrt:
        if name in m.param_names:
            idx.append(m.param_names.index(name))
        elif name in family.names:
            idx.append(m.np + family.names.index(name))
        else:
            raise UserError(
                f"cannot differentiate with respect to '{name}': it is neither a parameter of "
                f"model '{m.name}' ({', '.join(m.param_names)}) nor a coefficient of damper "
                f"law '{law.name}' ({', '.join(family.names)})"
            )
    z = ca.MX.sym("z", m.np + family.n)
    J = metric(law_channels(sim, law, family, z, speed, p))
    value, grad = ca.Function("law_sens", [z], [J, gradient_expression(J, z, idx, mode)])(
        np.concatenate([p, theta])
    )
    return float(value), np.array(grad).ravel()
