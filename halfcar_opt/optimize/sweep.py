"""Damping sweeps (``study damping``): law parameter x speed x road grids, in parallel.

Every run is the RK4 rollout of :mod:`halfcar_opt.optimize.ride_problem` (the engine's discretisation)
reduced inside one CasADi Function to four numbers: comfort J [m/s^2], road holding (RMS of
the dynamic tyre force over the static load, worst axle) [-], peak suspension travel [m] and
the lowest dynamic tyre force over the static load [-]. That Function is compiled to C once per
grid length and mapped over a chunk of parameter values with CasADi's ``thread`` map.

Runners give identical numbers (the same compiled code on the same inputs):

- :func:`run_local`: chunks one after another in this process, each a threaded map;
- :func:`run_dask`: the same chunks as tasks on a Dask cluster (``dask.distributed``): a
  ``LocalCluster`` by default, or an existing scheduler by address.
"""

from __future__ import annotations

import math
import os
import sys
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Any

import casadi as ca
import numpy as np
import pandas as pd

from halfcar_opt.engine.dampers import load_law
from halfcar_opt.engine.integrators import compile_function
from halfcar_opt.engine.law_families import LawFamily, LinearFamily, ScaledFamily
from halfcar_opt.engine.model import load_model
from halfcar_opt.errors import UserError
from halfcar_opt.limits import MAX_SWEEP_RUNS, check_magnitude
from halfcar_opt.optimize.ride_problem import (
    DEFAULT_DT,
    LawRollout,
    RideChannels,
    RideSpec,
    make_ride_scenario,
    scenario_data,
)

PARAMETERS = ("c", "scale")
METRICS = ("comfort", "road_holding", "travel", "tyre_min")
#: Units of the sweep table's columns ("" dimensionless, None text or boolean), for its CSV header.
UNITS = {"c": "N s/m", "scale": "", "speed": "m/s", "road": None, "comfort": "m/s^2", "road_holding": "",
         "travel": "m", "tyre_min": "", "feasible": None, "pareto": None}
#: Parameter values per threaded map call.
CHUNK = 250


@dataclass(frozen=True)
class SweepSpec:
    """A sweep: ``parameter`` (``c`` [N s/m] of F = c v, or ``scale`` [-] of ``base_law``) values
    x ``speeds`` [m/s] x ``roads``, on RK4 grids of step ``dt`` [s] and duration ``t_end`` [s]."""

    parameter: str
    values: tuple[float, ...]
    speeds: tuple[float, ...]
    roads: tuple[str, ...]
    base_law: str = "paper"
    dt: float = DEFAULT_DT
    t_end: float | None = None
    spec: RideSpec = field(default_factory=RideSpec)
    model: str = "halfcar"

    def __post_init__(self) -> None:
        if self.parameter not in PARAMETERS:
            raise UserError(f"sweep parameter must be one of {', '.join(PARAMETERS)}, "
                            f"got {self.parameter!r}")
        for label, items in (("parameter values", self.values), ("speeds", self.speeds),
                             ("roads", self.roads)):
            if not items:
                raise UserError(f"the sweep grid is empty: no {label} given")
        for v in self.values:
            check_magnitude(v, f"sweep value of {self.parameter}")
        if any(v < 0 for v in self.values):
            raise UserError(f"sweep values must be >= 0 (a negative {self.parameter} is an active, "
                            f"energy-supplying damper), got min {min(self.values)}")

    @property
    def size(self) -> int:
        """Number of runs."""
        return len(self.values) * len(self.speeds) * len(self.roads)


def parse_range(text: str, name: str) -> tuple[float, ...]:
    """``a:b:n`` (n values from a to b), or a comma list; a clear UserError otherwise."""
    text = str(text).strip()
    try:
        if ":" in text:
            a, b, n = text.split(":")
            lo, hi, count = float(a), float(b), int(n)
            if count < 1:
                raise UserError(f"{name} '{text}': the count must be >= 1")
            if count > MAX_SWEEP_RUNS:
                raise UserError(f"{name} '{text}': {count:,} values; the limit is "
                                f"{MAX_SWEEP_RUNS:,} runs per study (halfcar_opt.limits)")
            if count > 1 and not lo < hi:
                raise UserError(f"{name} '{text}': the range start must be below its end")
            return tuple(np.linspace(lo, hi, count).tolist())
        values = tuple(float(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise UserError(f"{name} '{text}': expected a:b:n or numbers separated by commas") from None
    if not values:
        raise UserError(f"{name} is empty: expected a:b:n or numbers separated by commas")
    return values


@lru_cache(maxsize=16)
def _metrics_function(model_name: str, family_key: tuple, n_steps: int, dt: float,
                      spec: RideSpec, p_key: tuple[float, ...]) -> ca.Function:
    """``(theta, x0, U0, Um, U1, U, h) -> metrics (4)`` for an N-step grid, compiled when possible."""
    model = load_model(model_name)
    p = np.array(p_key)
    family = _family_from_key(family_key)
    ch = RideChannels(model, p, spec)
    ro = LawRollout(model, family, n_steps)
    theta, x0 = ca.MX.sym("theta", family.n), ca.MX.sym("x0", model.nx)
    U0, Um, U1 = (ca.MX.sym(n, model.nu, n_steps) for n in ("U0", "Um", "U1"))
    U, h = ca.MX.sym("U", model.nu, n_steps + 1), ca.MX.sym("h", 1, n_steps)
    X, _ = ro.accum(x0, U0, Um, U1, theta, p, h)
    X = ca.horzcat(x0, X)
    Y, _ = ro.out_map(X, U, theta, p)
    Y = Y - ca.repmat(ca.DM(ch.offset), 1, n_steps + 1)
    comfort = ca.sqrt(ch.objective_sq(Y, 1.0 / dt))
    travel = ca.mmax(ca.fabs(ca.vertcat(*[Y[i, :] for i in ch.travel]))) if ch.travel else 0
    holding = [ca.sqrt(ca.sumsqr(Y[i, :]) / (n_steps + 1)) / s
               for i, s in zip(ch.tyre, ch.static_load, strict=True)]
    lowest = [ca.mmin(Y[i, :]) / s for i, s in zip(ch.tyre, ch.static_load, strict=True)]
    out = ca.vertcat(comfort, ca.mmax(ca.vertcat(*holding)) if holding else 0,
                     travel, ca.mmin(ca.vertcat(*lowest)) if lowest else 0)
    fun = ca.Function(f"sweep_metrics_{n_steps}", [theta, x0, U0, Um, U1, U, h], [out],
                      ["theta", "x0", "U0", "Um", "U1", "U", "h"], ["metrics"])
    return compile_function(fun) or fun


def _family_key(sweep: SweepSpec) -> tuple:
    return (sweep.parameter, sweep.base_law)


def _family_from_key(key: tuple) -> LawFamily:
    """The one-parameter family: F = c v, or s times a base law."""
    parameter, base = key
    return LinearFamily() if parameter == "c" else ScaledFamily(load_law(base))


@lru_cache(maxsize=64)
def _mapped(fun_key: tuple, chunk: int, threads: int) -> ca.Function:
    return _metrics_function(*fun_key).map(chunk, "thread", threads)


def run_chunk(task: dict[str, Any]) -> np.ndarray:
    """Metrics (len(values), 4) of one scenario for a chunk of parameter values (any process)."""
    model = load_model(task["model"])
    p = np.array(task["p"])
    sc = make_ride_scenario(model, p, task["road"], task["speed"], task["dt"], task["t_end"])
    d = scenario_data(model, p, sc)
    fun_key = (task["model"], task["family"], sc.n_steps, sc.dt, task["spec"], tuple(task["p"]))
    values = np.asarray(task["values"], dtype=float)
    padded = np.concatenate([values, np.full(task["chunk"] - values.size, values[-1])])
    mapped = _mapped(fun_key, task["chunk"], task["threads"])
    out = mapped(padded[None, :], d.x0, d.U0, d.Um, d.U1, d.U, d.h)
    return np.array(out).T[: values.size]


def tasks(sweep: SweepSpec, threads: int = 0, chunk: int = CHUNK) -> list[dict[str, Any]]:
    """The sweep as picklable tasks: one per (road, speed, chunk of values)."""
    model = load_model(sweep.model)
    p = tuple(float(x) for x in model.param_defaults)
    threads = threads or os.cpu_count() or 1
    chunk = min(chunk, len(sweep.values))
    out = []
    for road in sweep.roads:
        for speed in sweep.speeds:
            make_ride_scenario(model, np.array(p), road, speed, sweep.dt, sweep.t_end)  # validate early
            for k in range(0, len(sweep.values), chunk):
                out.append({"model": sweep.model, "p": p, "family": _family_key(sweep),
                            "road": road, "speed": float(speed), "dt": sweep.dt,
                            "t_end": sweep.t_end, "spec": sweep.spec, "chunk": chunk,
                            "threads": threads, "values": sweep.values[k:k + chunk]})
    return out


def _frame(task_list: Sequence[dict[str, Any]], results: Iterable[np.ndarray],
           parameter: str) -> pd.DataFrame:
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
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="run", file=sys.stderr, disable=None)


def run_local(sweep: SweepSpec, threads: int = 0, chunk: int = CHUNK,
              progress: bool = True) -> pd.DataFrame:
    """The sweep in this process, each chunk a CasADi ``thread`` map over ``threads`` threads."""
    task_list = tasks(sweep, threads, chunk)
    results = []
    bar = _progress(sweep.size, "sweep (threads)") if progress else None
    for task in task_list:
        results.append(run_chunk(task))
        if bar is not None:
            bar.update(len(task["values"]))
    if bar is not None:
        bar.close()
    return finish(sweep, _frame(task_list, results, sweep.parameter))


def run_dask(sweep: SweepSpec, scheduler: str | None = None, workers: int = 0,
             chunk: int = CHUNK, progress: bool = True) -> pd.DataFrame:
    """The sweep as Dask tasks: a ``LocalCluster`` (``workers`` processes) or ``scheduler``."""
    try:
        from dask.distributed import Client, LocalCluster, as_completed
    except ImportError:
        raise UserError("the Dask runner needs dask[distributed]: pip install 'halfcar_opt[dask]'"
                        ) from None
    n_workers = workers or os.cpu_count() or 1
    cluster = None
    try:
        if scheduler:
            try:
                client = Client(scheduler, timeout="10s")
            except (OSError, TimeoutError) as exc:
                raise UserError(f"cannot reach the Dask scheduler at {scheduler!r} ({exc})") from None
        else:
            cluster = LocalCluster(n_workers=n_workers, threads_per_worker=1, processes=True,
                                   dashboard_address=None)
            client = Client(cluster)
        threads = 1  # one thread per task; Dask parallelises across tasks
        task_list = tasks(sweep, threads, chunk)
        futures = client.map(run_chunk, task_list, pure=False)
        index = {f.key: i for i, f in enumerate(futures)}
        results: list[np.ndarray | None] = [None] * len(task_list)
        bar = _progress(sweep.size, "sweep (dask)") if progress else None
        for fut in as_completed(futures):
            i = index[fut.key]
            results[i] = fut.result()
            if bar is not None:
                bar.update(len(task_list[i]["values"]))
        if bar is not None:
            bar.close()
        client.close()
    finally:
        if cluster is not None:
            cluster.close()
    return finish(sweep, _frame(task_list, results, sweep.parameter))


def finish(sweep: SweepSpec, df: pd.DataFrame) -> pd.DataFrame:
    """Add ``feasible`` (limits met) and ``pareto`` (non-dominated within its road and speed).

    A run whose metrics are not finite (it blew up) is infeasible and never on the front.
    """
    spec = sweep.spec
    finite = np.isfinite(df[list(METRICS)].to_numpy(dtype=float)).all(axis=1)
    feasible = (df["travel"] <= spec.rattle) & finite
    if spec.tyre_contact:
        feasible &= df["tyre_min"] >= -1.0
    df["feasible"] = feasible
    df["pareto"] = False
    for _, group in df[finite].groupby(["road", "speed"], sort=False):
        pts = group[["comfort", "road_holding", "travel"]].to_numpy()
        keep = pareto_mask(pts)
        df.loc[group.index[keep], "pareto"] = True
    return df


def pareto_mask(points: np.ndarray) -> np.ndarray:
    """True for rows not dominated (all <= and one <) by another row; minimising every column."""
    pts = np.asarray(points, dtype=float)
    n = pts.shape[0]
    keep = np.ones(n, dtype=bool)
    for i in range(n):
        dominated = np.all(pts <= pts[i], axis=1) & np.any(pts < pts[i], axis=1)
        keep[i] = not dominated.any()
    return keep


def best_per_speed(sweep: SweepSpec, df: pd.DataFrame) -> pd.DataFrame:
    """Per road and speed: the feasible parameter value of least comfort objective."""
    rows = []
    for (road, speed), group in df.groupby(["road", "speed"], sort=True):
        ok = group[group["feasible"]]
        if ok.empty:
            rows.append({"road": road, "speed": speed, sweep.parameter: math.nan,
                         "comfort": math.nan, "road_holding": math.nan, "travel": math.nan})
            continue
        best = ok.loc[ok["comfort"].idxmin()]
        rows.append({"road": road, "speed": speed, sweep.parameter: best[sweep.parameter],
                     "comfort": best["comfort"], "road_holding": best["road_holding"],
                     "travel": best["travel"]})
    return pd.DataFrame(rows)
