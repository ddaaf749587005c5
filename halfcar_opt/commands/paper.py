"""``paper``: the seed study end to end (the main job); figures, CSV tables and report.md."""

from __future__ import annotations

import argparse
import time

from halfcar_opt.outputs import add_force_option

N_TASKS = 2 * 4 + 2 * 4 + 2 + 1  # bump runs, irregular runs, sweeps, phase check


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``paper`` sub-command."""
    p = sub.add_parser(
        "paper",
        help="reproduce the seed paper's study (figures, tables, report.md)",
        description="Linear vs the seed's polynomial damper on the half-car: bump runs at "
        "2.5-10 m/s, irregular-road runs at 5-27.5 m/s, RMS against speed 5-30 m/s, PSDs.",
    )
    p.add_argument(
        "--out",
        default=None,
        help="output folder (default paper_out/, or paper_out-2/ ... when that is not empty)",
    )
    p.add_argument(
        "--phases",
        default=None,
        help="phases of the irregular road's 5 components [rad], comma list or 'random' (default 0)",
    )
    p.add_argument("--seed", type=int, default=0, help="seed for --phases random (default 0)")
    add_force_option(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Run the study with a progress bar and write everything into ``--out``."""
    from tqdm import tqdm

    from halfcar_opt.engine.roads import parse_road
    from halfcar_opt.outputs import choose_folder, staged_folder
    from halfcar_opt.paper.report import findings, write_figures, write_report, write_tables
    from halfcar_opt.paper.study import run_study

    start = time.perf_counter()
    out, note = choose_folder(args.out, "paper", args.overwrite)
    if note:
        print(note)
    sine = parse_road("sine", phases=args.phases, seed=args.seed)
    with tqdm(total=N_TASKS, desc="seed study", unit="task") as bar:

        def step(label: str) -> None:
            bar.set_postfix_str(label)
            bar.update(1)

        study = run_study(progress=step, sine=sine)
    with staged_folder(out) as stage:
        write_figures(study, stage)
        write_tables(study, stage)
        report = out / write_report(study, stage, time.perf_counter() - start).relative_to(stage)
    f = findings(study)
    print(
        f"resonance (max RMS body displacement): {f['resonance_speed_linear']:g} m/s linear, "
        f"{f['resonance_speed_paper']:g} m/s polynomial (seed: 12.5 m/s)"
    )
    print(
        f"RMS body displacement at resonance, polynomial vs linear: {f['disp_diff_at_resonance_pct']:+.1f} %"
    )
    print(
        f"faster settling after the bump with the polynomial at {f['bump_faster_decay_count']} of 4 speeds"
    )
    for note in study.range_notes:
        print(f"warning: {note}")
    print(f"wrote {report} and figures/tables in {out} ({time.perf_counter() - start:.1f} s)")
    return 0
