"""``fit``: ``fit damper FILE`` (damper laws from bench data) and ``fit model RECORDING --spec
SPEC`` (grey-box output-error estimation of spec parameters; see docs/fit_model.md)."""

from __future__ import annotations

import argparse
import math

from halfcar_opt.cli_options import add_damper_option, damper_choice


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``fit`` command with its ``damper`` and ``model`` sub-commands."""
    p = sub.add_parser(
        "fit",
        help="fit damper laws or model parameters to measurements",
        description="Fit damper laws to bench data (fit damper) or model "
        "parameters to a recording (fit model).",
    )
    from halfcar_opt.commands.fit_damper import register_damper

    fit_sub = p.add_subparsers(dest="fit_command", metavar="WHAT")
    register_damper(fit_sub)
    register_model(fit_sub)
    p.set_defaults(func=lambda args: _no_target(p))


def _no_target(parser: argparse.ArgumentParser) -> int:
    parser.print_help()
    return 2


def register_model(fit_sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add ``model`` to the sub-parsers of ``fit``; returns the new parser."""
    from halfcar_opt.outputs import add_force_option

    p = fit_sub.add_parser(
        "model",
        help="estimate spec parameters from a recording (output error, multiple shooting)",
        description="Grey-box output-error fit of chosen spec parameters and the initial state to "
        "a recording (docs/conventions.md §2: t first, one column per channel; inputs by the model's "
        "input names, measured channels by its output names), by multiple shooting with exact "
        "CasADi sensitivities and Gauss-Newton/Levenberg-Marquardt. Prints parameters with "
        "standard errors and correlations, RMSE/NRMSE per channel on the training and test "
        "windows.",
    )
    p.add_argument("recording", metavar="RECORDING", help="CSV recording")
    p.add_argument(
        "--spec", required=True, help="model spec name (oscillator, halfcar, ...) or .toml"
    )
    p.add_argument("--free", required=True, metavar="P1,P2,...", help="parameters to estimate")
    p.add_argument(
        "--bounds",
        metavar="P=LO:HI,...",
        help="bounds of free parameters (default: the spec's bounds, else none); inf allowed",
    )
    p.add_argument("--start", metavar="P=V,...", help="starting values (default: spec defaults)")
    p.add_argument("--set", metavar="P=V,...", help="fixed values of other parameters")
    add_damper_option(p, car_default="linear")
    d = p.add_argument_group("data")
    d.add_argument("--fs", type=float, metavar="HZ", help="sampling frequency of a file without t")
    d.add_argument("--map", metavar="OLD=NEW,...", help="rename columns, e.g. V1=u,V2=y")
    d.add_argument(
        "--outputs",
        metavar="CH,...",
        help="measured channels to fit (default: every "
        "column that is a model output and not an input)",
    )
    d.add_argument(
        "--remove-mean",
        metavar="CH,...",
        help="subtract these columns' means over the "
        "whole record first (Silverbox: u,y as the authors' README)",
    )
    d.add_argument(
        "--noise",
        metavar="CH=SIGMA,...",
        help="noise standard deviations (channel units) used as weights (default: estimated)",
    )
    w = p.add_argument_group("windows (default: train on the whole record, no test)")
    tw = w.add_mutually_exclusive_group()
    tw.add_argument("--train-window", metavar="T0:T1", help="training window [s], t0 <= t <= t1")
    tw.add_argument("--train-samples", metavar="A:B", help="training samples, 0-based, half-open")
    sw = w.add_mutually_exclusive_group()
    sw.add_argument("--test-window", metavar="T0:T1", help="test window [s]")
    sw.add_argument("--test-samples", metavar="A:B", help="test samples, 0-based, half-open")
    w.add_argument(
        "--init-samples",
        type=int,
        default=50,
        metavar="N",
        help="samples at the start of the test window used to estimate its initial "
        "state, not scored (default 50, the Silverbox rule)",
    )
    n = p.add_argument_group("numerics")
    n.add_argument(
        "--shooting-interval",
        type=int,
        default=20,
        metavar="K",
        help="samples per multiple-shooting interval (default 20)",
    )
    n.add_argument(
        "--substeps", type=int, default=1, metavar="S", help="RK4 steps per sample (default 1)"
    )
    n.add_argument("--max-iter", type=int, default=100, metavar="N", help="iteration limit")
    o = p.add_argument_group("output")
    o.add_argument("--json", metavar="FILE", help="parameters, stderr, correlations, RMSE/NRMSE")
    o.add_argument("--plot", metavar="FILE.png", help="overlay of measured and simulated outputs")
    o.add_argument("--out", metavar="FILE.toml", help="the fitted parameter set")
    add_force_option(o)
    p.set_defaults(func=run_model)
    return p


def _names(text: str | None, what: str) -> list[str]:
    from halfcar_opt.errors import UserError

    names = [s.strip() for s in (text or "").split(",") if s.strip()]
    if text is not None and not names:
        raise UserError(f"{what}: expected a comma-separated list of names, got {text!r}")
    return names


def _values(text: str | None, what: str) -> dict[str, float]:
    from halfcar_opt.engine.recording import parse_map
    from halfcar_opt.errors import UserError

    out = {}
    for name, value in (parse_map(text) if text else {}).items():
        try:
            out[name] = float(value)
        except ValueError:
            raise UserError(f"{what}: {name}={value!r} is not a number") from None
        if not math.isfinite(out[name]):
            raise UserError(f"{what}: {name} must be finite, got {value}")
    return out


def _bounds(text: str | None) -> dict[str, tuple[float, float]]:
    from halfcar_opt.engine.recording import parse_map
    from halfcar_opt.errors import UserError

    out = {}
    for name, value in (parse_map(text) if text else {}).items():
        parts = value.split(":")
        try:
            if len(parts) != 2:
                raise ValueError
            lo, hi = float(parts[0]), float(parts[1])
        except ValueError:
            raise UserError(f"--bounds: {name}={value!r} is not LO:HI (numbers or inf)") from None
        if math.isnan(lo) or math.isnan(hi) or not lo < hi:
            raise UserError(f"--bounds: {name}={value!r} needs LO < HI")
        out[name] = (lo, hi)
    return out


def _samples(text: str, n: int, what: str) -> tuple[int, int]:
    from halfcar_opt.errors import UserError

    parts = text.split(":")
    try:
        if len(parts) != 2:
            raise ValueError
        a, b = int(parts[0]), int(parts[1])
    except ValueError:
        raise UserError(
            f"{what} {text!r}: expected A:B, 0-based sample indices, half-open"
        ) from None
    if not 0 <= a < b <= n:
        raise UserError(f"{what} {text!r} is outside the record, which has samples 0:{n}")
    return a, b


def _window(rec, seconds: str | None, samples: str | None, what: str) -> tuple[int, int] | None:
    """Sample range ``[A, B)`` of a window given in seconds (t0 <= t <= t1) or samples."""
    from halfcar_opt.engine.recording import parse_window

    if samples is not None:
        return _samples(samples, rec.t.size, f"--{what}-samples")
    if seconds is None:
        return None
    t0, t1 = parse_window(seconds)
    part = rec.window(t0, t1)
    a = round(float(part.t[0] - rec.t[0]) / rec.dt)
    return a, a + part.t.size


def run_model(args: argparse.Namespace) -> int:
    """Run ``fit model``; user mistakes raise UserError (exit code 2 in the CLI)."""
    import warnings

    from halfcar_opt.engine.dampers import load_law
    from halfcar_opt.engine.estimation import Estimator, FitNotConverged, FitOptions
    from halfcar_opt.engine.model import load_model
    from halfcar_opt.engine.progress import bar
    from halfcar_opt.engine.recording import parse_map, read_recording
    from halfcar_opt.engine.system import ClosedLoop
    from halfcar_opt.errors import UserError, numerical_warnings
    from halfcar_opt.fit import model_report as report
    from halfcar_opt.outputs import atomic_file, check_file, check_plot
    from halfcar_opt.results import write_json

    json_out = check_file(args.json, args.overwrite, "--json")
    plot = check_plot(args.plot, args.overwrite)
    out = check_file(args.out, args.overwrite, "--out")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "deriving into the cache" notices
        model = load_model(args.spec)
    rec = read_recording(
        args.recording, fs=args.fs, rename=parse_map(args.map) if args.map else None
    )
    for note in rec.notes:
        print(f"note: {note}")
    for message in rec.unit_warnings(dict(zip(model.outputs, model.output_units, strict=True))):
        print(f"warning: {message}")
    for name in _names(args.remove_mean, "--remove-mean"):
        if name not in rec.channels:
            raise UserError(
                f"--remove-mean: {args.recording} has no column {name!r} "
                f"(columns: {', '.join(rec.channels)})"
            )
        rec.channels[name] = rec.channels[name] - rec.channels[name].mean()
    channels = _names(args.outputs, "--outputs") or [
        c for c in rec.channels if c in model.outputs and c not in model.inputs
    ]
    if not channels:
        raise UserError(
            f"{args.recording}: no column is an output of model '{model.name}' "
            f"(columns: {', '.join(rec.channels)}; outputs: {', '.join(model.outputs)}); "
            "rename columns with --map OLD=NEW or choose them with --outputs"
        )
    free = _names(args.free, "--free")
    start, fixed = _values(args.start, "--start"), _values(args.set, "--set")
    clash = sorted(set(fixed) & set(free))
    if clash:
        raise UserError(f"--set fixes {clash}, which --free estimates")
    not_free = sorted(set(start) - set(free))
    if not_free:
        raise UserError(
            f"--start names {not_free}, which are not in --free (use --set to fix them)"
        )
    p0 = model.params({**fixed, **start})
    train = _window(rec, args.train_window, args.train_samples, "train") or (0, rec.t.size)
    test = _window(rec, args.test_window, args.test_samples, "test")
    law = load_law(damper_choice(args.spec, args.damper, "linear"))
    system = ClosedLoop(model, law if "damper" in model.port_types else None)
    options = FitOptions(
        interval=args.shooting_interval,
        substeps=args.substeps,
        max_iter=args.max_iter,
        init_samples=args.init_samples,
    )
    estimator = Estimator(system, channels, free, options)
    numerics: list[str] = []
    # a bar with the remaining time (an upper bound: the iteration limit) once it runs 5 s
    with numerical_warnings(numerics), bar(desc="fit model", unit="it", delay=5.0) as progress:
        result = estimator.fit(
            rec,
            train,
            test,
            p=p0,
            bounds=_bounds(args.bounds),
            noise=_values(args.noise, "--noise"),
            progress=progress,
        )
    if numerics:
        result.warnings.append(
            "numerical warnings during the fit (rejected trial points): " + "; ".join(numerics)
        )
    print(report.format_report(result))
    if json_out:
        write_json(
            json_out,
            "fit model",
            report.to_json(result, {"recording": str(args.recording), "spec": str(args.spec)}),
        )
        print(f"wrote {json_out}")
    if plot:
        with atomic_file(plot) as tmp:
            report.plot_overlay(tmp, result)
        print(f"wrote {plot}")
    if out:
        with atomic_file(out) as tmp:
            report.write_parameters(tmp, result, str(args.recording))
        print(f"wrote {out}")
    if not result.converged:
        raise FitNotConverged(result.stop_reason)
    return 0
