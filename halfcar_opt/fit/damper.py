"""Fitting damper force-velocity laws to bench data (the numerics of ``fit damper``).

Conventions (docs/conventions.md §1): velocity ``v`` [m/s] compression positive, force ``F`` [N],
``F > 0`` for ``v > 0``. Polynomial coefficients are highest power first (numpy.polyval, the
seed's a_1..a_8).

What is here:

* :func:`load_bench` / :func:`bench_from_recording`: velocity/force pairs or bench time series
  (time, displacement, force, optional velocity), columns given or guessed, units converted;
  velocity from displacement by a zero-phase low-pass differentiator (:func:`differentiate`);
  :func:`cycle_peaks` reduces sinusoidal tests to per-half-cycle peak force and velocity.
* memoryless fits: :func:`linear_average` (the seed's average of F/v), :func:`linear_ls`,
  :func:`fit_polynomial` with constraints ``passive`` (F v >= 0), ``monotone`` (dF/dv >= 0) and
  ``split`` (separate compression/rebound polynomials, continuous at v = 0), and
  :func:`cross_validate_order` (K-fold, one-standard-error rule).
* :func:`detect_hysteresis`: is the force a single function of velocity?
* :func:`fit_bouc_wen`: a dynamic (hysteretic) law fitted to the time series;
  :func:`fit_voltage_bouc_wen`: the same with Spencer's voltage dependence (c0, alpha affine in
  the lagged voltage u) when the record has a voltage column (``--voltage COL``).
"""

from __future__ import annotations

import functools
import itertools
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy import optimize, signal

from halfcar_opt.engine import formats
from halfcar_opt.engine.metrics import rms
from halfcar_opt.engine.recording import Recording, check_csv_file, read_recording
from halfcar_opt.errors import UserError
from halfcar_opt.fit.damper_options import (
    CONSTRAINTS,
    DISPLACEMENT_UNITS,
    FORCE_UNITS,
    VELOCITY_UNITS,
)

#: Column names tried, in order and case-insensitively, when a role's column is not given.
GUESSES: dict[str, tuple[str, ...]] = {
    "time": ("t", "time", "time_s"),
    "velocity": ("v", "vel", "velocity", "defl_vel_front", "defl_vel_rear"),
    "force": ("f", "force", "damper_force_front", "damper_force_rear"),
    "displacement": ("d", "x", "disp", "displacement", "defl_front", "defl_rear"),
}

#: ``progress(text, planned)``: a step of the fit begins, announcing ``planned`` more steps (this
#: one included), as :class:`halfcar_opt.engine.progress.Steps` takes them.
Progress = Callable[[str, int], None]
#: Force evaluations a Bouc-Wen refinement takes, announced to the progress bar up front (39 on
#: the MR-damper record of docs/fit_damper.md, plain and passive; others vary, and the bar never
#: passes 100 %).
REFINE_EVALS = 40


def _no_progress(text: str, planned: int = 0) -> None:
    """The default of ``progress``: say nothing."""


#: The seed's linear-from-average skips points with |v| below this share of max |v|.
AVERAGE_MIN_SHARE = 0.1
#: Velocity grid points on which polynomial constraints are imposed.
CONSTRAINT_GRID = 1001
#: Passivity/monotonicity of a written law is checked to this share of its force range.
LAW_CHECK_RTOL = 1e-6
#: Hysteresis is "detected" when the F-v loop area ratio exceeds its noise floor by this much,
LOOP_EXCESS = 0.02
#: or when history terms explain at least this share of the residual
#: variance of the velocity polynomial ...
HYSTERESIS_R2 = 0.10
#: ... and at least this share of the total force variance.
HYSTERESIS_SHARE = 0.01


# ----------------------------------------------------------------------------- input


@dataclass
class BenchData:
    """Damper test data in SI units: velocity [m/s], force [N], optional time series parts."""

    velocity: np.ndarray
    force: np.ndarray
    source: str
    t: np.ndarray | None = None
    displacement: np.ndarray | None = None
    acceleration: np.ndarray | None = None
    notes: list[str] = field(default_factory=list)
    voltage: np.ndarray | None = None  # control voltage [V] (MR damper circuit), when given

    @property
    def is_series(self) -> bool:
        """True when the samples are a uniformly sampled time series."""
        return self.t is not None

    @property
    def velocity_range(self) -> tuple[float, float]:
        """Smallest and largest velocity of the data [m/s]."""
        return float(np.min(self.velocity)), float(np.max(self.velocity))


def _unit(table: dict[str, float], unit: str, what: str) -> float:
    if unit not in table:
        raise UserError(f"--{what}-unit {unit!r}: expected one of {', '.join(table)}")
    return table[unit]


def guess_column(names: Sequence[str], role: str, given: str | None, source: str) -> str | None:
    """The column for ``role`` (time/velocity/force/displacement): ``given`` or a guess."""
    if given is not None:
        if given not in names:
            raise UserError(
                f"{source}: no column {given!r} for the {role}; the file has {list(names)}"
            )
        return given
    lower = {n.lower(): n for n in names}
    for candidate in GUESSES[role]:
        if candidate in lower:
            return lower[candidate]
    return None


def differentiate(x: np.ndarray, fs: float, cutoff: float) -> np.ndarray:
    """dx/dt of a uniformly sampled signal: zero-phase 4th-order Butterworth low-pass at
    ``cutoff`` [Hz] (``sosfiltfilt``), then second-order central differences."""
    if not 0 < cutoff < fs / 2:
        raise UserError(f"--cutoff {cutoff:g} Hz must lie between 0 and fs/2 = {fs / 2:g} Hz")
    sos = signal.butter(4, cutoff, fs=fs, output="sos")
    padlen = min(3 * 2 * sos.shape[0], x.size - 1)
    return np.gradient(signal.sosfiltfilt(sos, x, padlen=padlen), 1.0 / fs)


def bench_from_recording(
    rec: Recording,
    *,
    velocity: str | None = None,
    force: str | None = None,
    displacement: str | None = None,
    velocity_unit: str = "m/s",
    force_unit: str = "N",
    displacement_unit: str = "m",
    differentiate_displacement: bool = False,
    cutoff: float | None = None,
    series: bool = True,
    voltage: str | None = None,
) -> BenchData:
    """Bench data from a recording: columns given or guessed (:data:`GUESSES`), units to SI.

    Velocity is the velocity column, or (when there is none or ``differentiate_displacement``)
    :func:`differentiate` of the displacement; acceleration is the derivative of velocity.
    ``cutoff`` [Hz] defaults to fs/10. ``series=False`` treats rows as velocity/force pairs.
    ``voltage`` names the control-voltage column [V] of an MR damper (never guessed).
    """
    names = list(rec.channels)
    src = rec.source
    f_col = guess_column(names, "force", force, src)
    if f_col is None:
        raise UserError(
            f"{src}: no force column found (tried {GUESSES['force']}); give --force COL"
            f"; the file has {names}"
        )
    v_col = guess_column(names, "velocity", velocity, src)
    d_col = guess_column(names, "displacement", displacement, src)
    vel_scale = _unit(VELOCITY_UNITS, velocity_unit, "velocity")
    frc = rec.channels[f_col] * _unit(FORCE_UNITS, force_unit, "force")
    disp = None
    if d_col is not None:
        disp = rec.channels[d_col] * _unit(DISPLACEMENT_UNITS, displacement_unit, "displacement")
    notes = [*rec.notes, f"force from column {f_col!r} [{force_unit}]"]
    if not series:
        if voltage is not None:
            raise UserError(f"{src}: --voltage needs a time series (a time column or --fs)")
        if v_col is None:
            raise UserError(
                f"{src}: velocity/force pairs need a velocity column (tried "
                f"{GUESSES['velocity']}); give --velocity COL, or --time/--fs for a "
                f"time series; the file has {names}"
            )
        notes.append(f"velocity from column {v_col!r} [{velocity_unit}]; rows are v/F pairs")
        bench = BenchData(rec.channels[v_col] * vel_scale, frc, src, notes=notes)
    else:
        cutoff = rec.fs / 10 if cutoff is None else cutoff
        if v_col is not None and not differentiate_displacement:
            vel = rec.channels[v_col] * vel_scale
            notes.append(f"velocity from column {v_col!r} [{velocity_unit}]")
        elif disp is not None:
            vel = differentiate(disp, rec.fs, cutoff)
            notes.append(
                f"velocity = d/dt of column {d_col!r} [{displacement_unit}] "
                f"(zero-phase Butterworth low-pass {cutoff:g} Hz + central differences)"
            )
        else:
            raise UserError(
                f"{src}: need a velocity column or a displacement column to "
                f"differentiate (give --velocity COL or --displacement COL); the file "
                f"has {names}"
            )
        if disp is None:
            disp = np.concatenate([[0.0], np.cumsum(0.5 * (vel[1:] + vel[:-1]) * rec.dt)])
            notes.append("displacement = trapezoidal integral of velocity (no displacement column)")
        bench = BenchData(
            vel,
            frc,
            src,
            t=rec.t,
            displacement=disp,
            acceleration=differentiate(vel, rec.fs, cutoff),
            notes=notes,
        )
        if voltage is not None:
            bench.voltage = rec.channels[guess_column(names, "voltage", voltage, src)]  # type: ignore[index]
            notes.append(f"voltage from column {voltage!r} [V]")
    vmax = float(np.max(np.abs(bench.velocity)))
    if vmax > 10.0:
        bench.notes.append(f"warning: |v| reaches {vmax:g} m/s; is --velocity-unit right?")
    if vmax == 0.0:
        raise UserError(f"{src}: the velocity is zero everywhere; nothing to fit")
    if np.ptp(bench.velocity) == 0.0:
        raise UserError(
            f"{src}: the velocity is constant ({bench.velocity[0]:g} m/s in every row); "
            "a force-velocity law needs at least two different velocities"
        )
    return bench


def load_bench(
    path: str | Path,
    *,
    time: str | None = None,
    fs: float | None = None,
    rename: dict[str, str] | None = None,
    **options: object,
) -> BenchData:
    """Read bench data (CSV, Parquet, MATLAB or MDF4 by extension, as :func:`read_recording`):
    a time series when it has a time column (``time`` or guessed) or ``fs`` [Hz] is given, else
    velocity/force pairs. ``rename`` maps file column names to new ones first (``--map``);
    ``options`` go to :func:`bench_from_recording`."""
    path = str(path)
    if formats.is_other_format(path):
        if not Path(path).is_file():
            raise UserError(f"{path}: no such file")
        header = [str(c) for c in formats.read_table(path).frame.columns]
    else:
        header = [formats.split_unit(c)[0] for c in check_csv_file(path)]
        if not any(header):
            raise UserError(f"{path}: not a readable CSV file (no header row)")
    rename = dict(rename or {})
    header = [rename.get(c, c) for c in header]
    t_col = guess_column(header, "time", time, path)
    if t_col not in (None, "t"):
        original = next((old for old, new in rename.items() if new == t_col), t_col)
        rename[original] = "t"
    if t_col is not None or fs is not None:
        rec = read_recording(path, fs=fs, rename=rename or None)
        return bench_from_recording(rec, series=True, **options)  # type: ignore[arg-type]
    rec = read_recording(path, fs=1.0, rename=rename or None)
    return bench_from_recording(rec, series=False, **options)  # type: ignore[arg-type]


def _sign_runs(v: np.ndarray) -> list[tuple[int, int]]:
    """Index ranges [i0, i1) of maximal runs of constant sign of ``v`` (zeros join the run)."""
    s = np.sign(v)
    for i in range(1, s.size):  # zeros take the previous sign
        if s[i] == 0:
            s[i] = s[i - 1]
    edges = np.flatnonzero(np.diff(s) != 0) + 1
    bounds = np.concatenate([[0], edges, [s.size]])
    return [(int(a), int(b)) for a, b in itertools.pairwise(bounds)]


def cycle_peaks(bench: BenchData, min_share: float = 0.05) -> BenchData:
    """Per half-cycle peaks of a sinusoidal test: for each run of constant velocity sign
    (first and last, partial, runs dropped; runs whose peak |v| is below ``min_share`` of the
    largest are noise and dropped), the extreme velocity and the extreme force of that sign."""
    if not bench.is_series:
        raise UserError(f"{bench.source}: --cycles needs a time series (a time column or --fs)")
    runs = _sign_runs(bench.velocity)[1:-1]
    if not runs:
        raise UserError(f"{bench.source}: --cycles found no complete half cycle of velocity")
    v_pk, f_pk = [], []
    for a, b in runs:
        seg_v, seg_f = bench.velocity[a:b], bench.force[a:b]
        up = seg_v[0] > 0
        v_pk.append(seg_v.max() if up else seg_v.min())
        f_pk.append(seg_f.max() if up else seg_f.min())
    v_arr, f_arr = np.array(v_pk), np.array(f_pk)
    keep = np.abs(v_arr) >= min_share * np.abs(v_arr).max()
    if keep.sum() < 2:
        raise UserError(f"{bench.source}: --cycles found fewer than two usable half cycles")
    return BenchData(
        v_arr[keep],
        f_arr[keep],
        bench.source,
        notes=[
            *bench.notes,
            f"reduced to {int(keep.sum())} per-half-cycle peaks (peak force against peak velocity)",
        ],
    )


# ----------------------------------------------------------------------------- memoryless fits


def rmse_r2(force: np.ndarray, predicted: np.ndarray) -> tuple[float, float]:
    """Root-mean-square error [N] and coefficient of determination of ``predicted``."""
    resid = force - predicted
    sst = float(np.sum((force - force.mean()) ** 2))
    r2 = 1.0 - float(np.sum(resid**2)) / sst if sst > 0 else math.nan
    return rms(resid), r2


def linear_average(v: np.ndarray, f: np.ndarray) -> float:
    """The seed's damping coefficient [N s/m]: the arithmetic mean of F_i / v_i over the points
    with |v_i| >= :data:`AVERAGE_MIN_SHARE` x max|v| (near-zero velocities make the ratio blow up)."""
    keep = np.abs(v) >= AVERAGE_MIN_SHARE * np.max(np.abs(v))
    return float(np.mean(f[keep] / v[keep]))


def linear_ls(v: np.ndarray, f: np.ndarray) -> float:
    """Least-squares damping coefficient through the origin, sum(F v) / sum(v^2) [N s/m]."""
    return float(np.dot(f, v) / np.dot(v, v))


def _check_points(n: int, order: int, source: str) -> None:
    if order < 0:
        raise UserError(f"--order must be >= 0, got {order}")
    if n < order + 2:
        raise UserError(
            f"{source}: a polynomial of order {order} needs at least {order + 2} points "
            f"(order + 1 coefficients and one to spare), the data have {n}"
        )


def _constraint_rows(u: np.ndarray, order: int, constraint: str) -> np.ndarray:
    """Rows G with G b >= 0 meaning the constraint at the scaled velocities ``u``."""
    vander = np.vander(u, order + 1)
    if constraint == "passive":  # F v >= 0 on the grid, and F(0) = 0 (continuity forces it)
        zero = np.zeros((2, order + 1))
        zero[:, -1] = [1.0, -1.0]
        return np.vstack([np.sign(u)[:, None] * vander, zero])
    powers = np.arange(order, -1, -1)
    deriv = np.zeros_like(vander)
    deriv[:, :-1] = powers[:-1] * np.vander(u, order)
    return deriv


def _lsq_inequality(a: np.ndarray, b: np.ndarray, g: np.ndarray) -> np.ndarray:
    """min ||a x - b|| subject to g x >= 0, exactly: with a = QR and z = R x it is the
    least-distance problem min ||z - Q^T b|| s.t. (g R^-1) z >= 0, solved by NNLS
    (Lawson & Hanson, Solving Least Squares Problems, 1974, ch. 23)."""
    q, r = np.linalg.qr(a)
    c = q.T @ b
    e = np.linalg.solve(r.T, g.T).T  # g R^-1
    rhs = -e @ c  # constraints on y = z - c:  e y >= rhs
    n = c.size
    lhs = np.vstack([e.T, rhs[None, :]])
    target = np.zeros(n + 1)
    target[-1] = 1.0
    u, _ = optimize.nnls(lhs, target, maxiter=50 * lhs.shape[1])
    resid = lhs @ u - target
    if abs(resid[-1]) < 1e-12:
        raise UserError("the constrained polynomial fit is infeasible on the velocity grid")
    y = -resid[:n] / resid[-1]
    return np.linalg.solve(r, c + y)


def fit_polynomial(
    v: np.ndarray, f: np.ndarray, order: int, constraint: str = "none", source: str = "data"
) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """Least-squares polynomial F(v) of ``order``; coefficients highest power first [N, m/s].

    ``constraint``: ``none``; ``passive`` (F v >= 0, hence F(0) = 0) or ``monotone``
    (dF/dv >= 0), imposed on :data:`CONSTRAINT_GRID` points spanning the data's velocity range
    (0 included); ``split`` returns
    ``(compression, rebound)`` coefficients for v >= 0 and v < 0 sharing F(0).
    """
    if constraint not in CONSTRAINTS:
        raise UserError(f"--constraint {constraint!r}: expected one of {', '.join(CONSTRAINTS)}")
    _check_points(v.size, order, source)
    vs = float(np.max(np.abs(v)))
    fs_ = float(np.std(f)) or 1.0
    u, y = v / vs, f / fs_
    unscale = fs_ / vs ** np.arange(order, -1, -1)
    if constraint == "split":
        pos = u >= 0
        if min(pos.sum(), (~pos).sum()) < order + 1:
            raise UserError(
                f"{source}: --constraint split with order {order} needs at least "
                f"{order + 1} points of each sign of velocity"
            )
        vander = np.vander(u, order + 1)
        a = np.zeros((u.size, 2 * order + 1))
        a[pos, :order] = vander[pos, :-1]
        a[~pos, order : 2 * order] = vander[~pos, :-1]
        a[:, -1] = 1.0
        x = np.linalg.lstsq(a, y, rcond=None)[0]
        comp = np.append(x[:order], x[-1]) * unscale
        reb = np.append(x[order : 2 * order], x[-1]) * unscale
        return comp, reb
    a = np.vander(u, order + 1)
    if constraint == "none":
        return np.linalg.lstsq(a, y, rcond=None)[0] * unscale
    grid = np.union1d(np.linspace(u.min(), u.max(), CONSTRAINT_GRID), [0.0])
    return _lsq_inequality(a, y, _constraint_rows(grid, order, constraint)) * unscale


def split_force(comp: np.ndarray, reb: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Force [N] of a split law: ``comp`` polynomial for v >= 0, ``reb`` for v < 0."""
    return np.where(v >= 0, np.polyval(comp, v), np.polyval(reb, v))


@dataclass
class OrderChoice:
    """Cross-validated polynomial order: mean and standard error of fold RMSE per order [N]."""

    order: int
    orders: list[int]
    cv_rmse: list[float]
    cv_se: list[float]
    folds: int
    scheme: str


def cross_validate_order(
    bench: BenchData, max_order: int = 15, folds: int = 5, seed: int = 0
) -> OrderChoice:
    """Choose the polynomial order by K-fold cross-validation and the one-standard-error rule:
    the smallest order whose CV RMSE is within one standard error of the best. Time series use
    contiguous blocks (neighbouring samples are correlated), pairs a seeded shuffle."""
    v, f = bench.velocity, bench.force
    n = v.size
    if n < 2 * folds:
        raise UserError(
            f"{bench.source}: --order auto needs at least {2 * folds} points, the data have {n}"
        )
    if bench.is_series:
        fold_of = np.arange(n) * folds // n
        scheme = "contiguous blocks"
    else:
        fold_of = np.random.default_rng(seed).permutation(n) % folds
        scheme = "shuffled (seed 0)"
    n_train = n - int(np.bincount(fold_of).max())
    top = min(max_order, n_train - 2)
    if top < 1:
        raise UserError(f"{bench.source}: too few points ({n}) to cross-validate an order")
    orders = list(range(1, top + 1))
    means, ses = [], []
    for order in orders:
        errs = []
        for k in range(folds):
            test = fold_of == k
            coef = fit_polynomial(v[~test], f[~test], order)
            errs.append(rms(f[test] - np.polyval(coef, v[test])))
        means.append(float(np.mean(errs)))
        ses.append(float(np.std(errs, ddof=1) / np.sqrt(folds)))
    best = int(np.argmin(means))
    chosen = next(o for o, m in zip(orders, means, strict=True) if m <= means[best] + ses[best])
    return OrderChoice(chosen, orders, means, ses, folds, scheme)


# ----------------------------------------------------------------------------- hysteresis


@dataclass
class HysteresisCheck:
    """Is the force a single function of velocity? The evidence, in numbers."""

    detected: bool | None
    reason: str
    loop_area_ratio: float = math.nan
    loop_area_ratio_null: float = math.nan
    residual_r2_history: float = math.nan
    history_share_of_variance: float = math.nan
    residual_corr_displacement: float = math.nan
    residual_corr_acceleration: float = math.nan
    cycles: int = 0

    def to_dict(self) -> dict[str, object]:
        """JSON-ready evidence (NaN as None)."""
        out: dict[str, object] = {}
        for key, value in self.__dict__.items():
            out[key] = None if isinstance(value, float) and math.isnan(value) else value
        return out


def loop_area_ratio(v: np.ndarray, f: np.ndarray) -> tuple[float, int]:
    """Sum over velocity cycles (upward zero crossing to the next) of |closed integral F dv|,
    divided by the sum of each cycle's box (force range x velocity range). 0 for any F(v)
    single-valued in v; pi/4 for an ellipse (F a pure spring force). Returns (ratio, cycles)."""
    up = np.flatnonzero((v[:-1] < 0) & (v[1:] >= 0)) + 1
    if up.size < 2:
        return math.nan, 0
    seg_v, seg_f = v[up[0] : up[-1] + 1], f[up[0] : up[-1] + 1]
    starts = up[:-1] - up[0]
    pieces = 0.5 * (seg_f[1:] + seg_f[:-1]) * np.diff(seg_v)
    area = np.abs(np.add.reduceat(pieces, starts))
    ends = np.append(starts[1:], seg_v.size - 1)  # each cycle includes its closing sample
    box = np.array(
        [
            np.ptp(seg_f[a : b + 1]) * np.ptp(seg_v[a : b + 1])
            for a, b in zip(starts, ends, strict=True)
        ]
    )
    total = float(box.sum())
    return (float(area.sum()) / total if total > 0 else math.nan), int(up.size - 1)


def _history_features(bench: BenchData, coefficients: np.ndarray) -> np.ndarray:
    """Regressors a memory would leave in the residual of a velocity law: displacement,
    acceleration x slope of the law (a lag), displacement since the last velocity reversal,
    and the sign of acceleration (loading vs unloading branch)."""
    assert bench.displacement is not None and bench.acceleration is not None
    x = bench.displacement - bench.displacement.mean()
    acc = bench.acceleration
    since = np.empty_like(x)
    for a, b in _sign_runs(bench.velocity):
        since[a:b] = x[a:b] - x[a]
    slope = np.polyval(np.polyder(coefficients), bench.velocity)
    return np.column_stack([np.ones_like(x), x, acc * slope, since, np.sign(acc)])


def detect_hysteresis(bench: BenchData, order: int, permutations: int = 20) -> HysteresisCheck:
    """Test whether the force depends on more than the current velocity.

    Primary evidence: the F-v loop area ratio (:func:`loop_area_ratio`) against its noise
    floor, the largest ratio of ``permutations`` surrogates "polynomial of ``order`` + randomly
    permuted residual" (memoryless by construction, same noise). Detected when the measured ratio
    exceeds that floor by :data:`LOOP_EXCESS` or more. Supporting evidence: the R^2 of the
    polynomial's residual regressed on history terms (:func:`_history_features`) and its share
    of the force variance; detected also when R^2 >= :data:`HYSTERESIS_R2` and the share >=
    :data:`HYSTERESIS_SHARE`.
    """
    if not bench.is_series:
        return HysteresisCheck(None, "not testable: the data are v/F pairs, not a time series")
    assert bench.displacement is not None and bench.acceleration is not None
    v = bench.velocity
    coefficients = fit_polynomial(v, bench.force, order, source=bench.source)
    fitted_poly = np.polyval(coefficients, v)
    resid = bench.force - fitted_poly
    feats = _history_features(bench, coefficients)
    fitted = feats @ np.linalg.lstsq(feats, resid, rcond=None)[0]
    sst = float(np.sum((resid - resid.mean()) ** 2))
    r2_hist = 1.0 - float(np.sum((resid - fitted) ** 2)) / sst if sst > 0 else 0.0
    share = r2_hist * float(np.var(resid) / np.var(bench.force))
    ratio, cycles = loop_area_ratio(v, bench.force)
    rng = np.random.default_rng(0)
    null = max(
        loop_area_ratio(v, fitted_poly + rng.permutation(resid))[0] for _ in range(permutations)
    )
    by_loop = bool(ratio >= null + LOOP_EXCESS)
    by_resid = bool(r2_hist >= HYSTERESIS_R2 and share >= HYSTERESIS_SHARE)
    detected = by_loop or by_resid
    verdict = (
        "hysteresis: the force is not a single function of velocity"
        if detected
        else "no hysteresis found: the force behaves as a single function of velocity"
    )
    x = feats[:, 1]
    return HysteresisCheck(
        detected=detected,
        reason=(
            f"{verdict} (F-v loop area ratio {ratio:.3f} over {cycles} cycles against a "
            f"noise floor of {null:.3f}; history terms explain {100 * r2_hist:.1f}% of the "
            f"order-{order} polynomial's residual, {100 * share:.1f}% of the force variance)"
        ),
        loop_area_ratio=ratio,
        loop_area_ratio_null=float(null),
        residual_r2_history=r2_hist,
        history_share_of_variance=share,
        residual_corr_displacement=correlation(resid, x),
        residual_corr_acceleration=correlation(resid, bench.acceleration),
        cycles=cycles,
    )


def correlation(a: np.ndarray, b: np.ndarray) -> float:
    """Pearson correlation of two signals; 0 when either is constant or not finite (no NaN)."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b))):
        return 0.0
    da, db = a - a.mean(), b - b.mean()
    den = float(np.sqrt((da @ da) * (db @ db)))
    return float(da @ db / den) if den > 0 and np.isfinite(den) else 0.0


# ----------------------------------------------------------------------------- Bouc-Wen


@dataclass
class BoucWen:
    """Bouc-Wen damper (Spencer et al. 1997, Ikhouane-Rodellar normalised form):

        F = c0 v + k0 x + alpha w + f0,
        dw/dt = rho (v - sigma |v| |w|^(n-1) w + (sigma - 1) v |w|^n),   w(0) = 0,

    ``c0`` [N s/m], ``k0`` [N/m], ``alpha`` [N], ``f0`` [N], ``rho`` [1/m], ``sigma`` [-],
    ``n`` [-]; ``x`` [m] is the displacement about its mean. The classic form
    dz/dt = A v - beta |v| |z|^(n-1) z - gamma v |z|^n with A = 1 has z = w / rho,
    beta = sigma rho^n, gamma = (1 - sigma) rho^n and alpha_classic = alpha rho.
    """

    c0: float
    k0: float
    alpha: float
    f0: float
    rho: float
    sigma: float
    n: float = 2.0  # fixed: the exact state update of simulate_w is for n = 2

    def classic(self) -> dict[str, float]:
        """The parameters of the classic form (A = 1)."""
        return {
            "A": 1.0,
            "beta": self.sigma * self.rho**self.n,
            "gamma": (1 - self.sigma) * self.rho**self.n,
            "alpha_z": self.alpha * self.rho,
        }

    def parameters(self) -> dict[str, float]:
        """The fitted parameters by name (SI)."""
        return {
            k: float(getattr(self, k)) for k in ("c0", "k0", "alpha", "f0", "rho", "sigma", "n")
        }

    def force(self, bench: BenchData) -> np.ndarray:
        """Predicted force [N] along the time series of ``bench`` (w starts at 0)."""
        w = simulate_w(bench, self.rho, self.sigma)
        x = _require_series(bench)
        x = x - x.mean()
        return self.c0 * bench.velocity + self.k0 * x + self.alpha * w + self.f0


@functools.lru_cache(maxsize=8)
def _w_integrator(samples: int) -> Callable[..., object]:
    """The normalised Bouc-Wen state (n = 2) over ``samples`` displacement steps dx, updated
    exactly for a motion of one direction within each step (CasADi, map-accumulated, built once per
    record length). The law is rate-independent, dw/dx = rho g(w), and with u = sign(dx) w,
    D = rho |dx|: du/dD = 1 - u^2 for u >= 0 (u = tanh), 1 + q^2 u^2 for u < 0 (u = tan / q,
    q = sqrt(2 sigma - 1)), so no step size limits stability."""
    import casadi as ca

    w = ca.SX.sym("w")
    dx = ca.SX.sym("dx")
    p = ca.SX.sym("p", 2)  # rho [1/m], sigma [-] (>= 1/2)
    rho, sigma = p[0], p[1]
    sgn = ca.sign(dx)
    u0 = sgn * w
    big_d = rho * ca.fabs(dx)
    q = ca.fmax(ca.sqrt(ca.fmax(2 * sigma - 1, 0)), 1e-6)
    th = ca.tanh(big_d)
    rising = (u0 + th) / (1 + u0 * th)  # tanh(atanh(u0) + D), u0 >= 0
    d_zero = ca.atan(-q * u0) / q  # D that brings a negative u0 back to 0
    tq = ca.tan(q * ca.fmin(big_d, d_zero))
    recovering = (q * u0 + tq) / (1 - q * u0 * tq) / q
    crossed = ca.tanh(big_d - d_zero)
    u1 = ca.if_else(u0 >= 0, rising, ca.if_else(big_d < d_zero, recovering, crossed))
    step = ca.Function("bouc_wen_step", [w, dx, p], [ca.if_else(dx == 0, w, sgn * u1)])
    return step.mapaccum("bouc_wen", samples)


def _require_series(bench: BenchData) -> np.ndarray:
    if bench.displacement is None or bench.t is None:
        raise UserError(f"{bench.source}: a dynamic law needs a time series")
    return bench.displacement


def simulate_w(bench: BenchData, rho: float, sigma: float) -> np.ndarray:
    """The Bouc-Wen state w(t) [-] (n = 2) driven by the bench velocity, w = 0 at the first
    sample; each step moves by the trapezoidal displacement increment dx = (v_k + v_k+1) dt / 2."""
    _require_series(bench)
    assert bench.t is not None
    dt = float((bench.t[-1] - bench.t[0]) / (bench.t.size - 1))
    dx = 0.5 * (bench.velocity[None, :-1] + bench.velocity[None, 1:]) * dt
    out = np.asarray(_w_integrator(bench.velocity.size - 1)(0.0, dx, [rho, sigma]))
    return np.concatenate([[0.0], out.ravel()])


def _bouc_wen_linear(
    bench: BenchData, w: np.ndarray, passive: bool = False
) -> tuple[np.ndarray, np.ndarray]:
    """(c0, k0, alpha, f0) by linear least squares for the state ``w``, with ``c0, k0 >= 0`` when
    ``passive``; and the force residual [N]."""
    x = _require_series(bench)
    design = np.column_stack([bench.velocity, x - x.mean(), w, np.ones_like(w)])
    if passive:
        norm = np.maximum(np.linalg.norm(design, axis=0), 1e-300)
        sol = optimize.lsq_linear(
            design / norm, bench.force, bounds=([0.0, 0.0, -np.inf, -np.inf], np.inf)
        )
        coef = sol.x / norm
    else:
        coef = np.linalg.lstsq(design, bench.force, rcond=None)[0]
    return coef, bench.force - design @ coef


def non_physical(bw: BoucWen) -> list[str]:
    """The passive-damper terms of a Bouc-Wen law that are negative, in words (empty: none)."""
    return [
        f"{what} {name} = {value:.5g} {unit} < 0"
        for name, value, what, unit in (
            ("c0", bw.c0, "viscous damping", "N s/m"),
            ("k0", bw.k0, "stiffness", "N/m"),
        )
        if value < 0
    ]


def _counted(
    resid: Callable[[np.ndarray], np.ndarray], text: str, planned: int, progress: Progress
) -> Callable[[np.ndarray], np.ndarray]:
    """``resid`` telling ``progress`` of each evaluation (the first one announces ``planned``)."""
    calls = [0]

    def run(theta: np.ndarray) -> np.ndarray:
        calls[0] += 1
        progress(f"{text}, run {calls[0]}", planned if calls[0] == 1 else 0)
        return resid(theta)

    return run


def fit_bouc_wen(
    bench: BenchData, passive: bool = False, progress: Progress = _no_progress
) -> BoucWen:
    """Fit :class:`BoucWen` to a time series by variable projection: for each (rho, sigma) the
    state w is simulated and (c0, k0, alpha, f0) follow by linear least squares (``passive``:
    bounded to c0, k0 >= 0); (log rho, sigma in [0.5, 20]) are searched on a grid scaled by the
    displacement RMS, then refined by ``scipy.optimize.least_squares``."""
    x = _require_series(bench)
    x_rms = float(np.std(x)) or float(np.max(np.abs(x))) or 1.0
    grid = [
        (math.log(s / x_rms), sig) for s in (0.3, 1.0, 3.0, 10.0, 30.0) for sig in (0.5, 1.0, 2.0)
    ]

    def w_resid(theta: np.ndarray) -> np.ndarray:
        return _bouc_wen_linear(bench, simulate_w(bench, math.exp(theta[0]), theta[1]), passive)[1]

    what = "Bouc-Wen (passive)" if passive else "Bouc-Wen"
    resid = _counted(w_resid, what, len(grid) + REFINE_EVALS, progress)
    start = min(grid, key=lambda th: float(np.sum(resid(np.array(th)) ** 2)))
    sol = optimize.least_squares(
        resid,
        np.array(start),
        bounds=([-np.inf, 0.5], [np.inf, 20.0]),
        x_scale=[1.0, 0.5],
        diff_step=1e-4,
        max_nfev=40,
    )
    rho, sigma = math.exp(sol.x[0]), float(sol.x[1])
    coef, _ = _bouc_wen_linear(bench, simulate_w(bench, rho, sigma), passive)
    return BoucWen(
        c0=float(coef[0]),
        k0=float(coef[1]),
        alpha=float(coef[2]),
        f0=float(coef[3]),
        rho=rho,
        sigma=sigma,
    )


def effective_voltage(bench: BenchData, eta: float) -> np.ndarray:
    """The current driver's lagged voltage u(t) [V], u' = -eta (u - Y), u = 0 at the first sample,
    with Y [V] linearly interpolated between samples (the step is exact for that, so it equals what
    an ODE solver gives on the same interpolated input); ``eta`` [1/s]."""
    if bench.voltage is None or bench.t is None:
        raise UserError(
            f"{bench.source}: the voltage-dependent law needs --voltage COL and a time series"
        )
    y = bench.voltage
    h = float((bench.t[-1] - bench.t[0]) / (bench.t.size - 1))
    a = math.exp(-eta * h)
    b = (1.0 - a) / (eta * h)  # u_k+1 = a u_k + (1 - b) Y_k+1 + (b - a) Y_k
    out = np.zeros_like(y, dtype=float)
    out[1:] = signal.lfilter([1.0], [1.0, -a], (1.0 - b) * y[1:] + (b - a) * y[:-1])
    return out


@dataclass
class VoltageBoucWen:
    """Voltage-dependent Bouc-Wen MR damper (Spencer et al. 1997, without the series dashpot c1):
    the :class:`BoucWen` law with c0 and alpha affine in the lagged voltage u [V],

        F = (c0 + c0_u u) v + k0 x + (alpha + alpha_u u) w + f0,   u' = -eta (u - Y),

    w as in :class:`BoucWen` (n = 2), u(0) = w(0) = 0; ``c0_u`` [N s/(m V)], ``alpha_u`` [N/V],
    ``eta`` [1/s], the others as in :class:`BoucWen`."""

    c0: float
    c0_u: float
    k0: float
    alpha: float
    alpha_u: float
    f0: float
    rho: float
    sigma: float
    eta: float
    n: float = 2.0

    def classic(self) -> dict[str, float]:
        """The classic-form parameters of the voltage-free part (see :meth:`BoucWen.classic`)."""
        return BoucWen(self.c0, self.k0, self.alpha, self.f0, self.rho, self.sigma).classic()

    def parameters(self) -> dict[str, float]:
        """The fitted parameters by name (SI, volts)."""
        return {
            k: float(getattr(self, k))
            for k in ("c0", "c0_u", "k0", "alpha", "alpha_u", "f0", "rho", "sigma", "eta", "n")
        }

    def force(self, bench: BenchData) -> np.ndarray:
        """Predicted force [N] along the time series of ``bench`` (its voltage drives u)."""
        coef = np.array([self.c0, self.c0_u, self.k0, self.alpha, self.alpha_u, self.f0])
        return (
            _voltage_design(
                bench, simulate_w(bench, self.rho, self.sigma), effective_voltage(bench, self.eta)
            )
            @ coef
        )


def _voltage_design(bench: BenchData, w: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Columns multiplying (c0, c0_u, k0, alpha, alpha_u, f0)."""
    x = _require_series(bench)
    return np.column_stack(
        [bench.velocity, u * bench.velocity, x - x.mean(), w, u * w, np.ones_like(w)]
    )


def fit_voltage_bouc_wen(
    bench: BenchData, start: BoucWen, progress: Progress = _no_progress
) -> VoltageBoucWen:
    """Fit :class:`VoltageBoucWen` by variable projection over (log rho, sigma, log eta): the linear
    coefficients by least squares, eta started on a grid (20, 100, 500 /s) at the voltage-free
    fit's (rho, sigma) ``start``, then all three refined by ``scipy.optimize.least_squares``."""

    def v_resid(theta: np.ndarray) -> np.ndarray:
        design = _voltage_design(
            bench,
            simulate_w(bench, math.exp(theta[0]), theta[1]),
            effective_voltage(bench, math.exp(theta[2])),
        )
        return bench.force - design @ np.linalg.lstsq(design, bench.force, rcond=None)[0]

    grid = [
        np.array([math.log(start.rho), start.sigma, math.log(eta)]) for eta in (20.0, 100.0, 500.0)
    ]
    resid = _counted(v_resid, "voltage Bouc-Wen", len(grid) + 2 * REFINE_EVALS, progress)
    theta0 = min(grid, key=lambda th: float(np.sum(resid(th) ** 2)))
    sol = optimize.least_squares(
        resid,
        theta0,
        bounds=([-np.inf, 0.5, 0.0], [np.inf, 20.0, 12.0]),
        x_scale=[1.0, 0.5, 1.0],
        diff_step=1e-4,
        max_nfev=40,
    )
    rho, sigma, eta = math.exp(sol.x[0]), float(sol.x[1]), math.exp(sol.x[2])
    design = _voltage_design(bench, simulate_w(bench, rho, sigma), effective_voltage(bench, eta))
    c = np.linalg.lstsq(design, bench.force, rcond=None)[0]
    return VoltageBoucWen(
        c0=float(c[0]),
        c0_u=float(c[1]),
        k0=float(c[2]),
        alpha=float(c[3]),
        alpha_u=float(c[4]),
        f0=float(c[5]),
        rho=rho,
        sigma=sigma,
        eta=eta,
    )


# ----------------------------------------------------------------------------- the whole fit


@dataclass
class ModelFit:
    """One fitted model with its scores on the fitting data."""

    name: str
    kind: str  # "linear" | "polynomial" | "split" | "bouc_wen" | "bouc_wen_voltage"
    rmse: float
    r2: float
    velocity_range: tuple[float, float]
    parameters: dict[str, float | list[float]]
    law: object = None  # a memoryless halfcar_opt.engine.dampers.DamperLaw, None for a dynamic law
    dynamic: BoucWen | VoltageBoucWen | None = None

    def predict(self, bench: BenchData) -> np.ndarray:
        """Predicted force [N] on ``bench``: a memoryless law with its range rule (as simulate
        uses it), a dynamic law along the time series."""
        if self.dynamic is not None:
            return self.dynamic.force(bench)
        return np.asarray(self.law.force(bench.velocity))  # type: ignore[attr-defined]

    def score(self, bench: BenchData) -> tuple[float, float]:
        """(RMSE [N], R^2) of the model on ``bench``."""
        return rmse_r2(bench.force, self.predict(bench))

    def to_dict(self) -> dict[str, object]:
        """JSON-ready summary; polynomials carry ``coefficients`` (highest power first)."""
        out: dict[str, object] = {
            "name": self.name,
            "kind": self.kind,
            "rmse": self.rmse,
            "r2": self.r2,
            "velocity_range": list(self.velocity_range),
        }
        out.update(self.parameters)
        if self.dynamic is not None:
            out["classic_parameters"] = self.dynamic.classic()
        return out


@dataclass
class DamperFit:
    """Everything ``fit damper`` found: the models, the order choice, the hysteresis check."""

    source: str
    n_points: int
    notes: list[str]
    force_offset: float
    models: list[ModelFit]
    primary: ModelFit
    hysteresis: HysteresisCheck
    order_choice: OrderChoice | None = None
    validation: dict[str, dict[str, float]] = field(default_factory=dict)
    validation_source: str = ""


def _memoryless(
    name: str,
    kind: str,
    law: object,
    fit_data: BenchData,
    parameters: dict[str, float | list[float]],
) -> ModelFit:
    predicted = np.asarray(law.force(fit_data.velocity))  # type: ignore[attr-defined]
    rmse, r2 = rmse_r2(fit_data.force, predicted)
    return ModelFit(name, kind, rmse, r2, fit_data.velocity_range, parameters, law=law)


def fit_damper(
    fit_data: BenchData,
    *,
    order: int | None = 7,
    constraint: str = "none",
    series: BenchData | None = None,
    bouc_wen: bool = True,
    progress: Progress = _no_progress,
) -> DamperFit:
    """Fit every model to ``fit_data``; ``order=None`` chooses it by cross-validation. The
    hysteresis check and the dynamic law use ``series`` (default ``fit_data`` when it is a time
    series; with ``--cycles`` it is the unreduced record).  ``progress`` hears of each step (the
    Bouc-Wen fits: each run of the hysteresis state)."""
    from halfcar_opt.engine.dampers import LinearDamper, PolynomialDamper, TableDamper

    series = series if series is not None else (fit_data if fit_data.is_series else None)
    progress("memoryless laws", 2)
    v, f, src = fit_data.velocity, fit_data.force, fit_data.source
    choice = cross_validate_order(fit_data) if order is None else None
    order = choice.order if choice is not None else order
    assert order is not None
    _check_points(v.size, order, src)
    lo, hi = fit_data.velocity_range
    desc = f"fitted to {Path(src).name} ({v.size} points, v in [{lo:.4g}, {hi:.4g}] m/s)"
    models: list[ModelFit] = []
    c_avg = linear_average(v, f)
    models.append(
        _memoryless(
            "linear_average",
            "linear",
            LinearDamper(c_avg, name="linear_average", description=desc),
            fit_data,
            {"c": c_avg},
        )
    )
    c_ls = linear_ls(v, f)
    models.append(
        _memoryless(
            "linear_ls",
            "linear",
            LinearDamper(c_ls, name="linear_ls", description=desc),
            fit_data,
            {"c": c_ls},
        )
    )
    coef = fit_polynomial(v, f, order, source=src)
    poly_name = f"polynomial_{order}"
    models.append(
        _memoryless(
            poly_name,
            "polynomial",
            PolynomialDamper(
                tuple(coef), name=poly_name, description=desc, velocity_range=(lo, hi)
            ),
            fit_data,
            {"order": order, "coefficients": [float(c) for c in coef]},
        )
    )
    if constraint == "split":
        comp, reb = fit_polynomial(v, f, order, "split", source=src)
        grid = np.linspace(lo, hi, 201)
        name = f"polynomial_{order}_split"
        law = TableDamper(
            tuple(grid),
            tuple(split_force(comp, reb, grid)),
            name=name,
            description=desc + "; compression (v >= 0) and rebound polynomials",
        )
        models.append(
            _memoryless(
                name,
                "split",
                law,
                fit_data,
                {
                    "order": order,
                    "compression_coefficients": [float(c) for c in comp],
                    "rebound_coefficients": [float(c) for c in reb],
                },
            )
        )
    elif constraint != "none":
        ccoef = fit_polynomial(v, f, order, constraint, source=src)
        name = f"polynomial_{order}_{constraint}"
        models.append(
            _memoryless(
                name,
                "polynomial",
                PolynomialDamper(
                    tuple(ccoef),
                    name=name,
                    description=f"{desc}; {constraint}",
                    velocity_range=(lo, hi),
                ),
                fit_data,
                {"order": order, "coefficients": [float(c) for c in ccoef]},
            )
        )
    primary = models[-1]
    notes = list(fit_data.notes) + _law_warnings(primary)
    progress("hysteresis check", 0)
    if series is not None:
        hyst = detect_hysteresis(series, order)
    else:
        hyst = HysteresisCheck(None, "not testable: the data are v/F pairs, not a time series")
    if hyst.detected and bouc_wen and series is not None:
        bw = fit_bouc_wen(series, progress=progress)
        rmse, r2 = rmse_r2(series.force, bw.force(series))
        models.append(
            ModelFit(
                "bouc_wen", "bouc_wen", rmse, r2, series.velocity_range, bw.parameters(), dynamic=bw
            )
        )
        bad = non_physical(bw)
        if bad:  # not a passive damper: offer the constrained law next to it
            bwp = fit_bouc_wen(series, passive=True, progress=progress)
            rmse_p, r2_p = rmse_r2(series.force, bwp.force(series))
            models.append(
                ModelFit(
                    "bouc_wen_passive",
                    "bouc_wen",
                    rmse_p,
                    r2_p,
                    series.velocity_range,
                    bwp.parameters(),
                    dynamic=bwp,
                )
            )
            notes.append(
                f"warning: bouc_wen is not physical for a passive damper ({'; '.join(bad)}); "
                f"bouc_wen_passive (c0, k0 >= 0) is fitted too: RMSE {rmse_p:.4g} N vs "
                f"{rmse:.4g} N unconstrained"
            )
        if series.voltage is not None:
            mr = fit_voltage_bouc_wen(series, bw, progress)
            rmse_v, r2_v = rmse_r2(series.force, mr.force(series))
            mr_params: dict[str, float | list[float]] = dict(mr.parameters())
            models.append(
                ModelFit(
                    "bouc_wen_voltage",
                    "bouc_wen_voltage",
                    rmse_v,
                    r2_v,
                    series.velocity_range,
                    mr_params,
                    dynamic=mr,
                )
            )
    return DamperFit(src, int(v.size), notes, force_offset(v, f), models, primary, hyst, choice)


def _law_warnings(model: ModelFit) -> list[str]:
    """Warnings when the law to be written is not passive or not monotone in its range."""
    lo, hi = model.velocity_range
    grid = np.linspace(lo, hi, 2001)
    force = np.asarray(model.law.force(grid))  # type: ignore[attr-defined]
    tol = LAW_CHECK_RTOL * float(np.ptp(force))
    out = []
    power = force * grid
    if np.any(power < -tol * max(abs(lo), abs(hi))):
        bad = grid[power < -tol * max(abs(lo), abs(hi))]
        out.append(
            f"warning: {model.name} is not passive (F v < 0) for v in "
            f"[{bad.min():.3g}, {bad.max():.3g}] m/s; --constraint passive avoids it"
        )
    slope = np.diff(force)
    if np.any(slope < -tol):
        bad = grid[1:][slope < -tol]
        out.append(
            f"warning: {model.name} decreases (dF/dv < 0) for some v in "
            f"[{bad.min():.3g}, {bad.max():.3g}] m/s ({100 * np.mean(slope < -tol):.0f}% of "
            f"the range); --constraint monotone avoids it"
        )
    return out


def force_offset(v: np.ndarray, f: np.ndarray) -> float:
    """Intercept f0 [N] of the least-squares line F = c v + f0: the force at rest."""
    vc = v - v.mean()
    slope = float(np.dot(vc, f - f.mean()) / np.dot(vc, vc))
    return float(np.mean(f) - slope * np.mean(v))


def validate(result: DamperFit, bench: BenchData) -> None:
    """Score every model of ``result`` on a second record ``bench`` (cross-record validation):
    RMSE [N] and R^2 over all samples (memoryless laws extended by their range rule), the share
    of samples outside the fitted velocity range and the RMSE [N] inside it."""
    result.validation_source = bench.source
    for model in result.models:
        if model.dynamic is not None and not bench.is_series:
            continue
        if isinstance(model.dynamic, VoltageBoucWen) and bench.voltage is None:
            continue
        predicted = model.predict(bench)
        rmse, r2 = rmse_r2(bench.force, predicted)
        lo, hi = model.velocity_range
        inside = (bench.velocity >= lo) & (bench.velocity <= hi)
        rmse_in = rms((bench.force - predicted)[inside]) if inside.any() else math.nan
        result.validation[model.name] = {
            "rmse": rmse,
            "r2": r2,
            "share_outside_range": float(1 - inside.mean()),
            "rmse_inside_range": rmse_in,
        }
