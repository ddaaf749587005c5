"""The registry of timed cases of ``python -m halfcar_opt bench``: one entry per path.

A module of :data:`CASE_MODULES` registers its cases at import with :func:`register`; ``bench``
imports them in that order (a listed module that does not exist is skipped), runs every case
(or those of ``--only``) and prints and saves one row each.  A case's ``measure(ctx)`` returns
an entry: at least ``seconds``, ``cpu_seconds``, ``runs`` and ``load_average`` (what
:func:`timed` and :func:`timed_process` return); optionally ``setting``, ``error``,
``reaches_baseline_accuracy`` (False: reported as not reaching it, no ratio) and ``reference``
(an entry of the same shape measured in the same run, for a ratio of the case's own).  ``bench``
adds ``includes``, ``group``, ``target_s``, ``meets_target`` and, for ``vs_baseline`` cases,
``speedup`` and ``speedup_cpu`` against the same-run baseline (docs/conventions.md §4).
"""

from __future__ import annotations

import importlib
import os
import resource
import statistics
import subprocess
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
#: Modules whose import registers cases, in table order (a missing module is skipped).
CASE_MODULES = ("halfcar_opt.bench.benchmark", "halfcar_opt.bench.optimisation")


@dataclass
class Context:
    """What a case's ``measure`` gets: repetitions, a progress log, the same-run baseline, and
    values earlier cases left in ``shared`` (e.g. ``"rk4_substeps"``, the simulation problem)."""

    repeats: int
    log: Callable[[str], None]
    baseline: dict = field(default_factory=dict)
    shared: dict = field(default_factory=dict)


@dataclass(frozen=True)
class Case:
    """One timed path: JSON key, table label, what its seconds include, how to measure it."""

    key: str
    title: str
    includes: str
    measure: Callable[[Context], dict]
    target_s: float | None = None  # target on a quiet machine [s]; None: no target
    vs_baseline: bool = False  # ratio to the same-run solve_ivp + lambdify baseline
    group: str = "warm"  # "warm", "cold", "sweep", "export_c", "optimisation", ...


CASES: dict[str, Case] = {}


def register(case: Case) -> Case:
    """Add ``case`` to the registry (its key must be new)."""
    if case.key in CASES:
        raise ValueError(f"bench case '{case.key}' is registered twice")
    CASES[case.key] = case
    return case


def load_cases() -> dict[str, Case]:
    """Import :data:`CASE_MODULES` (registering their cases) and return the registry."""
    for name in CASE_MODULES:
        try:
            importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name != name:
                raise
    return CASES


def load() -> float:
    """1-minute load average."""
    return os.getloadavg()[0]


def timed(fn: Callable[[], object], repeats: int) -> tuple[dict, object]:
    """Median wall and CPU seconds of ``repeats`` calls of ``fn()``, the load average before and
    after, and the last result."""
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
    """Median wall and CPU seconds (its own and its children's) of a fresh process ``argv``,
    optionally with an empty cache folder each time."""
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


def run_case(case: Case, ctx: Context) -> dict:
    """Measure ``case`` and add what ``bench`` reports with every entry (ratios, target)."""
    entry = case.measure(ctx)
    ok = entry.get("reaches_baseline_accuracy", True)
    entry.update(includes=case.includes, group=case.group, title=case.title)
    entry["target_s"] = case.target_s
    entry["meets_target"] = (
        None if case.target_s is None else bool(ok and entry["seconds"] <= case.target_s)
    )
    if case.vs_baseline and ctx.baseline:
        entry["speedup"] = ctx.baseline["seconds"] / entry["seconds"] if ok else None
        # CPU-time ratio: less sensitive to other processes on a shared machine than wall clock
        entry["speedup_cpu"] = ctx.baseline["cpu_seconds"] / entry["cpu_seconds"] if ok else None
    if "reference" in entry:
        ref = entry["reference"]
        entry["vs_reference"] = ref["seconds"] / entry["seconds"] if entry["seconds"] else None
    return entry


def results_path(folder: Path, stem: str = "bench") -> Path:
    """A new file ``<stem>-<UTC date and time>.json`` in ``folder`` (never an existing one)."""
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
    out, n = folder / f"{stem}-{stamp}.json", 1
    while out.exists():
        n += 1
        out = folder / f"{stem}-{stamp}-{n}.json"
    return out
