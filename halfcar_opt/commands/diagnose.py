"""``diagnose RECORDING [RECORDING ...] --spec SPEC``: locate a model-data mismatch and name the
physics left out; several recordings of one machine get one verdict that explains all of them.

See docs/diagnose.md.
"""

from __future__ import annotations

import argparse

from halfcar_opt.cli_options import add_damper_option, damper_choice


def register(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add the ``diagnose`` sub-command."""
    from halfcar_opt.outputs import add_force_option

    p = subparsers.add_parser(
        "diagnose",
        help="locate a model-data mismatch, name the missing physics, model it",
        description="Fit the spec to an estimation part of the recording, locate the residual "
        "above the noise floor, fit every candidate effect of docs/conventions.md §3 as a spec "
        "augmentation, and decide on the validation part.  Several recordings of the same "
        "machine (same channels): each is diagnosed, then one verdict for all of them with "
        "per-record scores, parameters and initial states.",
    )
    p.add_argument(
        "recording",
        metavar="RECORDING",
        nargs="+",
        help="CSV recording(s) (docs/conventions.md §2); several: diagnosed together",
    )
    p.add_argument("--spec", required=True, help="shipped spec name or a spec .toml")
    add_damper_option(p, car_default="linear")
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
    from halfcar_opt.engine.dampers import load_law
    from halfcar_opt.engine.model import load_model
    from halfcar_opt.engine.progress import Steps
    from halfcar_opt.engine.recording import parse_window
    from halfcar_opt.errors import UserError
    from halfcar_opt.outputs import check_file, check_folder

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
    paths = [args.recording] if isinstance(args.recording, str) else list(args.recording)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "deriving into the cache" notices
        model = load_model(args.spec)
    recs = [_read(args, path, model) for path in paths]
    options = {
        "channels": _list(args.channels),
        "est_window": parse_window(args.est) if args.est else None,
        "val_window": parse_window(args.val) if args.val else None,
        "effects": effects,
        "fit_names": _list(args.fit),
        "estimate_x0": args.x0 == "estimate",
    }
    law = load_law(damper_choice(args.spec, args.damper, "linear"))
    with Steps("diagnose", echo=lambda s: print(f"  ... {s}", flush=True)) as progress:
        try:
            if len(recs) == 1:
                from halfcar_opt.diagnose.pipeline import diagnose

                result = diagnose(recs[0], args.spec, law, progress=progress, **options)
            else:
                from halfcar_opt.diagnose.records import diagnose_records

                result = diagnose_records(recs, args.spec, law, progress=progress, **options)
        except (OverflowError, FloatingPointError, np.linalg.LinAlgError) as exc:
            raise UserError(
                f"{', '.join(paths)}: the diagnosis failed numerically ({exc}); check the "
                "record's units and magnitudes"
            ) from None
    if len(recs) == 1:
        _show_one(result, paths[0], json_out, report_dir)
    else:
        _show_many(result, json_out, report_dir)
    return 0


def _read(args: argparse.Namespace, path: str, model):
    """One recording with the command line's renaming, mean removal and window."""
    from halfcar_opt.engine.recording import parse_map, parse_window, read_recording
    from halfcar_opt.errors import UserError

    rec = read_recording(path, fs=args.fs, rename=parse_map(args.map) if args.map else None)
    for note in rec.notes:
        print(f"note: {note}")
    for message in rec.unit_warnings(dict(zip(model.outputs, model.output_units, strict=True))):
        print(f"warning: {message}")
    for name in _list(args.remove_mean) or []:
        if name not in rec.channels:
            raise UserError(
                f"--remove-mean: {path} has no column {name!r} (columns: {', '.join(rec.channels)})"
            )
        rec.channels[name] = rec.channels[name] - rec.channels[name].mean()
    if args.window:
        rec = rec.window(*parse_window(args.window))
    return rec


def _check_finite(d, path: str) -> dict:
    """The diagnosis' fit scores; UserError when they are not finite (a diverging baseline)."""
    import numpy as np

    from halfcar_opt.diagnose.report import to_json
    from halfcar_opt.errors import UserError

    fit = to_json(d)["fit"]
    scores = [fit[k]["val_rmse_per_channel"][c] for k in ("before", "after") for c in fit["units"]]
    if not np.all(np.isfinite(np.asarray(scores, dtype=float))):
        raise UserError(
            f"{path}: the diagnosis gave non-finite validation errors (the "
            "baseline model diverges on this record); check the record's units and "
            "magnitudes; no verdict"
        )
    return fit


def _show_one(d, path: str, json_out, report_dir) -> None:
    from halfcar_opt.diagnose.report import format_rmse, numerical_line, to_json, write_report

    fit = _check_finite(d, path)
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
    _write_outputs(json_out, "diagnose", to_json, report_dir, write_report, d)


def _show_many(r, json_out, report_dir) -> None:
    from halfcar_opt.diagnose.records import to_json, write_report

    for d, path in zip(r.diagnoses, r.sources, strict=True):
        _check_finite(d, path)
    v = r.verdict
    print(f"verdict: {v['effect']} (confidence {v['confidence']}, {len(r.sources)} records)")
    print(v["summary"])
    words = sorted({k for rec in v["records"] for k in rec["scores"]})
    print(
        f"{'candidate':22s} " + " ".join(f"{f'record {k + 1}':>10s}" for k in range(len(r.sources)))
    )
    for w in words:
        cells = [rec["scores"].get(w) for rec in v["records"]]
        print(f"{w:22s} " + " ".join("    failed" if c is None else f"{c:10.4f}" for c in cells))
    for k, rec in enumerate(v["records"]):
        print(
            f"record {k + 1}: {rec['source']}: {', '.join(rec['effects'])} "
            f"(confidence {rec['confidence']}, {rec['seconds']:.1f} s)"
        )
    print(f"({r.seconds:.1f} s)")
    _write_outputs(json_out, "diagnose records", to_json, report_dir, write_report, r)


def _write_outputs(json_out, command: str, to_json, report_dir, write_report, result) -> None:
    """``--json`` (one document) and ``--report`` (a folder staged then moved into place)."""
    from halfcar_opt.outputs import staged_folder
    from halfcar_opt.results import write_json

    if json_out:
        write_json(json_out, command, to_json(result))
        print(f"wrote {json_out}")
    if report_dir:
        with staged_folder(report_dir) as stage:
            name = write_report(result, stage).relative_to(stage)
        print(f"report: {report_dir / name}")
