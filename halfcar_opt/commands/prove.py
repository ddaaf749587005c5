"""``prove``: generate rig recordings with concealed effects and diagnose them blind.

See docs/prove.md.
"""

from __future__ import annotations

import argparse


def register(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add the ``prove`` sub-command."""
    from halfcar_opt.outputs import add_force_option

    p = subparsers.add_parser(
        "prove",
        help="benchmark diagnose on simulated records with concealed effects",
        description="Simulate half-car rig records with an independent simulator, one concealed "
        "effect each (plus none and parameter errors), diagnose them without the truth, and "
        "print the confusion matrix, parameter recovery and fit improvement.",
    )
    p.add_argument(
        "--out",
        default=None,
        help="folder for records and results (default prove_out/, or prove_out-2/ ... "
        "when that is not empty)",
    )
    p.add_argument("--duration", type=float, default=15.0, help="record length [s]")
    p.add_argument("--fs", type=float, default=250.0, help="sampling frequency [Hz]")
    p.add_argument("--seed", type=int, default=7)
    p.add_argument("--workers", type=int, default=2, help="parallel diagnoses")
    add_force_option(p)
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    """Run the benchmark."""

    from halfcar_opt.diagnose.prove import format_summary
    from halfcar_opt.diagnose.prove import run as prove
    from halfcar_opt.errors import UserError
    from halfcar_opt.outputs import choose_folder

    if not (args.duration >= 5 and args.fs >= 100):
        raise UserError("prove needs --duration >= 5 s and --fs >= 100 Hz")
    if args.seed < 0:
        raise UserError(f"--seed {args.seed}: expected an integer >= 0")
    out, note = choose_folder(args.out, "prove", args.overwrite)
    if note:
        print(note)
    summary = prove(out, args.duration, args.fs, args.seed, args.workers)
    print(format_summary(summary))
    print(f"results: {out / 'prove.json'}, {out / 'confusion.png'}")
    return 0
