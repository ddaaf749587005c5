"""``prove``: an error-rate benchmark of ``diagnose`` on simulated rig records, diagnosed blind.

See docs/prove.md.
"""

from __future__ import annotations

import argparse


def register(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add the ``prove`` sub-command."""
    from halfcar_opt.diagnose.prove_settings import DEFAULT as d
    from halfcar_opt.outputs import add_force_option

    p = subparsers.add_parser(
        "prove",
        help="error-rate benchmark of diagnose on simulated records with concealed effects",
        description="Simulate half-car rig records with an independent simulator (clean records, "
        "a ladder of effect sizes per effect, pairs of effects, truth laws of other forms, "
        "effects at one corner, nominal parameters off, out-of-catalogue physics), diagnose them "
        "without the truth, and report top-1 accuracy, false positives, all-effects accuracy, "
        "detection-rate curves and the confusion matrix (docs/prove.md).",
    )
    p.add_argument(
        "--out",
        default=None,
        help="folder for records and results (default prove_out/, or prove_out-2/ ... "
        "when that is not empty)",
    )
    p.add_argument(
        "--duration", type=float, default=None, help=f"record length [s] ({d.duration:g})"
    )
    p.add_argument("--fs", type=float, default=None, help=f"sampling frequency [Hz] ({d.fs:g})")
    p.add_argument("--seed", type=int, default=d.seed, help="base seed; every record has its own")
    p.add_argument("--clean", type=int, default=None, help=f"clean records ({d.clean})")
    p.add_argument(
        "--ladder",
        default=None,
        help="sizes below the catalogue size, in multiples of the sensor noise, comma separated "
        f"('{','.join(f'{x:g}' for x in d.ladder)}'; 'none' for no ladder)",
    )
    p.add_argument(
        "--seeds",
        type=int,
        default=None,
        help=f"records per ladder rung and effect, each its own road and noise ({d.seeds})",
    )
    p.add_argument("--pairs", type=int, default=None, help=f"records with two effects ({d.pairs})")
    p.add_argument("--no-forms", action="store_true", help="leave out the truth laws of other form")
    p.add_argument(
        "--no-extras",
        action="store_true",
        help="leave out one-corner, nominal-off and out-of-catalogue records",
    )
    p.add_argument("--only", default=None, help="comma-separated effects for the ladder (all)")
    p.add_argument(
        "--quick",
        action="store_true",
        help="the machinery on a few short records (a clean one, friction, a pair; < 2 min)",
    )
    p.add_argument(
        "--workers",
        type=int,
        default=None,
        help="records run at once, one process each (default: HALFCAR_OPT_WORKERS, else the CPU "
        "count, at most 4)",
    )
    p.add_argument(
        "--budget",
        type=float,
        default=None,
        metavar="MINUTES",
        help="start a record only if it is expected to end within MINUTES of the start; the "
        "records left out are listed and not scored (default: run every record)",
    )
    p.add_argument(
        "--plan",
        action="store_true",
        help="print the records per group and per rate with the 95 %% Wilson interval each "
        "allows, then stop (nothing simulated or written)",
    )
    add_force_option(p)
    p.set_defaults(func=run)
    return p


def settings_from(args: argparse.Namespace):
    """The run's :class:`~halfcar_opt.diagnose.prove.Settings` from the options, checked."""
    from dataclasses import replace

    from halfcar_opt.diagnose.candidates import REGISTRY
    from halfcar_opt.diagnose.prove_settings import DEFAULT, QUICK
    from halfcar_opt.errors import UserError

    s = QUICK if args.quick else DEFAULT
    s = replace(s, seed=args.seed)
    if args.duration is not None:
        s = replace(s, duration=args.duration)
    if args.fs is not None:
        s = replace(s, fs=args.fs)
    if not (s.duration >= 3 and s.fs >= 50):
        raise UserError(
            f"prove needs --duration >= 3 s and --fs >= 50 Hz (got {s.duration:g} s, {s.fs:g} Hz)"
        )
    if args.seed < 0:
        raise UserError(f"--seed {args.seed}: expected an integer >= 0")
    for opt, least in (("clean", 0), ("pairs", 0), ("seeds", 1)):
        n = getattr(args, opt)
        if n is not None:
            if n < least:
                raise UserError(f"--{opt} {n}: expected an integer >= {least}")
            s = replace(s, **{opt: n})
    if args.ladder is not None:
        text = args.ladder.strip()
        try:
            ladder = () if text.lower() == "none" else tuple(float(x) for x in text.split(","))
        except ValueError:
            raise UserError(
                f"--ladder {args.ladder!r}: expected sizes [noise multiples] such as '0.5,2', or 'none'"
            ) from None
        if any(not x > 0 for x in ladder):
            raise UserError(f"--ladder {args.ladder!r}: every size must be > 0")
        s = replace(s, ladder=ladder)
    if args.only is not None:
        known = ["parameter_error", *REGISTRY]
        only = tuple(w.strip() for w in args.only.split(",") if w.strip())
        bad = [w for w in only if w not in known]
        if bad or not only:
            raise UserError(
                f"--only {args.only!r}: unknown effect(s) {bad}; expected some of {known}"
            )
        s = replace(s, only=only)
    if args.no_forms:
        s = replace(s, forms=False)
    if args.no_extras:
        s = replace(s, extras=False)
    if args.workers is not None and args.workers < 1:
        raise UserError(f"--workers {args.workers}: expected an integer >= 1")
    if args.budget is not None and not args.budget > 0:
        raise UserError(f"--budget {args.budget:g}: expected minutes > 0")
    return s


def run(args: argparse.Namespace) -> int:
    """Run the benchmark."""
    from halfcar_opt.diagnose.prove import format_summary, plan
    from halfcar_opt.diagnose.prove import run as prove
    from halfcar_opt.engine.parallel import workers
    from halfcar_opt.outputs import choose_folder

    settings = settings_from(args)
    n_workers = args.workers or workers()
    if args.plan:
        from halfcar_opt.diagnose.prove import plan_table

        print(plan_table(settings))
        return 0
    out, note = choose_folder(args.out, "prove", args.overwrite)
    if note:
        print(note)
    print(
        f"prove: {len(plan(settings))} records, {settings.duration:g} s at {settings.fs:g} Hz, "
        f"{n_workers} worker(s)" + ("" if args.budget is None else f", budget {args.budget:g} min")
    )
    budget = None if args.budget is None else 60.0 * args.budget
    summary = prove(out, settings, n_workers, budget_s=budget)
    print(format_summary(summary))
    figs = [out / "confusion.png"] + ([out / "detection.png"] if summary["curves"] else [])
    print(f"results: {out / 'prove.json'}, {', '.join(map(str, figs))}")
    return 0
