"""Every speed figure of the engine in one run, side by side, against the baseline of docs/conventions.md §4.

Problem: the half-car with the ``paper`` damper on the irregular road (Eq. 9) at 12.5 m/s for
10 s, output every 1 ms.  Baseline: ``scipy.integrate.solve_ivp`` RK45 with a right-hand side
made by ``sympy.lambdify`` from the derived equations, rtol 1e-8, atol 1e-10.  Accuracy of each
path: the largest error of the body acceleration against a CVODES run at rtol 1e-12, relative
to its peak.  Each path takes the cheapest of its settings whose error does not exceed the
baseline's; a path none of whose settings does is reported as not reaching it (no ratio).

Paths: ``cvodes`` and ``rk4`` warm (built once, in process); the previous ``rk4`` path (CasADi
``mapaccum`` compiled, inputs in NumPy) for comparison; ``rk4`` cold in a fresh process (Python
start-up, imports, model load, kernel from the compiled cache, one run) and the first run ever
(same with an empty cache: the C compile included); the ``simulate`` command from a shell; the
seed's RMS sweep (26 speeds x 2 dampers, 13 s each); the exported C (steps per second).  Every
time is the median of ``repeats`` runs; wall and CPU time (for a fresh process: its CPU time and
its children's) and the 1-minute load average are recorded with each figure, and ratios to the
baseline are given for both.
"""

from __future__ import annotations

import os
import platform
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
import warnings
from collections.abc import Callable
from pathlib import Path

import numpy as np

from halfcar_opt.engine.dampers import DamperLaw, RangeWarning, load_law
from halfcar_opt.engine.excitation import RoadExcitation
from halfcar_opt.engine.integrators import Simulator
from halfcar_opt.engine.model import Model, load_model
from halfcar_opt.engine.roads import SineRoad
from halfcar_opt.engine.system import ClosedLoop

SPEED = 12.5
DURATION = 10.0
DT = 1e-3
ROOT = Path(__file__).resolve().parents[2]
#: Where ``bench`` saves its figures by default.
RESULTS = ROOT / "benchmarks" / "results" / "bench.json"
TARGETS = {
    "rk4_warm_s": 2e-3,
    "sweep_s": 0.15,
    "simulate_cold_s": 1.5,
    "exported_c_steps_per_s": 10e6,
}


def load() -> float:
    """1-minute load average."""
    return os.getloadavg()[0]


def timed(fn: Callable[[], object], repeats: int) -> tuple[dict, object]:
    """Median wall and CPU seconds of ``fn()`` over ``repeats`` calls (after none), load, last result."""
    walls, cpus, result = [], [], None
    load_before = load()
    for _ in range(repeats):
        wall, cpu = time.perf_counter(), time.process_time()
        result = fn()
        walls.append(time.perf_counter() - wall)
        cpus.append(time.process_time() - cpu)
    return {
        "seconds": statistics.median(walls),
        "cpu_seconds": statistics.median(cpus),
        "runs": walls,
        "load_average": [load_before, load()],
    }, result


def timed_process(
    argv: list[str], repeats: int, env: dict | None = None, fresh_cache: bool = False
) -> dict:
    """Median wall and CPU seconds of a fresh process ``argv`` (optionally with an empty cache each time)."""
    walls, cpus = [], []
    load_before = load()
    for _ in range(repeats):
        with tempfile.TemporaryDirectory() as tmp:
            run_env = {**os.environ, **(env or {}), "PYTHONPATH": str(ROOT), "MPLBACKEND": "Agg"}
            if fresh_cache:
                run_env["HALFCAR_OPT_CACHE"] = tmp
            before = resource.getrusage(resource.RUSAGE_CHILDREN)
            start = time.perf_counter()
            proc = subprocess.run(argv, capture_output=True, text=True, env=run_env, cwd=tmp)
            walls.append(time.perf_counter() - start)
            after = resource.getrusage(resource.RUSAGE_CHILDREN)
            cpus.append(after.ru_utime + after.ru_stime - before.ru_utime - before.ru_stime)
            if proc.returncode != 0:
                raise RuntimeError(f"{' '.join(argv)} failed: {proc.stderr[-500:]}")
    return {
        "seconds": statistics.median(walls),
        "cpu_seconds": statistics.median(cpus),
        "runs": walls,
        "load_average": [load_before, load()],
        "command": " ".join(argv),
    }


def lambdify_baseline(model: Model, law: DamperLaw, road: SineRoad, t: np.ndarray, p: np.ndarray):
    """The user's baseline: lambdified derived RHS, damper law in NumPy, SciPy RK45."""
    import sympy as sp
    from scipy.integrate import solve_ivp

    from derive.lagrange import derive
    from derive.spec import load_spec

    derived = derive(load_spec(model.spec_path))
    f = sp.lambdify(
        [derived.states, derived.inputs, derived.ports, derived.params], list(derived.rhs), "numpy"
    )
    ports = sp.lambdify(
        [derived.states, derived.inputs, derived.params], list(derived.port_kinematics), "numpy"
    )
    L = p[model.param_names.index("l_1")] + p[model.param_names.index("l_2")]
    x0 = model.x_equilibrium(p)

    def rhs(tt: float, x: np.ndarray) -> list[float]:
        u = [road.height(SPEED * tt), road.height(SPEED * tt - L)]
        dv = ports(x, u, p)
        return f(x, u, [float(law.force(dv[1])), float(law.force(dv[3]))], p)

    def run() -> np.ndarray:
        return solve_ivp(rhs, (t[0], t[-1]), x0, method="RK45", t_eval=t, rtol=1e-8, atol=1e-10).y

    return run


def run_benchmark(
    repeats: int = 5, log: Callable[[str], None] = print, export_c: bool = True
) -> dict:
    """All figures of the benchmark as a JSON-ready dict (see the module docstring)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RangeWarning)
        return _measure(repeats, log, export_c)


def _pick(
    name: str,
    settings: list,
    build: Callable,
    baseline_error: float,
    repeats: int,
    error_of: Callable,
    log: Callable[[str], None],
) -> dict:
    """Time ``build(setting)`` runs for each setting until one reaches the baseline's accuracy."""
    tried = []
    for label, sim_run in ((label, build(setting)) for label, setting in settings):
        sim_run()  # warm: first call outside the timing
        timing, X = timed(sim_run, repeats)
        entry = {"setting": label, "error": error_of(X), **timing}
        tried.append(entry)
        log(
            f"  {name} {label}: {entry['seconds'] * 1e3:.2f} ms (CPU {entry['cpu_seconds'] * 1e3:.2f} ms), "
            f"error {entry['error']:.2e}"
        )
        if entry["error"] <= baseline_error:
            return {**entry, "reaches_baseline_accuracy": True, "tried": tried}
    best = min(tried, key=lambda e: e["error"])
    log(
        f"  {name}: NO setting reaches the baseline's accuracy {baseline_error:.2e} (best {best['error']:.2e})"
    )
    return {**best, "reaches_baseline_accuracy": False, "tried": tried}


def _measure(repeats: int, log: Callable[[str], None], with_export_c: bool) -> dict:
    model = load_model("halfcar")
    p = model.params()
    law = load_law("paper")
    road = SineRoad()
    t = np.arange(round(DURATION / DT) + 1) * DT
    system = ClosedLoop(model, law)
    excitation = RoadExcitation(model, road)
    acc = model.outputs.index("body_acc")
    load_start = load()

    reference = (
        Simulator(system, excitation, t, "cvodes", rtol=1e-12, atol=1e-14).run(p, SPEED).Y[acc]
    )
    peak = float(np.max(np.abs(reference)))

    def error_of(X: np.ndarray) -> float:
        _, Y = system.trajectory(X, excitation.values(t, SPEED, p), p)
        return float(np.max(np.abs(Y[acc] - reference)) / peak)

    log("baseline: solve_ivp RK45 + sympy.lambdify (rtol 1e-8, atol 1e-10) ...")
    base_timing, X_base = timed(lambdify_baseline(model, law, road, t, p), repeats)
    baseline = {
        "setting": "RK45 rtol 1e-8 atol 1e-10, lambdify",
        "error": error_of(X_base),
        **base_timing,
    }
    log(f"  {baseline['seconds']:.3f} s, error {baseline['error']:.2e}")
    base_s, base_err = baseline["seconds"], baseline["error"]

    def cvodes(rtol: float) -> Callable:
        sim = Simulator(system, excitation, t, "cvodes", rtol=rtol, atol=rtol * 1e-2)
        return lambda: sim.run(p, SPEED, check_range=False).X

    def rk4(substeps: int, native: bool = True) -> Callable:
        sim = Simulator(system, excitation, t, "rk4", substeps=substeps)
        if not native:  # the previous path: CasADi mapaccum compiled, inputs sampled in NumPy
            sim._native = None
            sim._rk4 = sim._build_rk4(True)
        return lambda: sim.run(p, SPEED, check_range=False).X

    log("warm, in process (built once; median of runs after a first call):")
    paths = {
        "cvodes": _pick(
            "cvodes",
            [(f"rtol {r:g}, atol {r * 1e-2:g}", r) for r in (1e-8, 1e-9, 1e-10, 1e-11)],
            cvodes,
            base_err,
            repeats,
            error_of,
            log,
        ),
        "rk4_warm": _pick(
            "rk4",
            [(f"h = {DT / s * 1e3:g} ms", s) for s in (1, 2, 4, 8)],
            rk4,
            base_err,
            repeats,
            error_of,
            log,
        ),
    }
    substeps = round(DT * 1e3 / float(paths["rk4_warm"]["setting"].split()[2]))
    paths["rk4_previous_casadi"] = _pick(
        "rk4 (previous CasADi path)",
        [(paths["rk4_warm"]["setting"], substeps)],
        lambda s: rk4(s, native=False),
        base_err,
        repeats,
        error_of,
        log,
    )

    log("cold, fresh processes:")
    one_run = (
        "import numpy as np; from halfcar_opt.engine.dampers import load_law; "
        "from halfcar_opt.engine.excitation import RoadExcitation; "
        "from halfcar_opt.engine.integrators import Simulator; "
        "from halfcar_opt.engine.model import load_model; from halfcar_opt.engine.roads import SineRoad; "
        "from halfcar_opt.engine.system import ClosedLoop; m = load_model('halfcar'); "
        f"t = np.arange({t.size}) * {DT!r}; "
        "s = Simulator(ClosedLoop(m, load_law('paper')), RoadExcitation(m, SineRoad()), t, 'rk4', "
        f"substeps={substeps}); s.run(m.params(), {SPEED!r})"
    )
    paths["rk4_cold"] = {
        **timed_process([sys.executable, "-c", one_run], repeats),
        "includes": "Python start-up, imports, model load, kernel loaded from the compiled "
        "cache (no compile), one run with range check",
    }
    paths["rk4_first_run"] = {
        **timed_process([sys.executable, "-c", one_run], repeats, fresh_cache=True),
        "includes": "as rk4_cold with an empty cache: the kernel's C compile included",
    }
    for key, integrator in (("simulate_cli_rk4", "rk4"), ("simulate_cli_cvodes", "cvodes")):
        argv = [
            sys.executable,
            "-m",
            "halfcar_opt",
            "simulate",
            "--road",
            "sine",
            "--speed",
            str(SPEED),
            "--duration",
            str(DURATION),
            "--integrator",
            integrator,
        ]
        timed_process(argv, 1)  # fills the compiled cache of this machine
        paths[key] = {
            **timed_process(argv, repeats),
            "includes": "the whole command from a shell (second and later invocations: compiled "
            "cache filled), printing the channel summary",
        }
    for key in ("rk4_cold", "rk4_first_run", "simulate_cli_rk4", "simulate_cli_cvodes"):
        log(f"  {key}: {paths[key]['seconds']:.3f} s wall, CPU {paths[key]['cpu_seconds']:.3f} s")

    from halfcar_opt.engine.scenario import IRREGULAR_DURATION, SWEEP_SPEEDS

    sweep_t = np.arange(round(IRREGULAR_DURATION / DT) + 1) * DT
    sims = [
        Simulator(ClosedLoop(model, load_law(name)), excitation, sweep_t, "rk4")
        for name in ("linear", "paper")
    ]
    speeds = list(SWEEP_SPEEDS)
    sweep = {}
    for threads in (1, 2):
        timing, _ = timed(
            lambda th=threads: [s.run_many(p, speeds, threads=th) for s in sims], repeats
        )
        sweep[f"threads_{threads}"] = timing
        log(
            f"RMS sweep ({len(speeds)} speeds x 2 dampers, {IRREGULAR_DURATION:g} s each, rk4 1 ms, "
            f"{threads} thread(s)): {timing['seconds']:.3f} s (CPU {timing['cpu_seconds']:.3f} s)"
        )
    paths["sweep"] = {
        **min(sweep.values(), key=lambda e: e["seconds"]),
        "by_threads": sweep,
        "runs_count": 2 * len(speeds),
        "duration_s": IRREGULAR_DURATION,
    }

    for key in (
        "cvodes",
        "rk4_warm",
        "rk4_previous_casadi",
        "rk4_cold",
        "rk4_first_run",
        "simulate_cli_rk4",
        "simulate_cli_cvodes",
    ):
        entry = paths[key]
        ok = entry.get("reaches_baseline_accuracy", True)
        entry["speedup"] = base_s / entry["seconds"] if ok else None
        # CPU-time ratio: less sensitive to other processes on a shared machine than wall clock
        entry["speedup_cpu"] = baseline["cpu_seconds"] / entry["cpu_seconds"] if ok else None
    result = {
        "problem": f"half-car, paper damper, irregular road (Eq. 9) at {SPEED} m/s, {DURATION} s, output dt {DT} s",
        "repeats": repeats,
        "baseline": baseline,
        **paths,
        "targets": TARGETS,
        "machine": machine_info(),
        "load_average_1min": [load_start, load()],
        "command": "python -m halfcar_opt bench",
    }
    if with_export_c:
        from halfcar_opt.bench.export_c_speed import measure

        log("exported C (steps/s, median of 5):")
        result["exported_c"] = measure()
        for label, entry in result["exported_c"]["results"].items():
            log(
                f"  {label} ({entry['flags']}): {entry['steps_per_s_wall'] / 1e6:.2f} M steps/s wall, "
                f"{entry['steps_per_s_cpu'] / 1e6:.2f} M steps/s CPU"
            )
    return result


def machine_info() -> dict:
    """Where the figures were measured: CPU, cores, versions, compiler, date."""
    import casadi
    import scipy
    import sympy

    from halfcar_opt.bench.export_c_speed import cpu_name

    cc = shutil.which("gcc") or shutil.which("cc")
    return {
        "platform": platform.platform(),
        "processor": cpu_name(),
        "cpus": os.cpu_count(),
        "python": platform.python_version(),
        "casadi": casadi.__version__,
        "numpy": np.__version__,
        "scipy": scipy.__version__,
        "sympy": sympy.__version__,
        "cc": subprocess.run([cc, "--version"], capture_output=True, text=True).stdout.split("\n")[
            0
        ]
        if cc
        else None,
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
    }
