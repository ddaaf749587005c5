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
    FALLBACK_EXCESS,
    Verdict,
    decide,
    decide_fallback,
    effect_entry,
    evidence,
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
from halfcar_opt.diagnose.sindy import SindyResult, sparse_regression
from halfcar_opt.engine.dampers import DamperLaw
from halfcar_opt.engine.recording import Recording
from halfcar_opt.engine.specedit import clone, model_of, read_spec_data
from halfcar_opt.errors import UserError, numerical_warnings

MIN_SAMPLES = 300
COND_MAX = 1e4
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
    return FitData(rec.t, inputs, list(channels), Y, est, val)


def _substeps(model, p: np.ndarray, dt: float) -> int:
    """RK4 substeps so that h |lambda_max| <= 0.5 on the linearisation."""
    try:
        lam = np.max(np.abs(np.linalg.eigvals(model.linearize(p)["A"])))
    except Exception:
        lam = 0.0
    return int(np.clip(np.ceil(lam * dt / 0.5), 2, 16))


def choose_free(plant: Plant, p: np.ndarray, names: list[str], mask: np.ndarray) -> list[str]:
    """Drop parameters that the data cannot separate (lengths first, then masses): condition <= COND_MAX."""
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
    while keep:
        Jn = J[:, keep] / np.maximum(np.linalg.norm(J[:, keep], axis=0), 1e-300)
        s = np.linalg.svd(Jn, compute_uv=False)
        if (
            s[-1] > 0
            and s[0] / s[-1] <= COND_MAX
            and np.all(np.linalg.norm(J[:, keep], axis=0) > 0)
        ):
            break
        dead = [k for k in keep if np.linalg.norm(J[:, k]) == 0]
        drop = dead[0] if dead else next(k for k in order if k in keep)
        keep.remove(drop)
    return [names[k] for k in keep]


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
    Floating-point warnings of trial steps and diverging candidates are gathered into
    :attr:`Diagnosis.numerical`, not shown raw.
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
    say = progress or (lambda *_: None)
    unknown = [e for e in effects or [] if e not in cands.REGISTRY]
    if unknown:
        raise UserError(
            f"unknown effect(s) {unknown} (expected some of: {', '.join(cands.EFFECTS)})"
        )
    raw, _ = read_spec_data(spec)
    base_data, _added = cands.baseline_spec(raw, law)
    base_model, base_path = model_of(base_data, header=f"diagnose baseline of {spec}")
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
    say("choosing identifiable parameters")
    names = choose_free(plant, p0, names, data.est)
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
        step=data.dt / sub,
        peak_frequency=max(loc.peak_frequency, 0.5),
        heaviest_body=_heaviest(
            base_data,
            ctx_values=dict(zip(base_model.param_names, baseline.p.tolist(), strict=False)),
        ),
    )
    base_free = [
        FreeParam(f.name, baseline.values[f.name], f.scale, f.lower, f.upper) for f in free
    ]
    x0 = {n: baseline.value(n) for n in plant.x0_names}
    names_all = list(cands.EFFECTS if effects is None else effects)
    fits = _fit_all(names_all, base_data, ctx, base_free, x0, data, sub, loc, [], say)
    verdict = decide(data, nominal, baseline, fits, loc, free)
    if verdict.chosen is not None:
        _more_effects(
            verdict, names_all, base_free, x0, ctx, data, sub, base_model, variables, free, say
        )
    if (
        verdict.effect in ("none", "parameter_error")
        and unexplained(data, baseline, loc) >= FALLBACK_EXCESS
    ):
        say("no named effect explains the residual: sparse regression on the element library")
        found, refit = _fallback(base_data, ctx, baseline, base_free, x0, data, sub)
        verdict = decide_fallback(data, baseline, verdict, found, refit, loc)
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
) -> list[CandidateFit]:
    """Fit every applicable candidate of ``names`` on top of ``base`` (with the measurement terms
    ``carried`` of effects already accepted); candidates that cannot be built on it are left out."""
    fits = []
    for effect in names:
        entry = cands.REGISTRY[effect]
        if not entry.applies(base):
            continue
        try:
            aug = entry.build(base, ctx)
        except UserError:  # e.g. its parameters exist already: an effect accepted before
            continue
        if say:
            say(f"candidate {effect}")
        fits.append(_fit_candidate(aug, ctx, base_free, values, data, sub, carried))
        fits[-1].evidence = evidence(effect, loc, fits[-1].aug.where)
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
    entries = [effect_entry(chosen, data, before, first_before)]
    left = [n for n in names if n != chosen.effect]
    while len(entries) < MAX_ROUNDS and left:
        res = chosen.result
        carry = dict(zip(res.plant.param_names, res.p.tolist(), strict=True))
        base = fitted_data(chosen.aug.data, carry)
        carried = list(res.plant.measurement)
        base_free = [
            FreeParam(f.name, carry[f.name], f.scale, f.lower, f.upper)
            for f in [*base_free, *chosen.aug.free]
            if f.name in carry
        ]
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
        say(f"round {len(entries) + 1}: looking again on the residual of {chosen.effect}")
        fits = _fit_all(left, base, ctx, base_free, {**x0, **carry}, data, sub, loc, carried, say)
        nxt = decide(data, res, res, fits, loc, free) if fits else None
        if nxt is None or nxt.chosen is None:
            break
        before, chosen = res, nxt.chosen
        entries.append(effect_entry(chosen, data, before, first_before))
        left = [n for n in left if n != chosen.effect]
    entries.sort(key=lambda e: -e["error_removed"])
    verdict.effects = entries
    if len(entries) > 1:
        verdict.chosen, verdict.after = chosen, chosen.result
        verdict.summary += (
            " Further effects, each accepted on the residual of the ones before: "
            + "; ".join(
                f"{e['effect'].replace('_', ' ')} at {', '.join(e['where'])} (validation NRMSE "
                f"{e['val_nrmse_before']:.4f} -> {e['val_nrmse_after']:.4f})"
                for e in entries
                if e["effect"] != verdict.effect
            )
            + "."
        )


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
) -> tuple[SindyResult, CandidateFit | None]:
    """Sparse regression, the nonlinear refit of its terms, and one more refit without the terms
    whose refitted coefficient is within two standard errors of zero."""
    found = sparse_regression(base_data, ctx, baseline, base_free, x0, data, sub)
    if not found.kept:
        return found, None
    refit = _fit_candidate(found.augmentation(base_data), ctx, base_free, x0, data, sub)
    if refit.result is not None:
        res = refit.result
        weak = {
            q for _, _, q, _, _ in found.kept if abs(res.values[q]) < 2 * res.stderr.get(q, np.inf)
        }
        if weak and len(weak) < len(found.kept):
            found = found.without(weak)
            refit = _fit_candidate(found.augmentation(base_data), ctx, base_free, x0, data, sub)
    return found, refit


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
) -> CandidateFit:
    t0 = time.perf_counter()
    effect = aug.effect
    try:
        model, path = model_of(aug.data, header=f"diagnose candidate {effect}")
        plant = Plant(model, data, measurement=[*(carried or []), *aug.measurement], substeps=sub)
        p = plant.parameters({**ctx.values, **x0})
        for f in aug.free:
            p[plant.param_names.index(f.name)] = f.init
        if aug.free:  # the candidate's own parameters first, then jointly with the baseline's
            p = fit(plant, p, aug.free, data.est, max_iter=12).p
        free = [
            FreeParam(f.name, p[plant.param_names.index(f.name)], f.scale, f.lower, f.upper)
            for f in [*base_free, *aug.free]
            if f.name in plant.param_names
        ]
        res = fit(plant, p, free, data.est, max_iter=6)
        if not np.all(np.isfinite(res.Y)):
            raise RuntimeError("the fitted candidate diverges")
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
