"""Sparse regression (SINDy-style) of the residual force on a library of terms in local variables.

The fallback when no named effect of the catalogue explains the residual.  Output-error form, so
no noisy data is differentiated: at every distinct pair of connection points of the spec's
two-point elements (``top``, ``bottom``: a spring and a damper in parallel share one) a force

    F_extra = sum_k theta_k phi_k(dd, v),   dd = d - d0 (deflection about static), v = d'

is added to the baseline spec as an ordinary element (derived like any candidate), with every
``theta_k = 0``.  The sensitivities ``S_k = dY/dtheta_k`` along the baseline trajectory (one
batched simulation) carry a unit of force in term ``k`` through the model's dynamics to the
measured channels, so the baseline residual is, to first order, the linear regression
``r = sum_k theta_k S_k + sum_j dp_j S_j`` (``p_j`` the baseline's fitted parameters, never
thresholded: they absorb the linear part).  Sequentially thresholded least squares (STLSQ,
Brunton, Proctor & Kutz, PNAS 2016) on the estimation samples, on normalised columns, for a
path of thresholds; the support is chosen on the validation samples (relative reduction of the
scaled residual's mean square minus :data:`TERM_PENALTY` per term).  The chosen terms then form
an augmentation that the pipeline fits like any candidate (nonlinear output error, jointly with
the baseline's parameters), and the formula is reported with the refitted coefficients.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from halfcar_opt.diagnose.candidates import Augmentation, Context, add_parallel, name_model
from halfcar_opt.diagnose.fitting import (
    FitData,
    FreeParam,
    MeasurementTerm,
    Plant,
    PlantFit,
    sensitivities,
)
from halfcar_opt.engine.specedit import add_parameter, clone, model_of

#: Validation penalty per library term kept (share of the baseline's scaled mean square).
TERM_PENALTY = 0.005
#: Smallest validation reduction for a formula to be reported.
ACCEPT = 0.02
#: Thresholds of the STLSQ path, relative to the largest normalised coefficient.
THRESHOLDS = np.geomspace(1e-3, 0.9, 24)


@dataclass(frozen=True)
class Term:
    """A library term: printed name, spec expression (``D`` = deflection about static, ``v``),
    powers of length and velocity (for its coefficient's unit), and the §3 word it belongs to."""

    name: str
    expr: str
    length_power: int
    velocity_power: int
    effect: str | None


def library(stats) -> list[Term]:
    """The library at one location, from the baseline's motion there (``ElementStats``)."""
    eps = max(0.05 * stats.v_std, 1e-12)
    gc, ge = 0.7 * max(stats.d_max, 1e-12), 0.7 * max(-stats.d_min, 1e-12)
    return [
        Term("d^2", "D^2", 2, 0, "progressive_spring"),
        Term("d^3", "D^3", 3, 0, "progressive_spring"),
        Term(f"max(d - {gc:.3g}, 0)", f"max(D - {gc!r}, 0)", 1, 0, "bump_stop"),
        Term(f"min(d + {ge:.3g}, 0)", f"min(D + {ge!r}, 0)", 1, 0, "bump_stop"),
        Term(f"tanh(v/{eps:.3g})", f"tanh(v/{eps!r})", 0, 0, "coulomb_friction"),
        Term("|v|", "abs(v)", 0, 1, "asymmetric_damping"),
        Term("v|v|", "v*abs(v)", 0, 2, None),
        Term("v^3", "v^3", 0, 3, None),
        Term("d*v", "D*v", 1, 1, None),
        Term("d|v|", "D*abs(v)", 1, 1, None),
    ]


@dataclass
class LibrarySite:
    """Where extra force terms act: the elements between one pair of points."""

    name: str
    elements: list[str]
    d0: float
    terms: list[Term]
    params: list[str]


@dataclass
class SindyResult:
    """The sparse formula: kept terms per location with (linearised) coefficients and scores."""

    locations: list[LibrarySite]
    kept: list[
        tuple[LibrarySite, Term, str, float, float]
    ]  # location, term, parameter, coefficient,
    # share of the explained (linearised) residual
    gain: float  # validation reduction of the scaled mean square (linearised)
    path: list[dict]
    units: tuple[str, str]
    #: why the regression could not run (the library model cannot be built or simulated)
    error: str = ""

    @property
    def effect(self) -> str | None:
        """The §3 word of the leading term (None: no named effect has this form)."""
        return self.kept[0][1].effect if self.kept else None

    def without(self, params: set[str]) -> SindyResult:
        """The formula with the terms of coefficients ``params`` left out."""
        return SindyResult(
            self.locations,
            [k for k in self.kept if k[2] not in params],
            self.gain,
            self.path,
            self.units,
            self.error,
        )

    def augmentation(self, base: dict) -> Augmentation:
        """The kept terms as an augmentation of the baseline spec (start: linearised coefficients)."""
        data = clone(base)
        free, where = [], []
        for loc in self.locations:
            mine = [(t, p, c) for lo, t, p, c, _ in self.kept if lo is loc]
            if not mine:
                continue
            _add_location(data, loc, [t for t, _, _ in mine], [p for _, p, _ in mine], self.units)
            free += [FreeParam(p, c, max(abs(c), 1e-12)) for _, p, c in mine]
            where.append(loc.name)
        name_model(data, "sindy")
        return Augmentation("sindy", data, free, where=where)


def formula(kept: list[tuple[str, Term, float, float]], units: tuple[str, str]) -> str:
    """``F_<location> = c1 term1 + ...`` with units; ``kept`` = (location, term, value, stderr)."""
    out = []
    for loc in dict.fromkeys(k[0] for k in kept):
        parts = [
            f"{v:+.4g}{'' if not np.isfinite(se) else f' (±{se:.2g})'} [{coefficient_unit(t, units)}]"
            f" * {t.name}"
            for lo, t, v, se in kept
            if lo == loc
        ]
        out.append(f"F_extra at {loc} = " + " ".join(parts))
    return "; ".join(out)


def coefficient_unit(term: Term, units: tuple[str, str]) -> str:
    """Unit of a term's coefficient: force / (length^a (length/s)^b)."""
    length, force = units
    den = []
    if term.length_power:
        den.append(length if term.length_power == 1 else f"{length}^{term.length_power}")
    if term.velocity_power:
        vel = f"({length}/s)"
        den.append(vel if term.velocity_power == 1 else f"{vel}^{term.velocity_power}")
    return force if not den else f"{force}/({' '.join(den)})"


def spec_units(data: dict) -> tuple[str, str]:
    """(length, force) units of a spec: its first coordinate's, and the unit of an input that
    drives a point force (the data's units for electrical analogues), else N."""
    coords = data.get("coordinates", {})
    length = next((str(c.get("unit", "m")) for c in coords.values()), "m")
    inputs = data.get("inputs", {})
    for e in data.get("elements", {}).values():
        if e.get("type") == "force" and str(e.get("force", "")).strip() in inputs:
            return length, str(inputs[str(e["force"]).strip()].get("unit", "N"))
    return length, "N"


def _locations(base: dict, ctx: Context) -> list[LibrarySite]:
    groups: dict[tuple[str, str], list[str]] = {}
    for name, e in base.get("elements", {}).items():
        if e.get("type") in ("spring", "damper", "tyre") and name in ctx.elements:
            groups.setdefault((e["top"], e["bottom"]), []).append(name)
    out = []
    for names in groups.values():
        terms = library(_merged(ctx, names))
        out.append(
            LibrarySite(
                "/".join(names),
                names,
                ctx.elements[names[0]].d0,
                terms,
                [f"sx{k}_{names[0]}" for k in range(len(terms))],
            )
        )
    return out


def _merged(ctx: Context, names: list[str]):
    """The motion statistics of a location (its elements share deflection; force: the largest)."""
    s = ctx.elements[names[0]]
    return replace(s, force_scale=max(ctx.elements[n].force_scale for n in names))


def _add_location(
    data: dict, loc: LibrarySite, terms: list[Term], params: list[str], units: tuple[str, str]
) -> None:
    d0 = f"d0x_{loc.elements[0]}"
    add_parameter(data, d0, loc.d0, units[0], f"static deflection at {loc.name} (fixed)")
    for t, p in zip(terms, params, strict=True):
        add_parameter(
            data,
            p,
            0.0,
            coefficient_unit(t, units),
            f"sparse-regression coefficient of {t.name} at {loc.name}",
        )
    force = " + ".join(
        f"{p}*({t.expr.replace('D', f'(d - {d0})')})" for t, p in zip(terms, params, strict=True)
    )
    add_parallel(data, loc.elements[0], f"sindy_{loc.elements[0]}", force)


def stlsq(
    A: np.ndarray, b: np.ndarray, keep: np.ndarray, threshold: float, iters: int = 10
) -> np.ndarray:
    """Sequentially thresholded least squares: ``A x ~ b``; columns in ``keep`` are never dropped."""
    active = np.ones(A.shape[1], bool)
    x = np.zeros(A.shape[1])
    for _ in range(iters):
        x = np.zeros(A.shape[1])
        x[active] = np.linalg.lstsq(A[:, active], b, rcond=None)[0]
        small = (np.abs(x) < threshold) & ~keep
        if not np.any(small & active):
            break
        active &= ~small
    return x


def sparse_regression(
    base: dict,
    ctx: Context,
    baseline: PlantFit,
    base_free: list[FreeParam],
    x0: dict[str, float],
    data: FitData,
    sub: int,
    measurement: list[MeasurementTerm] | None = None,
) -> SindyResult:
    """Regress the baseline residual on the library at every location (see module docstring);
    ``measurement``: the baseline's sensor terms (of effects accepted before), kept as fitted."""
    locs = _locations(base, ctx)
    units = spec_units(base)
    aug = clone(base)
    for loc in locs:
        _add_location(aug, loc, loc.terms, loc.params, units)
    name_model(aug, "library")
    model, _ = model_of(aug, header="diagnose sparse-regression library")
    plant = Plant(model, data, measurement=measurement or [], substeps=sub)
    p = plant.parameters({**ctx.values, **x0})
    Y0 = plant.simulate(p)
    lib = [q for loc in locs for q in loc.params]
    base_names = [f.name for f in base_free if f.name in plant.param_names]
    steps = [_probe(ctx, loc, t) for loc in locs for t in loc.terms]
    steps += [1e-4 * f.scale for f in base_free if f.name in plant.param_names]
    S = sensitivities(plant, p, lib + base_names, np.array(steps), Y0)
    w = 1.0 / data.scale[:, None]
    S = np.nan_to_num(S * w[None])
    r = (data.Y - Y0) * w

    def rows(mask):
        return S[:, :, mask].reshape(S.shape[0], -1).T, r[:, mask].ravel()

    A_est, b_est = rows(data.est)
    A_val, b_val = rows(data.val)
    norm = np.maximum(np.linalg.norm(A_est, axis=0), 1e-300)
    keep = np.zeros(A_est.shape[1], bool)
    keep[len(lib) :] = True
    usable = np.linalg.norm(A_est, axis=0) > 0
    A_est, A_val = A_est / norm, A_val / norm
    ms0 = float(b_val @ b_val) / b_val.size
    # the linear part alone (the baseline's parameters refitted): the reference for the terms
    ref = stlsq(A_est, b_est, keep, np.inf)
    ms_ref = float(np.sum((b_val - A_val @ ref) ** 2)) / b_val.size
    full = stlsq(A_est[:, usable], b_est, keep[usable], 0.0)
    top = float(np.max(np.abs(full[~keep[usable]]), initial=0.0))
    path, best, best_score = [], (0.0, np.zeros(A_est.shape[1])), -np.inf
    for th in THRESHOLDS * top:
        x = np.zeros(A_est.shape[1])
        x[usable] = stlsq(A_est[:, usable], b_est, keep[usable], th)
        n_terms = int(np.count_nonzero(x[: len(lib)]))
        ms = float(np.sum((b_val - A_val @ x) ** 2)) / b_val.size
        gain = (ms_ref - ms) / max(ms0, 1e-300)
        path.append({"threshold": float(th), "terms": n_terms, "val_gain": gain})
        score = gain - TERM_PENALTY * n_terms
        if n_terms and score > best_score:
            best, best_score = (gain, x), score
    gain, x = best
    coef = x / norm
    kept = []
    flat = [(loc, t, q) for loc in locs for t, q in zip(loc.terms, loc.params, strict=True)]
    total = float(np.sum(np.abs(x[: len(lib)]))) or 1.0
    for k, (loc, t, q) in enumerate(flat):
        if coef[k] != 0 and gain >= ACCEPT:
            kept.append((loc, t, q, float(coef[k]), float(abs(x[k]) / total)))
    kept.sort(key=lambda k: -k[4])
    return SindyResult(locs, kept, float(gain), path, units)


def _probe(ctx: Context, loc: LibrarySite, term: Term) -> float:
    """A finite-difference step for a term's coefficient: 1e-4 of the location's force scale
    at the term's typical size."""
    s = _merged(ctx, loc.elements)
    size = (max(s.d_std, 1e-12) ** term.length_power) * (max(s.v_std, 1e-12) ** term.velocity_power)
    return 1e-4 * s.force_scale / max(size, 1e-300)
