"""Every speed figure of the engine in one run, side by side, against the baseline of docs/conventions.md §4.

Problem: the half-car with the ``paper`` damper on the irregular road (Eq. 9) at 12.5 m/s for
10 s, output every 1 ms.  Baseline: ``scipy.integrate.solve_ivp`` RK45 with a right-hand side
made by ``sympy.lambdify`` from the derived equations, rtol 1e-8, atol 1e-10.  Accuracy of each
path: the largest error of the body acceleration against a CVODES run at rtol 1e-12, relative
to its peak.  Each path takes the cheapest of its settings whose error does not exceed the
baseline's; a path none of whose settings does is reported as not reaching it (no ratio).

The paths are cases of the registry :mod:`halfcar_opt.bench.cases`, registered here: ``cvodes``,
``rk4`` and ``dp5`` warm (built once, in process); the previous ``rk4`` path (CasADi ``mapaccum``
compiled, inputs in NumPy) for comparison; ``dp5`` and ``rk4`` cold in a fresh process (Python
start-up, imports, model load, kernel from the compiled cache, one run) and the first run ever
(same with an empty cache: the C compile included); the ``simulate`` command from a shell; the
seed's RMS sweep (26 speeds x 2 dampers, 13 s each); the exported C (steps per second).  Other
modules of :data:`~halfcar_opt.bench.cases.CASE_MODULES` add theirs (optimisation problems).
A progress bar (cases done, the current one, the time left from the mean case time) shows on a
terminal once the run has taken 5 s.  Every time is the median of ``repeats`` runs; wall and CPU time (for a fresh process: its CPU
time and its children's) and the 1-minute load average are recorded with each figure, and
ratios to the baseline are given for both."""

from __future__ import annotations

import os
import platform
import shutil
import subprocess
import sys
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from halfcar_opt.bench.cases import (
    ROOT,
    Case,
    Context,
    load,
    load_cases,
    register,
    run_case,
    timed,
    timed_process,
)
from halfcar_opt.engine.dampers import DamperLaw, RangeWarning, load_law
from halfcar_opt.engine.excitation import RoadExcitation
from halfcar_opt.engine.integrators import Simulator
from halfcar_opt.engine.model import Model, load_model
from halfcar_opt.engine.progress import Steps
from halfcar_opt.engine.roads import SineRoad
from halfcar_opt.engine.system import ClosedLoop
from halfcar_opt.errors import UserError

SPEED = 12.5
DURATION = 10.0
DT = 1e-3
#: Where ``bench`` saves its figures by default: a new ``bench-<UTC time>.json`` there each run.
RESULTS = ROOT / "benchmarks" / "results"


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


@dataclass
class Problem:
    """The bench problem: model, parameters, output grid, system, road, reference solution."""

    model: Model
    p: np.ndarray
    t: np.ndarray
    system: ClosedLoop
    excitation: RoadExcitation
    reference: np.ndarray  # body acceleration by CVODES at rtol 1e-12 [m/s^2]

    def error_of(self, X: np.ndarray) -> float:
        """Largest body-acceleration error of states ``X`` against the reference, relative to its peak."""
        acc = self.model.outputs.index("body_acc")
        _, Y = self.system.trajectory(X, self.excitation.values(self.t, SPEED, self.p), self.p)
        return float(np.max(np.abs(Y[acc] - self.reference)) / np.max(np.abs(self.reference)))


def problem(ctx: Context) -> Problem:
    """The bench problem, built once per ``bench`` run (kept in ``ctx.shared``)."""
    if "problem" not in ctx.shared:
        model = load_model("halfcar")
        p = model.params()
        t = np.arange(round(DURATION / DT) + 1) * DT
        system = ClosedLoop(model, load_law("paper"))
        excitation = RoadExcitation(model, SineRoad())
        ref = Simulator(system, excitation, t, "cvodes", rtol=1e-12, atol=1e-14).run(p, SPEED)
        acc = model.outputs.index("body_acc")
        ctx.shared["problem"] = Problem(model, p, t, system, excitation, ref.Y[acc])
    return ctx.shared["problem"]


def measure_baseline(ctx: Context) -> dict:
    """The same-run baseline: solve_ivp RK45 + sympy.lambdify (docs/conventions.md §4)."""
    pb = problem(ctx)
    law = pb.system.laws[next(iter(pb.system.laws))]
    assert law is not None and isinstance(pb.excitation.road, SineRoad)
    ctx.log("baseline: solve_ivp RK45 + sympy.lambdify (rtol 1e-8, atol 1e-10) ...")
    run = lambdify_baseline(pb.model, law, pb.excitation.road, pb.t, pb.p)
    timing, X = timed(run, ctx.repeats)
    entry = {"setting": "RK45 rtol 1e-8 atol 1e-10, lambdify", "error": pb.error_of(X), **timing}
    ctx.log(f"  {entry['seconds']:.3f} s, error {entry['error']:.2e}")
    return entry


def _warm(
    method: str, settings: list[tuple[str, Any]], **options: Any
) -> Callable[[Context], dict]:
    """A warm in-process case of ``method``: the cheapest setting at the baseline's accuracy."""

    def measure(ctx: Context) -> dict:
        pb = problem(ctx)

        def build(setting: Any) -> Callable[[], np.ndarray]:
            if method == "cvodes":
                sim = Simulator(
                    pb.system, pb.excitation, pb.t, "cvodes", rtol=setting, atol=setting * 1e-2
                )
            else:
                sim = Simulator(pb.system, pb.excitation, pb.t, method, substeps=setting)
                if options.get("previous"):  # CasADi mapaccum compiled, inputs sampled in NumPy
                    sim._native = None
                    sim._rk4 = sim._build_rk4(True)
            return lambda: sim.run(pb.p, SPEED, check_range=False).X

        chosen = settings
        if options.get("previous"):
            sub = ctx.shared.get("rk4_substeps", 2)
            chosen = [(f"h = {DT / sub * 1e3:g} ms", sub)]
        entry = _pick(
            method, chosen, build, ctx.baseline["error"], ctx.repeats, pb.error_of, ctx.log
        )
        if method != "cvodes" and not options.get("previous"):
            ctx.shared[f"{method}_substeps"] = dict(chosen)[entry["setting"]]
        return entry

    return measure


def _steps(method: str) -> list[tuple[str, int]]:
    return [(f"h = {DT / s * 1e3:g} ms", s) for s in ((1, 2, 4, 8) if method == "rk4" else (1, 2))]


def _one_run_code(ctx: Context, method: str) -> str:
    """Python for a fresh process: imports, model load, kernel (cached), one run with range check."""
    sub = ctx.shared.get(f"{method}_substeps", 1 if method == "dp5" else 2)
    n = round(DURATION / DT) + 1
    return (
        "import numpy as np; from halfcar_opt.engine.dampers import load_law; "
        "from halfcar_opt.engine.excitation import RoadExcitation; "
        "from halfcar_opt.engine.integrators import Simulator; "
        "from halfcar_opt.engine.model import load_model; from halfcar_opt.engine.roads import SineRoad; "
        "from halfcar_opt.engine.system import ClosedLoop; m = load_model('halfcar'); "
        f"t = np.arange({n}) * {DT!r}; "
        "s = Simulator(ClosedLoop(m, load_law('paper')), RoadExcitation(m, SineRoad()), t, "
        f"{method!r}, substeps={sub}); s.run(m.params(), {SPEED!r})"
    )


def _cold(method: str, fresh_cache: bool) -> Callable[[Context], dict]:
    def measure(ctx: Context) -> dict:
        argv = [sys.executable, "-c", _one_run_code(ctx, method)]
        if not fresh_cache:
            timed_process(argv, 1)  # fills the compiled cache with this code's kernel
        entry = timed_process(argv, ctx.repeats, fresh_cache=fresh_cache)
        ctx.log(
            f"  {method} {'first run' if fresh_cache else 'cold'}: {entry['seconds']:.3f} s wall, CPU {entry['cpu_seconds']:.3f} s"
        )
        return entry

    return measure


def _simulate_cli(integrator: str) -> Callable[[Context], dict]:
    def measure(ctx: Context) -> dict:
        argv = [sys.executable, "-m", "halfcar_opt", "simulate", "--road", "sine", "--speed", str(SPEED),
                "--duration", str(DURATION), "--integrator", integrator]  # fmt: skip
        timed_process(argv, 1)  # fills the compiled cache of this machine
        entry = timed_process(argv, ctx.repeats)
        ctx.log(
            f"  simulate --integrator {integrator}: {entry['seconds']:.3f} s wall, CPU {entry['cpu_seconds']:.3f} s"
        )
        return entry

    return measure


def _sweep(ctx: Context) -> dict:
    """The seed's RMS study: 26 speeds x 2 dampers, 13 s each, rk4 1 ms, all speeds in one C call."""
    from halfcar_opt.engine.scenario import IRREGULAR_DURATION, SWEEP_SPEEDS

    pb = problem(ctx)
    sweep_t = np.arange(round(IRREGULAR_DURATION / DT) + 1) * DT
    sims = [
        Simulator(ClosedLoop(pb.model, load_law(name)), pb.excitation, sweep_t, "rk4")
        for name in ("linear", "paper")
    ]
    speeds = list(SWEEP_SPEEDS)
    by_threads = {}
    for threads in (1, 2):
        [s.run_many(pb.p, speeds, threads=threads) for s in sims]  # warm
        timing, _ = timed(
            lambda th=threads: [s.run_many(pb.p, speeds, threads=th) for s in sims], ctx.repeats
        )
        by_threads[f"threads_{threads}"] = timing
        ctx.log(
            f"  RMS sweep ({len(speeds)} speeds x 2 dampers, {IRREGULAR_DURATION:g} s each, rk4 1 ms, "
            f"{threads} thread(s)): {timing['seconds']:.3f} s (CPU {timing['cpu_seconds']:.3f} s)"
        )
    best = min(by_threads, key=lambda k: by_threads[k]["seconds"])
    return {**by_threads[best], "setting": f"rk4 h = 1 ms, {best.replace('_', ' ')}",
            "by_threads": by_threads, "runs_count": 2 * len(speeds), "duration_s": IRREGULAR_DURATION}  # fmt: skip


def _exported_c(ctx: Context) -> dict:
    """Steps per second of the exported C at the shipped flags (and -march=native, and CasADi's)."""
    from halfcar_opt.bench.export_c_speed import N_STEPS, measure

    ctx.log("  exported C (steps/s, median of 5) ...")
    found = measure()
    shipped = found["results"]["exported_c_shipped"]
    for label, e in found["results"].items():
        ctx.log(f"    {label} ({e['flags']}): {e['steps_per_s_wall'] / 1e6:.2f} M steps/s wall, "
                f"{e['steps_per_s_cpu'] / 1e6:.2f} M steps/s CPU")  # fmt: skip
    return {
        "seconds": shipped["wall_s"],
        "cpu_seconds": shipped["cpu_s"],
        "runs": [shipped["wall_s"]],
        "load_average": found["machine"]["load_average_1min"],
        "setting": shipped["flags"],
        "steps": N_STEPS,
        "steps_per_s": shipped["steps_per_s_wall"],
        "steps_per_s_cpu": shipped["steps_per_s_cpu"],
        **found,
    }


_WARM = "the Simulator built once in the process, one call timed after a first one: sim.run(p, 12.5, check_range=False), returning states, inputs, port forces and all 24 channels"
_COLD = "a fresh `python -c` process: interpreter start-up, imports, model load, the compiled kernel loaded from the cache (no compile), one run with the range check"
_FIRST = "as the cold process with an empty cache folder: the kernel's C compile included"
_CLI = "`python -m halfcar_opt simulate --road sine --speed 12.5 --duration 10 --integrator {}` from a shell, second and later invocations (compiled cache filled), printing the channel summary"
for _case in (
    Case("cvodes", "cvodes warm", _WARM, _warm("cvodes", [(f"rtol {r:g}, atol {r * 1e-2:g}", r) for r in (1e-8, 1e-9, 1e-10, 1e-11)]), vs_baseline=True),
    Case("rk4_warm", "rk4 warm (compiled kernel)", _WARM, _warm("rk4", _steps("rk4")), 2e-3, True),
    Case("dp5_warm", "dp5 warm (compiled kernel)", _WARM, _warm("dp5", _steps("dp5")), 2e-3, True),
    Case("rk4_previous_casadi", "rk4 warm, CasADi mapaccum", _WARM + "; the rk4 path before issue 15 (CasADi mapaccum compiled, road sampled in NumPy), at rk4's setting", _warm("rk4", [], previous=True), vs_baseline=True),
    Case("dp5_cold", "dp5 cold process", _COLD, _cold("dp5", False), vs_baseline=True, group="cold"),
    Case("dp5_first_run", "dp5 first run (compile)", _FIRST, _cold("dp5", True), vs_baseline=True, group="cold"),
    Case("rk4_cold", "rk4 cold process", _COLD, _cold("rk4", False), vs_baseline=True, group="cold"),
    Case("rk4_first_run", "rk4 first run (compile)", _FIRST, _cold("rk4", True), vs_baseline=True, group="cold"),
    Case("simulate_cli_dp5", "simulate dp5 (shell)", _CLI.format("dp5"), _simulate_cli("dp5"), 1.5, True, "cold"),
    Case("simulate_cli_rk4", "simulate rk4 (shell)", _CLI.format("rk4") + " (rk4 at dt = 1 ms: below the baseline's accuracy)", _simulate_cli("rk4"), 1.5, False, "cold"),
    Case("simulate_cli_cvodes", "simulate cvodes (shell)", _CLI.format("cvodes") + " (cvodes at its default rtol 1e-8: below the baseline's accuracy)", _simulate_cli("cvodes"), 1.5, False, "cold"),
    Case("sweep", "RMS sweep, 52 runs x 13 s", "the seed's RMS study, 26 speeds x 2 dampers (linear, paper), 13 s each, rk4 1 ms, Simulator.run_many (all speeds of a damper in C calls, range check included); 1 and 2 threads, the faster reported", _sweep, 0.15, group="sweep"),
    Case("exported_c", "exported C, shipped flags", "halfcar_step of `export-c` in a C loop, 200,000 RK4 steps at h = 1 ms storing every state, built with the exported Makefile's CFLAGS (target 10 M steps/s = 20 ms)", _exported_c, 0.02, group="export_c"),
):  # fmt: skip
    register(_case)


def run_benchmark(
    repeats: int = 5,
    log: Callable[[str], None] | None = None,
    export_c: bool = True,
    only: list[str] | None = None,
) -> dict:
    """Every registered case (or those of ``only``) and the baseline, as a JSON-ready dict;
    ``log`` gets the progress lines (default: printed above the progress bar)."""
    cases = load_cases()
    keys = [k for k in cases if (only is None or k in only) and (export_c or k != "exported_c")]
    unknown = sorted(set(only or []) - set(cases))
    if unknown:
        raise UserError(f"bench --only: no case {', '.join(unknown)} (cases: {', '.join(cases)})")
    load_start = load()
    baseline = any(cases[k].vs_baseline for k in keys)
    with warnings.catch_warnings(), Steps("bench") as step:
        warnings.simplefilter("ignore", RangeWarning)
        log = log or step.write
        ctx = Context(repeats, log)
        result: dict[str, Any] = {}
        if baseline:
            step("baseline", planned=1 + len(keys))
            ctx.baseline = measure_baseline(ctx)
            result["baseline"] = ctx.baseline
        for i, key in enumerate(keys):
            step(cases[key].title, planned=0 if baseline or i else len(keys))
            log(f"{cases[key].title}:")
            result[key] = run_case(cases[key], ctx)
    return {
        "problem": f"half-car, paper damper, irregular road (Eq. 9) at {SPEED} m/s, {DURATION} s, output dt {DT} s",
        "repeats": repeats,
        **result,
        "cases": keys,
        "targets": {k: cases[k].target_s for k in keys if cases[k].target_s is not None},
        "machine": machine_info(),
        "load_average_1min": [load_start, load()],
        "command": "python -m halfcar_opt bench",
    }


def _fmt_s(seconds: float | None) -> str:
    if seconds is None:
        return ""
    return f"{seconds:.3f} s" if seconds >= 1 else f"{seconds * 1e3:.2f} ms"


def format_table(r: dict) -> str:
    """The benchmark as a text table: one row per case, then what each row includes."""
    lines = [
        f"{'case':22s} {'group':9s} {'setting':24s} {'error':>9s} {'wall':>10s} {'CPU':>10s} "
        f"{'vs baseline wall, CPU':>22s} {'target':>9s} {'met':>4s}"
    ]
    for key in ["baseline", *r["cases"]]:
        if key not in r:
            continue
        e = r[key]
        if key == "baseline":
            ratio = "1x"
        elif e.get("reaches_baseline_accuracy") is False:
            ratio = "accuracy not reached"
        elif e.get("speedup") is not None:
            ratio = f"{e['speedup']:.0f}x, {e['speedup_cpu']:.0f}x"
        elif e.get("vs_reference") is not None:
            ratio = f"{e['vs_reference']:.2f}x vs reference"
        else:
            ratio = ""
        err = f"{e['error']:.2e}" if e.get("error") is not None else ""
        met = {None: "", True: "yes", False: "no"}[e.get("meets_target")]
        lines.append(
            f"{key:22s} {e.get('group', ''):9s} {str(e.get('setting', ''))[:24]:24s} {err:>9s} "
            f"{_fmt_s(e['seconds']):>10s} {_fmt_s(e['cpu_seconds']):>10s} {ratio:>22s} "
            f"{_fmt_s(e.get('target_s')):>9s} {met:>4s}"
        )
        if "steps_per_s" in e:
            lines[-1] += (
                f"  ({e['steps_per_s'] / 1e6:.2f} M steps/s wall, {e['steps_per_s_cpu'] / 1e6:.2f} M CPU)"
            )
    lines.append("")
    lines.extend(f"{key}: {r[key]['includes']}" for key in r["cases"])
    load0, load1 = r["load_average_1min"]
    lines.append(
        f"1-minute load average {load0:.1f} -> {load1:.1f} on {r['machine']['cpus']} cores; "
        "targets are for a quiet machine; ratios against the baseline measured in this run"
    )
    return "\n".join(lines)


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
