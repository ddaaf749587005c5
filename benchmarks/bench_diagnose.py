"""Speed of ``diagnose`` (issue 13 item 6): the whole catalogue on a 30 s, 500 Hz, six-channel
half-car record, target under 30 s on this 2-core machine.

The record comes from the independent truth simulator (``diagnose/prove_truth.py``) with 40 N
Coulomb friction.  The machine is shared, so the time is printed with the load average before
and after, the CPU time of all processes (this one, its workers, gcc) and a same-run reference,
a fixed single-threaded Python loop timed just before and after (``ratio`` = diagnose time /
reference time).  Derivations and compiled code are cached across runs; ``--cold`` gives the
run a fresh cache folder (every candidate derived and compiled, as on a first record);
``--seed N`` another road and noise: after a run with the default seed, a new record of the
same machine on a warm cache (the candidates' derivations are shared by structure, the compiled
code by its source: see docs/diagnose.md, "Speed").

Run: ``python benchmarks/bench_diagnose.py [--cold] [--workers N] [--seed N]``.
"""

from __future__ import annotations

import argparse
import os
import resource
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from halfcar_opt.diagnose import prove_truth as pt
from halfcar_opt.diagnose.pipeline import diagnose
from halfcar_opt.engine.dampers import load_law
from halfcar_opt.engine.recording import Recording


def reference_seconds() -> float:
    """A fixed single-threaded workload [s]: a pure-Python loop of 3 million steps (about 0.2 s
    on a quiet core; it slows with the load as the single-threaded diagnosis does)."""
    start = time.perf_counter()
    total = 0
    for i in range(3_000_000):
        total += i * i % 7
    return time.perf_counter() - start


def record(seed: int = 11) -> Recording:
    """30 s at 500 Hz, six channels, 40 N Coulomb friction, from the truth simulator (road and
    noise from ``seed``)."""
    rng = np.random.default_rng(seed)
    t, f, r, _ = pt.rig_road(30.0, 500.0, rng)
    case = pt.TruthCase("coulomb_friction", effect_params={"Fc": 40.0})
    meas = pt.measure(pt.simulate_truth(case, t, f, r), case, rng)
    return Recording(t, {"road_front": f, "road_rear": r, **{c: meas[c] for c in pt.CHANNELS}})


def cpu_seconds() -> float:
    """User + system CPU time of this process and its waited-for children (workers, gcc) [s]."""
    me, kids = (resource.getrusage(w) for w in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN))
    return me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cold", action="store_true", help="a fresh cache: derive and compile all")
    ap.add_argument("--workers", type=int, default=0, help="worker processes (default: engine's)")
    ap.add_argument(
        "--seed",
        type=int,
        default=11,
        help="road and noise seed (another seed after a run: a new record on a warm cache)",
    )
    args = ap.parse_args()
    if args.cold:
        os.environ["HALFCAR_OPT_CACHE"] = tempfile.mkdtemp(prefix="bench-diagnose-")
    if args.workers:
        os.environ["HALFCAR_OPT_WORKERS"] = str(args.workers)
    rec = record(args.seed)
    load0, ref0 = os.getloadavg()[0], reference_seconds()
    start, cpu = time.perf_counter(), cpu_seconds()
    d = diagnose(rec, "halfcar", load_law("linear"))
    total, cpu = time.perf_counter() - start, cpu_seconds() - cpu
    load1, ref1 = os.getloadavg()[0], reference_seconds()
    ref = 0.5 * (ref0 + ref1)
    print(
        f"verdict {d.verdict.effect}; {total:.1f} s for 30 s at 500 Hz, "
        f"{len(d.data.channels)} channels, {len(d.candidates)} candidates "
        f"(target < 30 s); load average {load0:.1f} -> {load1:.1f}; reference "
        f"{ref0:.2f} / {ref1:.2f} s, ratio {total / ref:.0f}; CPU {cpu:.1f} s (all processes)"
    )
    for c in d.candidates:
        print(f"  {c.effect:22s} {c.seconds:6.1f} s  score {c.score:.4f}")


if __name__ == "__main__":
    main()
