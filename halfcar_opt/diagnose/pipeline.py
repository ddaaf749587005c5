"""The whole diagnosis: baseline fit, residual location, candidate fits, verdict on validation data."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import sympy as sp

from derive.spec import load_spec
from halfcar_opt.diagnose import candidates as cands
from halfcar_opt.diagnose.decide import (
    ACCEPT,
    CORR_MAX,
    FALLBACK_EXCESS,
    Verdict,
    decide,
    decide_fallback,
    effect_entry,
    evidence,
    flag_inseparable,
    near_tie_text,
    unexplained,
)
from halfcar_opt.diagnose.fitting import (
    FitData,
    FreeParam,
    MeasurementTerm,
    Plant,
    PlantFit,
    channel_nrmse,
    fit,
)
from halfcar_opt.diagnose.locate import ResidualAnalysis, locate
from halfcar_opt.diagnose.sindy import SindyResult, sparse_regression, spec_units
from halfcar_opt.engine.dampers import DamperLaw
from halfcar_opt.engine.parallel import map_jobs
from halfcar_opt.engine.recording import Recording
from halfcar_opt.engine.specedit import clone, model_of, read_spec_data
from halfcar_opt.errors import UserError, numerical_warnings

MIN_SAMPLES = 300
COND_MAX = 1e4
#: RK4 substeps per sample: at least MIN_SUBSTEPS, at most MAX_SUBSTEPS, so that
#: h |lambda_max| <= STEP_REACH on the fit's own linearisation (see :func:`_substeps`).
MIN_SUBSTEPS = 2
MAX_SUBSTEPS = 64
STEP_REACH = 0.5
#: Largest change of a fit's score (validation MSE change relative to the reference fit's, mean
#: over channels) and of its own validation MSE (relative) when it is replayed with twice the
#: substeps; a fit that changes more is refitted finer once, then refused.
STEP_TOL = 0.005
STEP_TOL_OWN = 0.1
#: Expected relative standard error above which a parameter is held at its spec value.
REL_SE_MAX = 1.0
#: Most effects accepted one after another (rounds of accept, refit, look again).
MAX_ROUNDS = 4


@dataclass
class CandidateFit:
    """One fitted candidate with its validation scores."""

    effect: str
    aug: cands.Augmentation
    result: PlantFit | None
    spec_path: Path | None
    val_nrmse: np.ndarray | None
    val_mse: np.ndarray | None
    n_added: int
    seconds: float
    error: str = ""
    score: float = float("nan")
    evidence: dict = field(default_factory=dict)
    #: RK4 substeps per sample the candidate was fitted with (from its own stiffness)
    substeps: int = 0
    #: the replay with twice the substeps (:func:`step_check`)
    step_check: dict | None = None


@dataclass
class Diagnosis:
    """Everything ``diagnose`` found (see :mod:`halfcar_opt.diagnose.report`)."""

    data: FitData
    base_spec: Path
    nominal: PlantFit
    baseline: PlantFit
    location: ResidualAnalysis
    variables: dict[str, np.ndarray]
    candidates: list[CandidateFit]
    verdict: Verdict
    seconds: float
    numerical: list[str] = field(default_factory=list)
    #: how the record's time column sits on its uniform grid (:attr:`Recording.time_grid`)
    time_grid: dict = field(default_factory=dict)
    #: parameters fixed (with the reason), pairs the data cannot separate, the baseline's step check
    identifiability: dict = field(default_factory=dict)


def _masks(
    n: int,
    burn: int,
    est_window: tuple[int, int] | None,
    val_window: tuple[int, int] | None,
    blocks: int = 9,
) -> tuple[np.ndarray, np.ndarray]:
    est = np.zeros(n, bool)
    val = np.zeros(n, bool)
    if est_window or val_window:
        if not (est_window and val_window):
            raise UserError("give both --est and --val windows, or neither")
        est[est_window[0] : est_window[1]] = True
        val[val_window[0] : val_window[1]] = True
        est &= ~val
    else:
        edges = np.linspace(burn, n, blocks + 1).astype(int)
        for b in range(blocks):
            (val if b % 3 == 2 else est)[edges[b] : edges[b + 1]] = True
    est[:burn] = False
    val[:burn] = False
    for a, b in ((est, "estimation"), (val, "validation")):
        if a.sum() < 100:
            raise UserError(
                f"the record is too short to split: {a.sum()} {b} samples after the "
                f"first {burn} (need at least 100 in each part)"
            )
    return est, val


def prepare(
    rec: Recording,
    model_inputs: list[str],
    outputs: list[str],
    channels: list[str] | None,
    est_window: tuple[float, float] | None = None,
    val_window: tuple[float, float] | None = None,
    burn_s: float = 0.2,
) -> FitData:
    """Inputs (with derived rates and drift time), channels and masks from a recording."""
    n = rec.t.size
    if n < MIN_SAMPLES:
        raise UserError(
            f"{rec.source}: {n} samples is too short to split into estimation and "
            f"validation parts (need at least {MIN_SAMPLES})"
        )
    base_inputs = [u for u in model_inputs if not u.endswith("_dot") and u != cands.DRIFT_INPUT]
    missing = [u for u in base_inputs if u not in rec.channels]
    if missing:
        raise UserError(
            f"{rec.source}: the spec's input(s) {missing} are not in the recording "
            f"(columns: {', '.join(rec.channels)}); rename columns with --map OLD=NEW"
        )
    inputs = {u: rec.channels[u] for u in base_inputs}
    if all(np.std(v) <= 1e-12 * max(np.max(np.abs(v)), 1e-300) for v in inputs.values()):
        raise UserError(
            f"{rec.source}: the inputs {base_inputs} are constant: they do not excite the "
            "model, nothing can be identified"
        )
    for u in base_inputs:
        inputs[f"{u}_dot"] = np.gradient(inputs[u], rec.t)
    inputs[cands.DRIFT_INPUT] = rec.t - 0.5 * (rec.t[0] + rec.t[-1])
    if channels is None:
        channels = [c for c in rec.channels if c not in base_inputs]
    unknown = [c for c in channels if c not in outputs]
    if unknown:
        raise UserError(
            f"{rec.source}: the spec cannot predict channel(s) {unknown} (its outputs: "
            f"{', '.join(o for o in outputs if o not in base_inputs)}); select channels "
            "with --channels or rename them with --map"
        )
    absent = [c for c in channels if c not in rec.channels]
    if absent:
        raise UserError(f"{rec.source}: no channel(s) {absent} in the recording")
    if not channels:
        raise UserError(f"{rec.source}: no measured channel besides the inputs {base_inputs}")
    Y = np.stack([rec.channels[c] for c in channels])
    burn = round(burn_s * rec.fs)

    def idx(w):
        return (
            None
            if w is None
            else (int(np.searchsorted(rec.t, w[0])), int(np.searchsorted(rec.t, w[1])))
        )

    est, val = _masks(n, burn, idx(est_window), idx(val_window))
    return FitData(rec.t, inputs, list(channels), Y, est, val, source=str(rec.source))


def _substeps(model, p: np.ndarray, dt: float) -> int:
    """RK4 substeps per sample so that h |lambda_max| <= :data:`STEP_REACH` on the linearisation
    of ``model`` at its parameters ``p`` (a candidate's own stiffness: a tanh friction's slope
    F_c/v_eps is its linearisation at rest), within [:data:`MIN_SUBSTEPS`, :data:`MAX_SUBSTEPS`]."""
    try:
        lam = np.max(np.abs(np.linalg.eigvals(model.linearize(p[: model.np])["A"])))
    except Exception:
        lam = 0.0
    if not np.isfinite(lam):
        lam = 0.0
    return int(np.clip(np.ceil(lam * dt / STEP_REACH), MIN_SUBSTEPS, MAX_SUBSTEPS))


def step_check(res: PlantFit, data: FitData, ref: PlantFit | None = None) -> dict:
    """Replay the fit ``res`` with twice its RK4 substeps (CasADi's virtual machine, no compile):
    the change of its score (validation MSE change relative to the MSE of ``ref``, the model it
    is scored against; ``res`` itself when None) and of its own validation MSE, means over
    channels, and whether they are within :data:`STEP_TOL` and :data:`STEP_TOL_OWN` (a
    non-finite replay fails)."""
    plant = res.plant
    fine = Plant(
        plant.model,
        data,
        measurement=plant.measurement,
        substeps=2 * plant.substeps,
        compiled=False,
    )
    try:
        Y2 = fine.simulate(res.p)
    except (RuntimeError, UserError):
        Y2 = np.full_like(res.Y, np.nan)

    def mse(Y: np.ndarray) -> np.ndarray:
        return np.mean((data.Y - Y)[:, data.val] ** 2, axis=1)

    m1, m2 = mse(res.Y), mse(Y2)
    m_ref = m1 if ref is None else mse(ref.Y)
    score = float(np.mean(np.abs(m2 - m1) / np.maximum(m_ref, 1e-300)))
    own = float(np.mean(np.abs(m2 - m1) / np.maximum(m1, 1e-300)))
    ok = bool(np.isfinite(own) and score <= STEP_TOL and own <= STEP_TOL_OWN)
    return {
        "substeps": plant.substeps,
        "check_substeps": fine.substeps,
        "score_change": score if np.isfinite(score) else None,
        "val_mse_change": own if np.isfinite(own) else None,
        "ok": ok,
    }


def choose_free(
    plant: Plant, p: np.ndarray, names: list[str], mask: np.ndarray
) -> tuple[list[str], dict[str, str]]:
    """Drop parameters that the data cannot separate (lengths first, then masses) until the
    column-normalised sensitivities have condition <= COND_MAX; returns the kept names and, per
    dropped one, the reason (the parameters of the degenerate direction it was dropped from)."""
    free = [
        FreeParam(n, p[plant.param_names.index(n)], max(abs(p[plant.param_names.index(n)]), 1e-9))
        for n in names
    ]
    idx = [plant.param_names.index(f.name) for f in free]
    P = []
    for i in idx:
        q = p.copy()
        q[i] += 1e-5 * free[idx.index(i)].scale
        P.append(q)
    Y0 = plant.simulate(p)
    Ys = plant.simulate_many(np.column_stack(P))
    w = 1 / plant.data.scale[:, None]
    J = np.column_stack([((Yi - Y0) * w)[:, mask].ravel() / 1e-5 for Yi in Ys])
    units = dict(zip(plant.model.param_names, plant.model.param_units, strict=True))
    order = sorted(
        range(len(names)),
        key=lambda k: (
            0 if units.get(names[k]) == "m" else 1 if units.get(names[k]) == "kg" else 2,
            k,
        ),
    )
    keep = list(range(len(names)))
    fixed: dict[str, str] = {}
    while keep:
        Jn = J[:, keep] / np.maximum(np.linalg.norm(J[:, keep], axis=0), 1e-300)
        _, s, Vt = np.linalg.svd(Jn, full_matrices=False)
        if (
            s[-1] > 0
            and s[0] / s[-1] <= COND_MAX
            and np.all(np.linalg.norm(J[:, keep], axis=0) > 0)
        ):
            break
        dead = [k for k in keep if np.linalg.norm(J[:, k]) == 0]
        drop = dead[0] if dead else next(k for k in order if k in keep)
        if dead:
            fixed[names[drop]] = "it has no effect on the measured channels"
        else:
            v = np.abs(Vt[-1])
            partners = [names[keep[j]] for j in np.flatnonzero(v >= 0.1 * v.max())]
            fixed[names[drop]] = (
                f"held at its spec value (lengths first, then masses) while the column-normalised "
                f"sensitivities have condition number {s[0] / max(s[-1], 1e-300):.2g} > "
                f"{COND_MAX:g}: the data fix only a combination of {', '.join(partners)}"
                + (
                    ", so the values fitted for the others are relative to it"
                    if names[drop] in partners
                    else ""
                )
            )
        keep.remove(drop)
    # pairs the data cannot separate: correlation of the expected estimates near +-1 (lengths
    # first, then masses, are held: the data fix only the ratio to the partner)
    while len(keep) > 1:
        C = np.linalg.pinv(J[:, keep].T @ J[:, keep])
        sd = np.sqrt(np.maximum(np.diag(C), 1e-300))
        R = C / np.outer(sd, sd)
        np.fill_diagonal(R, 0.0)
        i, j = np.unravel_index(int(np.argmax(np.abs(R))), R.shape)
        if abs(R[i, j]) < CORR_MAX:
            break
        a, b = keep[i], keep[j]
        drop, other = (a, b) if order.index(a) < order.index(b) else (b, a)
        fixed[names[drop]] = (
            f"not separable from {names[other]} (expected correlation {R[i, j]:+.4f}): the data fix "
            f"only their ratio, so it is held at its spec value and {names[other]} is relative to it"
        )
        keep.remove(drop)
    # practical identifiability: a parameter whose expected standard error (from the nominal
    # residual, an upper bound of the noise) exceeds REL_SE_MAX of its value is not fixed by the
    # data at all (a rod mass far above the excited band); parameters at zero have no relative scale
    r = ((plant.data.Y - Y0) * w)[:, mask].ravel()
    s2 = float(r @ r) / max(r.size, 1)
    while keep:
        Jk = J[:, keep]
        rel = np.sqrt(np.maximum(np.diag(np.linalg.pinv(Jk.T @ Jk)), 0) * s2)
        rel[[p[plant.param_names.index(names[k])] == 0 for k in keep]] = 0.0
        worst = int(np.argmax(rel))
        if not rel[worst] > REL_SE_MAX:
            break
        fixed[names[keep[worst]]] = (
            f"the data do not fix it: its expected standard error is {rel[worst]:.2g} times its "
            f"value (its effect on the measured channels is below the residual level), so it is "
            f"held at its spec value"
        )
        keep.pop(worst)
    return [names[k] for k in keep], fixed


def _element_variables(
    spec_path: Path, model, X: np.ndarray, p: np.ndarray, U: np.ndarray, dt: float
) -> tuple[dict[str, np.ndarray], dict[str, cands.ElementStats]]:
    """Deflection, its rate and force of every two-point element along the baseline trajectory."""
    spec = load_spec(spec_path)
    q = [sp.Symbol(c, real=True) for c in model.coordinates]
    psyms = [spec.symbols[n] for n in model.param_names]
    usyms = [sp.Symbol(n, real=True) for n in model.inputs]
    heights = {pt.name: pt.expr for pt in spec.points}
    qx = X[: model.nq]
    x_eq = model.x_equilibrium(p[: model.np])[: model.nq]
    variables, stats = {}, {}
    for e in spec.elements:
        if e.type == "force":
            continue

        def h(name):
            return sp.Integer(0) if name == "ground" else heights.get(name, spec.symbols.get(name))

        dexpr = h(e.bottom) - h(e.top)
        fd = sp.lambdify([q, psyms, usyms], dexpr, "numpy")
        d = np.broadcast_to(
            np.asarray(fd(list(qx), list(p[: model.np]), list(U)), float), X.shape[1:]
        ).copy()
        u0 = np.zeros(len(usyms))
        d_static = float(fd(list(x_eq), list(p[: model.np]), list(u0)))
        v = np.gradient(d, dt)
        fexpr = e.force if e.force is not None else sp.Integer(0)
        ff = sp.lambdify(
            [sp.Symbol("d", real=True), sp.Symbol("v", real=True), psyms, usyms], fexpr, "numpy"
        )
        F = np.broadcast_to(np.asarray(ff(d, v, list(p[: model.np]), list(U)), float), d.shape)
        dd = d - d_static
        stats[e.name] = cands.ElementStats(
            d_static,
            float(np.std(dd)),
            float(np.max(dd)),
            float(np.min(dd)),
            float(np.std(v)),
            float(max(np.std(F), 1e-9)),
        )
        variables[f"d_{e.name}"] = dd
        variables[f"v_{e.name}"] = v
        variables[f"sign_v_{e.name}"] = np.tanh(v / max(0.05 * np.std(v), 1e-300))
        if e.type == "tyre":
            variables[f"load_{e.name}"] = F
    return variables, stats


def diagnose(
    rec: Recording,
    spec: str | Path,
    law: DamperLaw | None,
    *,
    channels: list[str] | None = None,
    est_window: tuple[float, float] | None = None,
    val_window: tuple[float, float] | None = None,
    effects: list[str] | None = None,
    fit_names: list[str] | None = None,
    estimate_x0: bool = True,
    progress=None,
) -> Diagnosis:
    """Diagnose the mismatch between ``spec`` (with damper ``law``) and recording ``rec``.

    ``estimate_x0``: fit the initial state with the baseline's parameters (and score from the
    first sample); otherwise start at static equilibrium and leave the first 0.2 s out.
    ``progress(text, planned)`` is called as each step begins (``planned``: steps announced from
    it on, see :class:`halfcar_opt.engine.progress.Steps`).  Floating-point warnings of trial
    steps and diverging candidates are gathered into :attr:`Diagnosis.numerical`, not shown raw.
    """
    notes: list[str] = []
    with numerical_warnings(notes):
        d = _diagnose(
            rec,
            spec,
            law,
            channels=channels,
            est_window=est_window,
            val_window=val_window,
            effects=effects,
            fit_names=fit_names,
            estimate_x0=estimate_x0,
            progress=progress,
        )
    d.numerical = notes
    return d


def _diagnose(
    rec: Recording,
    spec: str | Path,
    law: DamperLaw | None,
    *,
    channels: list[str] | None,
    est_window: tuple[float, float] | None,
    val_window: tuple[float, float] | None,
    effects: list[str] | None,
    fit_names: list[str] | None,
    estimate_x0: bool,
    progress,
) -> Diagnosis:
    start = time.perf_counter()
    say = progress or (lambda *_: None)  # (text, planned steps): see engine.progress.Steps
    unknown = [e for e in effects or [] if e not in cands.REGISTRY]
    if unknown:
        raise UserError(
            f"unknown effect(s) {unknown} (expected some of: {', '.join(cands.EFFECTS)})"
        )
    raw, _ = read_spec_data(spec)
    base_data, _added = cands.baseline_spec(raw, law)
    base_model, base_path = model_of(base_data, header=f"diagnose baseline of {spec}")
    for q in base_model.free:  # stays free when a candidate adds terms in its deflection
        base_data["coordinates"][q]["free"] = True
    data = prepare(
        rec,
        base_model.inputs,
        base_model.outputs,
        channels,
        est_window,
        val_window,
        burn_s=0.0 if estimate_x0 else 0.2,
    )
    sub = _substeps(base_model, base_model.param_defaults, data.dt)
    plant = Plant(base_model, data, substeps=sub)
    p0 = plant.defaults.copy()
    names = fit_names or _default_fit(base_model)
    unknown = [n for n in names if n not in base_model.param_names]
    if unknown:
        raise UserError(
            f"--fit: no parameter(s) {unknown} in the spec (parameters: "
            f"{', '.join(base_model.param_names)})"
        )
    nominal = fit(plant, p0, [], data.est)
    if not np.all(np.isfinite(nominal.Y)):
        raise UserError(
            f"the spec's nominal model diverges on {rec.source}; check units and the damper law"
        )
    if np.max(np.std(nominal.Y[:, data.est | data.val], axis=1)) == 0:
        raise UserError(f"{rec.source}: the inputs do not excite the measured channels of the spec")
    names_all = list(cands.EFFECTS if effects is None else effects)
    # steps announced: this one, the baseline fit and one per candidate (progress with an ETA)
    say("choosing identifiable parameters", 2 + len(names_all))
    names, fixed = choose_free(plant, p0, names, data.est)
    free = [
        FreeParam(
            n,
            p0[plant.param_names.index(n)],
            max(abs(p0[plant.param_names.index(n)]), 1e-9),
            *(_bounds(base_model, n)),
        )
        for n in names
    ]
    say(f"baseline fit of {', '.join(names)}" + (" and the initial state" if estimate_x0 else ""))
    x0_free = _x0_free(plant, p0) if estimate_x0 else []
    baseline = fit(plant, p0, [*free, *x0_free], data.est)
    need = _substeps(base_model, baseline.p, data.dt)
    if need > sub:  # the fitted model is stiffer than the spec's defaults: refit on a finer step
        sub = need
        plant = Plant(base_model, data, substeps=sub)
        baseline = fit(plant, baseline.p, [*free, *x0_free], data.est)
    identifiability = {
        "fixed": fixed,
        "correlated": flag_inseparable(baseline),
        "baseline_step_check": step_check(baseline, data),
    }
    X = plant.states(baseline.p)
    U = plant.U
    variables, stats = _element_variables(base_path, base_model, X, baseline.p, U, data.dt)
    variables["time"] = data.t.copy()
    accs = [i for i, c in enumerate(data.channels) if "acc" in c]
    if accs:
        variables["acc_level"] = np.max(np.abs(data.Y[accs] / data.scale[accs, None]), axis=0)
    mask = data.est | data.val
    loc = locate(
        data.t,
        data.Y,
        baseline.Y,
        data.channels,
        mask,
        {k: v for k, v in data.inputs.items() if k in base_model.inputs and k != cands.DRIFT_INPUT},
        variables,
    )
    ctx = cands.Context(
        values=dict(zip(base_model.param_names, baseline.p.tolist(), strict=False)),
        elements=stats,
        channels=data.channels,
        channel_std=dict(zip(data.channels, data.scale.tolist(), strict=True)),
        duration=float(data.t[-1] - data.t[0]),
        sample_interval=data.dt,
        peak_frequency=max(loc.peak_frequency, 0.5),
        heaviest_body=_heaviest(
            base_data,
            ctx_values=dict(zip(base_model.param_names, baseline.p.tolist(), strict=False)),
        ),
    )
    base_free = [
        FreeParam(f.name, baseline.values[f.name], f.scale, f.lower, f.upper) for f in free
    ]
    # a free coordinate's position integrates every force error: its initial state is refitted
    # with each candidate (else a sensor bias stands in for it); the other states keep the baseline's
    held = {f"x0_{q}" for q in base_model.free} | {f"x0_{q}_dot" for q in base_model.free}
    base_free += [
        FreeParam(f.name, baseline.values[f.name], f.scale) for f in x0_free if f.name in held
    ]
    x0 = {n: baseline.value(n) for n in plant.x0_names}
    fits = _fit_all(names_all, base_data, ctx, base_free, x0, data, sub, loc, [], say, baseline)
    verdict = decide(data, nominal, baseline, fits, loc, free, fixed)
    if verdict.chosen is not None:
        _more_effects(
            verdict, names_all, base_free, x0, ctx, data, sub, base_model, variables, free, say
        )
        inputs = {
            k: v
            for k, v in data.inputs.items()
            if k in base_model.inputs and k != cands.DRIFT_INPUT
        }
        first = (base_data, base_free, loc)
        verdict = (
            _fallback_after_effects(
                verdict, base_free, x0, ctx, data, sub, inputs, variables, first, say
            )
            or verdict
        )
    if (
        verdict.effect in ("none", "parameter_error")
        and unexplained(data, baseline, loc) >= FALLBACK_EXCESS
    ):
        say("no named effect explains the residual: sparse regression on the element library", 1)
        found, refit = _fallback(base_data, ctx, baseline, base_free, x0, data, sub)
        verdict = decide_fallback(data, baseline, verdict, found, refit, loc)
        if found.error:
            verdict.fallback["rejected"] = found.error
    if verdict.fallback and verdict.fallback.get("formula") and not verdict.effects:
        # the formula is the verdict: its entry in verdict.effects, with the formula
        entry = effect_entry(verdict.chosen, data, verdict.before, verdict.before, verdict)
        verdict.effects = [
            {**entry, "effect": verdict.effect, "formula": verdict.fallback["formula"]}
        ]
    return Diagnosis(
        data,
        base_path,
        nominal,
        baseline,
        loc,
        variables,
        fits,
        verdict,
        time.perf_counter() - start,
        time_grid=dict(rec.time_grid),
        identifiability=identifiability,
    )


def _fit_all(
    names: list[str],
    base: dict,
    ctx: cands.Context,
    base_free: list[FreeParam],
    values: dict[str, float],
    data: FitData,
    sub: int,
    loc: ResidualAnalysis,
    carried: list[MeasurementTerm],
    say=None,
    ref: PlantFit | None = None,
) -> list[CandidateFit]:
    """Fit every applicable candidate of ``names`` on top of ``base`` (with the measurement terms
    ``carried`` of effects already accepted); candidates that cannot be built on it are left out."""
    augs = []
    for effect in names:
        entry = cands.REGISTRY[effect]
        if not entry.applies(base):
            continue
        try:
            augs.append(entry.build(base, ctx))
        except UserError:  # e.g. its parameters exist already: an effect accepted before
            continue

    def job(aug: cands.Augmentation):
        def run() -> CandidateFit:
            cf = _fit_candidate(aug, ctx, base_free, values, data, sub, carried, ref)
            cf.aug = None  # its closures stay here; the caller puts it back
            return cf

        return run

    def done(i: int) -> None:
        if say:
            say(f"candidate {augs[i].effect} ({i + 1}/{len(augs)})")

    fits = map_jobs([job(aug) for aug in augs], done)
    for cf, aug in zip(fits, augs, strict=True):
        cf.aug = aug
        cf.evidence = evidence(aug.effect, loc, aug.where)
    return fits


def _more_effects(
    verdict: Verdict,
    names: list[str],
    base_free: list[FreeParam],
    x0: dict[str, float],
    ctx: cands.Context,
    data: FitData,
    sub: int,
    base_model,
    variables: dict,
    free: list[FreeParam],
    say,
) -> None:
    """Accept the verdict's effect, refit, look again on the new residual; repeat until nothing
    passes the validation test, the residual is noise, or :data:`MAX_ROUNDS` effects.  Fills
    ``verdict.effects`` (most important first); ``verdict.chosen``/``after`` become the model
    with every accepted effect."""
    first_before = verdict.before
    chosen, before = verdict.chosen, verdict.before
    entries = [effect_entry(chosen, data, before, first_before, verdict)]
    left = [n for n in names if n != chosen.effect]
    while len(entries) < MAX_ROUNDS and left:
        res = chosen.result
        base, base_free, carried, carry = _accepted_model(chosen, base_free)
        mask = data.est | data.val
        loc = locate(
            data.t,
            data.Y,
            res.Y,
            data.channels,
            mask,
            {
                k: v
                for k, v in data.inputs.items()
                if k in base_model.inputs and k != cands.DRIFT_INPUT
            },
            variables,
        )
        if unexplained(data, res, loc) < FALLBACK_EXCESS:
            break  # the residual is consistent with the noise
        say(
            f"round {len(entries) + 1}: looking again on the residual of {chosen.effect}",
            1 + len(left),
        )
        fits = _fit_all(
            left, base, ctx, base_free, {**x0, **carry}, data, sub, loc, carried, say, res
        )
        nxt = decide(data, res, res, fits, loc, free) if fits else None
        if nxt is None or nxt.chosen is None:
            break
        before, chosen = res, nxt.chosen
        entries.append(effect_entry(chosen, data, before, first_before, nxt))
        left = [n for n in left if n != chosen.effect]
    entries.sort(key=lambda e: -e["error_removed"])
    verdict.effects = entries
    if len(entries) > 1:
        verdict.chosen, verdict.after = chosen, chosen.result
        verdict.summary += (
            " Further effects, each accepted on the residual of the ones before: "
            + "; ".join(
                f"{e['effect'].replace('_', ' ')} at {', '.join(e['where'])} (validation NRMSE "
                f"{e['val_nrmse_before']:.4f} -> {e['val_nrmse_after']:.4f}, confidence "
                f"{e['confidence']})"
                for e in entries
                if e["effect"] != verdict.effect
            )
            + "."
            + "".join(
                near_tie_text(e["effect"], e["near_ties"])
                for e in entries
                if e["effect"] != verdict.effect
            )
        )


def _accepted_model(
    chosen: CandidateFit, base_free: list[FreeParam]
) -> tuple[dict, list[FreeParam], list[MeasurementTerm], dict[str, float]]:
    """The model with the accepted effects as the next round's baseline: spec data with the
    fitted values, the parameters to refit (the baseline's and the effect's, from their fitted
    values), the measurement terms carried on, and every fitted value by name."""
    res = chosen.result
    carry = dict(zip(res.plant.param_names, res.p.tolist(), strict=True))
    free = [
        FreeParam(f.name, carry[f.name], f.scale, f.lower, f.upper)
        for f in [*base_free, *chosen.aug.free]
        if f.name in carry
    ]
    return fitted_data(chosen.aug.data, carry), free, list(res.plant.measurement), carry


def _fallback_after_effects(
    verdict: Verdict,
    base_free: list[FreeParam],
    x0: dict[str, float],
    ctx: cands.Context,
    data: FitData,
    sub: int,
    inputs: dict[str, np.ndarray],
    variables: dict,
    first: tuple[dict, list[FreeParam], ResidualAnalysis],
    say,
) -> Verdict | None:
    """Open world: the accepted effects leave a residual above the noise, so the sparse
    regression looks at it; a formula that passes the validation test becomes one more entry of
    ``verdict.effects`` (``other`` when no §3 word has its form, with the formula).  ``first``:
    the first baseline's spec data, free parameters and residual analysis.  Returns a new
    verdict when the formula alone explains as much as with the effects accepted before."""
    chosen = verdict.chosen
    res = chosen.result
    mask = data.est | data.val
    loc = locate(data.t, data.Y, res.Y, data.channels, mask, inputs, variables)
    if unexplained(data, res, loc) < FALLBACK_EXCESS:
        return None
    say(
        f"residual above the noise after {chosen.effect}: sparse regression on the element library",
        1,
    )
    base, free, carried, carry = _accepted_model(chosen, base_free)
    found, refit = _fallback(base, ctx, res, free, {**x0, **carry}, data, sub, carried)
    after = decide_fallback(data, res, Verdict("none", ""), found, refit, loc)
    verdict.fallback = after.fallback
    if found.error:
        verdict.fallback["rejected"] = found.error
    if after.chosen is None:
        return None
    if after.effect in {e["effect"] for e in verdict.effects}:
        # a refinement of an effect already named (another smoothing of the same friction):
        # the formula is reported in verdict.sindy, the named effects stay
        verdict.fallback["note"] = (
            f"the formula has the form of {after.effect}, already named: reported, not added"
        )
        return None
    # the formula alone on the first baseline: when the effects accepted before add less than the
    # acceptance share to it, they were stand-ins for it (a cubic spring for x|v|): drop them
    alone = _fit_candidate(found.augmentation(first[0]), ctx, first[1], x0, data, sub)
    mse0 = np.mean((data.Y - verdict.before.Y)[:, data.val] ** 2, axis=1)
    if (
        alone.result is not None
        and float(np.mean((alone.val_mse - after.chosen.val_mse) / mse0)) < ACCEPT
    ):
        out = decide_fallback(data, verdict.before, verdict, found, alone, first[2])
        dropped = ", ".join(e["effect"] for e in verdict.effects)
        out.summary += (
            f" The effect(s) accepted before the formula ({dropped}) add less than "
            f"{100 * ACCEPT:.0f}% of the validation error to it: stand-ins for it, dropped."
        )
        return out
    entry = effect_entry(after.chosen, data, res, verdict.before, after)
    entry.update(effect=after.effect, formula=after.fallback["formula"])
    verdict.effects = sorted([*verdict.effects, entry], key=lambda e: -e["error_removed"])
    if verdict.effects[0] is entry:  # the formula removed the most: it leads the verdict
        verdict.effect, verdict.parameters = entry["effect"], entry["parameters"]
    verdict.chosen, verdict.after = after.chosen, after.after
    verdict.summary += f" On the remaining residual: {after.summary}"
    return None


def fitted_data(spec_data: dict, values: dict[str, float]) -> dict:
    """A copy of spec data with every parameter that ``values`` has set to it."""
    out = clone(spec_data)
    for name, entry in out.get("parameters", {}).items():
        if name in values:
            entry["value"] = float(values[name])
    return out


def _fallback(
    base_data: dict,
    ctx: cands.Context,
    baseline: PlantFit,
    base_free: list[FreeParam],
    x0: dict[str, float],
    data: FitData,
    sub: int,
    carried: list[MeasurementTerm] | None = None,
) -> tuple[SindyResult, CandidateFit | None]:
    """Sparse regression, the nonlinear refit of its terms, and one more refit without the terms
    whose refitted coefficient is within two standard errors of zero (``carried``: measurement
    terms of effects accepted before)."""
    try:
        found = sparse_regression(base_data, ctx, baseline, base_free, x0, data, sub, carried)
    except (UserError, RuntimeError) as exc:  # e.g. library terms in a free coordinate
        return SindyResult([], [], 0.0, [], spec_units(base_data), str(exc)[:300]), None
    if not found.kept:
        return found, None
    refit = _fit_candidate(
        found.augmentation(base_data), ctx, base_free, x0, data, sub, carried, baseline
    )
    if refit.result is not None:
        res = refit.result
        weak = {
            q for _, _, q, _, _ in found.kept if abs(res.values[q]) < 2 * res.stderr.get(q, np.inf)
        }
        if weak and len(weak) < len(found.kept):
            found = found.without(weak)
            refit = _fit_candidate(
                found.augmentation(base_data), ctx, base_free, x0, data, sub, carried, baseline
            )
    return found, refit


def _fit_resolved(
    plant: Plant, p: np.ndarray, aug: cands.Augmentation, base_free: list[FreeParam], data: FitData
) -> tuple[PlantFit, Plant]:
    """The candidate's own parameters first, then jointly with the baseline's; while the fitted
    model is stiffer than the plant's step (:func:`_substeps` at the fitted parameters: a friction
    force that grew), rebuild the plant on the finer step and refit (at most twice)."""
    if aug.free:
        p = fit(plant, p, aug.free, data.est, max_iter=12).p
    free = [
        FreeParam(f.name, p[plant.param_names.index(f.name)], f.scale, f.lower, f.upper)
        for f in [*base_free, *aug.free]
        if f.name in plant.param_names
    ]
    res = fit(plant, p, free, data.est, max_iter=6)
    for _ in range(2):
        need = _substeps(plant.model, res.p, data.dt)
        if need <= plant.substeps:
            break
        plant = Plant(plant.model, data, measurement=plant.measurement, substeps=need)
        res = fit(plant, res.p, res.free, data.est, max_iter=6)
    return res, plant


def _x0_free(plant: Plant, p: np.ndarray) -> list[FreeParam]:
    """Initial-state offsets to fit, scaled by each state's spread along the nominal simulation."""
    spread = np.std(plant.states(p)[: plant.model.nx], axis=1)
    return [
        FreeParam(n, 0.0, float(max(s, 1e-9))) for n, s in zip(plant.x0_names, spread, strict=True)
    ]


def _bounds(model, name: str) -> tuple[float, float]:
    b = model.param_bounds[model.param_names.index(name)]
    return (b[0], b[1]) if b else (-np.inf, np.inf)


def _default_fit(model) -> list[str]:
    """Parameters with bounds when the spec gives any, else all (gravity ``g`` excluded)."""
    bounded = [
        n for n, b in zip(model.param_names, model.param_bounds, strict=True) if b is not None
    ]
    names = bounded or list(model.param_names)
    return [n for n in names if n != "g"]


def _heaviest(data: dict[str, Any], ctx_values: dict[str, float]) -> str:
    def mass(b):
        m = str(data["bodies"][b]["mass"])
        return ctx_values.get(m, 0.0)

    return max(data["bodies"], key=mass)


def _fit_candidate(
    aug: cands.Augmentation,
    ctx: cands.Context,
    base_free: list[FreeParam],
    x0: dict[str, float],
    data: FitData,
    sub: int,
    carried: list[MeasurementTerm] | None = None,
    ref: PlantFit | None = None,
) -> CandidateFit:
    t0 = time.perf_counter()
    effect = aug.effect
    try:
        model, path = model_of(aug.data, header=f"diagnose candidate {effect}")
        measurement = [*(carried or []), *aug.measurement]
        start = {**ctx.values, **x0, **{f.name: f.init for f in aug.free}}
        pm = np.array(
            [start.get(n, v) for n, v in zip(model.param_names, model.param_defaults, strict=True)]
        )
        own = max(sub, _substeps(model, pm, data.dt))
        plant = Plant(model, data, measurement=measurement, substeps=own)
        p = plant.parameters({**ctx.values, **x0})
        for f in aug.free:
            p[plant.param_names.index(f.name)] = f.init
        res, plant = _fit_resolved(plant, p, aug, base_free, data)
        check = step_check(res, data, ref)
        if not check["ok"] and 2 * plant.substeps <= MAX_SUBSTEPS:  # once more, twice finer
            plant = Plant(model, data, measurement=measurement, substeps=2 * plant.substeps)
            res = fit(plant, res.p, res.free, data.est, max_iter=6)
            check = step_check(res, data, ref)
        if not check["ok"]:
            raise RuntimeError(
                f"the fit is not resolved in the integration step: its validation MSE changes "
                f"by {100 * (check['val_mse_change'] or np.inf):.1f}% between "
                f"{check['substeps']} and {check['check_substeps']} RK4 substeps per sample"
            )
        if not np.all(np.isfinite(res.Y)):
            raise RuntimeError("the fitted candidate diverges")
        flag_inseparable(res)
        val_mse = np.mean((data.Y - res.Y)[:, data.val] ** 2, axis=1)
        return CandidateFit(
            effect,
            aug,
            res,
            path,
            channel_nrmse(data.Y, res.Y, data.val),
            val_mse,
            len(aug.free),
            time.perf_counter() - t0,
            substeps=plant.substeps,
            step_check=check,
        )
    except (UserError, RuntimeError, ValueError, np.linalg.LinAlgError) as exc:
        return CandidateFit(
            effect,
            aug,
            None,
            None,
            None,
            None,
            len(aug.free),
            time.perf_counter() - t0,
            error=str(exc)[:300],
        )
