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

from halfcar_opt.engine.dampers import PolynomialDamper, load_law
from halfcar_opt.engine.integrators import compile_function
from halfcar_opt.engine.law_families import (
    CoefficientFamily,
    FixedFamily,
    LawFamily,
    LinearFamily,
    ScaledFamily,
)
from halfcar_opt.engine.model import load_model
from halfcar_opt.engine.progress import bar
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
#: Parameter values per threaded map call.
CHUNK = 250


@dataclass(frozen=True)
class SweepSpec:
    """A sweep: ``parameter`` values x ``speeds`` [m/s] x ``roads``, on RK4 grids of step ``dt`` [s]
    and duration ``t_end`` [s], for the spec ``model`` with parameter overrides ``params``.

    ``parameter``: ``c`` [N s/m] of F = c v; ``scale`` [-] of ``base_law``; ``law:a_K`` the K-th
    coefficient of the polynomial ``base_law`` (K = 1 the highest power, as the seed's a_1..a_8);
    or the name of a spec parameter (``k``, ``M``, ...; the damper is then ``base_law``).
    """

    parameter: str
    values: tuple[float, ...]
    speeds: tuple[float, ...]
    roads: tuple[str, ...]
    base_law: str = "paper"
    dt: float = DEFAULT_DT
    t_end: float | None = None
    spec: RideSpec = field(default_factory=RideSpec)
    model: str = "halfcar"
    params: tuple[tuple[str, float], ...] = ()

    def __post_init__(self) -> None:
        for label, items in (
            ("parameter values", self.values),
            ("speeds", self.speeds),
            ("roads", self.roads),
        ):
            if not items:
                raise UserError(f"the sweep grid is empty: no {label} given")
        for v in self.values:
            check_magnitude(v, f"sweep value of {self.parameter}")
        kind = self.kind
        if kind in ("c", "scale") and any(v < 0 for v in self.values):
            raise UserError(
                f"sweep values must be >= 0 (a negative {self.parameter} is an active, "
                f"energy-supplying damper), got min {min(self.values)}"
            )
        if kind == "spec":
            model = load_model(self.model)
            if self.parameter not in model.param_names:
                raise UserError(
                    f"sweep parameter {self.parameter!r}: expected c, scale, law:a_K or "
                    f"a parameter of '{model.name}' ({', '.join(model.param_names)})"
                )
            bounds = model.param_bounds[model.index("params", self.parameter)]
            if bounds is not None and not all(bounds[0] <= v <= bounds[1] for v in self.values):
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
                raise UserError(
                    f"{name} '{text}': {count:,} values; the limit is "
                    f"{MAX_SWEEP_RUNS:,} runs per study (halfcar_opt.limits)"
                )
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
    return _metrics_function(*fun_key).map(chunk, "thread", threads)


def _run_parameters(task: dict[str, Any], model: Any, value: float) -> np.ndarray:
    """The spec parameters of one run: the task's, with the swept spec parameter set to value."""
    p = np.array(task["p"])
    if task["family"][0] == "spec":
        p[model.index("params", task["parameter"])] = value
    return p


def run_chunk(task: dict[str, Any]) -> np.ndarray:
    """Metrics (len(values), 4) of one scenario for a chunk of parameter values (any process)."""
    model = load_model(task["model"])
    values = np.asarray(task["values"], dtype=float)
    padded = np.concatenate([values, np.full(task["chunk"] - values.size, values[-1])])
    spec: RideSpec = task["spec"]
    tyre = RideChannels(model, model.param_defaults, spec).tyre
    cols: dict[str, list] = {
        k: [] for k in ("p", "x0", "offset", "load", "U0", "Um", "U1", "U", "h")
    }
    per_value = task["family"][0] == "spec"
    n_steps, dt = None, None
    for value in padded if per_value else padded[:1]:
        p = _run_parameters(task, model, value)
        sc = make_ride_scenario(model, p, task["road"], task["speed"], task["dt"], task["t_end"])
        d = scenario_data(model, p, sc)
        n_steps, dt = sc.n_steps, sc.dt
        offset = model.output_offset(p)
        for key, val in (
            ("p", p),
            ("x0", d.x0),
            ("offset", offset),
            ("load", np.abs(offset[tyre])),
            ("U0", d.U0),
            ("Um", d.Um),
            ("U1", d.U1),
            ("U", d.U),
            ("h", d.h),
        ):
            cols[key].append(
                np.reshape(val, (-1, 1))
                if key in ("p", "x0", "offset", "load")
                else np.atleast_2d(val)
            )
    fun_key = (task["model"], task["family"], n_steps, dt, spec)
    mapped = _mapped(fun_key, task["chunk"], task["threads"])
    args = [np.hstack(v) for v in cols.values()]
    theta = np.zeros((0, 1)) if per_value else padded[None, :]
    out = mapped(theta, *args)
    return np.array(out).T[: values.size]


def tasks(sweep: SweepSpec, threads: int = 0, chunk: int = CHUNK) -> list[dict[str, Any]]:
    """The sweep as picklable tasks: one per (road, speed, chunk of values).

    A spec-parameter sweep runs every value on the longest default grid of its values (a bump
    lasts until the rear wheel of the longest car has left it), so one Function serves them all.
    """
    model = load_model(sweep.model)
    p = model.params(dict(sweep.params))
    threads = threads or os.cpu_count() or 1
    chunk = min(chunk, len(sweep.values))
    family = _family_key(sweep)
    out = []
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
                out.append(
                    {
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
                        "values": sweep.values[k : k + chunk],
                    }
                )
    return out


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


def run_local(
    sweep: SweepSpec, threads: int = 0, chunk: int = CHUNK, progress: bool = True
) -> pd.DataFrame:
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


def run_dask(
    sweep: SweepSpec,
    scheduler: str | None = None,
    workers: int = 0,
    chunk: int = CHUNK,
    progress: bool = True,
) -> pd.DataFrame:
    """The sweep as Dask tasks: a ``LocalCluster`` (``workers`` processes) or ``scheduler``."""
    try:
        from dask.distributed import Client, LocalCluster, as_completed
    except ImportError:
        raise UserError(
            "the Dask runner needs dask[distributed]: pip install 'halfcar_opt[dask]'"
        ) from None
    n_workers = workers or os.cpu_count() or 1
    cluster = None
    try:
        if scheduler:
            try:
                client = Client(scheduler, timeout="10s")
            except (OSError, TimeoutError) as exc:
                raise UserError(
                    f"cannot reach the Dask scheduler at {scheduler!r} ({exc})"
                ) from None
        else:
            cluster = LocalCluster(
                n_workers=n_workers, threads_per_worker=1, processes=True, dashboard_address=None
            )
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
