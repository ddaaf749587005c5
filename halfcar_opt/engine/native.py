"""Compiled rollouts from the derived C: many runs, road and output channels in one C call.

The kernel is one C translation unit made of the model's derived C (``generated/<model>/<model>.c``,
the derive pipeline's C backend, never re-typed; its functions made ``static inline`` so that
the steps inline them), the damper laws of :mod:`halfcar_opt.engine.damper_c`, an explicit
Runge-Kutta step (:data:`RK4`, the classical method with inputs at the step start, midpoint and
end as :func:`~.integrators.rk4_step`, or :data:`DP5`, the Dormand-Prince 5th-order formula at
a fixed step), the road evaluated in C and a loop over runs.  For each run and step the kernel
evaluates the road at the stage times (Gaussian bump exactly; a sum of sinusoids on a uniform
grid by rotating each term's sin/cos from step to step, re-anchored with ``sin``/``cos`` every
``ANCHOR`` steps, the stage values as fixed rotations of the step start's), takes the step, and
at every output time stores the state, inputs, port forces and rates and the reported channels
as soon as the state is known (the road and the outputs overlap with the steps' dependency
chain).  Python calls it once through ``ctypes`` with preallocated NumPy arrays; a batch of runs
(speeds, parameter sets, initial states) is one call.  In its metrics mode (:meth:`NativeRollout.sums`)
the kernel keeps no time series: every output is reduced as it is computed into per-run sums
(sum of squares, max, min per channel, sum of F v per port) from which RMS, peak and mean
power follow (:class:`RunSums`), and channels may be weighted (ISO 2631 Wk) on the way; a
study's runs cost the steps alone.  Each mode is a library of its own (compiled on first use):
with both entry points in one translation unit gcc inlined the steps less (7 % slower).  Other excitations (a measured road, a
recording) are sampled in NumPy at the stage times and handed to the same kernel.

Compiled libraries are cached across processes in ``<cache>/compiled`` (``$HALFCAR_OPT_CACHE`` or
``~/.cache/halfcar_opt``), named by the SHA-256 of the kernel source (which holds the model's
derived C, the spec hash, the laws and the method), the compiler, its flags and
:data:`GENERATOR_VERSION`; each process compiles to its own temporary name and renames
atomically, so concurrent processes never see a partial library.
"""

from __future__ import annotations

import ctypes
import hashlib
import math
import os
import shutil
import subprocess
import threading
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

from halfcar_opt.engine.excitation import Excitation, RoadExcitation, wheelbase
from halfcar_opt.engine.roads import BumpRoad, HarmonicRoad
from halfcar_opt.engine.system import ClosedLoop
from halfcar_opt.outputs import cache_dir

T = TypeVar("T")

#: Bump this when the kernel's C changes meaning: it is part of every compiled library's name.
GENERATOR_VERSION = 5
#: Compiler flags of the engine's kernels (no -ffast-math: IEEE arithmetic, results reproducible).
CFLAGS = ("-std=c99", "-O3", "-fPIC", "-shared")
#: Points between exact sin/cos evaluations of a sinusoid (the recurrence in between).
ANCHOR = 32
#: Road kinds understood by the kernel (0: inputs sampled in NumPy and passed in).
ROAD_TABLE, ROAD_HARMONIC, ROAD_BUMP = 0, 1, 2
#: Parameter sets whose offsets a rollout remembers.
OFFSET_MEMO = 4096

_KERNEL = r"""
/* Engine kernel for '@NAME@' (generator version @VERSION@): derived model C, damper laws, road, @METHOD@. */
#include <math.h>
#include <string.h>

@MODEL_H@
@MODEL_C@
#define NX @PREFIX@_NX
#define NU @PREFIX@_NU
#define NY @PREFIX@_NY
#define NF_DIM (@PREFIX@_NF > 0 ? @PREFIX@_NF : 1)
#define NU_DIM (NU > 0 ? NU : 1)
/* parameters per run: the model's, then (scaled laws) the factor of every damper law */
#define NPR (@PREFIX@_NP + @SCALED@)
#define NP_DIM (NPR > 0 ? NPR : 1)
/* per-run sums of the metrics mode: sum y^2, max y, min y per channel, sum F v per port, then
 * the sum of squares of each weighted channel */
#define NSUM (3 * NY + @PREFIX@_NF)
#define ANCHOR @ANCHOR@
/* distinct stage times per step (fractions OFFSETS of the step); the step's end is the next start */
#define S @N_OFFSETS@

@LAWS@
/* Port forces F at state x, inputs u; the port rates [m/s] into R unless R is 0 (the steps). */
static inline void port_forces(const double *x, const double *u, const double *p, double *F, double *R)
{
@PORT_FORCES@
}

static inline void closed_rhs(const double *x, const double *u, const double *p, double *xdot)
{
    double F[NF_DIM] = {0.0};
    port_forces(x, u, p, F, 0);
    @NAME@_rhs(x, u, F, p, xdot);
}

/* One step of size hj from x (in place); w: inputs at the S stage times and the step's end.
 * Each stage adds its newest slope last, so the dependency chain from one slope to the next
 * stage is one multiply-add. */
static inline void rk_step(double *restrict x, const double *restrict w, const double *restrict p,
                           double hj)
{
@STEP@
}

/* Road height (rate = 0) or its time rate V dw/dx (rate = 1) at x = V t - off: kind 1 a sum of
 * A_i sin(k_i x + phi_i), rp = [A; k; phi] (n_harm each), kind 2 a Gaussian bump,
 * rp = [height, position, sigma^2]. */
static double road_point(int kind, const double *rp, int n_harm, int rate, double V, double x)
{
    int i;
    double total = 0.0;
    if (kind == @ROAD_BUMP@) {
        const double bp = rp[1], s2 = rp[2], z = ((x - bp) * (x - bp)) / (2.0 * s2);
        const double w = z > 746.0 ? 0.0 : rp[0] * exp(-z);  /* exp(-z) is exactly 0 beyond 745.2 */
        return rate ? V * (-(x - bp) / s2 * w) : w;
    }
    for (i = 0; i < n_harm; ++i) {
        const double a = rp[n_harm + i] * x + rp[2 * n_harm + i];
        total = rate ? total + rp[i] * rp[n_harm + i] * cos(a) : total + rp[i] * sin(a);
    }
    return rate ? V * total : total;
}

/* Inputs of one road input at the stage times of step j into out[i * NU], i = first..S.
 * A sum of sinusoids on a uniform grid: sin/cos of each term at the step start by rotation
 * (exact every ANCHOR steps), and at the stages as fixed rotations of it (al, be: the stage
 * offsets' cos/sin folded with the amplitudes).  st: 4 n_harm + 2 (S + 1) n_harm doubles. */
static void road_stages(int kind, const double *rp, int n_harm, int rate, int j, int first,
                        const double *restrict ts, double hs, double V, double off, int uniform,
                        double *restrict out, double *restrict st)
{
    int i, k;
    if (kind != @ROAD_HARMONIC@ || !uniform) {
        for (i = first; i <= S; ++i) out[i * NU] = road_point(kind, rp, n_harm, rate, V, V * ts[(long)j * S + i] - off);
        return;
    }
    {
        const double *A = rp, *K = rp + n_harm, *PHI = rp + 2 * n_harm;
        double *s = st, *c = st + n_harm, *cd = st + 2 * n_harm, *sd = st + 3 * n_harm;
        double *al = st + 4 * n_harm, *be = al + (S + 1) * n_harm;
        if (j == 0) {
            for (k = 0; k < n_harm; ++k) {
                cd[k] = cos(K[k] * V * hs);
                sd[k] = sin(K[k] * V * hs);
                for (i = 0; i <= S; ++i) {
                    const double d = K[k] * V * (ts[i] - ts[0]);
                    const double amp = rate ? V * A[k] * K[k] : A[k];
                    al[k * (S + 1) + i] = rate ? -amp * sin(d) : amp * cos(d);
                    be[k * (S + 1) + i] = rate ? amp * cos(d) : amp * sin(d);
                }
            }
        }
        if (j % ANCHOR == 0) {
            const double x = V * ts[(long)j * S] - off;
            for (k = 0; k < n_harm; ++k) {
                s[k] = sin(K[k] * x + PHI[k]);
                c[k] = cos(K[k] * x + PHI[k]);
            }
        } else {
            for (k = 0; k < n_harm; ++k) {
                const double s1 = s[k] * cd[k] + c[k] * sd[k];
                c[k] = c[k] * cd[k] - s[k] * sd[k];
                s[k] = s1;
            }
        }
        {
            double total[S + 1] = {0.0};  /* the stages side by side: a fixed-length inner loop */
            for (k = 0; k < n_harm; ++k) {
                for (i = 0; i <= S; ++i) total[i] = total[i] + al[k * (S + 1) + i] * s[k] + be[k * (S + 1) + i] * c[k];
            }
            for (i = first; i <= S; ++i) out[i * NU] = total[i];
        }
    }
}

/* Weighting of the metrics mode: channels ch[n_ch] each through the same n_sec second-order
 * sections sos[6 k ..] = (b0, b1, b2, 1, a1, a2), transposed direct form II from zero state. */
typedef struct {
    int n_ch, n_sec;
    const int *ch;
    const double *sos;
} Weighting;

/* Reduce one output into a run's sums a (metrics mode): y^2, max and min per channel, F v per
 * port, and the square of each weighted channel (z: its filters' states, 2 n_sec per channel). */
static inline void reduce(double *restrict a, const double *restrict y, const double *restrict f,
                          const double *restrict v, const Weighting *wt, double *restrict z)
{
    int i, c, k;
    for (i = 0; i < NY; ++i) {
        a[i] += y[i] * y[i];
        a[NY + i] = y[i] > a[NY + i] ? y[i] : a[NY + i];
        a[2 * NY + i] = y[i] < a[2 * NY + i] ? y[i] : a[2 * NY + i];
    }
    for (i = 0; i < @PREFIX@_NF; ++i) a[3 * NY + i] += f[i] * v[i];
    (void)f; (void)v;
    for (c = 0; c < wt->n_ch; ++c) {
        double x = y[wt->ch[c]], *zc = z + 2 * c * wt->n_sec;
        for (k = 0; k < wt->n_sec; ++k) {
            const double *q = wt->sos + 6 * k;
            const double out = q[0] * x + zc[2 * k];
            zc[2 * k] = q[1] * x - q[4] * out + zc[2 * k + 1];
            zc[2 * k + 1] = q[2] * x - q[5] * out;
            x = out;
        }
        a[NSUM + c] += x * x;
    }
}

/* The output at state x, inputs u: states, inputs, port forces and rates, channels (less their offsets). */
static inline void emit(const double *restrict x, const double *restrict u, const double *restrict p,
                        const double *restrict yoff, double *restrict Xo, double *restrict Uo,
                        double *restrict Fo, double *restrict Ro, double *restrict Yo, int o,
                        int *restrict status)
{
    int i;
    for (i = 0; i < NX; ++i) {
        Xo[i] = x[i];
        if (!isfinite(x[i]) && *status < 0) *status = o;
    }
    for (i = 0; i < NU; ++i) Uo[i] = u[i];
    port_forces(x, u, p, Fo, Ro);
    @NAME@_outputs(x, u, Fo, p, Yo);
    for (i = 0; i < NY; ++i) Yo[i] -= yoff[i];
}

/* Runs r < n_runs.  Stage times ts[S n_steps + 1] (step j's stages at j S + i, its end at (j + 1) S),
 * step sizes h[n_steps], output o at step start o * sub (the last at the end).  Per run: x0 (NX),
 * p (NPR), speed, rear offset; yoff (NY): equilibrium offsets of the channels.  Inputs: the road
 * (kind, rp, n_harm), evaluated step by step beside the steps, or, for kind 0, u_in
 * (n_runs x n_ts x NU).  Out: X (n_out x NX), U (n_out x NU), F (n_out x NF), Y (n_out x NY) per
 * run and the port rates R (n_out x NF), each output computed as soon as its state is known; status[r] = first output index with a
 * non-finite state, -1 if none.  work: NU (4 + 2 (S + 1)) n_harm doubles.  Metrics mode
 * (_engine_metrics): X, U, F, R, Y hold one output (overwritten), reduced into
 * acc[r (NSUM + n_wk) ...] (see reduce), channels wk_ch[n_wk] weighted by n_sec sections sos;
 * wk_z: 2 n_sec n_wk doubles. */
#if defined(__GNUC__)
#define ALWAYS_INLINE inline __attribute__((always_inline))
#else
#define ALWAYS_INLINE inline
#endif

/* The loop of both entry points; metrics (a constant in each) removes the other mode's code. */
static ALWAYS_INLINE void run_loop(int n_runs, int n_steps, int sub, const double *restrict ts,
                                   const double *restrict h, int uniform, const double *restrict x0,
                                   const double *restrict p, const double *restrict speed,
                                   const double *restrict off, int kind, const double *restrict rp,
                                   int n_harm, const double *restrict u_in, const double *restrict yoff,
                                   double *restrict X, double *restrict U, double *restrict F,
                                   double *restrict R, double *restrict Y, int *restrict status,
                                   double *restrict work, double *restrict acc, const Weighting *wt,
                                   double *restrict wk_z, const int metrics)
{
    const long nacc = metrics ? NSUM + wt->n_ch : 0;
    const long n_ts = (long)S * n_steps + 1, n_out = n_steps / sub + 1;
    const long rows = metrics ? 0 : n_out;  /* output rows kept per run (0: one, overwritten) */
    const double hs = n_steps > 0 ? (ts[n_ts - 1] - ts[0]) / n_steps : 0.0;
    const long per_input = (long)(4 + 2 * (S + 1)) * n_harm;
    int r;
    for (r = 0; r < n_runs; ++r) {
        double pr[NP_DIM];  /* local copies: the compiler may keep them in registers */
        double yo[NY], x[NX], wbuf[(S + 1) * NU_DIM];
        double *Xr = X + (long)r * rows * NX, *Ur = U + (long)r * rows * NU_DIM;
        double *Fr = F + (long)r * rows * NF_DIM, *Rr = R + (long)r * rows * NF_DIM;
        double *Yr = Y + (long)r * rows * NY, *ar = metrics ? acc + (long)r * nacc : 0;
        const double *W = kind == @ROAD_TABLE@ ? u_in + (long)r * n_ts * NU : wbuf;
        const double *w = W;
        int i, j, o, k;
        memcpy(x, x0 + (long)r * NX, sizeof x);
        memcpy(pr, p + (long)r * NPR, sizeof(double) * NPR);
        memcpy(yo, yoff + (long)r * NY, sizeof yo);
        memset(wbuf, 0, sizeof wbuf);
        status[r] = -1;
        if (metrics) {
            for (k = 0; k < nacc; ++k) ar[k] = k < NY || k >= 3 * NY ? 0.0 : (k < 2 * NY ? -HUGE_VAL : HUGE_VAL);
            for (k = 0; k < 2 * wt->n_sec * wt->n_ch; ++k) wk_z[k] = 0.0;
        }
        for (j = 0, o = 0, i = 0; j < n_steps; ++j) {
            if (kind == @ROAD_TABLE@) {
                w = W + (long)j * S * NU;
            } else {
                if (j > 0) memcpy(wbuf, wbuf + S * NU, sizeof(double) * NU);  /* end -> start */
@INPUT_FILL@
            }
            if (i == 0) {
                k = metrics ? 0 : o;
                emit(x, w, pr, yo, Xr + (long)k * NX, Ur + (long)k * NU_DIM, Fr + (long)k * NF_DIM,
                     Rr + (long)k * NF_DIM, Yr + (long)k * NY, o, status + r);
                if (metrics) reduce(ar, Yr, Fr, Rr, wt, wk_z);
                ++o;
            }
            i = i + 1 == sub ? 0 : i + 1;
            rk_step(x, w, pr, h[j]);
        }
        w = kind == @ROAD_TABLE@ ? W + (long)n_steps * S * NU : wbuf + S * NU;
        k = metrics ? 0 : o;
        emit(x, w, pr, yo, Xr + (long)k * NX, Ur + (long)k * NU_DIM, Fr + (long)k * NF_DIM,
             Rr + (long)k * NF_DIM, Yr + (long)k * NY, o, status + r);
        if (metrics) reduce(ar, Yr, Fr, Rr, wt, wk_z);
    }
}

#define LOOP_ARGS n_runs, n_steps, sub, ts, h, uniform, x0, p, speed, off, kind, rp, n_harm, u_in, \
                  yoff, X, U, F, R, Y, status, work

/* One entry point per library: with both, gcc inlines the steps less (measured 7 % slower). */
#if !@METRICS@
void @NAME@_engine_rollout(int n_runs, int n_steps, int sub, const double *restrict ts,
                           const double *restrict h, int uniform, const double *restrict x0,
                           const double *restrict p, const double *restrict speed,
                           const double *restrict off, int kind, const double *restrict rp, int n_harm,
                           const double *restrict u_in, const double *restrict yoff,
                           double *restrict X, double *restrict U, double *restrict F,
                           double *restrict R, double *restrict Y, int *restrict status,
                           double *restrict work)
{
    const Weighting none = {0, 0, 0, 0};
    run_loop(LOOP_ARGS, 0, &none, 0, 0);
}
#else
void @NAME@_engine_metrics(int n_runs, int n_steps, int sub, const double *restrict ts,
                           const double *restrict h, int uniform, const double *restrict x0,
                           const double *restrict p, const double *restrict speed,
                           const double *restrict off, int kind, const double *restrict rp, int n_harm,
                           const double *restrict u_in, const double *restrict yoff,
                           double *restrict X, double *restrict U, double *restrict F,
                           double *restrict R, double *restrict Y, int *restrict status,
                           double *restrict work, double *restrict acc, int n_wk,
                           const int *restrict wk_ch, int n_sec, const double *restrict sos,
                           double *restrict wk_z)
{
    const Weighting wt = {n_wk, n_sec, wk_ch, sos};
    run_loop(LOOP_ARGS, acc, &wt, wk_z, 1);
}
#endif
"""


@dataclass(frozen=True)
class Tableau:
    """An explicit Runge-Kutta method: stage time offsets, coefficients and weights.

    ``offsets``: the distinct stage times as fractions of the step, from 0, without 1 (the step's
    end, which is the next step's start); ``stages``: (offset index, ``a`` row) per stage, offset
    index ``len(offsets)`` meaning the end; ``weights``: ``b``.
    """

    name: str
    offsets: tuple[float, ...]
    stages: tuple[tuple[int, tuple[float, ...]], ...]
    weights: tuple[float, ...]

    def times(self) -> np.ndarray:
        """Stage offsets with the end: fractions of a step."""
        return np.array([*self.offsets, 1.0])


#: Classical RK4: inputs at the step start, midpoint (twice) and end.
RK4 = Tableau(
    "rk4",
    (0.0, 0.5),
    ((0, ()), (1, (0.5,)), (1, (0.0, 0.5)), (2, (0.0, 0.0, 1.0))),
    (1 / 6, 1 / 3, 1 / 3, 1 / 6),
)
#: Dormand-Prince 5(4) (the seed's RK45 pair) used at a fixed step: its 5th-order solution, six
#: right-hand sides per step (Hairer, Norsett & Wanner, Table II.5.2).
DP5 = Tableau(
    "dp5",
    (0.0, 1 / 5, 3 / 10, 4 / 5, 8 / 9),
    (
        (0, ()),
        (1, (1 / 5,)),
        (2, (3 / 40, 9 / 40)),
        (3, (44 / 45, -56 / 15, 32 / 9)),
        (4, (19372 / 6561, -25360 / 2187, 64448 / 6561, -212 / 729)),
        (5, (9017 / 3168, -355 / 33, 46732 / 5247, 49 / 176, -5103 / 18656)),
    ),
    (35 / 384, 0.0, 500 / 1113, 125 / 192, -2187 / 6784, 11 / 84),
)
TABLEAUS = {t.name: t for t in (RK4, DP5)}


def _combination(coefficients: tuple[float, ...], base: str) -> str:
    """C of ``base[i] + hj * (older terms) + (hj * a_newest) * k_newest[i]`` (zero terms left out)."""
    terms = [(c, j) for j, c in enumerate(coefficients) if c != 0.0]
    *older, (a_new, j_new) = terms
    expr = base
    if older:
        expr = f"{base} + hj * ({' + '.join(f'{c!r} * k{j}[i]' for c, j in older)})"
    return f"{expr} + (hj * {a_new!r}) * k{j_new}[i]"


def _step_c(tableau: Tableau) -> str:
    """C body of ``rk_step`` for ``tableau``: stages unrolled, constants as 17-digit literals."""
    n = len(tableau.stages)
    lines = [f"    double xs[NX], {', '.join(f'k{s}[NX]' for s in range(n))};", "    int i;"]
    for s, (where, a) in enumerate(tableau.stages):
        if s:
            lines.append(f"    for (i = 0; i < NX; ++i) xs[i] = {_combination(a, 'x[i]')};")
        lines.append(f"    closed_rhs({'x' if s == 0 else 'xs'}, w + {where} * NU, p, k{s});")
    lines.append(f"    for (i = 0; i < NX; ++i) x[i] = {_combination(tableau.weights, 'x[i]')};")
    return "\n".join(lines)


def _road_kind(excitation: Excitation) -> tuple[int, np.ndarray, int]:
    """(kind, road parameters, number of harmonics) of an excitation for the kernel."""
    road = getattr(excitation, "road", None) if isinstance(excitation, RoadExcitation) else None
    if not _kernel_road(excitation):
        return ROAD_TABLE, np.zeros(1), 0  # sampled in NumPy at the stage times
    if isinstance(road, HarmonicRoad):
        k = 2.0 * math.pi * road.frequencies  # as HarmonicRoad._terms
        return ROAD_HARMONIC, np.concatenate([road.amplitudes, k, road.phases]), int(k.size)
    if isinstance(road, BumpRoad):
        return ROAD_BUMP, np.array([road.bump_height, road.bump_position, road._sigma2()]), 0
    return ROAD_TABLE, np.zeros(1), 0


def _kernel_road(excitation: Excitation) -> bool:
    """True when the kernel's own road evaluation is the excitation's (one track, no fade-in, a
    distance profile); otherwise the road is sampled in NumPy (a faded-in or two-track ISO road, a
    time-based profile)."""
    if not isinstance(excitation, RoadExcitation):
        return True
    road = excitation.road
    if getattr(road, "fade_in", 0.0) or excitation.time_based:
        return False
    return all(track is road for track in excitation.tracks.values())


def kernel_source(
    system: ClosedLoop, tableau: Tableau = RK4, scaled: bool = False, metrics: bool = False
) -> str | None:
    """C source of the engine kernel for ``system`` stepping by ``tableau``, or None when a port
    law has no C form.  ``scaled``: every law's force times a per-run factor, the parameter row's
    last entry (a sweep of F = s F_law(v) in one library); ``metrics``: the entry point of the
    metrics mode (``<name>_engine_metrics``) instead of the rollout's."""
    from halfcar_opt.engine import damper_c

    model = system.model
    name = model.module.NAME
    folder = Path(str(model.module.__file__)).parent
    header, source = folder / f"{name}.h", folder / f"{name}.c"
    if not (header.exists() and source.exists()):
        return None
    laws, forces = [], []
    for i, (port, law) in enumerate(system.laws.items()):
        if law is None:
            forces.append(f"    F[{i}] = 0.0;  /* port {port}: zero force */")
            continue
        try:
            laws.append(damper_c.law_function(law, f"law_{i}"))
        except TypeError:
            return None
        factor = "p[NPR - 1] * " if scaled else ""
        forces.append(f"    F[{i}] = {factor}law_{i}(dv[{2 * i + 1}]);  /* port {port} */")
    if model.nf:
        forces.insert(
            0, f"    double dv[2 * {name.upper()}_NF];\n    {name}_port_kinematics(x, u, p, dv);"
        )
        rates = " ".join(f"R[{i}] = dv[{2 * i + 1}];" for i in range(model.nf))
        forces.append(f"    if (R) {{ {rates} }}")
    else:
        forces = ["    (void)x; (void)u; (void)p; (void)F; (void)R;"]
    # the model's functions private to the kernel (static inline, prototypes dropped): otherwise
    # gcc keeps the six right-hand sides of a step as calls (measured 1.3x slower)
    public = f"void {name}_"
    model_h = "\n".join(
        line for line in header.read_text().splitlines() if not line.startswith(public)
    )
    model_c = "\n".join(
        f"static inline {line}" if line.startswith(public) else line
        for line in source.read_text().splitlines()
        if not line.startswith('#include "')
    )
    values = {
        "NAME": name,
        "PREFIX": name.upper(),
        "VERSION": str(GENERATOR_VERSION),
        "ANCHOR": str(ANCHOR),
        "MODEL_H": model_h,
        "MODEL_C": model_c,
        "LAWS": "\n".join(laws),
        "PORT_FORCES": "\n".join(forces),
        "METHOD": tableau.name + (", laws scaled per run" if scaled else ""),
        "SCALED": str(int(scaled)),
        "METRICS": str(int(metrics)),
        "N_OFFSETS": str(len(tableau.offsets)),
        "STEP": _step_c(tableau),
        "ROAD_BUMP": str(ROAD_BUMP),
        "ROAD_HARMONIC": str(ROAD_HARMONIC),
        "ROAD_TABLE": str(ROAD_TABLE),
        "INPUT_FILL": _input_fill(system),
    }
    text = _KERNEL
    for key, value in values.items():
        text = text.replace(f"@{key}@", value)
    return text


def _input_fill(system: ClosedLoop) -> str:
    """C lines filling one step's stage-time inputs of a run from the road, per input role."""
    from halfcar_opt.engine.excitation import _road_role

    lines = []
    for i, input_name in enumerate(system.model.inputs):
        role = _road_role(input_name)
        if role is None:
            continue  # inputs other than the road stay 0
        where, rate = role[:2]
        off = "off[r]" if where == "rear" else "0.0"
        lines.append(
            f"                road_stages(kind, rp, n_harm, {int(rate)}, j, j > 0, ts, hs, speed[r], {off}, "
            f"uniform, wbuf + {i}, work + {i} * per_input);  /* {input_name} */"
        )
    return "\n".join(lines)


@cache
def _compiler() -> tuple[str, str] | None:
    """(path, version line) of the system C compiler, or None."""
    cc = shutil.which("gcc") or shutil.which("cc")
    if cc is None:
        return None
    version = subprocess.run([cc, "--version"], capture_output=True, text=True).stdout.split("\n")[
        0
    ]
    return cc, version


def compile_cached(source: str, stem: str, flags: tuple[str, ...] = CFLAGS) -> Path | None:
    """Shared library of C ``source`` from the cross-process cache (compiled on a miss), or None.

    Keyed by the source, the compiler and its version, the flags and :data:`GENERATOR_VERSION`.
    """
    found = _compiler()
    if found is None:
        return None
    cc, version = found
    key = hashlib.sha256(
        "\0".join([source, cc, version, *flags, str(GENERATOR_VERSION)]).encode()
    ).hexdigest()
    folder = cache_dir() / "compiled"
    lib = folder / f"{stem}_{key[:20]}.so"
    if lib.exists():
        return lib
    tmp = folder / "tmp"
    tmp.mkdir(parents=True, exist_ok=True)
    part = f"{stem}_{key[:20]}.{os.getpid()}-{threading.get_ident()}"
    src, partial = tmp / f"{part}.c", tmp / f"{part}.so"
    src.write_text(source)
    result = subprocess.run(
        [cc, *flags, str(src), "-o", str(partial), "-lm"], capture_output=True, text=True
    )
    src.unlink(missing_ok=True)
    if result.returncode != 0:
        partial.unlink(missing_ok=True)
        warnings.warn(
            f"C compilation of {stem} failed, falling back to CasADi: {result.stderr[:300]}",
            stacklevel=3,
        )
        return None
    os.replace(partial, lib)  # atomic: another process sees no library or a whole one
    return lib


_COMPILING = threading.Lock()


def _stem(system: ClosedLoop, tableau: Tableau, scaled: bool, metrics: bool) -> str:
    """Name stem of a kernel library in the cache."""
    return (
        f"{system.model.module.NAME}_engine_{tableau.name}"
        + ("_scaled" if scaled else "")
        + ("_metrics" if metrics else "")
    )


@dataclass(frozen=True)
class RunSums:
    """Per-run reductions of the kernel's metrics mode over the ``n`` output samples of each run
    (no time series kept): channels less their equilibrium offsets, as :class:`SimResult`'s Y.

    ``sumsq``, ``maximum``, ``minimum``: (runs, ny) sum of y^2, max and min of each channel;
    ``power``: (runs, nf) sum of F v per port [W] (F the port force, v its deflection rate);
    ``weighted``: (runs, n) sum of squares of each weighted channel (:meth:`NativeRollout.sums`);
    ``finite``: (runs,) False where the state became non-finite (its sums are then NaN).
    """

    n: int
    sumsq: np.ndarray
    maximum: np.ndarray
    minimum: np.ndarray
    power: np.ndarray
    weighted: np.ndarray
    finite: np.ndarray


def in_threads(fn: Callable[[np.ndarray], T], n: int, threads: int) -> list[T]:
    """``fn(indices)`` over ``threads`` contiguous parts of ``range(n)`` in parallel threads (the
    kernel's ``ctypes`` call releases the GIL), in order; one part runs in this thread."""
    parts = np.array_split(np.arange(n), max(1, min(int(threads), n)))
    if len(parts) == 1:
        return [fn(parts[0])]
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(len(parts)) as pool:
        return list(pool.map(fn, parts))


class NativeRollout:
    """Runs of ``system`` under ``excitation`` on the output grid ``t`` [s] by ``tableau`` (RK4 or
    DP5) with ``substeps`` steps per output interval, compiled C.  ``scaled``: every law's force
    is multiplied by a per-run factor (``scale`` of :meth:`run` and :meth:`sums`).

    Build with :meth:`create` (None when there is no compiler or a law has no C form).
    """

    def __init__(
        self,
        system: ClosedLoop,
        excitation: Excitation,
        t: np.ndarray,
        substeps: int,
        lib: Path,
        tableau: Tableau = RK4,
        scaled: bool = False,
        metrics: bool = False,
    ):
        self.system, self.excitation, self.model = system, excitation, system.model
        self.t, self.substeps, self.tableau, self.scaled = t, int(substeps), tableau, scaled
        frac = np.arange(self.substeps) / self.substeps
        fine = np.append((t[:-1, None] + np.diff(t)[:, None] * frac).ravel(), t[-1])
        self.h = np.ascontiguousarray(np.diff(fine))
        self.n_steps = self.h.size
        n_off = len(tableau.offsets)
        stage = fine[:-1, None] + self.h[:, None] * np.array(tableau.offsets)
        self.ts = np.append(stage.ravel(), fine[-1])  # step j's stages at j * n_off + i
        self.kind, self.road_params, self.n_harm = _road_kind(excitation)
        # the road's recurrence needs equal steps (to rounding): otherwise sin/cos at every point
        even = fine[0] + np.arange(fine.size) * ((fine[-1] - fine[0]) / (fine.size - 1))
        self.uniform = int(
            np.max(np.abs(fine - even)) <= 8 * np.finfo(float).eps * np.max(np.abs(fine))
        )
        self._offset_memo: dict[bytes, tuple[np.ndarray, np.ndarray]] = {}
        self._work_size = max(1, self.model.nu * (4 + 2 * (n_off + 1)) * self.n_harm)
        self._entries: dict[bool, tuple[ctypes.CDLL, Any]] = {metrics: self._bind(lib, metrics)}

    def _bind(self, lib: Path, metrics: bool) -> tuple[ctypes.CDLL, Any]:
        """The library and its entry point (rollout, or the metrics mode's)."""
        handle = ctypes.CDLL(str(lib))
        mode = "metrics" if metrics else "rollout"
        fn = getattr(handle, f"{self.model.module.NAME}_engine_{mode}")
        i, d = ctypes.c_int, ctypes.c_void_p
        fn.argtypes = [i, i, i, d, d, i, d, d, d, d, i, d, i, d, d, d, d, d, d, d, d, d]
        if metrics:
            fn.argtypes += [d, i, d, i, d, d]  # sums, weighting
        fn.restype = None
        return handle, fn

    def _entry(self, metrics: bool) -> Any:
        """The entry point of a mode, its library compiled (cached) on first use."""
        found = self._entries.get(metrics)
        if found is None:
            with _COMPILING:
                found = self._entries.get(metrics)
                if found is None:
                    source = kernel_source(self.system, self.tableau, self.scaled, metrics)
                    lib = None if source is None else compile_cached(source, self._stem(metrics))
                    if lib is None:
                        raise RuntimeError("the engine kernel's library could not be compiled")
                    found = self._entries[metrics] = self._bind(lib, metrics)
        return found[1]

    def _stem(self, metrics: bool) -> str:
        return _stem(self.system, self.tableau, self.scaled, metrics)

    @classmethod
    def create(
        cls,
        system: ClosedLoop,
        excitation: Excitation,
        t: np.ndarray,
        substeps: int,
        tableau: Tableau = RK4,
        scaled: bool = False,
        metrics: bool = False,
    ) -> NativeRollout | None:
        """The compiled rollout, or None (no C compiler, a law without a C form, no derived C).
        ``metrics``: compile the metrics mode's library now (a study), the rollout's when first
        used; otherwise the other way round."""
        source = kernel_source(system, tableau, scaled, metrics)
        if source is None:
            return None
        lib = compile_cached(source, _stem(system, tableau, scaled, metrics))
        if lib is None:
            return None
        return cls(system, excitation, t, substeps, lib, tableau, scaled, metrics)

    def offsets(self, P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Rear-road offsets [m] (n) and channel offsets (n, ny) of parameter rows ``P``, each
        distinct row computed once and remembered (a repeated run, or a chunk of runs of one
        parameter set, skips the channels at equilibrium in NumPy)."""
        m = self.model
        if P.shape[0] == 1 and (single := self._offset_memo.get(P.tobytes())) is not None:
            return single  # a repeated single run: one lookup
        if (P[:1] == P).all():  # one parameter set (a single run, a sweep of a law): no sort
            rows, inverse = P[:1], np.zeros(P.shape[0], dtype=np.intp)
        else:
            rows, inverse = np.unique(P, axis=0, return_inverse=True)
        found = []
        for row in rows:
            key = row.tobytes()
            hit = self._offset_memo.get(key)  # runs of a batch may call this from several threads
            if hit is None:
                if len(self._offset_memo) >= OFFSET_MEMO:
                    self._offset_memo.clear()
                hit = self._offset_memo[key] = (
                    np.array([float(wheelbase(m, row))]),
                    np.asarray(m.output_offset(row), dtype=float).reshape(1, m.ny),
                )
            found.append(hit)
        index = np.ravel(inverse)
        off = np.ascontiguousarray(np.concatenate([f[0] for f in found])[index])
        yoff = np.ascontiguousarray(np.concatenate([f[1] for f in found])[index])
        return off, yoff

    def run(
        self, P: np.ndarray, speeds: np.ndarray, X0: np.ndarray, scale: np.ndarray | None = None
    ) -> tuple[np.ndarray, ...]:
        """Runs with parameters ``P`` (n, np), speeds [m/s] (n) and initial states ``X0`` (n, nx);
        ``scale`` (n): the law factors of a ``scaled`` rollout (default 1).

        Returns X (n, n_out, nx), U (n, n_out, nu), F (n, n_out, nf), the port rates R (n, n_out,
        nf) [m/s], Y (n, n_out, ny) and the per-run index of the first non-finite state (-1 if none).
        """
        m = self.model
        X, U, F, R, Y, status = self._call(P, speeds, X0, scale, None)
        return X, U[:, :, : m.nu], F[:, :, : m.nf], R[:, :, : m.nf], Y, status

    def sums(
        self,
        P: np.ndarray,
        speeds: np.ndarray,
        X0: np.ndarray,
        scale: np.ndarray | None = None,
        threads: int = 1,
        weighted: Sequence[int] = (),
        sos: np.ndarray | None = None,
    ) -> RunSums:
        """The runs of :meth:`run` reduced in the C loop (metrics mode): :class:`RunSums`, no time
        series; ``threads`` parallel calls over contiguous parts of the runs (the sums of a run
        do not depend on the split).  ``weighted``: channel indices also filtered by the
        second-order sections ``sos`` (n_sec, 6) from zero state (``scipy.signal.sosfilt``'s
        recursion, on the output samples), their sums of squares in ``RunSums.weighted``."""
        m = self.model
        P = np.atleast_2d(np.asarray(P, dtype=float))
        speeds, X0 = np.ravel(np.asarray(speeds, dtype=float)), np.atleast_2d(X0)
        scale = None if scale is None else np.ravel(np.asarray(scale, dtype=float))
        ny, nf = m.ny, m.nf
        channels = np.ascontiguousarray(weighted, dtype=np.intc)
        if channels.size and (sos is None or np.ndim(sos) != 2 or np.shape(sos)[1] != 6):
            raise ValueError("weighted channels need sos sections of shape (n_sec, 6)")
        if channels.size and not np.all((channels >= 0) & (channels < ny)):
            raise ValueError(f"weighted channels must be output indices 0..{ny - 1}")
        sections = np.ascontiguousarray(np.zeros((0, 6)) if sos is None else sos, dtype=float)
        wk = (channels, sections)

        def part(idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            acc = np.empty((idx.size, 3 * ny + nf + channels.size))
            status = self._call(
                P[idx], speeds[idx], X0[idx], None if scale is None else scale[idx], acc, wk
            )[-1]
            return acc, status

        parts = in_threads(part, speeds.size, threads)
        acc = np.concatenate([a for a, _ in parts])
        finite = np.concatenate([s for _, s in parts]) < 0
        acc[~finite] = np.nan
        return RunSums(
            self.t.size,
            acc[:, :ny],
            acc[:, ny : 2 * ny],
            acc[:, 2 * ny : 3 * ny],
            acc[:, 3 * ny : 3 * ny + nf],
            acc[:, 3 * ny + nf :],
            finite,
        )

    def _call(
        self,
        P: np.ndarray,
        speeds: np.ndarray,
        X0: np.ndarray,
        scale: np.ndarray | None,
        acc: np.ndarray | None,
        weighting: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> tuple[np.ndarray, ...]:
        """One kernel call: every output kept, or (``acc`` given) one output row reduced into
        ``acc``, with ``weighting`` (channels, sections) of :meth:`sums`."""
        m = self.model
        P = np.ascontiguousarray(P, dtype=float)
        X0 = np.ascontiguousarray(X0, dtype=float)
        speeds = np.ascontiguousarray(speeds, dtype=float)
        n = speeds.size
        off, yoff = self.offsets(P)
        if self.scaled:
            factor = np.ones(n) if scale is None else np.asarray(scale, dtype=float)
            P_run = np.ascontiguousarray(np.column_stack([P, factor]))
        elif scale is not None:
            raise ValueError("scale needs a rollout created with scaled=True")
        else:
            P_run = P
        if self.kind == ROAD_TABLE:
            u_in = np.ascontiguousarray(
                np.stack(
                    [
                        self.excitation.values(self.ts, v, p).T
                        for v, p in zip(speeds, P, strict=True)
                    ]
                )
            )
        else:
            u_in = np.zeros(1)
        runs, n_out = (n, self.t.size) if acc is None else (1, 1)
        X = np.empty((runs, n_out, m.nx))
        U = np.empty((runs, n_out, max(m.nu, 1)))
        F = np.empty((runs, n_out, max(m.nf, 1)))
        R = np.empty((runs, n_out, max(m.nf, 1)))
        Y = np.empty((runs, n_out, m.ny))
        status = np.empty(n, dtype=np.intc)
        work = np.empty(self._work_size)  # per call: calls may overlap
        a = [
            arr.ctypes.data
            for arr in (self.ts, self.h, X0, P_run, speeds, off, self.road_params, u_in, yoff)
        ]
        b = [arr.ctypes.data for arr in (X, U, F, R, Y, status, work)]
        common = (
            n, self.n_steps, self.substeps, a[0], a[1], self.uniform, *a[2:6], self.kind, a[6],
            self.n_harm, a[7], a[8], *b,
        )  # fmt: skip
        if acc is None:
            self._entry(False)(*common)
            return X, U, F, R, Y, status
        channels, sos = weighting or (np.zeros(1, dtype=np.intc), np.zeros((1, 6)))
        n_wk = 0 if weighting is None else channels.size
        z = np.empty(max(1, 2 * sos.shape[0] * n_wk))  # the filters' states, per call
        self._entry(True)(
            *common, acc.ctypes.data, n_wk, channels.ctypes.data, sos.shape[0], sos.ctypes.data,
            z.ctypes.data,
        )  # fmt: skip
        return X, U, F, R, Y, status
