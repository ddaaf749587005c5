"""RK4 steps per second: the exported C (``export-c``) against the CasADi compiled path.

Both advance the half-car with the seed's polynomial (``paper``) damper by the same classical RK4
step over the same sampled road inputs, storing every state:

- exported C: ``halfcar_step`` in a loop (a timing driver written here, linked to the export),
  built with the export's Makefile flags (``-std=c99 -O3``) and with ``-O3 -march=native``;
- CasADi: ``Simulator.step_function`` ("halfcar_rk4_step") rolled out with ``mapaccum`` and compiled
  by ``halfcar_opt.engine.integrators.compile_function`` (gcc ``-O3``), called from Python.

Median of 5 repetitions each, run side by side (docs/conventions.md §4), as wall-clock time and as CPU
time of the process (the machine is shared: CPU time does not count time spent descheduled).
:func:`measure` is part of ``python -m halfcar_opt bench``; ``python benchmarks/bench_export_c.py``
runs it alone, prints a table and writes a new ``benchmarks/results/export_c-<UTC time>.json``.
"""

from __future__ import annotations

import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

from halfcar_opt.engine.dampers import load_law
from halfcar_opt.engine.excitation import RoadExcitation, SampledExcitation
from halfcar_opt.engine.integrators import Simulator, compile_function
from halfcar_opt.engine.model import load_model
from halfcar_opt.engine.roads import BumpRoad
from halfcar_opt.engine.system import ClosedLoop

N_STEPS = 200_000
DT = 1e-3
REPEATS = 5
#: Where ``main`` writes: a new ``export_c-<UTC time>.json`` there each run (never overwritten).
RESULTS = Path(__file__).resolve().parents[2] / "benchmarks" / "results"

DRIVER = r"""
#define _POSIX_C_SOURCE 199309L
#include "halfcar_sim.h"
#include <stdio.h>
#include <stdlib.h>
#include <time.h>

/* argv: n_steps repeats h, then reads u0 rows (n_steps + 1 lines of NU numbers) from stdin */
int main(int argc, char **argv)
{
    long n = atol(argv[1]), k;
    int reps = atoi(argv[2]), r, i;
    double h = atof(argv[3]);
    double *u = malloc(sizeof(double) * (size_t)(n + 1) * HALFCAR_NU);
    double *um = malloc(sizeof(double) * (size_t)n * HALFCAR_NU);
    double *X = malloc(sizeof(double) * (size_t)n * HALFCAR_NX);
    halfcar_params prm = halfcar_params_default();
    (void)argc;
    for (k = 0; k < (n + 1) * HALFCAR_NU; ++k) {
        if (scanf("%lf", &u[k]) != 1) return 2;
    }
    for (k = 0; k < n * HALFCAR_NU; ++k) {
        um[k] = 0.5 * (u[k] + u[k + HALFCAR_NU]);
    }
    for (r = 0; r < reps; ++r) {
        halfcar_state s;
        struct timespec a, b, ca, cb;
        halfcar_init_equilibrium(&s, &prm);
        clock_gettime(CLOCK_MONOTONIC, &a);
        clock_gettime(CLOCK_PROCESS_CPUTIME_ID, &ca);
        for (k = 0; k < n; ++k) {
            halfcar_step(&s, &u[k * HALFCAR_NU], &um[k * HALFCAR_NU], &u[(k + 1) * HALFCAR_NU], &prm, h);
            for (i = 0; i < HALFCAR_NX; ++i) X[k * HALFCAR_NX + i] = s.x[i];
        }
        clock_gettime(CLOCK_PROCESS_CPUTIME_ID, &cb);
        clock_gettime(CLOCK_MONOTONIC, &b);
        printf("%.9f %.9f\n", (double)(b.tv_sec - a.tv_sec) + 1e-9 * (double)(b.tv_nsec - a.tv_nsec),
               (double)(cb.tv_sec - ca.tv_sec) + 1e-9 * (double)(cb.tv_nsec - ca.tv_nsec));
    }
    for (i = 0; i < HALFCAR_NX; ++i) printf("%.17g\n", X[(n - 1) * HALFCAR_NX + i]);
    free(u); free(um); free(X);
    return 0;
}
"""


def road_inputs(model) -> tuple[np.ndarray, np.ndarray]:
    """Sample times and the two road inputs (bump then a sine, 5 m/s) on N_STEPS intervals."""
    t = np.arange(N_STEPS + 1) * DT
    u = RoadExcitation(model, BumpRoad(0.03, 1.0, 5.0)).values(t, 5.0, model.param_defaults)
    return t, u + 0.002 * np.sin(2 * np.pi * 1.5 * t)


def bench_c(folder: Path, u: np.ndarray, flags: list[str]) -> tuple[dict[str, float], np.ndarray]:
    """Median wall and CPU seconds for N_STEPS exported-C steps, and the final state."""
    (folder / "bench.c").write_text(DRIVER)
    exe = folder / "bench"
    cc = shutil.which("cc") or shutil.which("gcc")
    subprocess.run(
        [cc, *flags, "-o", str(exe), "bench.c", "halfcar_sim.c", "halfcar.c", "-lm"],
        cwd=folder,
        check=True,
    )
    rows = "\n".join(" ".join(repr(float(x)) for x in col) for col in u.T)
    out = subprocess.run(
        [str(exe), str(N_STEPS), str(REPEATS), repr(DT)],
        input=rows,
        capture_output=True,
        text=True,
        check=True,
    ).stdout.split()
    times = np.array(out[: 2 * REPEATS], dtype=float).reshape(REPEATS, 2)
    return _medians(times), np.array(out[2 * REPEATS :], dtype=float)


def bench_casadi(model, law, t: np.ndarray, u: np.ndarray) -> tuple[dict[str, float], np.ndarray]:
    """Median wall and CPU seconds for the compiled CasADi mapaccum rollout of N_STEPS steps, final state."""
    sim = Simulator(
        ClosedLoop(model, law),
        SampledExcitation(model, t, dict(zip(model.inputs, u, strict=True))),
        t,
        "rk4",
        compile_c=False,
    )
    rollout = compile_function(sim.step_function.mapaccum("halfcar_rk4_sim", N_STEPS, [0], [0]))
    if rollout is None:
        raise SystemExit("no C compiler: the CasADi compiled path is not available")
    p = model.param_defaults
    x0 = model.x_equilibrium(p)
    u0, u1 = u[:, :-1], u[:, 1:]
    um, h = (u0 + u1) / 2, np.full((1, N_STEPS), DT)
    times = []
    for _ in range(REPEATS):
        wall, cpu = time.perf_counter(), time.process_time()
        X = np.array(rollout(x0, u0, um, u1, p, h))
        times.append((time.perf_counter() - wall, time.process_time() - cpu))
    return _medians(np.array(times)), X[:, -1]


def _medians(times: np.ndarray) -> dict[str, float]:
    """Median wall-clock and CPU seconds of (repeats, 2) timings, and the steps/s they give."""
    wall, cpu = np.median(times, axis=0)
    return {
        "wall_s": float(wall),
        "cpu_s": float(cpu),
        "steps_per_s_wall": N_STEPS / float(wall),
        "steps_per_s_cpu": N_STEPS / float(cpu),
    }


def measure() -> dict:
    """Steps per second of the exported C (shipped flags and -O3 -march=native) and of CasADi's rollout."""
    model, law = load_model("halfcar"), load_law("paper")
    t, u = road_inputs(model)
    results = {}
    with warnings.catch_warnings(), tempfile.TemporaryDirectory() as tmp:
        warnings.simplefilter("ignore")
        folder = Path(tmp)
        # the shipped command, in its own process (the bench workflow does not import the export workflow)
        subprocess.run(
            [
                sys.executable,
                "-m",
                "halfcar_opt",
                "export-c",
                "--spec",
                "halfcar",
                "--damper",
                "paper",
                "--out",
                str(folder),
            ],
            check=True,
            capture_output=True,
            env={**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[2])},
        )
        load_before = os.getloadavg()[0]
        timing, x_casadi = bench_casadi(model, law, t, u)
        results["casadi_compiled"] = {"flags": "-O3 (compile_function)", **timing}
        for label, flags in (
            ("exported_c_shipped", shipped_flags(folder)),
            ("exported_c_O3_native", ["-std=c99", "-O3", "-march=native"]),
        ):
            timing, x_c = bench_c(folder, u, flags)
            diff = float(np.max(np.abs(x_c - x_casadi) / (np.abs(x_casadi) + 1e-12)))
            results[label] = {"flags": " ".join(flags), **timing, "final_state_rel_diff": diff}
    base = results["casadi_compiled"]
    for entry in results.values():
        entry["vs_casadi_cpu"] = entry["steps_per_s_cpu"] / base["steps_per_s_cpu"]
        entry["vs_casadi_wall"] = entry["steps_per_s_wall"] / base["steps_per_s_wall"]
    cc = shutil.which("cc") or shutil.which("gcc")
    return {
        "problem": f"halfcar, paper damper, RK4 h = {DT} s, {N_STEPS} steps storing every state, median of {REPEATS}",
        "machine": {
            "cpu": cpu_name(),
            "cores": os.cpu_count(),
            "python": platform.python_version(),
            "load_average_1min": [load_before, os.getloadavg()[0]],
            "cc": subprocess.run([cc, "--version"], capture_output=True, text=True).stdout.split(
                "\n"
            )[0],
        },
        "results": results,
    }


def shipped_flags(folder: Path) -> list[str]:
    """The CFLAGS of the exported Makefile (what a user's ``make`` builds with)."""
    for line in (folder / "Makefile").read_text().splitlines():
        if line.startswith("CFLAGS ?="):
            return [
                f
                for f in line.split("=", 1)[1].split()
                if not f.startswith("-W") and f != "-pedantic"
            ]
    raise RuntimeError("the exported Makefile has no CFLAGS line")


def main() -> None:
    summary = {**measure(), "command": "python benchmarks/bench_export_c.py"}
    results = summary["results"]
    print(
        f"{'path':22s} {'flags':38s} {'steps/s CPU':>12s} {'steps/s wall':>13s} {'vs CasADi (CPU)':>16s}"
    )
    for label, entry in results.items():
        print(
            f"{label:22s} {entry['flags']:38s} {entry['steps_per_s_cpu']:12.3e} "
            f"{entry['steps_per_s_wall']:13.3e} {entry['vs_casadi_cpu']:16.2f}"
        )
    load = summary["machine"]["load_average_1min"]
    print(
        f"1-minute load average {load[0]:.1f} -> {load[1]:.1f} on {os.cpu_count()} cores "
        "(wall-clock rates fall when other processes share the cores; CPU-time rates do not)"
    )
    from halfcar_opt.bench.cases import results_path

    RESULTS.mkdir(parents=True, exist_ok=True)
    out = results_path(RESULTS, "export_c")
    out.write_text(json.dumps(summary, indent=2) + "\n")
    print(f"wrote {out}")


def cpu_name() -> str:
    """The CPU's model name (from /proc/cpuinfo where there is one)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


if __name__ == "__main__":
    main()
