"""Speed of the simulation engine against the baseline of docs/conventions.md §4, at matched accuracy.

Problem: the half-car with the ``paper`` damper on the irregular road (Eq. 9) at 12.5 m/s for
10 s, output every 1 ms.  Baseline: ``scipy.integrate.solve_ivp`` RK45 with a right-hand side
made by ``sympy.lambdify`` from the derived equations, rtol 1e-8, atol 1e-10.  Accuracy of each
path: the largest error of the body acceleration against a CVODES run at rtol 1e-12, relative
to its peak; the fixed-step RK4 takes the fewest substeps whose error does not exceed the
baseline's.  Every time is the median of ``repeats`` runs, measured side by side in one process.
"""

from __future__ import annotations

import platform
import statistics
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass

import casadi
import numpy as np
import scipy
import sympy as sp

from halfcar_opt.engine.dampers import DamperLaw, RangeWarning, load_law
from halfcar_opt.engine.excitation import RoadExcitation
from halfcar_opt.engine.integrators import Simulator
from halfcar_opt.engine.model import Model, load_model
from halfcar_opt.engine.roads import SineRoad
from halfcar_opt.engine.system import ClosedLoop

SPEED = 12.5
DURATION = 10.0
DT = 1e-3


@dataclass
class Timing:
    """Median wall time [s] of a path and its accuracy (max |error| / peak of body_acc)."""

    name: str
    seconds: float
    error: float
    runs: list[float]


def median_time(fn: Callable[[], object], repeats: int) -> tuple[float, list[float], object]:
    """Median wall time [s] of ``fn()`` over ``repeats`` calls, all times, last result."""
    times, result = [], None
    for _ in range(repeats):
        start = time.perf_counter()
        result = fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times), times, result


def lambdify_baseline(model: Model, law: DamperLaw, road: SineRoad, t: np.ndarray, p: np.ndarray):
    """The user's baseline: lambdified derived RHS, damper law in NumPy, SciPy RK45."""
    from scipy.integrate import solve_ivp

    from derive.lagrange import derive
    from derive.spec import load_spec

    derived = derive(load_spec(model.spec_path))
    f = sp.lambdify([derived.states, derived.inputs, derived.ports, derived.params], list(derived.rhs), "numpy")
    ports = sp.lambdify([derived.states, derived.inputs, derived.params], list(derived.port_kinematics), "numpy")
    L = p[model.param_names.index("l_1")] + p[model.param_names.index("l_2")]
    x0 = model.x_equilibrium(p)

    def rhs(tt: float, x: np.ndarray) -> list[float]:
        u = [road.height(SPEED * tt), road.height(SPEED * tt - L)]
        dv = ports(x, u, p)
        return f(x, u, [float(law.force(dv[1])), float(law.force(dv[3]))], p)

    def run() -> np.ndarray:
        sol = solve_ivp(rhs, (t[0], t[-1]), x0, method="RK45", t_eval=t, rtol=1e-8, atol=1e-10)
        return sol.y

    return run


def run_benchmark(repeats: int = 5, log: Callable[[str], None] = print) -> dict:
    """All figures of the simulation benchmark as a JSON-ready dict."""
    model = load_model("halfcar")
    p = model.params()
    law = load_law("paper")
    road = SineRoad()
    t = np.arange(round(DURATION / DT) + 1) * DT
    system = ClosedLoop(model, law)
    excitation = RoadExcitation(model, road)
    acc = model.outputs.index("body_acc")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RangeWarning)
        return _measure(model, p, law, road, t, system, excitation, acc, repeats, log)


def _measure(model: Model, p: np.ndarray, law: DamperLaw, road: SineRoad, t: np.ndarray, system: ClosedLoop,
             excitation: RoadExcitation, acc: int, repeats: int, log: Callable[[str], None]) -> dict:

    reference = Simulator(system, excitation, t, "cvodes", rtol=1e-12, atol=1e-14).run(p, SPEED).Y[acc]
    peak = float(np.max(np.abs(reference)))

    def error_of(X: np.ndarray) -> float:
        _, Y = system.trajectory(X, excitation.values(t, SPEED, p), p)
        return float(np.max(np.abs(Y[acc] - reference)) / peak)

    log("baseline: solve_ivp RK45 + sympy.lambdify (rtol 1e-8, atol 1e-10) ...")
    base_run = lambdify_baseline(model, law, road, t, p)
    base_s, base_times, X_base = median_time(base_run, repeats)
    baseline = Timing("baseline", base_s, error_of(X_base), base_times)
    log(f"  {base_s:.3f} s, error {baseline.error:.2e}")

    cv = None
    for rtol in (1e-8, 1e-9, 1e-10):
        sim = Simulator(system, excitation, t, "cvodes", rtol=rtol, atol=rtol * 1e-2)
        cv_s, cv_times, res = median_time(lambda sim=sim: sim.run(p, SPEED, check_range=False), repeats)
        cv = Timing(f"cvodes (rtol {rtol:g})", cv_s, error_of(res.X), cv_times)
        if cv.error <= baseline.error:
            break
    log(f"{cv.name}: {cv.seconds:.4f} s, error {cv.error:.2e}, {base_s / cv.seconds:.0f}x")

    rk4 = None
    for substeps in (1, 2, 4, 8):
        sim = Simulator(system, excitation, t, "rk4", substeps=substeps)
        rk_s, rk_times, res = median_time(lambda sim=sim: sim.run(p, SPEED, check_range=False), repeats)
        rk4 = Timing(f"rk4 (h = {DT / substeps * 1e3:g} ms)", rk_s, error_of(res.X), rk_times)
        if rk4.error <= baseline.error:
            break
    log(f"{rk4.name}: {rk4.seconds:.4f} s, error {rk4.error:.2e}, {base_s / rk4.seconds:.0f}x")

    from halfcar_opt.engine.scenario import IRREGULAR_DURATION, SWEEP_SPEEDS

    sweep_t = np.arange(round(IRREGULAR_DURATION / DT) + 1) * DT
    sims = [Simulator(ClosedLoop(model, load_law(name)), excitation, sweep_t, "rk4") for name in ("linear", "paper")]
    sweep_s, sweep_times, _ = median_time(lambda: [s.run_many(p, list(SWEEP_SPEEDS)) for s in sims], repeats)
    log(f"RMS sweep ({len(SWEEP_SPEEDS)} speeds x 2 dampers, {IRREGULAR_DURATION:g} s each, rk4 1 ms): "
        f"{sweep_s:.3f} s")
    return {
        "problem": f"half-car, paper damper, irregular road (Eq. 9) at {SPEED} m/s, {DURATION} s, output dt {DT} s",
        "repeats": repeats,
        "baseline": vars(baseline),
        "cvodes": {**vars(cv), "speedup": base_s / cv.seconds},
        "rk4": {**vars(rk4), "speedup": base_s / rk4.seconds},
        "sweep": {"seconds": sweep_s, "runs": sweep_times, "speeds": len(SWEEP_SPEEDS), "dampers": 2,
                  "duration_s": IRREGULAR_DURATION},
        "machine": machine_info(),
    }


def machine_info() -> dict:
    """Where the figures were measured."""
    import os

    return {"platform": platform.platform(), "processor": platform.processor() or platform.machine(),
            "cpus": os.cpu_count(), "python": platform.python_version(), "casadi": casadi.__version__,
            "numpy": np.__version__, "scipy": scipy.__version__, "sympy": sp.__version__,
            "date": time.strftime("%Y-%m-%d")}
