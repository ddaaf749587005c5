"""The ride-optimisation problem shared by ``optimize force``, ``optimize damper`` and ``study``.

One discretisation for every objective, so the numbers compare exactly: classical RK4 on a
uniform grid with the road inputs at the stage times (as :class:`~halfcar_opt.engine.integrators.
Simulator` ``method="rk4"``), the damper force evaluated at every RK4 stage. A force
trajectory is given per stage (4 values per port per step, plus one at the last node); a damper
law fills the stages with ``F(v_stage)``, so every passive law is one particular force
trajectory and ``active >= semi-active >= passive`` as sets.

Objective (per scenario, over the N+1 grid samples): ``J = sqrt(mean(a^2) + L^2 mean(th^2))``
with ``a`` the body acceleration at the CG [m/s^2], ``th`` the pitch acceleration [rad/s^2] and
``L`` the pitch weight [m] (0: heave only); a spec without those outputs (a seat, a custom model)
names its comfort channels and weights instead (``RideSpec.comfort``: ``J^2 = sum w_i^2 mean(y_i^2)``).
Travel channels are the outputs ``defl*`` (not ``defl_vel*``), tyre channels ``tyre_force*``
(CONVENTIONS §2), whatever the spec's corners are called. ``weighting="wk"`` passes each through the ISO 2631-1
Wk filter as :func:`scipy.signal.sosfilt` of :func:`~halfcar_opt.engine.metrics.iso2631_wk_sos` (causal,
zero initial state) does. Constraints at the grid samples: ``|defl_*| <= rattle`` (from
equilibrium), dynamic tyre force ``>= -static load`` (the tyre keeps contact), ``|F| <= F_max``.
"""

from __future__ import annotations

import math
import os
import shutil
import tempfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Any

import casadi as ca
import numpy as np

from halfcar_opt.engine.excitation import SampledExcitation, source_excitation, wheelbase
from halfcar_opt.engine.integrators import SimResult, Simulator, rk4
from halfcar_opt.engine.law_families import LawFamily
from halfcar_opt.engine.metrics import iso2631_wk_sos
from halfcar_opt.engine.model import Model
from halfcar_opt.engine.roads import BumpRoad, Road
from halfcar_opt.engine.scenario import RECORDING_PREFIX, parse_source
from halfcar_opt.engine.system import ClosedLoop
from halfcar_opt.errors import UserError
from halfcar_opt.limits import check_samples
from halfcar_opt.outputs import cache_dir

#: Default grid step [s] and settling time after the rear wheel leaves a bump [s].
DEFAULT_DT = 0.005
BUMP_SETTLE = 3.0
#: Default duration on a road that is not a bump [s].
DEFAULT_DURATION = 8.0
#: Default scenario set: the seed's bump and irregular-road speeds [m/s].
DEFAULT_SCENARIOS = (
    "bump@2.5",
    "bump@5",
    "bump@7.5",
    "bump@10",
    "sine@5",
    "sine@12.5",
    "sine@20",
    "sine@27.5",
)
WEIGHTINGS = ("plain", "wk")


@dataclass(frozen=True)
class RideScenario:
    """A road driven at a speed [m/s] on the RK4 grid t = 0, dt, ..., t_end [s] of the ride problem.

    ``road`` may be a recording of the model's inputs instead (``inputs:FILE``; speed unused).

    (A user's run of `simulate` is :class:`halfcar_opt.engine.scenario.Scenario`.)
    """

    road_text: str
    speed: float
    dt: float
    t_end: float
    road: Road | SampledExcitation = field(compare=False, repr=False)

    @property
    def label(self) -> str:
        """``road@speed`` (``inputs:FILE``) as on the command line."""
        return self.road_text if self.recorded else f"{self.road_text}@{self.speed:g}"

    @property
    def title(self) -> str:
        """The label with its unit for messages: ``bump@5 m/s``; a recording's label alone."""
        return self.label if self.recorded else f"{self.label} m/s"

    @property
    def recorded(self) -> bool:
        """True when the inputs come from a recording."""
        return isinstance(self.road, SampledExcitation)

    @property
    def n_steps(self) -> int:
        """Number of RK4 steps (grid intervals)."""
        return round(self.t_end / self.dt)

    @property
    def t(self) -> np.ndarray:
        """The output grid [s]."""
        return np.linspace(0.0, self.n_steps * self.dt, self.n_steps + 1)

    def describe(self) -> dict[str, Any]:
        """JSON-ready: road, speed (None for a recording: it has no speed), grid."""
        return {
            "road": self.road_text,
            "speed": None if self.recorded else self.speed,
            "dt": self.dt,
            "t_end": self.n_steps * self.dt,
            "steps": self.n_steps,
        }


def make_ride_scenario(
    model: Model,
    p: np.ndarray,
    road_text: str,
    speed: float,
    dt: float = DEFAULT_DT,
    t_end: float | None = None,
) -> RideScenario:
    """A scenario; ``t_end`` default: a bump until ``BUMP_SETTLE`` s after the rear wheel left it."""
    if not (math.isfinite(speed) and speed > 0):
        raise UserError(f"scenario '{road_text}@{speed}': speed must be a finite number > 0 m/s")
    if not (math.isfinite(dt) and dt > 0):
        raise UserError(f"time step must be a finite number > 0 s, got {dt}")
    road = parse_source(model, road_text)
    if t_end is None:
        if isinstance(road, SampledExcitation):  # the recording's length
            t_end = float(road.t[-1])
        elif isinstance(road, BumpRoad):
            t_end = (
                road.bump_position + road.bump_width + float(wheelbase(model, p))
            ) / speed + BUMP_SETTLE
        else:
            t_end = DEFAULT_DURATION
    if not (math.isfinite(t_end) and t_end >= 2 * dt):
        raise UserError(
            f"scenario '{road_text}@{speed:g}': duration {t_end} s must be at least "
            f"two time steps ({2 * dt} s)"
        )
    check_samples(
        t_end / dt + 1,
        model.nx + model.nu + len(model.outputs),
        f"scenario '{road_text}@{speed:g}': --duration {t_end:g} s at --dt {dt:g} s",
    )
    t_end = round(t_end / dt) * dt
    return RideScenario(road_text, float(speed), float(dt), float(t_end), road)


def parse_ride_scenarios(
    model: Model,
    p: np.ndarray,
    texts: Sequence[str] | None,
    dt: float = DEFAULT_DT,
    t_end: float | None = None,
) -> list[RideScenario]:
    """``road@speed`` items (comma-separated or a list; empty/None: :data:`DEFAULT_SCENARIOS`)."""
    items = [s.strip() for text in (texts or DEFAULT_SCENARIOS) for s in str(text).split(",")]
    items = [s for s in items if s]
    if not items:
        raise UserError(
            "no scenarios given: expected items like 'bump@5,sine@12.5' (road@speed m/s)"
        )
    out = []
    for item in items:
        road_text, sep, speed_text = item.rpartition("@")
        if item.startswith(RECORDING_PREFIX) and not sep:  # a recording: no speed
            road_text, sep, speed_text = item, "@", "1"
        if not sep or not road_text:
            raise UserError(f"scenario '{item}': expected road@speed, for example bump@5")
        try:
            speed = float(speed_text)
        except ValueError:
            raise UserError(
                f"scenario '{item}': speed '{speed_text}' is not a number (m/s)"
            ) from None
        out.append(make_ride_scenario(model, p, road_text, speed, dt, t_end))
    return out


@dataclass(frozen=True)
class RideSpec:
    """Objective and limits: weighting ``plain``|``wk``, pitch weight [m], rattle [m], F_max [N].

    ``c_max`` [N s/m] bounds the damping a semi-active damper can set (F = c v, 0 <= c <= c_max).
    """

    weighting: str = "plain"
    pitch_weight: float = 0.0
    rattle: float = 0.075
    tyre_contact: bool = True
    force_max: float | None = None
    c_max: float = 20000.0
    #: comfort channels and weights [(output name, weight)]; empty: body_acc (+ pitch_acc x L)
    comfort: tuple[tuple[str, float], ...] = ()

    def __post_init__(self) -> None:
        if self.weighting not in WEIGHTINGS:
            raise UserError(
                f"weighting must be one of {', '.join(WEIGHTINGS)}, got {self.weighting!r}"
            )
        if not (math.isfinite(self.pitch_weight) and self.pitch_weight >= 0):
            raise UserError(f"pitch weight must be a finite number >= 0 m, got {self.pitch_weight}")
        if not (math.isfinite(self.rattle) and self.rattle > 0):
            raise UserError(f"rattle space must be a finite number > 0 m, got {self.rattle}")
        if self.force_max is not None and not (
            math.isfinite(self.force_max) and self.force_max > 0
        ):
            raise UserError(f"force bound must be a finite number > 0 N, got {self.force_max}")
        if not (math.isfinite(self.c_max) and self.c_max > 0):
            raise UserError(
                f"semi-active damping bound must be a finite number > 0 N s/m, got {self.c_max}"
            )
        for name, weight in self.comfort:
            if not (math.isfinite(weight) and weight > 0):
                raise UserError(
                    f"comfort channel '{name}': weight must be a finite number > 0, got {weight}"
                )
        if self.comfort and self.pitch_weight > 0:
            raise UserError(
                "give the pitch term either as --pitch-weight or as pitch_acc:L in "
                "--comfort, not both"
            )

    def describe(self) -> dict[str, Any]:
        """JSON-ready objective definition."""
        return {
            "weighting": self.weighting,
            "pitch_weight_m": self.pitch_weight,
            "rattle_m": self.rattle,
            "tyre_contact": self.tyre_contact,
            "force_max_N": self.force_max,
            "c_max_Ns_per_m": self.c_max,
            "comfort": [list(c) for c in self.comfort] or None,
        }


def wk_step(fs: float) -> ca.Function:
    """One sample of the Wk filter: ``(z, a) -> (z_next, a_w)``, 2 states per section (DF2T).

    The recursion :func:`scipy.signal.sosfilt` runs on :func:`iso2631_wk_sos` ``(fs)``.
    """
    sos = iso2631_wk_sos(fs)
    z, a = ca.SX.sym("z", 2 * sos.shape[0]), ca.SX.sym("a")
    x, z_next = a, []
    for i, (b0, b1, b2, _, a1, a2) in enumerate(sos):
        s1, s2 = z[2 * i], z[2 * i + 1]
        y = b0 * x + s1
        z_next += [b1 * x - a1 * y + s2, b2 * x - a2 * y]
        x = y
    return ca.Function("wk_step", [z, a], [ca.vertcat(*z_next), x], ["z", "a"], ["z_next", "a_w"])


def wk_filter_numpy(fs: float, a: np.ndarray) -> np.ndarray:
    """Wk-weighted samples [m/s^2] of ``a`` (rows filtered independently), causal, zero state."""
    from scipy.signal import sosfilt

    return sosfilt(iso2631_wk_sos(fs), np.asarray(a, dtype=float), axis=-1)


class RideChannels:
    """Indices, static loads and scalings of the channels the objective and limits use."""

    def __init__(self, model: Model, p: np.ndarray, spec: RideSpec):
        self.model, self.spec = model, spec
        #: (output index, weight) of each comfort row: J^2 = sum w^2 mean(y^2)
        self.rows = self._comfort_rows(model, spec)
        self.travel = [
            i
            for i, n in enumerate(model.outputs)
            if n.startswith("defl") and not n.startswith("defl_vel")
        ]
        self.rates = [i for i, n in enumerate(model.outputs) if n.startswith("defl_vel")]
        self.tyre = (
            [i for i, n in enumerate(model.outputs) if n.startswith("tyre_force")]
            if spec.tyre_contact
            else []
        )
        self.offset = model.output_offset(p)
        #: static load per tyre channel [N]: the absolute tyre force at equilibrium
        self.static_load = np.abs(self.offset[self.tyre])
        if self.tyre and np.any(self.static_load <= 0):
            raise UserError(
                f"model '{model.name}': a tyre channel has no static load at equilibrium; "
                "use --no-tyre-contact"
            )

    @staticmethod
    def _comfort_rows(model: Model, spec: RideSpec) -> list[tuple[int, float]]:
        wanted = list(spec.comfort) or [("body_acc", 1.0)] + (
            [("pitch_acc", spec.pitch_weight)] if spec.pitch_weight > 0 else []
        )
        missing = [n for n, _ in wanted if n not in model.outputs]
        if missing:
            raise UserError(
                f"model '{model.name}' ({model.spec_path.name}) has no output(s) "
                f"{missing} for the comfort objective; name its channels with "
                f"--comfort NAME[:WEIGHT],... (outputs: {', '.join(model.outputs)})"
            )
        return [(model.index("outputs", n), float(w)) for n, w in wanted]

    @property
    def row_indices(self) -> list[int]:
        """Output indices of the comfort rows."""
        return [i for i, _ in self.rows]

    def weighted_sum(self, rows: Sequence[Any], n: int) -> Any:
        """J^2 = sum w^2 sum(row^2) / n over the comfort rows (CasADi or NumPy rows)."""
        total = 0
        for r, (_, w) in zip(rows, self.rows, strict=True):
            total = (
                total
                + w**2
                * (
                    ca.sumsqr(r)
                    if isinstance(r, (ca.SX, ca.MX, ca.DM))
                    else float(np.sum(np.asarray(r) ** 2))
                )
                / n
            )
        return total

    # -- objective -----------------------------------------------------------------------------
    def objective_sq(self, Y: Any, fs: float) -> Any:
        """J^2 from reported channels Y (ny, N+1), CasADi (SX/MX)."""
        rows = [Y[i, :] for i in self.row_indices]
        if self.spec.weighting == "wk":
            wk = wk_step(fs).mapaccum(Y.shape[1])
            nz = wk.size1_in(0)
            rows = [wk(ca.DM.zeros(nz), r)[1] for r in rows]
        return self.weighted_sum(rows, Y.shape[1])

    def objective_numpy(self, Y: np.ndarray, fs: float) -> float:
        """J from reported channels Y (ny, N+1) (units of the comfort channels, m/s^2 by default)."""
        rows = Y[self.row_indices]
        if self.spec.weighting == "wk":
            rows = wk_filter_numpy(fs, rows)
        return float(np.sqrt(self.weighted_sum(list(rows), Y.shape[1])))

    # -- limits ----------------------------------------------------------------------------------
    def limit_rows(self, Y: Any) -> Any:
        """Scaled limit functions, each required in [-1, 1] (travel) or >= -1 (tyre)."""
        travel = ca.vertcat(*[Y[i, :] / self.spec.rattle for i in self.travel])
        tyre = ca.vertcat(*[Y[i, :] / s for i, s in zip(self.tyre, self.static_load, strict=True)])
        return travel, tyre

    def violations(self, t: np.ndarray, Y: np.ndarray, tol: float = 1e-6) -> list[str]:
        """Sentences for every limit a run breaks (empty: all met), with the amount and time."""
        out = []
        for i in self.travel:
            k = int(np.argmax(np.abs(Y[i])))
            excess = abs(Y[i, k]) - self.spec.rattle
            if excess > tol * self.spec.rattle:
                out.append(
                    f"rattle space: |{self.model.outputs[i]}| reaches {abs(Y[i, k]):.4g} m "
                    f"> {self.spec.rattle:g} m (by {excess:.3g} m) at t = {t[k]:.3g} s"
                )
        for i, s in zip(self.tyre, self.static_load, strict=True):
            k = int(np.argmin(Y[i]))
            excess = -s - Y[i, k]
            if excess > tol * s:
                out.append(
                    f"tyre contact: {self.model.outputs[i]} falls to {Y[i, k]:.4g} N, below "
                    f"minus the static load -{s:.4g} N (by {excess:.3g} N) at t = {t[k]:.3g} s"
                )
        return out

    def summary(self, t: np.ndarray, Y: np.ndarray) -> dict[str, float]:
        """Peak travel [m] and rate [m/s], RMS and least dynamic tyre force / static load [-]."""
        out: dict[str, float] = {}
        for i in self.travel + self.rates:
            out[f"peak_{self.model.outputs[i]}"] = float(np.max(np.abs(Y[i])))
        for i, s in zip(self.tyre, self.static_load, strict=True):
            out[f"rms_{self.model.outputs[i]}_rel"] = float(np.sqrt(np.mean(Y[i] ** 2)) / s)
            out[f"min_{self.model.outputs[i]}_rel"] = float(np.min(Y[i]) / s)
        return out


ForceAt = Callable[[int, Any], Any]


def rk4_with_stage_forces(
    model: Model, x: Any, u0: Any, um: Any, u1: Any, p: Any, h: Any, force_at: ForceAt
) -> tuple[Any, list, list]:
    """One RK4 step; ``force_at(stage, v)`` gives the port forces at a stage from its port rates.

    Returns x_next and, per stage, the forces and the port deflection rates (CasADi columns).
    """
    rhs, ports = model.casadi["rhs"], model.casadi["ports"]
    forces, rates = [], []

    def slope(stage: int, xs: Any, u: Any) -> Any:
        v = ports(xs, u, p)[1::2]
        f = force_at(stage, v)
        forces.append(f)
        rates.append(v)
        return rhs(xs, u, f, p)

    return rk4(x, u0, um, u1, h, slope), forces, rates


def damper_mask(model: Model) -> np.ndarray:
    """1 for damper ports, 0 for others (a law drives only the damper ports)."""
    return np.array([1.0 if k == "damper" else 0.0 for k in model.port_types])


def law_forces(model: Model, family: LawFamily, v: Any, theta: Any) -> Any:
    """Port forces [N] of a law family from the port rates v: the law on damper ports, else 0."""
    out, j = [], 0
    for i, kind in enumerate(model.port_types):
        if kind == "damper":
            out.append(family.port_casadi(j, v[i], theta))
            j += 1
        else:
            out.append(0 * v[i])
    return ca.vertcat(*out)


def _process_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


#: glibc ``mallopt`` parameters and the freed heap [bytes] :func:`keep_freed_memory` keeps.
_M_TRIM_THRESHOLD, _M_MMAP_MAX = -1, -4
_KEEP_BYTES = 1 << 30


@lru_cache(maxsize=1)
def keep_freed_memory() -> bool:
    """Serve large allocations from the heap and keep up to 1 GiB of freed heap (glibc).

    An IPOPT iteration allocates and frees the same work arrays (MUMPS factors, the work vector
    of a rollout Function, tens of MB) every time; glibc maps such blocks fresh and unmaps them
    again, and each evaluation faults the pages in anew: 3-4 of 18-23 s CPU were system time on
    one damper start, 0.2 s with this (docs/optimize_damper.md). True when set; other C
    libraries are left alone.
    """
    import ctypes
    import ctypes.util

    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    return bool(mallopt(_M_MMAP_MAX, 0) and mallopt(_M_TRIM_THRESHOLD, _KEEP_BYTES))


@lru_cache(maxsize=1)
def jit_options() -> dict[str, Any]:
    """CasADi options to compile a Function and its derivatives just in time with the C compiler.

    The compiler's scratch files (``jit_tmp*.c``, ``tmp_casadi_compiler_shell*``) go into a
    per-process folder under ``$HALFCAR_OPT_CACHE/jit``, never the working folder. CasADi removes
    its files when the Functions die; folders of processes that no longer run (killed) are
    removed here.
    """
    folder = cache_dir() / "jit"
    folder.mkdir(parents=True, exist_ok=True)
    for old in folder.glob("p*-*"):
        pid = old.name[1:].split("-")[0]
        if pid.isdigit() and not _process_alive(int(pid)):
            shutil.rmtree(old, ignore_errors=True)
    scratch = tempfile.mkdtemp(prefix=f"p{os.getpid()}-", dir=folder)
    options: dict[str, Any] = {
        "jit": True,
        "compiler": "shell",
        "jit_options": {"flags": ["-O2"], "verbose": False, "directory": scratch + os.sep},
    }
    options["der_options"] = dict(options)
    return options


def law_step(model: Model, family: LawFamily, options: dict[str, Any] | None = None) -> ca.Function:
    """RK4 step of the model closed with ``family``: ``(x, u0, um, u1, theta, p, h) -> (x+, F4)``.

    F4 stacks the port forces of the four stages (4 nf) [N].
    """
    x, p, h = ca.SX.sym("x", model.nx), ca.SX.sym("p", model.np), ca.SX.sym("h")
    u0, um, u1 = (ca.SX.sym(n, model.nu) for n in ("u0", "um", "u1"))
    theta = ca.SX.sym("theta", family.n)

    def force_at(_: int, v: Any) -> Any:
        return law_forces(model, family, v, theta)

    xn, forces, _ = rk4_with_stage_forces(model, x, u0, um, u1, p, h, force_at)
    return ca.Function(
        "law_rk4_step",
        [x, u0, um, u1, theta, p, h],
        [xn, ca.vertcat(*forces)],
        ["x", "u0", "um", "u1", "theta", "p", "h"],
        ["xnext", "F4"],
        options or {},
    )


def law_outputs(model: Model, family: LawFamily) -> ca.Function:
    """Absolute outputs at a node with the law's force: ``(x, u, theta, p) -> (y, F)``."""
    x, u, p = ca.SX.sym("x", model.nx), ca.SX.sym("u", model.nu), ca.SX.sym("p", model.np)
    theta = ca.SX.sym("theta", family.n)
    v = model.casadi["ports"](x, u, p)[1::2]
    f = law_forces(model, family, v, theta)
    return ca.Function(
        "law_outputs",
        [x, u, theta, p],
        [model.casadi["outputs"](x, u, f, p), f],
        ["x", "u", "theta", "p"],
        ["y", "F"],
    )


def law_sensitivity_step(model: Model, family: LawFamily) -> ca.Function:
    """RK4 step of the state and its forward sensitivity to the law parameters:
    ``(xa, u0, um, u1, theta, p, h) -> xa+`` with ``xa = [x; vec(S)]``, ``S = dx/dtheta`` (nx, n).

    One step Function for both, so that a rollout's gradient is one forward sweep; CasADi's
    adjoint sweep through an MX rollout costs about five forward sweeps (docs/optimize_damper.md).
    """
    nx, n = model.nx, family.n
    x, S = ca.SX.sym("x", nx), ca.SX.sym("S", nx, n)
    p, h, theta = ca.SX.sym("p", model.np), ca.SX.sym("h"), ca.SX.sym("theta", n)
    u0, um, u1 = (ca.SX.sym(k, model.nu) for k in ("u0", "um", "u1"))

    def force_at(_: int, v: Any) -> Any:
        return law_forces(model, family, v, theta)

    xn, _, _ = rk4_with_stage_forces(model, x, u0, um, u1, p, h, force_at)
    Sn = ca.jtimes(xn, x, S) + ca.jacobian(xn, theta)
    return ca.Function(
        "law_sens_step",
        [ca.vertcat(x, ca.vec(S)), u0, um, u1, theta, p, h],
        [ca.vertcat(xn, ca.vec(Sn))],
        ["xa", "u0", "um", "u1", "theta", "p", "h"],
        ["xa_next"],
    )


def law_sensitivity_outputs(model: Model, family: LawFamily) -> ca.Function:
    """Absolute outputs at a node and their sensitivity: ``(xa, u, theta, p) -> (y, vec(dy^T))``,
    ``dy = dy/dtheta`` (ny, n) from ``xa = [x; vec(S)]`` as :func:`law_sensitivity_step`."""
    nx, n = model.nx, family.n
    x, S = ca.SX.sym("x", nx), ca.SX.sym("S", nx, n)
    u, p, theta = ca.SX.sym("u", model.nu), ca.SX.sym("p", model.np), ca.SX.sym("theta", n)
    v = model.casadi["ports"](x, u, p)[1::2]
    y = model.casadi["outputs"](x, u, law_forces(model, family, v, theta), p)
    dy = ca.jtimes(y, x, S) + ca.jacobian(y, theta)
    return ca.Function(
        "law_sens_outputs",
        [ca.vertcat(x, ca.vec(S)), u, theta, p],
        [y, ca.vec(dy.T)],
        ["xa", "u", "theta", "p"],
        ["y", "dyT"],
    )


@dataclass
class ScenarioData:
    """Numeric inputs of one scenario on its grid: RK4 stage inputs, node inputs, x0."""

    scenario: RideScenario
    U0: np.ndarray
    Um: np.ndarray
    U1: np.ndarray
    h: np.ndarray
    U: np.ndarray
    x0: np.ndarray


def scenario_data(
    model: Model, p: np.ndarray, sc: RideScenario, sim: Simulator | None = None
) -> ScenarioData:
    """Stage inputs as the engine's RK4 simulator uses them, and the start: static equilibrium
    (a recording: at rest under its first sample, as ``simulate --inputs``); ``sim``: the
    scenario's :func:`reference_simulator` for ``p`` when the caller keeps one."""
    sim = sim or reference_simulator(model, None, sc, p)
    u0, um, u1, h = sim.rk4_inputs(sc.speed, p)
    U = sim.excitation.values(sim.t, sc.speed, p)
    x0 = model.rest_state(p, U[:, 0]) if sc.recorded else model.x_equilibrium(p)
    return ScenarioData(sc, u0, um, u1, h, U, x0)


def reference_simulator(
    model: Model, law: Any, sc: RideScenario, p: np.ndarray | None = None
) -> Simulator:
    """The engine's RK4 simulator (not compiled) of ``model`` with ``law`` on the scenario grid."""
    exc = source_excitation(model, sc.road, p)
    return Simulator(ClosedLoop(model, law), exc, sc.t, "rk4", compile_c=False)


def simulate_law(model: Model, p: np.ndarray, law: Any, sc: RideScenario) -> SimResult:
    """A run of ``law`` on the scenario by the engine's simulator (what ``simulate`` does)."""
    sim = reference_simulator(model, law, sc, p)
    x0 = (
        model.rest_state(p, sim.excitation.values(sim.t[:1], sc.speed, p)[:, 0])
        if sc.recorded
        else None
    )
    return sim.run(p, sc.speed, x0=x0, check_range=False)


class LawRollout:
    """Reported channels Y (ny, N+1) of a law family on an N-step grid, built once per (family, N).

    ``channels(theta, data, p)`` takes symbolic or numeric theta (CasADi); ``step`` (default
    :func:`law_step`) may be shared between rollouts of different lengths.
    """

    def __init__(
        self, model: Model, family: LawFamily, n_steps: int, step: ca.Function | None = None
    ):
        self.model, self.family, self.n_steps = model, family, n_steps
        self.step = step or law_step(model, family)
        self.accum = self.step.mapaccum("law_rollout", n_steps, [0], [0])
        self.out_map = law_outputs(model, family).map(n_steps + 1)

    def channels(self, theta: Any, d: ScenarioData, p: np.ndarray) -> Any:
        """Reported channels (ny, N+1) and node forces (nf, N+1)."""
        X, _ = self.accum(d.x0, d.U0, d.Um, d.U1, theta, p, d.h)
        X = ca.horzcat(ca.DM(d.x0), X)
        Y, F = self.out_map(X, d.U, theta, p)
        offset = ca.DM(self.model.output_offset(p))
        return Y - ca.repmat(offset, 1, self.n_steps + 1), F


class LawSensitivityRollout:
    """Reported channels Y (ny, N+1) of a law family on an N-step grid and their derivative with
    respect to the law parameters, by forward sensitivities (one sweep), built once per N.

    ``channels(theta, data, p)`` returns Y and ``Dt`` (n, ny (N+1)) with ``Dt[j, k ny + i] =
    dY[i, k] / dtheta_j``: ``Dt @ vec(W)`` is the gradient of ``sum(W * Y)``.
    """

    def __init__(self, model: Model, n_steps: int, step: ca.Function, outputs: ca.Function):
        self.model, self.n_steps = model, n_steps
        self.n = step.size1_in(4)
        self.accum = step.mapaccum("law_sens_rollout", n_steps, [0], [0])
        self.out_map = outputs.map(n_steps + 1)

    def channels(self, theta: Any, d: ScenarioData, p: np.ndarray) -> tuple[Any, Any]:
        """Reported channels (ny, N+1) and their parameter derivative ``Dt`` (n, ny (N+1))."""
        m = self.model
        xa0 = np.concatenate([d.x0, np.zeros(m.nx * self.n)])
        Xa = ca.horzcat(ca.DM(xa0), self.accum(xa0, d.U0, d.Um, d.U1, theta, p, d.h))
        Y, Q = self.out_map(Xa, d.U, theta, p)
        offset = ca.DM(m.output_offset(p))
        Dt = ca.reshape(Q, self.n, Q.numel() // self.n)
        return Y - ca.repmat(offset, 1, self.n_steps + 1), Dt
