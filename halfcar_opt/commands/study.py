"""``study damping``: sweeps of a damper-law parameter x speeds x roads (see docs/study_damping.md)."""

from __future__ import annotations

import argparse

from halfcar_opt.cli_options import add_damper_option, damper_choice


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``study`` with ``damping``."""
    from halfcar_opt.optimize.ride_options import add_ride_options
    from halfcar_opt.outputs import add_force_option

    st = subparsers.add_parser(
        "study",
        help="parameter studies (damping sweeps)",
        description="Sweeps over damper-law parameters, speeds and roads.",
    )
    sub = st.add_subparsers(dest="what", metavar="WHAT", required=True)
    d = sub.add_parser(
        "damping",
        help="comfort / road holding / travel over a damping grid",
        description="RK4 runs over parameter x speed x road, in parallel (threads "
        "of this process) or on a Dask cluster: carpet plots, Pareto fronts and the best "
        "parameter per speed.",
    )
    d.add_argument(
        "--parameter",
        default="c",
        metavar="c|scale|law:a_K|NAME",
        help="c: linear damper F = c v [N s/m]; scale: s * BASE law [-]; law:a_K: the "
        "K-th coefficient of a polynomial BASE law (a_1 multiplies the highest power); "
        "NAME: a parameter of the spec (k, M, k_t, ...) with the BASE law [default c]",
    )
    d.add_argument(
        "--base-law",
        default="paper",
        metavar="LAW",
        help="the law of --parameter scale, law:a_K or NAME: paper, linear or a TOML "
        "file [default paper]",
    )
    d.add_argument(
        "--values",
        default="500:8000:16",
        metavar="A:B:N|LIST",
        help="parameter values [default 500:8000:16]",
    )
    d.add_argument(
        "--speeds",
        default="2.5,5,7.5,10",
        metavar="A:B:N|LIST",
        help="speeds [m/s] [default 2.5,5,7.5,10]",
    )
    d.add_argument(
        "--roads",
        default="bump",
        metavar="LIST",
        help="comma-separated roads: bump, sine, iso8608:<A..H>, CSV [default bump]",
    )
    add_ride_options(d)
    r = d.add_argument_group("runner")
    r.add_argument(
        "--runner",
        choices=("threads", "dask"),
        default="threads",
        help="threads: chunks side by side on threads of this process; dask: a Dask cluster "
        "[default threads]",
    )
    r.add_argument(
        "--scheduler",
        metavar="ADDRESS",
        help="existing Dask scheduler (implies --runner dask), e.g. tcp://host:8786",
    )
    r.add_argument(
        "--workers",
        type=int,
        default=0,
        metavar="N",
        help="threads, or local Dask worker processes [default: CPU count]",
    )
    o = d.add_argument_group("output")
    o.add_argument(
        "--out",
        metavar="FILE.csv|FILE.parquet",
        help="one row per run; .parquet streams the rows to disk chunk by chunk (memory flat, "
        "up to 10^7 runs, no pareto column)",
    )
    o.add_argument("--plot", metavar="FILE.png", help="carpet plots and Pareto fronts")
    o.add_argument("--json", metavar="FILE", help="best parameter per speed, grid, timings")
    add_force_option(o)
    d.set_defaults(func=run)

    from halfcar_opt.optimize.ride_options import add_spec_options

    s = sub.add_parser(
        "speed",
        help="RMS of ride channels against forward speed (paper Figs. 10-11)",
        description="Each damper law over one road at every speed (compiled RK4, "
        "from rest on the road's initial heights), RMS of ride channels after the "
        "start transient, for any spec.",
    )
    add_spec_options(s)
    s.add_argument(
        "--road", default="sine", help="bump | sine | iso8608:<A..H> | CSV [default sine]"
    )
    s.add_argument("--seed", type=int, default=0, help="seed of ISO 8608 phases [default 0]")
    s.add_argument(
        "--speeds",
        default="5:30:26",
        metavar="A:B:N|LIST",
        help="speeds [m/s] [default 5:30:26, the seed's RMS study]",
    )
    s.add_argument(
        "--dampers",
        default="linear,paper",
        metavar="LAW,...",
        help="damper laws: linear, paper or TOML files [default linear,paper]",
    )
    s.add_argument(
        "--channels",
        default=None,
        metavar="NAME,...",
        help="output channels [default: body_acc, body_disp, pitch_acc, roll_acc, "
        "defl*, tyre_force* where the spec has them]",
    )
    s.add_argument(
        "--duration", type=float, default=13.0, metavar="S", help="run length [default 13 s]"
    )
    s.add_argument(
        "--window-start",
        type=float,
        default=3.0,
        metavar="S",
        help="RMS over t >= this [default 3 s]",
    )
    s.add_argument("--dt", type=float, default=1e-3, metavar="S", help="RK4 step [default 0.001 s]")
    o = s.add_argument_group("output")
    o.add_argument("--out", metavar="FILE.csv", help="one row per damper and speed")
    o.add_argument("--plot", metavar="FILE.png", help="RMS against speed, one panel per channel")
    o.add_argument("--json", metavar="FILE", help="peak speeds, grid, timings")
    add_force_option(o)
    s.set_defaults(func=run_speed)

    fr = sub.add_parser(
        "frequency",
        help="transmissibility / Bode plots from the linearisation",
        description="Frequency response of outputs to one input of any spec, "
        "from the linearisation at static equilibrium with the damper laws' "
        "slopes at v = 0; optionally checked against time simulation.",
    )
    add_spec_options(fr)
    fr.add_argument(
        "--input", default=None, metavar="NAME", help="input of the spec [default: its first input]"
    )
    fr.add_argument(
        "--speed",
        type=float,
        default=None,
        metavar="V",
        help="respond to one road profile at V m/s instead of --input: every road input, "
        "the rear ones a wheelbase / V later",
    )
    fr.add_argument(
        "--outputs",
        default=None,
        metavar="NAME,...",
        help="output channels [default: body_acc, body_disp, defl*, tyre_force* "
        "where the spec has them]",
    )
    fr.add_argument(
        "--road",
        default=None,
        metavar="iso8608:CLASS[:...]",
        help="with --speed: also the output PSD and RMS on this random road, on two coherent "
        "tracks for a car with left and right wheels (isotropic coherence, Dodds & Robson)",
    )
    add_damper_option(fr, car_default="linear")  # linearised at v = 0
    fr.add_argument(
        "--freqs",
        default="0.1:50:400",
        metavar="A:B:N|LIST",
        help="frequencies [Hz]: A:B:N log-spaced, or a list [default 0.1:50:400]",
    )
    fr.add_argument(
        "--check",
        default=None,
        metavar="F,...",
        help="also simulate a sinusoidal input at these frequencies [Hz] and compare "
        "the steady-state amplitude ratio (RK4, 10 s settling)",
    )
    o = fr.add_argument_group("output")
    o.add_argument("--out", metavar="FILE.csv", help="f, then |H| and phase [deg] per output")
    o.add_argument("--plot", metavar="FILE.png", help="Bode plot")
    o.add_argument("--json", metavar="FILE", help="peaks, checks")
    add_force_option(o)
    fr.set_defaults(func=run_frequency)


def run(args: argparse.Namespace) -> int:
    """Run ``study damping``."""
    import time

    from halfcar_opt.engine.overrides import model_and_params, parse_param_items
    from halfcar_opt.engine.study_runner import ChunkRunner
    from halfcar_opt.errors import UserError
    from halfcar_opt.limits import MAX_STREAMED_RUNS, MAX_SWEEP_RUNS, check_runs
    from halfcar_opt.optimize.report import markdown_table, plot_sweep
    from halfcar_opt.optimize.ride_options import grid_step, ride_spec
    from halfcar_opt.optimize.sweep import (
        UNITS,
        SweepSpec,
        best_per_speed,
        parse_grid,
        parse_range,
        run_streamed,
        run_sweep,
    )
    from halfcar_opt.outputs import atomic_file, check_file, check_plot
    from halfcar_opt.results import write_csv, write_json

    out = check_file(args.out, args.overwrite, "--out")
    plot = check_plot(args.plot, args.overwrite)
    json_out = check_file(args.json, args.overwrite, "--json")
    streamed = out is not None and out.suffix.lower() == ".parquet"
    if streamed and plot:
        raise UserError(
            "--plot draws Pareto fronts, which need every run in memory: give it with a CSV "
            "--out (or none), not with a streamed --out FILE.parquet"
        )
    if args.workers < 0:
        raise UserError(f"--workers must be >= 0, got {args.workers}")
    roads = tuple(r.strip() for r in args.roads.split(",") if r.strip())
    model_and_params(args.spec, args.param)  # unknown spec, parameter or out-of-bounds: exit 2
    sweep = SweepSpec(
        args.parameter,
        parse_grid(args.values, "--values", MAX_STREAMED_RUNS if streamed else MAX_SWEEP_RUNS),
        parse_range(args.speeds, "--speeds"),
        roads,
        base_law=args.base_law,
        dt=grid_step(args),
        t_end=args.duration,
        spec=ride_spec(args),
        model=args.spec,
        params=tuple(parse_param_items(args.param).items()),
    )
    check_runs(
        sweep.size,
        f"--values ({len(sweep.values)}) x --speeds ({len(sweep.speeds)}) x --roads ({len(roads)})",
        streamed,
    )
    t0 = time.perf_counter()
    runner = ChunkRunner(args.runner, args.scheduler, args.workers)
    if streamed:
        summary = run_streamed(sweep, out, runner)
        best = summary.best_per_speed(args.parameter)
        feasible_runs, pareto_runs = summary.feasible, None
    else:
        df = run_sweep(sweep, runner)
        best = best_per_speed(sweep, df)
        feasible_runs, pareto_runs = int(df["feasible"].sum()), int(df["pareto"].sum())
    elapsed = time.perf_counter() - t0
    print(
        f"study damping: {args.spec}, {sweep.size:,} runs ({len(sweep.values):,} "
        f"{args.parameter} x {len(sweep.speeds)} speeds x {len(roads)} roads) in {elapsed:.2f} s "
        f"({sweep.size / elapsed:,.0f} runs/s), {runner.describe()}"
        + (", streamed to Parquet" if streamed else "")
    )
    print(markdown_table(list(best.columns), best.to_numpy().tolist()))
    if out and streamed:
        print(f"wrote {out} ({sweep.size:,} rows)")
    elif out:
        write_csv(out, df, UNITS)
        print(f"wrote {out}")
    if plot:
        with atomic_file(plot) as tmp:
            plot_sweep(df, best, args.parameter, tmp)
        print(f"wrote {plot}")
    if json_out:
        write_json(
            json_out,
            "study damping",
            {
                "model": args.spec,
                "parameter": args.parameter,
                "runs": sweep.size,
                "runner": runner.describe(),
                "streamed": streamed,
                "elapsed_s": elapsed,
                "runs_per_s": sweep.size / elapsed,
                "spec": sweep.spec.describe(),
                "dt": sweep.dt,
                "values": sweep.values.tolist(),
                "speeds": list(sweep.speeds),
                "roads": list(roads),
                "best_per_speed": best.to_dict(orient="records"),
                "pareto_runs": pareto_runs,
                "feasible_runs": feasible_runs,
            },
        )
    return 0


def run_speed(args: argparse.Namespace) -> int:
    """Run ``study speed``."""
    import time

    from halfcar_opt.engine.dampers import load_law
    from halfcar_opt.engine.roads import parse_road
    from halfcar_opt.optimize.report import markdown_table, plot_speed_sweep
    from halfcar_opt.optimize.ride_options import spec_model
    from halfcar_opt.optimize.speed_sweep import (
        SpeedSweep,
        default_channels,
        peak_speeds,
        run_speed_sweep,
    )
    from halfcar_opt.optimize.sweep import parse_range
    from halfcar_opt.outputs import atomic_file, check_file, check_plot
    from halfcar_opt.results import write_json

    t0 = time.perf_counter()
    out = check_file(args.out, args.overwrite, "--out")
    plot = check_plot(args.plot, args.overwrite)
    json_out = check_file(args.json, args.overwrite, "--json")
    model, p = spec_model(args)
    channels = (
        tuple(c.strip() for c in args.channels.split(",") if c.strip())
        if args.channels
        else tuple(default_channels(model))
    )
    sweep = SpeedSweep(
        parse_range(args.speeds, "--speeds"), channels, args.duration, args.window_start, args.dt
    )
    road = parse_road(args.road, seed=args.seed)
    laws = [load_law(n.strip()) for n in args.dampers.split(",") if n.strip()]
    df = run_speed_sweep(model, p, road, laws, sweep)
    peaks = peak_speeds(df, channels)
    if out:
        with atomic_file(out) as tmp:
            df.to_csv(tmp, index=False)
        print(f"wrote {out}")
    if plot:
        units = dict(zip(model.outputs, model.output_units, strict=True))
        with atomic_file(plot) as tmp:
            plot_speed_sweep(
                df, channels, units, tmp, f"{model.name}: RMS against speed on {args.road}"
            )
        print(f"wrote {plot}")
    elapsed = time.perf_counter() - t0
    print(
        f"study speed: {model.name}, {len(laws)} dampers x {len(sweep.speeds)} speeds on "
        f"{args.road}, RMS over t >= {sweep.window_start:g} s, {elapsed:.1f} s"
    )
    print(markdown_table(list(peaks.columns), peaks.to_numpy().tolist()))
    if json_out:
        write_json(
            json_out,
            "study speed",
            {
                "model": model.name,
                "road": args.road,
                "speeds": list(sweep.speeds),
                "dampers": [law.name for law in laws],
                "channels": list(channels),
                "dt": sweep.dt,
                "duration": sweep.duration,
                "window_start": sweep.window_start,
                "elapsed_s": elapsed,
                "peaks": peaks.to_dict(orient="records"),
                "rows": df.to_dict(orient="records"),
            },
        )
    return 0


def run_frequency(args: argparse.Namespace) -> int:
    """Run ``study frequency``."""
    import numpy as np
    import pandas as pd

    from halfcar_opt.engine.dampers import load_law
    from halfcar_opt.engine.frequency import (
        frequency_response,
        road_response,
        steady_state_ratio,
        two_track_psd,
    )
    from halfcar_opt.engine.progress import track
    from halfcar_opt.engine.roads import ISO8608Road, parse_road
    from halfcar_opt.errors import UserError
    from halfcar_opt.optimize.report import markdown_table, plot_bode
    from halfcar_opt.optimize.ride_options import spec_model
    from halfcar_opt.optimize.speed_sweep import default_channels
    from halfcar_opt.optimize.sweep import parse_range
    from halfcar_opt.outputs import atomic_file, check_file, check_plot
    from halfcar_opt.results import write_json

    out = check_file(args.out, args.overwrite, "--out")
    plot = check_plot(args.plot, args.overwrite)
    json_out = check_file(args.json, args.overwrite, "--json")
    model, p = spec_model(args)
    if not model.inputs:
        raise UserError(f"model '{model.name}' has no inputs")
    inp = args.input or model.inputs[0]
    if args.speed is not None:  # the road profile, every road input (rear delayed)
        inp = f"road profile at {args.speed:g} m/s"
    road = parse_road(args.road) if args.road else None
    if road is not None and not (isinstance(road, ISO8608Road) and args.speed is not None):
        raise UserError(
            f"--road {args.road}: the PSD response needs a random road iso8608:CLASS and --speed"
        )

    def response(freqs: np.ndarray) -> np.ndarray:
        if args.speed is None:
            return frequency_response(model, p, law, inp, outputs, freqs)
        return road_response(model, p, law, outputs, freqs, args.speed)

    outputs = (
        [c.strip() for c in args.outputs.split(",") if c.strip()]
        if args.outputs
        else [c for c in default_channels(model) if c not in ("pitch_acc", "roll_acc")]
    )
    values = np.array(parse_range(args.freqs, "--freqs"))
    if not np.all(values > 0):
        raise UserError(f"--freqs '{args.freqs}': frequencies must be > 0 Hz")
    f = np.geomspace(values[0], values[-1], values.size) if ":" in args.freqs else values
    law = load_law(damper_choice(args.spec, args.damper, "linear"))
    H = response(f)
    units = dict(zip(model.outputs, model.output_units, strict=True))
    peaks = [
        [o, float(f[np.argmax(np.abs(h))]), float(np.max(np.abs(h)))]
        for o, h in zip(outputs, H, strict=True)
    ]
    print(
        f"study frequency: {model.name}, {', '.join(outputs)} against {inp}, damper {law.name} "
        f"(slope at 0: {float(law.slope(0.0)):.5g} N s/m), {f.size} frequencies"
    )
    print(markdown_table(["output", "peak at [Hz]", "peak |H|"], peaks))
    checks = []
    items = [item for item in (args.check or "").split(",") if item.strip()]
    for item in track(items, "steady-state checks", "frequency"):
        try:
            fk = float(item)
        except ValueError:
            raise UserError(f"--check '{item}': expected frequencies in Hz") from None
        Hk = response(np.array([fk]))[:, 0]
        simulated = steady_state_ratio(model, p, law, inp, outputs, fk, speed=args.speed)
        for o, h, sim in zip(outputs, Hk, simulated, strict=True):
            checks.append(
                {
                    "f_Hz": fk,
                    "output": o,
                    "H": abs(h),
                    "simulated": abs(sim),
                    "relative_difference": abs(sim - h) / abs(h),
                }
            )
    psd, rms = None, []
    if road is not None:
        assert args.speed is not None
        psd = two_track_psd(model, p, law, outputs, f, args.speed, road)
        # expected variance over the road's band: its sub-bands (log-spaced) around each harmonic
        edges = np.geomspace(*road.band, road.frequencies.size + 1)
        fk = road.frequencies * args.speed
        band = two_track_psd(model, p, law, outputs, fk, args.speed, road) @ (
            np.diff(edges) * args.speed
        )
        rms = [[o, float(np.sqrt(v)), units[o]] for o, v in zip(outputs, band, strict=True)]
        print(f"expected RMS on {road.description} at {args.speed:g} m/s (linearised):")
        print(markdown_table(["output", "RMS", "unit"], rms))
    if checks:
        print(
            markdown_table(
                ["f [Hz]", "output", "|H| linearisation", "|H| simulation", "rel. diff"],
                [list(c.values()) for c in checks],
            )
        )
    if out:
        cols = {"f_Hz": f}
        for o, h in zip(outputs, H, strict=True):
            cols[f"mag_{o}"] = np.abs(h)
            cols[f"phase_deg_{o}"] = np.degrees(np.unwrap(np.angle(h)))
        for o, row in zip(outputs, psd if psd is not None else [], strict=False):
            cols[f"psd_{o}"] = row
        with atomic_file(out) as tmp:
            pd.DataFrame(cols).to_csv(tmp, index=False)
        print(f"wrote {out}")
    if plot:
        with atomic_file(plot) as tmp:
            plot_bode(
                f,
                H,
                outputs,
                units,
                inp,
                tmp,
                f"{model.name}: frequency response to {inp} (damper {law.name}, linearised)",
            )
    if json_out:
        write_json(
            json_out,
            "study frequency",
            {
                "model": model.name,
                "input": inp,
                "outputs": outputs,
                "damper": law.name,
                "peaks": peaks,
                "checks": checks,
                **({"road": road.description, "rms": rms} if road is not None else {}),
            },
        )
    return 0
