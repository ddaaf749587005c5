"""Damping sweeps (``study damping``): law parameter x speed x road grids, in parallel.

Every run is the RK4 rollout of :mod:`halfcar_opt.optimize.ride_problem` (the engine's discretisation)
reduced to four numbers: comfort J [m/s^2], road holding (RMS of the dynamic tyre force over the
static load, worst axle) [-], peak suspension travel [m] and the lowest dynamic tyre force over
the static load [-]. A chunk of parameter values is one call of compiled code: the engine
kernel's metrics mode (:meth:`halfcar_opt.engine.native.NativeRollout.sums`, per-run sums in the
C loop) where it applies (:func:`_native_rollout`), else one CasADi Function with the metrics
inside, compiled to C once per grid length and mapped over the chunk. The two agree to 1e-12.

Runners give identical numbers (the same compiled code on the same inputs; chunks are run by
:class:`halfcar_opt.engine.study_runner.ChunkRunner`):

- :func:`run_local`: chunks side by side on threads of this process;
- :func:`run_dask`: the same chunks as tasks on a Dask cluster (``dask.distributed``): a
  ``LocalCluster`` by default, or an existing scheduler by address;
- :func:`run_streamed`: either runner, each chunk's rows appended to a Parquet file as it
  arrives, the best run per speed reduced on the way: memory does not grow with the grid.
"""

from __future__ import annotations

import math
import sys
import threading
from collections import deque
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np
import pandas as pd

from halfcar_opt.engine.dampers import LinearDamper, PolynomialDamper, load_law
from halfcar_opt.engine.excitation import track_width
from halfcar_opt.engine.integrators import Simulator, compile_function
from halfcar_opt.engine.law_families import (
    CoefficientFamily,
    FixedFamily,
    LawFamily,
    LinearFamily,
    ScaledFamily,
)
from halfcar_opt.engine.metrics import iso2631_wk_sos
from halfcar_opt.engine.model import load_model
from halfcar_opt.engine.native import NativeRollout
from halfcar_opt.engine.progress import bar
from halfcar_opt.engine.study_runner import ChunkRunner, ParquetStream
from halfcar_opt.engine.system import ClosedLoop
from halfcar_opt.errors import UserError
from halfcar_opt.limits import MAX_ABS_VALUE, MAX_SWEEP_RUNS, check_magnitude
from halfcar_opt.optimize.ride_problem import (
    DEFAULT_DT,
    LawRollout,
    RideChannels,
    RideScenario,
    RideSpec,
    make_ride_scenario,
    reference_simulator,
    scenario_data,
)

#: Law parameters; ``law:a_K`` (a coefficient of the base polynomial) and any spec parameter too.
PARAMETERS = ("c", "scale")
METRICS = ("comfort", "road_holding", "travel", "tyre_min")
#: Units of the sweep table's columns ("" dimensionless, None text or boolean), for its CSV header.
UNITS = {
    "c": "N s/m",
    "scale": "",
    "speed": "m/s",
    "road": None,
    "comfort": "m/s^2",
    "road_holding": "",
    "travel": "m",
    "tyre_min": "",
    "feasible": None,
    "pareto": None,
}
#: Parameter values per chunk (one call of compiled code).
CHUNK = 250
#: Parameter values per call of a streamed study (fewer calls, the same numbers).
STREAM_CHUNK = 1000
#: Run chunks in the engine kernel's metrics mode where it applies (:func:`_native_rollout`);
#: False: always the CasADi Function (tests compare the two).
NATIVE = True
_BUILDING = threading.Lock()


@dataclass(frozen=True, eq=False)
class SweepSpec:
    """A sweep: ``parameter`` values x ``speeds`` [m/s] x ``roads``, on RK4 grids of step ``dt`` [s]
    and duration ``t_end`` [s], for the spec ``model`` with parameter overrides ``params``.

    ``parameter``: ``c`` [N s/m] of F = c v; ``scale`` [-] of ``base_law``; ``law:a_K`` the K-th
    coefficient of the polynomial ``base_law`` (K = 1 the highest power, as the seed's a_1..a_8);
    or the name of a spec parameter (``k``, ``M``, ...; the damper is then ``base_law``).
    ``values`` is stored as a read-only float array (8 bytes per value).
    """

    parameter: str
    values: np.ndarray
    speeds: tuple[float, ...]
    roads: tuple[str, ...]
    base_law: str = "paper"
    dt: float = DEFAULT_DT
    t_end: float | None = None
    spec: RideSpec = field(default_factory=RideSpec)
    model: str = "halfcar"
    params: tuple[tuple[str, float], ...] = ()

    def __post_init__(self) -> None:
        values = np.array(self.values, dtype=float).ravel()
        values.flags.writeable = False
        object.__setattr__(self, "values", values)
        for label, items in (
            ("parameter values", values),
            ("speeds", self.speeds),
            ("roads", self.roads),
        ):
            if not len(items):
                raise UserError(f"the sweep grid is empty: no {label} given")
        bad = np.flatnonzero(~(np.abs(values) <= MAX_ABS_VALUE))
        if bad.size:
            check_magnitude(float(values[bad[0]]), f"sweep value of {self.parameter}")
        kind = self.kind
        if kind in ("c", "scale") and values.min() < 0:
            raise UserError(
                f"sweep values must be >= 0 (a negative {self.parameter} is an active, "
                f"energy-supplying damper), got min {values.min()}"
            )
        if kind == "spec":
            model = load_model(self.model)
            if self.parameter not in model.param_names:
                raise UserError(
                    f"sweep parameter {self.parameter!r}: expected c, scale, law:a_K or "
                    f"a parameter of '{model.name}' ({', '.join(model.param_names)})"
                )
            bounds = model.param_bounds[model.index("params", self.parameter)]
            if bounds is not None and not np.all((bounds[0] <= values) & (values <= bounds[1])):
                raise UserError(
                    f"sweep values of {self.parameter} must lie inside the spec's bounds "
                    f"[{bounds[0]:g}, {bounds[1]:g}] ({model.spec_path.name})"
                )
        if kind == "law":
            _coefficient_index(self)

    @property
    def kind(self) -> str:
        """``c``, ``scale``, ``law`` (a base-law coefficient) or ``spec`` (a spec parameter)."""
        if self.parameter in PARAMETERS:
            return self.parameter
        return "law" if self.parameter.startswith("law:") else "spec"

    @property
    def size(self) -> int:
        """Number of runs."""
        return len(self.values) * len(self.speeds) * len(self.roads)


def _coefficient_index(sweep: SweepSpec) -> int:
    """Index (highest power first) of the ``law:a_K`` coefficient in the polynomial base law."""
    law = load_law(sweep.base_law)
    name = sweep.parameter.removeprefix("law:")
    if not isinstance(law, PolynomialDamper):
        raise UserError(
            f"sweep parameter {sweep.parameter!r}: the base law '{law.name}' is not a "
            "polynomial (law:a_K sweeps a coefficient of a polynomial --base-law)"
        )
    n = len(law.coefficients)
    k = name.removeprefix("a_")
    if not (name.startswith("a_") and k.isdigit() and 1 <= int(k) <= n):
        raise UserError(
            f"sweep parameter {sweep.parameter!r}: expected law:a_K with K in 1..{n} "
            f"(a_1 multiplies v^{n - 1}, a_{n} is the constant)"
        )
    return int(k) - 1


def parse_grid(text: str, name: str, limit: int = MAX_SWEEP_RUNS) -> np.ndarray:
    """``a:b:n`` (n values from a to b, ``numpy.linspace``), or a comma list, as a float array;
    a clear UserError otherwise (``limit``: the most values accepted)."""
    text = str(text).strip()
    try:
        if ":" in text:
            a, b, n = text.split(":")
            lo, hi, count = float(a), float(b), int(n)
            if count < 1:
                raise UserError(f"{name} '{text}': the count must be >= 1")
            if count > limit:
                raise UserError(
                    f"{name} '{text}': {count:,} values; the limit is "
                    f"{limit:,} runs per study (halfcar_opt.limits)"
                )
            if count > 1 and not lo < hi:
                raise UserError(f"{name} '{text}': the range start must be below its end")
            return np.linspace(lo, hi, count)
        values = np.array([float(x) for x in text.split(",") if x.strip()])
    except ValueError:
        raise UserError(f"{name} '{text}': expected a:b:n or numbers separated by commas") from None
    if not values.size:
        raise UserError(f"{name} is empty: expected a:b:n or numbers separated by commas")
    return values


def parse_range(text: str, name: str) -> tuple[float, ...]:
    """:func:`parse_grid` as a tuple of floats (speeds, frequencies)."""
    return tuple(parse_grid(text, name).tolist())


@lru_cache(maxsize=16)
def _metrics_function(
    model_name: str, family_key: tuple, n_steps: int, dt: float, spec: RideSpec
) -> ca.Function:
    """``(theta, p, x0, offset, load, U0, Um, U1, U, h) -> metrics (4)`` on an N-step grid.

    The parameters, start state, output offset and static tyre loads are inputs, so one compiled
    Function serves a sweep of a spec parameter too.
    """
    model = load_model(model_name)
    family = _family_from_key(family_key)
    ch = RideChannels(model, model.param_defaults, spec)
    ro = LawRollout(model, family, n_steps)
    theta, p = ca.MX.sym("theta", family.n), ca.MX.sym("p", model.np)
    x0, off = ca.MX.sym("x0", model.nx), ca.MX.sym("offset", model.ny)
    load = ca.MX.sym("load", len(ch.tyre))
    U0, Um, U1 = (ca.MX.sym(n, model.nu, n_steps) for n in ("U0", "Um", "U1"))
    U, h = ca.MX.sym("U", model.nu, n_steps + 1), ca.MX.sym("h", 1, n_steps)
    X, _ = ro.accum(x0, U0, Um, U1, theta, p, h)
    X = ca.horzcat(x0, X)
    Y, _ = ro.out_map(X, U, theta, p)
    Y = Y - ca.repmat(off, 1, n_steps + 1)
    comfort = ca.sqrt(ch.objective_sq(Y, 1.0 / dt))
    travel = ca.mmax(ca.fabs(ca.vertcat(*[Y[i, :] for i in ch.travel]))) if ch.travel else 0
    holding = [ca.sqrt(ca.sumsqr(Y[i, :]) / (n_steps + 1)) / load[j] for j, i in enumerate(ch.tyre)]
    lowest = [ca.mmin(Y[i, :]) / load[j] for j, i in enumerate(ch.tyre)]
    out = ca.vertcat(
        comfort,
        ca.mmax(ca.vertcat(*holding)) if holding else 0,
        travel,
        ca.mmin(ca.vertcat(*lowest)) if lowest else 0,
    )
    names = ["theta", "p", "x0", "offset", "load", "U0", "Um", "U1", "U", "h"]
    fun = ca.Function(
        f"sweep_metrics_{n_steps}",
        [theta, p, x0, off, load, U0, Um, U1, U, h],
        [out],
        names,
        ["metrics"],
    )
    return compile_function(fun) or fun


def _family_key(sweep: SweepSpec) -> tuple:
    kind = sweep.kind
    return (kind, sweep.base_law, _coefficient_index(sweep) if kind == "law" else None)


def _family_from_key(key: tuple) -> LawFamily:
    """The sweep's family: F = c v, s times a base law, one base-law coefficient, or the base law."""
    kind, base, index = key
    if kind == "c":
        return LinearFamily()
    if kind == "scale":
        return ScaledFamily(load_law(base))
    if kind == "law":
        return CoefficientFamily(load_law(base), index)
    return FixedFamily(load_law(base))


@lru_cache(maxsize=64)
def _mapped(fun_key: tuple, chunk: int, threads: int) -> ca.Function:
    fun = _metrics_function(*fun_key)
    return fun.map(chunk, "serial") if threads <= 1 else fun.map(chunk, "thread", threads)


def _run_parameters(task: dict[str, Any], model: Any, value: float) -> np.ndarray:
    """The spec parameters of one run: the task's, with the swept spec parameter set to value."""
    p = np.array(task["p"])
    if task["family"][0] == "spec":
        p[model.index("params", task["parameter"])] = value
    return p


_COLUMNS = ("p", "x0", "offset", "load", "U0", "Um", "U1", "U", "h")


@lru_cache(maxsize=8)
def _reference(
    model_name: str, p: tuple[float, ...], road: str, speed: float, dt: float, t_end: float | None
) -> tuple[RideScenario, Simulator]:
    """The scenario and its reference simulator for parameters ``p`` (which set a bump's default
    duration and the track width of a second road track)."""
    model = load_model(model_name)
    sc = make_ride_scenario(model, np.array(p), road, speed, dt, t_end)
    return sc, reference_simulator(model, None, sc, np.array(p))


@lru_cache(maxsize=8)
def _scenario_columns(
    model_name: str,
    p: tuple[float, ...],
    base: tuple[float, ...],
    road: str,
    speed: float,
    dt: float,
    t_end: float | None,
    spec: RideSpec,
) -> tuple[tuple[np.ndarray, ...], int, float]:
    """The Function's per-run inputs (as columns) for parameters ``p`` on one scenario, with its
    step count and step [s]; cached, so the chunks of one (road, speed) build them once. The
    values of a spec-parameter sweep (``t_end`` given) share the simulator of the base parameters
    ``base`` unless the value changes the track width."""
    model = load_model(model_name)
    pv = np.array(p)
    tyre = RideChannels(model, model.param_defaults, spec).tyre
    shared = t_end is not None and track_width(model, pv) == track_width(model, np.array(base))
    sc, sim = _reference(model_name, base if shared else p, road, speed, dt, t_end)
    d = scenario_data(model, pv, sc, sim)
    offset = model.output_offset(pv)
    columns = tuple(
        np.reshape(val, (-1, 1)) if key in ("p", "x0", "offset", "load") else np.atleast_2d(val)
        for key, val in zip(
            _COLUMNS,
            (pv, d.x0, offset, np.abs(offset[tyre]), d.U0, d.Um, d.U1, d.U, d.h),
            strict=True,
        )
    )
    return columns, sc.n_steps, sc.dt


def run_chunk(task: dict[str, Any]) -> np.ndarray:
    """Metrics (len(values), 4) of one scenario for a chunk of parameter values (any process):
    the engine kernel's metrics mode where it applies (:func:`_native_rollout`), else the
    compiled CasADi Function mapped over the chunk."""
    model = load_model(task["model"])
    values = np.asarray(task["values"], dtype=float)
    spec: RideSpec = task["spec"]
    per_value = task["family"][0] == "spec"
    with _BUILDING:  # chunks may run side by side; CasADi's graphs are built one at a time
        rollout = _native_rollout(task, values) if task.get("native", False) else None
        padded = values
        if rollout is None:
            padded = np.concatenate([values, np.full(task["chunk"] - values.size, values[-1])])
        parts = [
            _scenario_columns(
                task["model"],
                tuple(_run_parameters(task, model, value).tolist()),
                task["p"],
                task["road"],
                task["speed"],
                task["dt"],
                task["t_end"],
                spec,
            )
            for value in (padded if per_value else padded[:1])
            if rollout is None or not per_value  # the kernel needs no inputs per value
        ]
        if rollout is None:
            n_steps, dt = parts[0][1], parts[0][2]
            fun_key = (task["model"], task["family"], n_steps, dt, spec)
            mapped = _mapped(fun_key, task["chunk"], task["threads"])
    if rollout is not None:
        return _native_metrics(task, rollout, values, parts)
    args = [np.hstack([part[0][k] for part in parts]) for k in range(len(_COLUMNS))]
    theta = np.zeros((0, 1)) if per_value else padded[None, :]
    out = mapped(theta, *args)
    return np.array(out).T[: values.size]


def _native_rollout(task: dict[str, Any], values: np.ndarray) -> NativeRollout | None:
    """The engine kernel of a task's runs, or None where the CasADi Function must run them: the
    family ``c`` (F = c v: a per-run factor on F = 1 v), ``scale`` or a spec parameter that leaves
    the track width as it is (on a road, not a recording), a law with a C form and a C compiler."""
    kind = task["family"][0]
    if kind not in ("c", "scale", "spec"):
        return None
    key = (task["model"], task["p"], task["road"], task["speed"], task["dt"], task["t_end"])
    if kind == "spec":
        model = load_model(task["model"])
        width = track_width(model, np.array(task["p"]))
        if _reference(*key)[0].recorded or any(
            track_width(model, _run_parameters(task, model, v)) != width for v in values
        ):
            return None
    return _kernel(task["family"], *key)


@lru_cache(maxsize=8)
def _kernel(
    family_key: tuple,
    model_name: str,
    p: tuple[float, ...],
    road: str,
    speed: float,
    dt: float,
    t_end: float | None,
) -> NativeRollout | None:
    """The compiled kernel (laws scaled per run unless a spec parameter is swept) on the grid and
    excitation of the scenario's reference simulator."""
    kind, base, _ = family_key
    sc, sim = _reference(model_name, p, road, speed, dt, t_end)
    law = LinearDamper(1.0) if kind == "c" else load_law(base)
    system = ClosedLoop(load_model(model_name), law)
    return NativeRollout.create(
        system, sim.excitation, sc.t, 1, scaled=kind != "spec", metrics=True
    )


@lru_cache(maxsize=8)
def _channels(model_name: str, spec: RideSpec) -> RideChannels:
    model = load_model(model_name)
    return RideChannels(model, model.param_defaults, spec)


def _native_metrics(
    task: dict[str, Any], rollout: NativeRollout, values: np.ndarray, parts: list[tuple]
) -> np.ndarray:
    """The four metrics of :func:`_metrics_function` from the kernel's per-run sums. ``parts``:
    the scenario's columns (:func:`_scenario_columns`) of a law sweep; none for a spec-parameter
    sweep on a road, where each value starts at its static equilibrium (as
    :func:`~halfcar_opt.optimize.ride_problem.scenario_data`) and its static tyre forces are the
    loads."""
    model = load_model(task["model"])
    ch = _channels(task["model"], task["spec"])
    if parts:
        P = np.tile(task["p"], (values.size, 1))
        x0 = np.broadcast_to(parts[0][0][1].T, (values.size, model.nx))
        load = np.broadcast_to(parts[0][0][3].T, (values.size, len(ch.tyre)))
    else:
        P = np.stack([_run_parameters(task, model, v) for v in values])
        x0 = np.stack([model.x_equilibrium(p) for p in P])
        load = np.abs(rollout.offsets(P)[1][:, ch.tyre])
    wk = task["spec"].weighting == "wk"  # the Wk filter on the output samples, as wk_step
    sums = rollout.sums(P, np.full(values.size, task["speed"]), x0, values if parts else None,
                        task["threads"], ch.row_indices if wk else (),
                        iso2631_wk_sos(1.0 / task["dt"]) if wk else None)  # fmt: skip
    n = sums.n
    total = np.zeros(values.size)
    for k, (i, w) in enumerate(ch.rows):  # the order of RideChannels.weighted_sum
        total = total + w**2 * (sums.weighted[:, k] if wk else sums.sumsq[:, i]) / n
    zero = np.zeros(values.size)
    travel = [np.maximum(sums.maximum[:, i], -sums.minimum[:, i]) for i in ch.travel]
    holding = [np.sqrt(sums.sumsq[:, i] / n) / load[:, j] for j, i in enumerate(ch.tyre)]
    lowest = [sums.minimum[:, i] / load[:, j] for j, i in enumerate(ch.tyre)]
    return np.column_stack(
        [
            np.sqrt(total),
            np.max(holding, axis=0) if holding else zero,
            np.max(travel, axis=0) if travel else zero,
            np.min(lowest, axis=0) if lowest else zero,
        ]
    )


def tasks(sweep: SweepSpec, threads: int = 1, chunk: int = CHUNK) -> list[dict[str, Any]]:
    """The sweep as a list of picklable tasks (:func:`iter_tasks`)."""
    return list(iter_tasks(sweep, threads, chunk))


def iter_tasks(sweep: SweepSpec, threads: int = 1, chunk: int = CHUNK) -> Iterator[dict[str, Any]]:
    """The sweep as picklable tasks, lazily: one per (road, speed, chunk of values), in the order
    of the result table; ``threads`` per task's call.

    A spec-parameter sweep runs every value on the longest default grid of its values (a bump
    lasts until the rear wheel of the longest car has left it), so one Function serves them all.
    """
    model = load_model(sweep.model)
    p = model.params(dict(sweep.params))
    chunk = min(chunk, len(sweep.values))
    family = _family_key(sweep)
    for road in sweep.roads:
        for speed in sweep.speeds:
            t_end = sweep.t_end
            if sweep.kind == "spec" and t_end is None:
                t_end = max(
                    make_ride_scenario(
                        model,
                        _run_parameters(
                            {"p": p, "family": family, "parameter": sweep.parameter}, model, v
                        ),
                        road,
                        speed,
                        sweep.dt,
                    ).t_end
                    for v in sweep.values
                )
            make_ride_scenario(model, p, road, speed, sweep.dt, t_end)  # validate early
            for k in range(0, len(sweep.values), chunk):
                yield {
                    "model": sweep.model,
                    "p": tuple(float(x) for x in p),
                    "family": family,
                    "parameter": sweep.parameter,
                    "road": road,
                    "speed": float(speed),
                    "dt": sweep.dt,
                    "t_end": t_end,
                    "spec": sweep.spec,
                    "chunk": chunk,
                    "threads": threads,
                    "native": NATIVE,
                    "values": sweep.values[k : k + chunk],
                }


def _frame(
    task_list: Sequence[dict[str, Any]], results: Iterable[np.ndarray], parameter: str
) -> pd.DataFrame:
    rows = []
    for task, res in zip(task_list, results, strict=True):
        frame = pd.DataFrame(res, columns=list(METRICS))
        frame.insert(0, parameter, task["values"])
        frame.insert(1, "speed", task["speed"])
        frame.insert(2, "road", task["road"])
        rows.append(frame)
    df = pd.concat(rows, ignore_index=True)
    return df


def _progress(total: int, desc: str) -> Any:
    return bar(total, desc, "run", file=sys.stderr)


def _run(
    sweep: SweepSpec, runner: ChunkRunner, chunk: int, progress: bool, desc: str
) -> Iterator[tuple[dict[str, Any], np.ndarray]]:
    """(task, metrics) of every chunk in table order, with a progress bar (count, rate, ETA)."""
    task_list: deque[dict[str, Any]] = deque()

    def remember(it: Iterator[dict[str, Any]]) -> Iterator[dict[str, Any]]:
        for task in it:
            task_list.append(task)
            yield task

    progress_bar = _progress(sweep.size, desc) if progress else None
    try:
        results = runner.map(run_chunk, remember(iter_tasks(sweep, runner.threads_per_task, chunk)))
        for res in results:
            task = task_list.popleft()
            yield task, res
            if progress_bar is not None:
                progress_bar.update(len(task["values"]))
    finally:
        if progress_bar is not None:
            progress_bar.close()


def run_sweep(
    sweep: SweepSpec, runner: ChunkRunner, chunk: int = CHUNK, progress: bool = True
) -> pd.DataFrame:
    """The sweep on ``runner``, as one table in memory with ``feasible`` and ``pareto``."""
    task_list, results = [], []
    with runner:
        for task, res in _run(sweep, runner, chunk, progress, f"sweep ({runner.runner})"):
            task_list.append(task)
            results.append(res)
    return finish(sweep, _frame(task_list, results, sweep.parameter))


def run_local(
    sweep: SweepSpec, threads: int = 0, chunk: int = CHUNK, progress: bool = True
) -> pd.DataFrame:
    """The sweep in this process, chunks side by side on ``threads`` threads (0: the CPU count)."""
    return run_sweep(sweep, ChunkRunner("threads", workers=threads), chunk, progress)


def run_dask(
    sweep: SweepSpec,
    scheduler: str | None = None,
    workers: int = 0,
    chunk: int = CHUNK,
    progress: bool = True,
) -> pd.DataFrame:
    """The sweep as Dask tasks: a ``LocalCluster`` (``workers`` processes) or ``scheduler``."""
    return run_sweep(sweep, ChunkRunner("dask", scheduler, workers), chunk, progress)


@dataclass
class StreamSummary:
    """What a streamed study keeps in memory: counts and the best run per (road, speed)."""

    runs: int = 0
    feasible: int = 0
    best: dict[tuple[str, float], tuple[float, float, float, float]] = field(default_factory=dict)

    def add(self, task: dict[str, Any], metrics: np.ndarray, feasible: np.ndarray) -> None:
        """Count a chunk; keep its least-comfort feasible run if it beats the one kept (the first
        of equals wins, as :func:`best_per_speed`'s ``idxmin``)."""
        self.runs += metrics.shape[0]
        self.feasible += int(feasible.sum())
        key = (task["road"], task["speed"])
        self.best.setdefault(key, (math.nan, math.inf, math.nan, math.nan))
        if not feasible.any():
            return
        comfort = np.where(feasible, metrics[:, 0], np.inf)
        i = int(np.argmin(comfort))
        if comfort[i] < self.best[key][1]:
            self.best[key] = (
                float(task["values"][i]),
                float(metrics[i, 0]),
                float(metrics[i, 1]),
                float(metrics[i, 2]),
            )

    def best_per_speed(self, parameter: str) -> pd.DataFrame:
        """The table of :func:`best_per_speed` (sorted by road and speed)."""
        rows = []
        for (road, speed), (value, comfort, holding, travel) in sorted(self.best.items()):
            found = not math.isnan(value)
            rows.append(
                {
                    "road": road,
                    "speed": speed,
                    parameter: value,
                    "comfort": comfort if found else math.nan,
                    "road_holding": holding,
                    "travel": travel,
                }
            )
        return pd.DataFrame(rows)


def run_streamed(
    sweep: SweepSpec,
    path: Path,
    runner: ChunkRunner,
    chunk: int = STREAM_CHUNK,
    progress: bool = True,
) -> StreamSummary:
    """The sweep on ``runner``, every chunk's rows appended to the Parquet file ``path`` as it
    arrives (columns of :func:`run_local`'s table but ``pareto``, which needs every run of a
    (road, speed) at once: :func:`pareto_mask` on the file's three metric columns).

    Memory holds a few chunks and one Parquet row group whatever the grid's size; the numbers
    are those of :func:`run_local` (the same compiled Function on the same inputs).
    """
    summary = StreamSummary()
    units = {k: v for k, v in UNITS.items() if k not in ("c", "scale", "pareto")}
    units = {sweep.parameter: UNITS.get(sweep.parameter, ""), **units}
    meta = {
        "units": units,
        "model": sweep.model,
        "parameter": sweep.parameter,
        "base_law": sweep.base_law,
        "dt": sweep.dt,
        "spec": sweep.spec.describe(),
    }
    with runner, ParquetStream(path, "study damping", meta) as out:
        for task, res in _run(sweep, runner, chunk, progress, f"study ({runner.runner})"):
            ok = feasible_mask(sweep.spec, res)
            summary.add(task, res, ok)
            out.write(
                {
                    sweep.parameter: np.asarray(task["values"], dtype=float),
                    "speed": task["speed"],
                    "road": task["road"],
                    **{name: res[:, k] for k, name in enumerate(METRICS)},
                    "feasible": ok,
                }
            )
    return summary


def feasible_mask(spec: RideSpec, metrics: np.ndarray) -> np.ndarray:
    """Runs (rows of ``metrics``, columns :data:`METRICS`) that are finite and meet the limits:
    ``travel <= rattle`` and, with tyre contact, ``tyre_min >= -1``."""
    m = np.asarray(metrics, dtype=float)
    with np.errstate(invalid="ignore"):
        ok = np.isfinite(m).all(axis=1) & (m[:, 2] <= spec.rattle)
        if spec.tyre_contact:
            ok &= m[:, 3] >= -1.0
    return ok


def finish(sweep: SweepSpec, df: pd.DataFrame) -> pd.DataFrame:
    """Add ``feasible`` (limits met) and ``pareto`` (non-dominated within its road and speed).

    A run whose metrics are not finite (it blew up) is infeasible and never on the front.
    """
    metrics = df[list(METRICS)].to_numpy(dtype=float)
    finite = np.isfinite(metrics).all(axis=1)
    df["feasible"] = feasible_mask(sweep.spec, metrics)
    df["pareto"] = False
    for _, group in df[finite].groupby(["road", "speed"], sort=False):
        pts = group[["comfort", "road_holding", "travel"]].to_numpy()
        keep = pareto_mask(pts)
        df.loc[group.index[keep], "pareto"] = True
    return df


def pareto_mask(points: np.ndarray) -> np.ndarray:
    """True for rows not dominated (all <= and one <) by another row; minimising 1 to 3 columns.

    Exact, O(n log^2 n): rows are replaced by their ranks and made unique (equal rows dominate
    no one), sorted lexicographically; a row is dominated iff an earlier row is <= in the last
    two columns. That 2-D question is answered by halving (divide and conquer on the sorted
    order): at block size s, every row of a right half asks for the least last-column rank among
    the rows of its left half that are <= in the middle column, all blocks at once through one
    sort and a cumulative minimum (shifted per block so that it restarts at each block).
    """
    pts = np.asarray(points, dtype=float)
    n, d = pts.shape
    if not 1 <= d <= 3:
        raise ValueError(f"pareto_mask: 1 to 3 columns, got {d}")
    if n == 0:
        return np.zeros(0, dtype=bool)
    ranks = np.zeros((n, 3), dtype=np.int64)
    for k in range(d):
        ranks[:, k] = np.unique(pts[:, k], return_inverse=True)[1]
    rows, inverse = np.unique(ranks, axis=0, return_inverse=True)
    m = rows.shape[0]
    mid, last = rows[:, 1], rows[:, 2]
    idx = np.arange(m, dtype=np.int64)
    dominated = np.zeros(m, dtype=bool)
    shift = m + 1  # ranks are < m; m marks "no left row"
    s = 1
    while s < m:
        block = idx // (2 * s)
        right = (idx // s) % 2 == 1
        order = np.argsort((block * m + mid) * 2 + right, kind="stable")
        offset = block[order] * shift
        least = np.minimum.accumulate(np.where(right, m, last)[order] - offset) + offset
        r = right[order]
        dominated[order[r]] |= least[r] <= last[order[r]]
        s *= 2
    return ~dominated[inverse.ravel()]


def best_per_speed(sweep: SweepSpec, df: pd.DataFrame) -> pd.DataFrame:
    """Per road and speed: the feasible parameter value of least comfort objective."""
    rows = []
    for (road, speed), group in df.groupby(["road", "speed"], sort=True):
        ok = group[group["feasible"]]
        if ok.empty:
            rows.append(
                {
                    "road": road,
                    "speed": speed,
                    sweep.parameter: math.nan,
                    "comfort": math.nan,
                    "road_holding": math.nan,
                    "travel": math.nan,
                }
            )
            continue
        best = ok.loc[ok["comfort"].idxmin()]
        rows.append(
            {
                "road": road,
                "speed": speed,
                sweep.parameter: best[sweep.parameter],
                "comfort": best["comfort"],
                "road_holding": best["road_holding"],
                "travel": best["travel"],
            }
        )
    return pd.DataFrame(rows)
