"""Compiled RK4 rollouts from the derived C: many runs, road and output channels in one C call.

The kernel is one C translation unit made of the model's derived C (``generated/<model>/<model>.c``,
the derive pipeline's C backend, never re-typed), the damper laws of
:mod:`halfcar_opt.engine.damper_c`, the road evaluated in C (Gaussian bump; sums of sinusoids by
angle-addition recurrence, re-anchored with ``sin``/``cos`` every ``ANCHOR`` points) and a loop
over runs: for each run the inputs at every RK4 stage time, the classical RK4 steps (``substeps``
per output interval, inputs at the step start, midpoint and end, as :func:`~.integrators.rk4_step`)
and, at every output time, the inputs, port forces and reported channels.  Python calls it once
through ``ctypes`` with preallocated NumPy arrays; a batch of runs (speeds, parameter sets,
initial states) is one call.  Other excitations (a measured road, a recording) are sampled in
NumPy at the stage times and handed to the same kernel.

Compiled libraries are cached across processes in ``<cache>/compiled`` (``$HALFCAR_OPT_CACHE`` or
``~/.cache/halfcar_opt``), named by the SHA-256 of the kernel source (which holds the model's
derived C, the spec hash and the laws), the compiler, its flags and :data:`GENERATOR_VERSION`;
each process compiles to its own temporary name and renames atomically, so concurrent processes
never see a partial library.
"""

from __future__ import annotations

import ctypes
import hashlib
import math
import os
import shutil
import subprocess
import warnings
from functools import cache
from pathlib import Path

import numpy as np

from halfcar_opt.engine.excitation import Excitation, RoadExcitation, wheelbase
from halfcar_opt.engine.roads import BumpRoad, HarmonicRoad
from halfcar_opt.engine.system import ClosedLoop
from halfcar_opt.outputs import cache_dir

#: Bump this when the kernel's C changes meaning: it is part of every compiled library's name.
GENERATOR_VERSION = 3
#: Compiler flags of the engine's kernels (no -ffast-math: IEEE arithmetic, results reproducible).
CFLAGS = ("-std=c99", "-O3", "-fPIC", "-shared")
#: Points between exact sin/cos evaluations of a sinusoid (the recurrence in between).
ANCHOR = 32
#: Road kinds understood by the kernel (0: inputs sampled in NumPy and passed in).
ROAD_TABLE, ROAD_HARMONIC, ROAD_BUMP = 0, 1, 2

_KERNEL = r"""
/* Engine kernel for '@NAME@' (generator version @VERSION@): derived model C, damper laws, road, RK4. */
#include <math.h>
#include <string.h>

@MODEL_H@
@MODEL_C@
#define NX @PREFIX@_NX
#define NU @PREFIX@_NU
#define NY @PREFIX@_NY
#define NF_DIM (@PREFIX@_NF > 0 ? @PREFIX@_NF : 1)
#define NU_DIM (NU > 0 ? NU : 1)
#define NP_DIM (@PREFIX@_NP > 0 ? @PREFIX@_NP : 1)
#define ANCHOR @ANCHOR@

@LAWS@
static inline void port_forces(const double *x, const double *u, const double *p, double *F)
{
@PORT_FORCES@
}

static inline void closed_rhs(const double *x, const double *u, const double *p, double *xdot)
{
    double F[NF_DIM] = {0.0};
    port_forces(x, u, p, F);
    @NAME@_rhs(x, u, F, p, xdot);
}

/* One classical RK4 step of size hj from x (in place); w: inputs at the start, midpoint, end. */
static void rk4_step(double *x, const double *w, const double *p, double hj)
{
    double xs[NX], k1[NX], k2[NX], k3[NX], k4[NX];
    int i;
    closed_rhs(x, w, p, k1);
    for (i = 0; i < NX; ++i) xs[i] = x[i] + hj / 2 * k1[i];
    closed_rhs(xs, w + NU, p, k2);
    for (i = 0; i < NX; ++i) xs[i] = x[i] + hj / 2 * k2[i];
    closed_rhs(xs, w + NU, p, k3);
    for (i = 0; i < NX; ++i) xs[i] = x[i] + hj * k3[i];
    closed_rhs(xs, w + 2 * NU, p, k4);
    for (i = 0; i < NX; ++i) x[i] = x[i] + hj / 6 * (k1[i] + 2 * k2[i] + 2 * k3[i] + k4[i]);
}

/* Road height (rate = 0) or its time rate V dw/dx (rate = 1) at x_j = V t_j - off into out[j*stride].
 * kind 1: sum of A_i sin(k_i x + phi_i), rp = [A; k; phi] (n_harm each); kind 2: Gaussian bump,
 * rp = [height, position, sigma^2].  uniform: t_j equally spaced (the recurrence may be used). */
static void road_fill(int kind, const double *rp, int n_harm, int rate, int n, const double *t, double V,
                      double off, int uniform, double *out, int stride, double *s, double *c, double *cd,
                      double *sd)
{
    int j, i;
    if (kind == @ROAD_BUMP@) {
        const double bh = rp[0], bp = rp[1], s2 = rp[2];
        for (j = 0; j < n; ++j) {
            const double x = V * t[j] - off;
            const double w = bh * exp(-((x - bp) * (x - bp)) / (2.0 * s2));
            out[(long)j * stride] = rate ? V * (-(x - bp) / s2 * w) : w;
        }
        return;
    }
    {
        const double *A = rp, *K = rp + n_harm, *PHI = rp + 2 * n_harm;
        const double dx = uniform && n > 1 ? V * (t[n - 1] - t[0]) / (n - 1) : 0.0;
        for (i = 0; i < n_harm; ++i) {
            cd[i] = cos(K[i] * dx);
            sd[i] = sin(K[i] * dx);
        }
        for (j = 0; j < n; ++j) {
            double total = 0.0;
            if (!uniform || j % ANCHOR == 0) {
                const double x = V * t[j] - off;
                for (i = 0; i < n_harm; ++i) {
                    s[i] = sin(K[i] * x + PHI[i]);
                    c[i] = cos(K[i] * x + PHI[i]);
                }
            } else {
                for (i = 0; i < n_harm; ++i) {
                    const double s1 = s[i] * cd[i] + c[i] * sd[i];
                    c[i] = c[i] * cd[i] - s[i] * sd[i];
                    s[i] = s1;
                }
            }
            if (rate) {
                for (i = 0; i < n_harm; ++i) total = total + A[i] * K[i] * c[i];
                out[(long)j * stride] = V * total;
            } else {
                for (i = 0; i < n_harm; ++i) total = total + A[i] * s[i];
                out[(long)j * stride] = total;
            }
        }
    }
}

/* Runs r < n_runs.  Stage times ts[2 n_steps + 1] (step starts at even, midpoints at odd indices),
 * step sizes h[n_steps], output j at step start j * sub (the last at the end).  Per run: x0 (NX),
 * p (NP), speed, rear offset; yoff (NY): equilibrium offsets of the channels.  Inputs: the road
 * (kind, rp, n_harm) or, for kind 0, u_in (n_runs x n_ts x NU).  Out: X (n_out x NX), U (n_out x NU),
 * F (n_out x NF), Y (n_out x NY) per run; status[r] = first output index with a non-finite state, -1
 * if none.  work: n_ts x NU + 4 n_harm doubles. */
void @NAME@_engine_rollout(int n_runs, int n_steps, int sub, const double *ts, const double *h, int uniform,
                           const double *x0, const double *p, const double *speed, const double *off,
                           int kind, const double *rp, int n_harm, const double *u_in, const double *yoff,
                           double *X, double *U, double *F, double *Y, int *status, double *work)
{
    const int n_ts = 2 * n_steps + 1, n_out = n_steps / sub + 1;
    int r;
    for (r = 0; r < n_runs; ++r) {
        double pr[NP_DIM];  /* a local copy: the compiler may keep it in registers (outputs cannot alias it) */
        double *Xr = X + (long)r * n_out * NX, *Ur = U + (long)r * n_out * NU_DIM;
        double *Fr = F + (long)r * n_out * NF_DIM, *Yr = Y + (long)r * n_out * NY;
        const double *W;
        double x[NX];
        int i, j, o;
        if (kind == @ROAD_TABLE@) {
            W = u_in + (long)r * n_ts * NU;
        } else {
            double *Wr = work, *sc = work + (long)n_ts * NU_DIM;
            for (i = 0; i < (long)n_ts * NU; ++i) Wr[i] = 0.0;
@INPUT_FILL@
            W = Wr;
        }
        memcpy(x, x0 + (long)r * NX, sizeof x);
        memcpy(pr, p + (long)r * @PREFIX@_NP, sizeof(double) * @PREFIX@_NP);
        status[r] = -1;
        /* the steps first (a tight loop: states at the output times only), then the channels */
        for (j = 0, o = 0, i = 0; j < n_steps; ++j) {
            if (i == 0) memcpy(Xr + (long)o++ * NX, x, sizeof x);
            i = i + 1 == sub ? 0 : i + 1;
            rk4_step(x, W + (long)2 * j * NU, pr, h[j]);
        }
        memcpy(Xr + (long)o * NX, x, sizeof x);
        for (o = 0; o < n_out; ++o) {
            const double *xo = Xr + (long)o * NX, *uo = W + (long)2 * o * sub * NU;
            double *yo = Yr + (long)o * NY, *fo = Fr + (long)o * NF_DIM;
            for (i = 0; i < NX; ++i) {
                if (!isfinite(xo[i]) && status[r] < 0) status[r] = o;
            }
            for (i = 0; i < NU; ++i) Ur[(long)o * NU_DIM + i] = uo[i];
            port_forces(xo, uo, pr, fo);
            @NAME@_outputs(xo, uo, fo, pr, yo);
            for (i = 0; i < NY; ++i) yo[i] -= yoff[(long)r * NY + i];
        }
    }
}
"""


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


def kernel_source(system: ClosedLoop) -> str | None:
    """C source of the engine kernel for ``system``, or None when a port law has no C form."""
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
        forces.append(f"    F[{i}] = law_{i}(dv[{2 * i + 1}]);  /* port {port} */")
    if model.nf:
        forces.insert(
            0, f"    double dv[2 * {name.upper()}_NF];\n    {name}_port_kinematics(x, u, p, dv);"
        )
    else:
        forces = ["    (void)x; (void)u; (void)p; (void)F;"]
    model_c = "\n".join(
        line for line in source.read_text().splitlines() if not line.startswith('#include "')
    )
    values = {
        "NAME": name,
        "PREFIX": name.upper(),
        "VERSION": str(GENERATOR_VERSION),
        "ANCHOR": str(ANCHOR),
        "MODEL_H": header.read_text(),
        "MODEL_C": model_c,
        "LAWS": "\n".join(laws),
        "PORT_FORCES": "\n".join(forces),
        "ROAD_BUMP": str(ROAD_BUMP),
        "ROAD_TABLE": str(ROAD_TABLE),
        "INPUT_FILL": _input_fill(system),
    }
    text = _KERNEL
    for key, value in values.items():
        text = text.replace(f"@{key}@", value)
    return text


def _input_fill(system: ClosedLoop) -> str:
    """C lines filling the stage-time inputs of one run from the road, per input role."""
    from halfcar_opt.engine.excitation import _road_role

    lines = []
    for i, input_name in enumerate(system.model.inputs):
        role = _road_role(input_name)
        if role is None:
            continue  # inputs other than the road stay 0
        where, rate = role[:2]
        off = "off[r]" if where == "rear" else "0.0"
        lines.append(
            f"            road_fill(kind, rp, n_harm, {int(rate)}, n_ts, ts, speed[r], {off}, uniform, "
            f"Wr + {i}, NU, sc, sc + n_harm, sc + 2 * n_harm, sc + 3 * n_harm);  /* {input_name} */"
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
    part = f"{stem}_{key[:20]}.{os.getpid()}"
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


_DOUBLE_P = ctypes.POINTER(ctypes.c_double)


class NativeRollout:
    """RK4 runs of ``system`` under ``excitation`` on the output grid ``t`` [s], compiled C.

    Build with :meth:`create` (None when there is no compiler or a law has no C form).
    """

    def __init__(
        self, system: ClosedLoop, excitation: Excitation, t: np.ndarray, substeps: int, lib: Path
    ):
        self.system, self.excitation, self.model = system, excitation, system.model
        self.t, self.substeps = t, int(substeps)
        frac = np.arange(self.substeps) / self.substeps
        fine = np.append((t[:-1, None] + np.diff(t)[:, None] * frac).ravel(), t[-1])
        self.h = np.ascontiguousarray(np.diff(fine))
        self.ts = np.empty(2 * fine.size - 1)
        self.ts[0::2], self.ts[1::2] = fine, (fine[:-1] + fine[1:]) / 2
        self.n_steps = self.h.size
        self.kind, self.road_params, self.n_harm = _road_kind(excitation)
        # the recurrence needs equally spaced stage times (to rounding): otherwise sin/cos at every point
        even = self.ts[0] + np.arange(self.ts.size) * (
            (self.ts[-1] - self.ts[0]) / (self.ts.size - 1)
        )
        self.uniform = int(
            np.max(np.abs(self.ts - even)) <= 8 * np.finfo(float).eps * np.max(np.abs(self.ts))
        )
        self._lib = ctypes.CDLL(str(lib))
        self._fn = getattr(self._lib, f"{self.model.module.NAME}_engine_rollout")
        i, d = ctypes.c_int, ctypes.c_void_p
        self._fn.argtypes = [i, i, i, d, d, i, d, d, d, d, i, d, i, d, d, d, d, d, d, d, d]
        self._fn.restype = None

    @classmethod
    def create(
        cls, system: ClosedLoop, excitation: Excitation, t: np.ndarray, substeps: int
    ) -> NativeRollout | None:
        """The compiled rollout, or None (no C compiler, a law without a C form, no derived C)."""
        source = kernel_source(system)
        if source is None:
            return None
        lib = compile_cached(source, f"{system.model.module.NAME}_engine")
        return None if lib is None else cls(system, excitation, t, substeps, lib)

    def run(self, P: np.ndarray, speeds: np.ndarray, X0: np.ndarray) -> tuple[np.ndarray, ...]:
        """Runs with parameters ``P`` (n, np), speeds [m/s] (n) and initial states ``X0`` (n, nx).

        Returns X (n, n_out, nx), U (n, n_out, nu), F (n, n_out, nf), Y (n, n_out, ny) and the
        per-run index of the first non-finite state (-1 if none).
        """
        m = self.model
        P = np.ascontiguousarray(P, dtype=float)
        X0 = np.ascontiguousarray(X0, dtype=float)
        speeds = np.ascontiguousarray(speeds, dtype=float)
        n, n_out = speeds.size, self.t.size
        off = np.ascontiguousarray([float(wheelbase(m, p)) for p in P])
        yoff = np.ascontiguousarray([m.output_offset(p) for p in P], dtype=float).reshape(n, m.ny)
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
        X = np.empty((n, n_out, m.nx))
        U = np.empty((n, n_out, max(m.nu, 1)))
        F = np.empty((n, n_out, max(m.nf, 1)))
        Y = np.empty((n, n_out, m.ny))
        status = np.empty(n, dtype=np.intc)
        work = np.empty(
            self.ts.size * max(m.nu, 1) + 4 * max(self.n_harm, 1)
        )  # per call: calls may overlap
        a = [
            arr.ctypes.data
            for arr in (
                self.ts,
                self.h,
                X0,
                P,
                speeds,
                off,
                self.road_params,
                u_in,
                yoff,
                X,
                U,
                F,
                Y,
                status,
                work,
            )
        ]
        self._fn(
            n,
            self.n_steps,
            self.substeps,
            a[0],
            a[1],
            self.uniform,
            a[2],
            a[3],
            a[4],
            a[5],
            self.kind,
            a[6],
            self.n_harm,
            a[7],
            a[8],
            a[9],
            a[10],
            a[11],
            a[12],
            a[13],
            a[14],
        )
        return X, U[:, :, : m.nu], F[:, :, : m.nf], Y, status
