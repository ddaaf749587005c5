"""``diagnose RECORDING --spec SPEC``: locate a model-data mismatch and name the physics left out.

See docs/diagnose.md.
"""

from __future__ import annotations

import argparse


def register(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add the ``diagnose`` sub-command."""
    from halfcar_opt.outputs import add_force_option

    p = subparsers.add_parser(
        "diagnose",
        help="locate a model-data mismatch, name the missing physics, model it",
        description="Fit the spec to an estimation part of the recording, locate the residual "
        "above the noise floor, fit every candidate effect of docs/conventions.md §3 as a spec "
        "augmentation, and decide on the validation part.",
    )
    p.add_argument("recording", metavar="RECORDING", help="CSV recording (docs/conventions.md §2)")
    p.add_argument("--spec", required=True, help="shipped spec name or a spec .toml")
    p.add_argument(
        "--damper",
        default="linear",
        help="damper law for the spec's damper ports: linear (default), paper or a law file",
    )
    p.add_argument(
        "--fs", type=float, metavar="HZ", help="sampling frequency when there is no t column"
    )
    p.add_argument("--map", metavar="OLD=NEW,...", help="rename recording columns, e.g. V1=u,V2=y")
    p.add_argument(
        "--remove-mean",
        metavar="CH,...",
        help="subtract these columns' whole-record means first (as fit model), e.g. u,y",
    )
    p.add_argument(
        "--x0",
        choices=("estimate", "equilibrium"),
        default="estimate",
        help="initial state: fitted with the baseline (default) or the static equilibrium "
        "with the first 0.2 s left out",
    )
    p.add_argument(
        "--channels", metavar="A,B,...", help="measured channels to use (default: all but inputs)"
    )
    p.add_argument("--window", metavar="T0:T1", help="use only this part of the record [s]")
    p.add_argument(
        "--est", metavar="T0:T1", help="estimation part [s] (default: interleaved blocks)"
    )
    p.add_argument("--val", metavar="T0:T1", help="validation part [s]")
    p.add_argument(
        "--fit", metavar="P1,P2,...", help="spec parameters to fit (default: bounded ones)"
    )
    p.add_argument("--effects", metavar="E1,E2,...", help="restrict the candidate catalogue")
    p.add_argument("--json", metavar="FILE", help="write the diagnosis as JSON")
    p.add_argument(
        "--report", metavar="DIR", help="write report.md, figures and the augmented spec"
    )
    add_force_option(p)
    p.set_defaults(func=run)
    return p


def _list(text: str | None) -> list[str] | None:
    return None if text is None else [s.strip() for s in text.split(",") if s.strip()]


def run(args: argparse.Namespace) -> int:
    """Run the diagnosis; user mistakes raise UserError (exit code 2)."""
    import warnings

    import numpy as np

    from halfcar_opt.diagnose.candidates import EFFECTS
    from halfcar_opt.diagnose.pipeline import diagnose
    from halfcar_opt.diagnose.report import format_rmse, numerical_line, to_json, write_report
    from halfcar_opt.engine.dampers import load_law
    from halfcar_opt.engine.model import load_model
    from halfcar_opt.engine.recording import parse_map, parse_window, read_recording
    from halfcar_opt.errors import UserError
    from halfcar_opt.outputs import check_file, check_folder, staged_folder
    from halfcar_opt.results import write_json

    json_out = check_file(args.json, args.overwrite, "--json")
    report_dir = (
        check_folder(args.report, args.overwrite, "--report") if args.report is not None else None
    )
    effects = _list(args.effects)
    bad = [e for e in effects or [] if e not in EFFECTS]
    if bad:
        raise UserError(
            f"--effects: unknown effect(s) {bad} (expected some of: {', '.join(EFFECTS)})"
        )
    rec = read_recording(
        args.recording, fs=args.fs, rename=parse_map(args.map) if args.map else None
    )
    for note in rec.notes:
        print(f"note: {note}")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "deriving into the cache" notices
        model = load_model(args.spec)
    for message in rec.unit_warnings(dict(zip(model.outputs, model.output_units, strict=True))):
        print(f"warning: {message}")
    for name in _list(args.remove_mean) or []:
        if name not in rec.channels:
            raise UserError(
                f"--remove-mean: {args.recording} has no column {name!r} "
                f"(columns: {', '.join(rec.channels)})"
            )
        rec.channels[name] = rec.channels[name] - rec.channels[name].mean()
    if args.window:
        rec = rec.window(*parse_window(args.window))
    try:
        d = diagnose(
            rec,
            args.spec,
            load_law(args.damper),
            channels=_list(args.channels),
            est_window=parse_window(args.est) if args.est else None,
            val_window=parse_window(args.val) if args.val else None,
            effects=effects,
            fit_names=_list(args.fit),
            estimate_x0=args.x0 == "estimate",
            progress=lambda s: print(f"  ... {s}", flush=True),
        )
    except (OverflowError, FloatingPointError, np.linalg.LinAlgError) as exc:
        raise UserError(
            f"{args.recording}: the diagnosis failed numerically ({exc}); check the "
            "record's units and magnitudes"
        ) from None
    fit = to_json(d)["fit"]
    scores = [fit[k]["val_rmse_per_channel"][c] for k in ("before", "after") for c in fit["units"]]
    if not np.all(np.isfinite(np.asarray(scores, dtype=float))):
        raise UserError(
            f"{args.recording}: the diagnosis gave non-finite validation errors (the "
            "baseline model diverges on this record); check the record's units and "
            "magnitudes; no verdict"
        )
    v = d.verdict
    print(f"verdict: {v.effect}")
    print(v.summary)
    print(f"{'candidate':22s} {'score':>8s} {'val NRMSE':>10s}")
    for c in d.candidates:
        vn = "failed" if c.val_nrmse is None else f"{c.val_nrmse.mean():10.4f}"
        print(f"{c.effect:22s} {c.score:8.4f} {vn}")
    if v.fallback is not None:
        print(f"sparse regression: {v.fallback['formula'] or 'no term passes the validation test'}")
    print(
        "validation RMSE: "
        + ", ".join(
            f"{c} {format_rmse(fit['before']['val_rmse_per_channel'][c], u)} -> "
            f"{format_rmse(fit['after']['val_rmse_per_channel'][c], u)}"
            for c, u in fit["units"].items()
        )
    )
    if d.numerical:
        print(numerical_line(d))
    print(f"({d.seconds:.1f} s)")
    if json_out:
        write_json(json_out, "diagnose", to_json(d))
        print(f"wrote {json_out}")
    if report_dir:
        with staged_folder(report_dir) as stage:
            name = write_report(d, stage).relative_to(stage)
        print(f"report: {report_dir / name}")
    return 0
