"""The consistency chain of the optimal-damping results: active <= semi-active <= optimal passive
<= min(paper, best linear), summed over the scenarios (``optimize damper --chain``).

Each set contains the next (a passive law is one semi-active force trajectory, a semi-active one
is an active one), so on the same discretisation the optima must be ordered; a broken chain
means an optimiser stopped early.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np

from halfcar_opt.engine.model import Model
from halfcar_opt.engine.parallel import map_jobs
from halfcar_opt.optimize.damper import DamperDesign
from halfcar_opt.optimize.force import ForceOptimizer, WarmStart
from halfcar_opt.optimize.ride_problem import RideScenario, RideSpec, scenario_data


def consistency_chain(
    model: Model,
    p: np.ndarray,
    scenarios: list[RideScenario],
    spec: RideSpec,
    design: DamperDesign,
    progress: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Semi-active (warm-started from the optimal law) then active optima per scenario [m/s^2].

    Returns ``per_scenario`` rows, summed ``total`` objectives, whether the chain ``holds`` and
    the wall ``seconds`` it took; ``progress`` receives one line per scenario as it arrives (in
    this process, longest grids first). The optimizers are built once per grid and mode; the scenarios are solved on
    :func:`~halfcar_opt.engine.parallel.map_jobs` workers (``HALFCAR_OPT_WORKERS``).
    """
    t0 = time.perf_counter()
    built: dict[tuple, ForceOptimizer] = {}
    for sc in scenarios:  # built once per grid and mode, before the workers fork
        for mode in ("semi-active", "active"):
            key = (sc.n_steps, sc.dt, mode)
            if key not in built:
                built[key] = ForceOptimizer(model, p, sc.n_steps, sc.dt, spec, mode)

    def job(sc: RideScenario) -> Callable[[], dict[str, Any]]:
        def run() -> dict[str, Any]:
            d = scenario_data(model, p, sc)
            semi_opt = built[(sc.n_steps, sc.dt, "semi-active")]
            warm = semi_opt.warm_start(d, design.optimal.law)
            semi = semi_opt.solve(d, warm)
            act = built[(sc.n_steps, sc.dt, "active")].solve(
                d, WarmStart(semi.X, semi.F, "semi-active", semi.objective, semi.objective)
            )
            return {
                "scenario": sc.label,
                "active": act.objective,
                "semi-active": semi.objective,
                "optimal_passive": warm.law_objective,
                "optimal_passive_replayed": warm.objective,
                "active_status": act.status,
                "semi-active_status": semi.status,
            }

        return run

    def arrived(_: int, r: dict[str, Any]) -> None:
        if progress is not None:
            progress(
                f"chain {r['scenario']}: active {r['active']:.5g} <= semi-active "
                f"{r['semi-active']:.5g} <= optimal passive {r['optimal_passive']:.5g}"
            )

    # the longest grids first, so that two workers end at about the same time
    order = sorted(range(len(scenarios)), key=lambda i: -scenarios[i].n_steps)
    rows = map_jobs([job(scenarios[i]) for i in order], on_result=arrived)
    per = [rows[order.index(i)] for i in range(len(scenarios))]
    total = {
        "active": sum(r["active"] for r in per),
        "semi-active": sum(r["semi-active"] for r in per),
        "optimal_passive": sum(r["optimal_passive"] for r in per),
        "paper": design.paper.total,
        "best_linear": design.linear.total,
    }
    holds = (
        total["active"]
        <= total["semi-active"]
        <= total["optimal_passive"]
        <= min(total["paper"], total["best_linear"])
    )
    return {
        "per_scenario": per,
        "total": total,
        "holds": bool(holds),
        "seconds": time.perf_counter() - t0,
    }
