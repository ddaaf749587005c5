"""The optimisation problems of issue 15 item 3 as timed cases of ``python -m halfcar_opt bench``.

Each case times the whole command in a fresh process (Python start-up, imports, model load, NLP
build, solve, scoring, output files), as a user sees it, and keeps the objective values the
command wrote to its JSON, so a faster run that finds a worse optimum shows.  ``bench`` is a
workflow package and may not import :mod:`halfcar_opt.optimize` (tests/test_layering.py); the
commands are run through the command line instead.

- ``optimize_force_semiactive_exact``: semi-active optimal forces on the 10 s bump at 5 m/s,
  1000 intervals of 0.01 s, exact Hessian (target 5 s); reference: the same with L-BFGS.
- ``optimize_damper``: the order-7 passive law over the 8 default scenarios (target 20 s).
- ``optimize_damper_chain``: the same with ``--chain`` (16 force problems; target 60 s).

The damper commands run their starts and the chain's scenarios on ``HALFCAR_OPT_WORKERS``
processes (default: the CPU count, at most 4); the entry records how many. They take tens of
seconds each, so they run ``min(repeats, 1)`` times unless
``HALFCAR_OPT_BENCH_LONG_REPEATS`` says otherwise; the force case takes the median of ``repeats``.
"""

from __future__ import annotations

import json
import os
import sys
import tempfile
from pathlib import Path

from halfcar_opt.bench.cases import Case, Context, register, timed_process
from halfcar_opt.engine.parallel import workers

FORCE = ["--road", "bump", "--speed", "5", "--mode", "semi-active", "--dt", "0.01"]
FORCE += ["--duration", "10"]


def _long_repeats(ctx: Context) -> int:
    """Repetitions of a minute-long command: 1 by default (``HALFCAR_OPT_BENCH_LONG_REPEATS``)."""
    return max(1, min(ctx.repeats, int(os.environ.get("HALFCAR_OPT_BENCH_LONG_REPEATS", "1"))))


def _command(args: list[str], repeats: int, out: Path) -> tuple[dict, dict]:
    """Timing of ``python -m halfcar_opt ARGS --json OUT --force`` and the JSON it wrote."""
    argv = [sys.executable, "-m", "halfcar_opt", *args, "--json", str(out), "--force"]
    entry = timed_process(argv, repeats)
    return entry, json.loads(out.read_text())


def _force(ctx: Context) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        runs = {}
        for hessian in ("exact", "limited-memory"):
            ctx.log(f"optimize force semi-active, {hessian} Hessian")
            entry, data = _command(
                ["optimize", "force", *FORCE, "--hessian", hessian],
                ctx.repeats,
                Path(tmp) / f"force-{hessian}.json",
            )
            entry |= {
                "setting": f"{hessian} Hessian",
                "objective": data["objective"],
                "iterations": data["iterations"],
                "status": data["status"],
                "ipopt_s": data["solve_time_s"],
            }
            runs[hessian] = entry
    return runs["exact"] | {"reference": runs["limited-memory"]}


def _damper(chain: bool):
    def measure(ctx: Context) -> dict:
        with tempfile.TemporaryDirectory() as tmp:
            args = ["optimize", "damper", "--out-law", str(Path(tmp) / "law.toml")]
            ctx.log("optimize damper" + (" --chain" if chain else "") + " (8 default scenarios)")
            entry, data = _command(
                args + (["--chain"] if chain else []), _long_repeats(ctx), Path(tmp) / "d.json"
            )
        entry |= {
            "setting": f"order 7, 4 starts, {workers()} worker processes",
            "objective": data["objective"],
            "workers": workers(),
        }
        entry["design_s"] = data["solve_time_s"]
        if chain:
            entry["chain_total"] = data["chain"]["total"]
            entry["chain_holds"] = data["chain"]["holds"]
        return entry

    return measure


register(
    Case(
        "optimize_force_semiactive_exact",
        "optimize force semi-active, exact Hessian",
        "the whole `optimize force --mode semi-active` command on the 10 s bump (1000 "
        "intervals) in a fresh process: start-up, build, warm start, IPOPT, JSON; reference: "
        "the same with --hessian limited-memory",
        _force,
        target_s=5.0,
        group="optimisation",
    )
)
register(
    Case(
        "optimize_damper",
        "optimize damper, 8 scenarios",
        "the whole `optimize damper` command (order 7, 8 default scenarios, best linear, 4 "
        "starts, scoring by simulation, law and JSON files) in a fresh process",
        _damper(chain=False),
        target_s=20.0,
        group="optimisation",
    )
)
register(
    Case(
        "optimize_damper_chain",
        "optimize damper --chain",
        "the whole `optimize damper --chain` command: the design above and the semi-active "
        "and active force problems on each of the 8 scenarios, in a fresh process",
        _damper(chain=True),
        target_s=60.0,
        group="optimisation",
    )
)
