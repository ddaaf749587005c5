"""``optimize force`` and ``optimize damper`` (see docs/optimize_force.md, docs/optimize_damper.md)."""

from __future__ import annotations

import argparse
import sys
from typing import Any

from halfcar_opt.optimize.ride_options import (
    add_ride_options,
    add_spec_options,
    comfort_channels,
    grid_step,
    ride_spec,
    spec_model,
)


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``optimize`` with ``force`` and ``damper``."""
    from halfcar_opt.outputs import add_force_option

    opt = subparsers.add_parser(
        "optimize",
        help="optimal damper forces or the optimal damper law",
        description="Optimal control of the damper forces on one road, "
        "or the optimal passive damper law over a set of scenarios.",
    )
    sub = opt.add_subparsers(dest="what", metavar="WHAT", required=True)

    f = sub.add_parser(
        "force",
        help="optimal active / semi-active damper forces on a time grid",
        description="Optimal damper forces (CasADi Opti + IPOPT, multiple shooting "
        "on the RK4 grid) compared with the linear and paper dampers.",
    )
    f.add_argument(
        "--road", default="bump", help="bump | sine | iso8608:<A..H> | CSV [default bump]"
    )
    f.add_argument("--speed", type=float, default=5.0, metavar="M/S", help="[default 5 m/s]")
    f.add_argument("--mode", choices=("active", "semi-active"), default="active")
    f.add_argument(
        "--ports",
        default=None,
        metavar="NAME,...",
        help="optimise only these force ports; the other damper ports keep the better "
        "of the linear and paper laws (the warm start) [default every port]",
    )
    f.add_argument(
        "--hessian",
        choices=("exact", "limited-memory"),
        default="exact",
        help="IPOPT's Hessian: exact (from per-stage blocks) or limited-memory (L-BFGS) "
        "[default exact]",
    )
    f.add_argument(
        "--c-max",
        type=float,
        default=None,
        metavar="NS/M",
        help="semi-active damping bound, F = c v with 0 <= c <= c_max [default 20000]",
    )
    add_ride_options(f)
    o = f.add_argument_group("output")
    o.add_argument("--out", metavar="FILE.csv", help="every channel of the optimal run (t first)")
    o.add_argument("--plot", metavar="FILE.png", help="force against time and against velocity")
    o.add_argument("--json", metavar="FILE", help="objectives, status, limits, timings")
    add_force_option(o)
    f.set_defaults(func=run_force)

    d = sub.add_parser(
        "damper",
        help="optimal passive polynomial damper law over scenarios",
        description="The passive polynomial damper law of least summed objective "
        "over scenarios (multi-start IPOPT, exact gradients), against the paper "
        "polynomial and the best linear damper.",
    )
    d.add_argument(
        "--scenarios",
        action="append",
        metavar="ROAD@SPEED,...",
        help="e.g. bump@5,sine@12.5 (repeatable) [default: the seed's bump speeds "
        "2.5,5,7.5,10 and irregular-road speeds 5,12.5,20,27.5 m/s]",
    )
    d.add_argument(
        "--law",
        default="polynomial",
        metavar="polynomial|table:N",
        help="law family: polynomial of --order, or table:N, a piecewise-linear law through "
        "(0, 0) with N segments of non-negative slope (monotone and passive by construction) "
        "[default polynomial]",
    )
    d.add_argument("--order", type=int, default=7, help="polynomial order [default 7, the seed's]")
    d.add_argument(
        "--per-port",
        action="store_true",
        help="one law per damper port (written as FILE_<port>.toml each) instead of one "
        "law shared by every damper port",
    )
    d.add_argument(
        "--range",
        default=None,
        metavar="LO:HI",
        help="valid velocity range [m/s] [default the paper law's, -0.68:0.68]",
    )
    d.add_argument(
        "--starts",
        type=int,
        default=2,
        metavar="N",
        help="random starts besides best linear and paper [default 2]",
    )
    d.add_argument("--seed", type=int, default=0, help="seed of the random starts [default 0]")
    d.add_argument(
        "--chain",
        action="store_true",
        help="also solve the active and semi-active force problems per scenario and "
        "report active <= semi-active <= optimal passive <= paper, best linear",
    )
    add_ride_options(d, force_max_default=3000.0)
    o = d.add_argument_group("output")
    o.add_argument(
        "--out-law",
        metavar="FILE.toml",
        default=None,
        help="the optimal law for simulate --damper [default "
        "optimize_damper_out/optimal_damper.toml, or optimize_damper_out-2/... when that "
        "folder is not empty]",
    )
    o.add_argument("--plot", metavar="FILE.png", help="the laws F(v)")
    o.add_argument("--json", metavar="FILE", help="objectives, coefficients, scenarios")
    add_force_option(o)
    d.set_defaults(func=run_damper)

    s = sub.add_parser(
        "suspension",
        help="springs and dampers together: comfort against road holding",
        description="Spring parameters and a linear damper minimising comfort J "
        "subject to road holding and travel limits over scenarios (IPOPT, exact "
        "gradients through the RK4 rollouts), and the comfort / road holding "
        "Pareto front.",
    )
    add_spec_options(s)
    s.add_argument(
        "--scenarios",
        action="append",
        metavar="ROAD@SPEED,...",
        help="e.g. iso8608:C@20,iso8608:B@30 [default iso8608:C@20]",
    )
    s.add_argument(
        "--design",
        default=None,
        metavar="NAME,...",
        help="spec parameters to design, c (one linear damper on every damper port), "
        "spring/damper element names (each its own k_<element> / c_<element>), or springs, "
        "dampers (every one) [default k,c]",
    )
    s.add_argument(
        "--holding",
        type=float,
        default=None,
        metavar="FRACTION",
        help="one design: RMS dynamic tyre load <= FRACTION x static load [default: "
        "the front only]",
    )
    s.add_argument(
        "--travel",
        default="peak:0.075",
        metavar="rms|peak:M",
        help="suspension travel limit from equilibrium [default peak:0.075]",
    )
    s.add_argument(
        "--sag",
        type=float,
        default=0.25,
        metavar="M",
        help="static deflection limit of every defl channel [default 0.25 m, ~1 Hz]",
    )
    s.add_argument("--front", type=int, default=7, metavar="N", help="Pareto points [default 7]")
    s.add_argument(
        "--weighting",
        choices=("plain", "wk"),
        default="plain",
        help="comfort: plain RMS or ISO 2631-1 Wk-weighted [default plain]",
    )
    s.add_argument(
        "--comfort",
        default=None,
        metavar="NAME[:W],...",
        help="comfort channels and weights [default body_acc]",
    )
    s.add_argument("--dt", type=float, default=None, metavar="S", help="RK4 step [default 0.005 s]")
    s.add_argument("--duration", type=float, default=None, metavar="S", help="[default 8 s]")
    o = s.add_argument_group("output")
    o.add_argument("--table", metavar="FILE.csv", help="the front, one row per point")
    o.add_argument("--plot", metavar="FILE.png", help="comfort against road holding")
    o.add_argument("--json", metavar="FILE", help="default, design, front, simulation checks")
    add_force_option(o)
    s.set_defaults(func=run_suspension)


def run_force(args: argparse.Namespace) -> int:
    """Run ``optimize force``."""
    import numpy as np

    from halfcar_opt.optimize.force import OptimizationFailed, force_problem
    from halfcar_opt.optimize.report import plot_forces
    from halfcar_opt.optimize.ride_problem import make_ride_scenario
    from halfcar_opt.outputs import atomic_file, check_file, check_plot
    from halfcar_opt.results import write_csv, write_json

    out = check_file(args.out, args.overwrite, "--out")
    plot = check_plot(args.plot, args.overwrite)
    json_out = check_file(args.json, args.overwrite, "--json")
    model, p = spec_model(args)
    spec = ride_spec(args)
    sc = make_ride_scenario(model, p, args.road, args.speed, grid_step(args), args.duration)
    ports = [n.strip() for n in args.ports.split(",") if n.strip()] if args.ports else None
    problem = force_problem(model, p, sc, spec, args.mode, ports, args.hessian)
    d, passive, warm, ch = problem.data, problem.passive, problem.warm, problem.optimizer.ch
    base: dict[str, Any] = {
        "model": model.name,
        "mode": args.mode,
        "scenario": sc.describe(),
        "spec": spec.describe(),
        "integrator": "rk4",
        "warm_start": warm.source,
        "hessian": args.hessian,
        "ports": ports or list(model.ports),
    }
    try:
        sol = problem.solve()
    except OptimizationFailed as exc:
        if json_out:
            write_json(json_out, "optimize force", base | {"status": exc.status, "best": exc.best})
        raise
    objective = {
        "optimal": sol.objective,
        "linear": passive["linear"][1],
        "paper": passive["paper"][1],
    }
    print(
        f"optimize force: {model.name}, {args.mode} on {sc.title}, {sc.n_steps} intervals of {sc.dt:g} s "
        f"({sol.status}, {sol.iterations} iterations, {args.hessian} Hessian, IPOPT "
        f"{sol.solve_time:.2f} s; the whole command's time is printed last)"
    )
    for name, value in objective.items():
        print(f"  {name:8s} J = {value:.5g} m/s^2")
    limits = ch.violations(sc.t, sol.Y)
    print("  limits: " + ("; ".join(limits) if limits else "all met"))
    if out:
        import pandas as pd  # only for the CSV: about 0.4 s of start-up

        frame = pd.DataFrame({"t": sc.t, **{n: sol.Y[i] for i, n in enumerate(model.outputs)}})
        write_csv(
            out, frame, {"t": "s", **dict(zip(model.outputs, model.output_units, strict=True))}
        )
        print(f"wrote {out}")
    if plot:
        rates = model.port_kinematics(sol.X, d.U, p)[1::2]
        runs = {f"optimal ({args.mode})": (sol.F, rates)}
        for name, (run, _) in passive.items():
            runs[name] = (run.F, model.port_kinematics(run.X, run.U, p)[1::2])
        with atomic_file(plot) as tmp:
            plot_forces(
                sc.t, runs, model.ports, tmp, f"optimal damper forces, {sc.title} ({args.mode})"
            )
        print(f"wrote {plot}")
    if json_out:
        write_json(
            json_out,
            "optimize force",
            base
            | {
                "objective": objective,
                "status": sol.status,
                "iterations": sol.iterations,
                "solve_time_s": sol.solve_time,
                "warm_start_objective": warm.objective,
                "warm_start_law_objective": warm.law_objective,
                "limits_broken": limits,
                "peak_force_N": float(np.max(np.abs(sol.F))),
                "summary": {
                    "optimal": ch.summary(sc.t, sol.Y),
                    **{n: ch.summary(sc.t, r.Y) for n, (r, _) in passive.items()},
                },
            },
        )
    return 0


def _velocity_range(text: str | None) -> tuple[float, float]:
    from halfcar_opt.engine.dampers import load_law
    from halfcar_opt.errors import UserError

    if text is None:
        return load_law("paper").velocity_range
    try:
        lo, hi = (float(x) for x in text.split(":"))
    except ValueError:
        raise UserError(
            f"--range '{text}': expected LO:HI in m/s, for example -0.68:0.68"
        ) from None
    if not lo < 0 < hi:
        raise UserError(f"--range '{text}': expected LO < 0 < HI (m/s)")
    return lo, hi


def run_damper(args: argparse.Namespace) -> int:
    """Run ``optimize damper``."""
    import numpy as np

    from halfcar_opt.engine.dampers import load_law
    from halfcar_opt.engine.law_families import PerPortFamily, PolynomialFamily, TableFamily
    from halfcar_opt.errors import UserError
    from halfcar_opt.optimize.chain import consistency_chain
    from halfcar_opt.optimize.damper import design_damper
    from halfcar_opt.optimize.report import markdown_table, plot_optimal_laws
    from halfcar_opt.optimize.ride_problem import parse_ride_scenarios
    from halfcar_opt.outputs import atomic_file, check_file, check_plot, choose_folder
    from halfcar_opt.results import write_json

    if args.out_law is None:
        folder, note = choose_folder(None, "optimize_damper", args.overwrite)
        out_law = folder / "optimal_damper.toml"
    else:
        out_law, note = check_file(args.out_law, args.overwrite, "--out-law"), ""
    plot = check_plot(args.plot, args.overwrite)
    json_out = check_file(args.json, args.overwrite, "--json")
    if note:
        print(note)
    if args.starts < 0:
        raise UserError(f"--starts must be >= 0, got {args.starts}")
    if args.seed < 0:
        raise UserError(f"--seed {args.seed}: expected an integer >= 0")
    model, p = spec_model(args)
    spec = ride_spec(args)
    scenarios = parse_ride_scenarios(model, p, args.scenarios, grid_step(args), args.duration)
    kind, _, segments = args.law.partition(":")
    if kind == "polynomial" and not segments:
        family = PolynomialFamily(args.order, _velocity_range(args.range))
    elif kind == "table" and segments.isdigit():
        family = TableFamily(int(segments), _velocity_range(args.range))
    else:
        raise UserError(
            f"--law {args.law!r}: expected 'polynomial' or 'table:N' (N segments, e.g. table:12)"
        )
    base = family
    dampers = tuple(n for n, k in zip(model.ports, model.port_types, strict=True) if k == "damper")
    if args.per_port:
        if not dampers:
            raise UserError(f"--per-port: model '{model.name}' has no damper port")
        family = PerPortFamily(base, dampers)
    paper = load_law("paper")
    design = design_damper(model, p, scenarios, spec, family, paper, args.starts, args.seed)
    law = design.optimal.law
    laws = law if isinstance(law, dict) else {"": law}
    files = {port: _law_path(str(out_law), port) for port in laws}
    objective = {
        "optimal": design.optimal.total,
        "paper": design.paper.total,
        "best_linear": design.linear.total,
    }
    rows = [
        [s.scenario.label, s.objective, pp.objective, ll.objective]
        for s, pp, ll in zip(
            design.optimal.scenarios, design.paper.scenarios, design.linear.scenarios, strict=True
        )
    ]
    rows.append(["sum", *objective.values()])
    label = f"order {base.order}" if kind == "polynomial" else f"table of {base.n} segments"
    label += f", one law per port ({', '.join(dampers)})" if args.per_port else ""
    print(
        f"optimize damper: {model.name}, {label} over {list(base.velocity_range)} m/s, "
        f"{len(scenarios)} scenarios, design {design.solve_time:.1f} s (best linear, starts, "
        "scoring; the whole command's time is printed last)"
    )
    print(
        markdown_table(
            ["scenario", "optimal", "paper", f"best linear c={design.best_linear_c:.5g}"], rows
        )
    )
    chain = None
    if args.chain:  # minutes: a bar over the scenarios with the time left (on a terminal)
        from halfcar_opt.engine.progress import DELAY, bar

        with bar(len(scenarios), "consistency chain", "scenario", delay=DELAY) as done:

            def step(line: str) -> None:
                done.write(f"  {line}", file=sys.stderr)
                done.update(1)

            chain = consistency_chain(model, p, scenarios, spec, design, progress=step)
    if chain:
        tot = chain["total"]
        print(
            f"consistency chain (summed J): active {tot['active']:.5g} <= semi-active "
            f"{tot['semi-active']:.5g} <= optimal passive {tot['optimal_passive']:.5g} <= "
            f"min(paper {tot['paper']:.5g}, best linear {tot['best_linear']:.5g}): "
            + ("holds" if chain["holds"] else "DOES NOT HOLD")
            + f" ({chain['seconds']:.1f} s)"
        )
    meta = {
        "objective_sum": design.optimal.total,
        "scenarios": [s.label for s in scenarios],
        "integrator": "rk4",
        "dt": scenarios[0].dt,
        "weighting": spec.weighting,
    }
    for port, one in laws.items():
        with atomic_file(files[port]) as tmp:
            one.save(tmp, meta=meta | ({"port": port} if port else {}))
        print(f"wrote {files[port]}")
    if plot:
        v_seen = max(
            v
            for s in design.optimal.scenarios
            for k, v in s.summary.items()
            if k.startswith("peak_defl_vel")
        )
        with atomic_file(plot) as tmp:
            plot_optimal_laws(
                [*laws.values(), paper, design.linear.law],
                max(-base.velocity_range[0], base.velocity_range[1]) * 1.3,
                tmp,
                "optimal passive law against the paper and best linear laws",
                v_seen,
            )
        print(f"wrote {plot}")
    if json_out:
        dense_v = np.linspace(*base.velocity_range, 20001)

        def shape(one: Any) -> dict[str, Any]:
            return (
                {"coefficients": list(one.coefficients), "order": base.order}
                if kind == "polynomial"
                else {"table": {"velocity": list(one.velocity), "force": list(one.forces)}}
            )

        shapes = (
            {
                "per_port": {
                    port: shape(one) | {"law_file": files[port]} for port, one in laws.items()
                }
            }
            if args.per_port
            else shape(law) | {"law_file": str(out_law)}
        )
        write_json(
            json_out,
            "optimize damper",
            {
                "objective": objective,
                "law": kind,
                **shapes,
                "velocity_range": list(base.velocity_range),
                "outside": "linear",
                "best_linear_c": design.best_linear_c,
                "model": model.name,
                "integrator": "rk4",
                "spec": spec.describe(),
                "scenarios": [
                    s.scenario.describe()
                    | {
                        "objective": s.objective,
                        "paper": pp.objective,
                        "best_linear": ll.objective,
                        "limits_broken": s.violations,
                    }
                    for s, pp, ll in zip(
                        design.optimal.scenarios,
                        design.paper.scenarios,
                        design.linear.scenarios,
                        strict=True,
                    )
                ],
                "nlp_objective": design.nlp_objective,
                "starts": design.optimum.starts,
                "min_power_over_range_W": float(
                    min(np.min(one.force(dense_v) * dense_v) for one in laws.values())
                ),
                "solve_time_s": design.solve_time,
                "chain": chain,
            },
        )
    return 0


def _law_path(path: str, port: str) -> str:
    """``path`` itself for a shared law, ``<stem>_<port><suffix>`` for one port's law."""
    from pathlib import Path

    if not port:
        return path
    p = Path(path)
    return str(p.with_name(f"{p.stem}_{port}{p.suffix or '.toml'}"))


def run_suspension(args: argparse.Namespace) -> int:
    """Run ``optimize suspension``."""
    import time

    import pandas as pd

    from halfcar_opt.errors import UserError
    from halfcar_opt.optimize.report import markdown_table, plot_suspension_front
    from halfcar_opt.optimize.ride_problem import RideSpec, parse_ride_scenarios
    from halfcar_opt.optimize.suspension import SuspensionLimits, SuspensionProblem, dominates
    from halfcar_opt.outputs import atomic_file, check_file, check_plot
    from halfcar_opt.results import write_json

    t0 = time.perf_counter()
    table_out = check_file(args.table, args.overwrite, "--table")
    plot = check_plot(args.plot, args.overwrite)
    json_out = check_file(args.json, args.overwrite, "--json")
    model, p = spec_model(args)
    kind, _, limit = args.travel.partition(":")
    try:
        travel = float(limit)
    except ValueError:
        raise UserError(f"--travel {args.travel!r}: expected rms:M or peak:M (metres)") from None
    limits = SuspensionLimits(args.holding, travel, kind, args.sag)
    ride = RideSpec(weighting=args.weighting, comfort=comfort_channels(args.comfort))
    design = [n.strip() for n in (args.design or "k,c").split(",") if n.strip()]
    scenarios = parse_ride_scenarios(
        model, p, args.scenarios or ["iso8608:C@20"], grid_step(args), args.duration
    )
    prob = SuspensionProblem(model, p, scenarios, ride, design, limits)
    default = prob.default()
    single = prob.best_comfort(args.holding) if args.holding is not None else None
    front = prob.front(args.front)
    rows = []
    for d in [*front, *([single] if single else [])]:
        sim = prob.simulate(d)
        d.extra["simulated"] = sim
        d.extra["dominates_default"] = dominates(d, default)
    for d in front:
        rows.append(
            {
                "holding_limit": d.extra["holding_limit"],
                "comfort": d.comfort,
                "holding": d.holding,
                "travel": d.travel,
                "sag": d.extra["simulated"]["sag"],
                **{f"design_{n}": v for n, v in d.values.items()},
                "status": d.status,
                "dominates_default": d.extra["dominates_default"],
            }
        )
    table = pd.DataFrame(rows)
    elapsed = time.perf_counter() - t0
    print(
        f"optimize suspension: {model.name}, design {', '.join(design)}, "
        f"{len(scenarios)} scenarios, travel {kind} <= {travel:g} m, sag <= {args.sag:g} m, "
        f"{elapsed:.1f} s"
    )
    print(
        f"  default ({', '.join(f'{n}={v:.5g}' for n, v in default.values.items())}): "
        f"J = {default.comfort:.5g}, road holding {default.holding:.4g}, travel {default.travel:.4g} m"
    )
    if single:
        print(
            f"  design for road holding <= {args.holding:g}: "
            + ", ".join(f"{n}={v:.5g}" for n, v in single.values.items())
            + f": J = {single.comfort:.5g}, road holding {single.holding:.4g} ({single.status})"
        )
    print(markdown_table(list(table.columns), table.to_numpy().tolist()))
    print(
        f"  {int(table['dominates_default'].sum())} of {len(table)} front points dominate the default"
    )
    if prob.spec_path != model.spec_path:  # springs/dampers per element: the variant spec
        print(f"  designs are parameters of {prob.spec_path} (simulate --spec it --param ...)")
    if table_out:
        with atomic_file(table_out) as tmp:
            table.to_csv(tmp, index=False)
        print(f"wrote {table_out}")
    if plot:
        with atomic_file(plot) as tmp:
            plot_suspension_front(
                table,
                {"comfort": default.comfort, "holding": default.holding},
                tmp,
                f"{model.name}: comfort against road holding, "
                f"{', '.join(s.label for s in scenarios)} m/s",
            )
        print(f"wrote {plot}")
    if json_out:

        def entry(d: Any) -> dict[str, Any]:
            return {
                "values": d.values,
                "comfort": d.comfort,
                "holding": d.holding,
                "travel": d.travel,
                "status": d.status,
                **d.extra,
            }

        write_json(
            json_out,
            "optimize suspension",
            {
                "model": model.name,
                "design": design,
                "spec": str(prob.spec_path),
                "scenarios": [s.describe() for s in scenarios],
                "limits": {
                    "holding": args.holding,
                    "travel": travel,
                    "travel_kind": kind,
                    "sag": args.sag,
                },
                "ride": ride.describe(),
                "integrator": "rk4",
                "default": entry(default),
                "single": entry(single) if single else None,
                "front": [entry(d) for d in front],
                "elapsed_s": elapsed,
            },
        )
    return 0
