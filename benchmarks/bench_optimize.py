"""Benchmark of optimize force, optimize damper (with the consistency chain) and a sweep.

Writes benchmarks/results/optimize.json and the docs figures. Run from the repo root:

    python benchmarks/bench_optimize.py [--quick]

Targets (issue 5): optimize force on a 10 s bump at 1000 intervals < 10 s; optimize damper
over 8 scenarios < 2 min; a 10,000-run sweep < 60 s.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from pathlib import Path

import numpy as np

from halfcar_opt.engine.dampers import load_law
from halfcar_opt.engine.law_families import PolynomialFamily
from halfcar_opt.engine.model import load_model
from halfcar_opt.optimize.damper import DEFAULT_LAW_FORCE_MAX, design_damper
from halfcar_opt.optimize.force import ForceOptimizer, WarmStart
from halfcar_opt.optimize.report import plot_forces, plot_optimal_laws, plot_sweep
from halfcar_opt.optimize.ride_problem import (
    RideSpec,
    make_ride_scenario,
    parse_ride_scenarios,
    scenario_data,
)
from halfcar_opt.optimize.sweep import SweepSpec, best_per_speed, run_local

ROOT = Path(__file__).resolve().parent.parent
FIG = ROOT / "docs" / "figures"


def bench_force(model, p, repeats: int) -> dict:
    """Active (and once semi-active) on a 10 s bump at 5 m/s, 1000 intervals of 0.01 s."""
    sc = make_ride_scenario(model, p, "bump", 5.0, dt=0.01, t_end=10.0)
    spec = RideSpec()
    times, result = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        d = scenario_data(model, p, sc)
        opt = ForceOptimizer(model, p, sc.n_steps, sc.dt, spec, "active")
        warm = opt.warm_start(d, load_law("paper"))
        result = opt.solve(d, warm)
        times.append(time.perf_counter() - t0)
    t0 = time.perf_counter()
    opt.solve(d, warm)
    t_resolve = time.perf_counter() - t0
    t0 = time.perf_counter()
    semi_opt = ForceOptimizer(model, p, sc.n_steps, sc.dt, spec, "semi-active")
    semi = semi_opt.solve(d, semi_opt.warm_start(d, load_law("paper")))
    t_semi = time.perf_counter() - t0
    rates = lambda X: model.port_kinematics(X, d.U, p)[1::2]  # noqa: E731
    lin = semi_opt.warm_start(d, load_law("linear"))
    plot_forces(
        sc.t,
        {
            "semi-active optimum": (semi.F, rates(semi.X)),
            "paper law": (warm.F, rates(warm.X)),
            "linear law": (lin.F, rates(lin.X)),
        },
        model.ports,
        FIG / "optimize_force.png",
        "bump 0.03 m at 5 m/s: semi-active optimum vs passive",
    )
    return {
        "scenario": sc.describe(),
        "intervals": sc.n_steps,
        "active_wall_s_median": statistics.median(times),
        "active_wall_s_all": times,
        "active_resolve_s": t_resolve,
        "active_iterations": result.iterations,
        "active_objective": result.objective,
        "paper_objective": warm.law_objective,
        "linear_objective": lin.law_objective,
        "semi_active_wall_s": t_semi,
        "semi_active_iterations": semi.iterations,
        "semi_active_status": semi.status,
        "semi_active_objective": semi.objective,
    }


def bench_damper(model, p, dt: float, chain: bool) -> dict:
    """Optimal order-7 law over the 8 default scenarios, then the chain on the same scenarios."""
    scs = parse_ride_scenarios(model, p, None, dt=dt)
    spec = RideSpec(force_max=DEFAULT_LAW_FORCE_MAX)
    fam = PolynomialFamily(7, load_law("paper").velocity_range)
    t0 = time.perf_counter()
    design = design_damper(model, p, scs, spec, fam, load_law("paper"), n_random=2)
    wall = time.perf_counter() - t0
    v_seen = max(
        v
        for s in design.optimal.scenarios
        for k, v in s.summary.items()
        if k.startswith("peak_defl_vel")
    )
    plot_optimal_laws(
        [design.optimal.law, load_law("paper"), design.linear.law],
        0.9,
        FIG / "optimize_damper.png",
        "optimal passive law (8 seed scenarios)",
        v_seen,
    )
    out = {
        "scenarios": [s.label for s in scs],
        "dt": dt,
        "wall_s": wall,
        "objective": {
            "optimal": design.optimal.total,
            "paper": design.paper.total,
            "best_linear": design.linear.total,
        },
        "best_linear_c": design.best_linear_c,
        "coefficients": list(design.optimal.law.coefficients),
        "starts": design.optimum.starts,
        "per_scenario": [
            {
                "scenario": a.scenario.label,
                "optimal": a.objective,
                "paper": b.objective,
                "best_linear": c.objective,
            }
            for a, b, c in zip(
                design.optimal.scenarios,
                design.paper.scenarios,
                design.linear.scenarios,
                strict=True,
            )
        ],
    }
    if chain:
        rows, built = [], {}
        t0 = time.perf_counter()
        for sc in scs:
            d = scenario_data(model, p, sc)
            for mode in ("semi-active", "active"):
                key = (sc.n_steps, mode)
                if key not in built:
                    built[key] = ForceOptimizer(model, p, sc.n_steps, sc.dt, spec, mode)
            warm = built[(sc.n_steps, "semi-active")].warm_start(d, design.optimal.law)
            semi = built[(sc.n_steps, "semi-active")].solve(d, warm)
            act = built[(sc.n_steps, "active")].solve(
                d, WarmStart(semi.X, semi.F, "semi-active", semi.objective, semi.objective)
            )
            rows.append(
                {
                    "scenario": sc.label,
                    "active": act.objective,
                    "semi_active": semi.objective,
                    "optimal_passive": warm.law_objective,
                    "semi_active_status": semi.status,
                    "semi_active_iterations": semi.iterations,
                }
            )
            print(rows[-1], flush=True)
        tot = {k: sum(r[k] for r in rows) for k in ("active", "semi_active", "optimal_passive")}
        tot |= {"paper": design.paper.total, "best_linear": design.linear.total}
        out["chain"] = {
            "per_scenario": rows,
            "total": tot,
            "wall_s": time.perf_counter() - t0,
            "holds": tot["active"]
            <= tot["semi_active"]
            <= tot["optimal_passive"]
            <= min(tot["paper"], tot["best_linear"]),
        }
    return out


def bench_sweep() -> dict:
    """10,000 runs: 2500 linear coefficients x the seed's 4 bump speeds, default grids."""
    model = load_model("halfcar")
    sweep = SweepSpec(
        "c", tuple(np.linspace(300.0, 10000.0, 2500).tolist()), (2.5, 5.0, 7.5, 10.0), ("bump",)
    )
    run_local(sweep, progress=False)  # compile once (cached .so) before timing
    times = []
    for _ in range(3):
        t0 = time.perf_counter()
        df = run_local(sweep, progress=False)
        times.append(time.perf_counter() - t0)
    best = best_per_speed(sweep, df)
    small = SweepSpec(
        "c",
        tuple(np.linspace(300.0, 10000.0, 60).tolist()),
        (2.5, 5.0, 7.5, 10.0),
        ("bump", "sine"),
    )
    sdf = run_local(small, progress=False)
    plot_sweep(sdf, best_per_speed(small, sdf), "c", FIG / "study_damping.png")
    return {
        "runs": sweep.size,
        "wall_s_median": statistics.median(times),
        "wall_s_all": times,
        "rk4_steps_total": len(sweep.values)
        * sum(
            make_ride_scenario(model, model.param_defaults, "bump", v).n_steps for v in sweep.speeds
        ),
        "best_per_speed": best.to_dict(orient="records"),
    }


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--quick", action="store_true", help="skip the consistency chain")
    args = parser.parse_args()
    model = load_model("halfcar")
    p = model.param_defaults
    FIG.mkdir(parents=True, exist_ok=True)
    results = {
        "machine": {
            "cpus": os.cpu_count(),
            "python": platform.python_version(),
            "processor": platform.processor() or platform.machine(),
        }
    }
    results["sweep"] = bench_sweep()
    print("sweep", results["sweep"]["wall_s_median"], flush=True)
    results["force"] = bench_force(model, p, repeats=5)
    print("force", results["force"]["active_wall_s_median"], flush=True)
    results["damper"] = bench_damper(model, p, 0.005, chain=not args.quick)
    print("damper", results["damper"]["wall_s"], flush=True)
    out = ROOT / "benchmarks" / "results" / "optimize.json"
    out.write_text(json.dumps(results, indent=2) + "\n")
    print(json.dumps({k: v for k, v in results.items() if k != "machine"}, indent=2)[:4000])


if __name__ == "__main__":
    main()
