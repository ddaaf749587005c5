"""The verdict: which augmentation (if any) explains the residual, judged on validation data.

Scores are relative reductions of the validation mean-square error, averaged over channels,
against the baseline refit, minus a penalty per added parameter.  A candidate is named only when
its score clears :data:`ACCEPT` *and* it removes at least :data:`EXCESS_SHARE` of the baseline's
validation error above the noise floor; otherwise the verdict is ``parameter_error`` when the
refit of the spec's own parameters explained a clear nominal misfit (a parameter moved by more
than three standard errors, and by more than :data:`PARAM_CHANGE` relative or carrying at least
:data:`SHARE_MIN` of the improvement: see :func:`parameter_changes`), else ``none``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from halfcar_opt.diagnose.candidates import REGISTRY
from halfcar_opt.diagnose.fitting import (
    FitData,
    FreeParam,
    PlantFit,
    channel_nrmse,
    format_estimate,
)
from halfcar_opt.diagnose.locate import ResidualAnalysis
from halfcar_opt.diagnose.sindy import coefficient_unit, formula

PENALTY = 0.002
ACCEPT = 0.02
EXCESS_SHARE = 0.2
PARAM_CHANGE = 0.05
#: Share of the refit's improvement above which a parameter is named even when its relative
#: change is small or undefined (a parameter moving from zero).
SHARE_MIN = 0.05
NOMINAL_GAIN = 0.05
#: Validation mean square over the noise variance, minus one, above which the sparse-regression
#: fallback runs when no named effect is accepted (the channel threshold of :mod:`.locate`).
FALLBACK_EXCESS = 0.5


@dataclass
class Verdict:
    """The decision: one word of docs/conventions.md §3, a sentence, the fitted parameters."""

    effect: str
    summary: str
    parameters: dict[str, dict] = field(default_factory=dict)
    chosen: object | None = None
    before: PlantFit | None = None
    after: PlantFit | None = None
    confidence: str = "high"
    fallback: dict | None = None
    #: every accepted effect, most important first (see :func:`effect_entry`); the first is ``effect``
    effects: list[dict] = field(default_factory=list)


def effect_entry(cf, data: FitData, before: PlantFit, first_before: PlantFit) -> dict:
    """One accepted effect for ``verdict.effects``: word, location, fitted parameters, and the
    validation error it removed (NRMSE before -> after its round; share of the first baseline's
    validation MSE, averaged over channels, that it removed)."""
    mse0 = _mse(data, first_before.Y)
    removed = float(np.mean((_mse(data, before.Y) - cf.val_mse) / mse0))
    return {
        "effect": cf.effect,
        "where": cf.aug.where,
        "parameters": _param_table(cf.result, [f.name for f in cf.aug.free], cf.aug.derived_values),
        "val_nrmse_before": float(np.mean(before.nrmse(data.val))),
        "val_nrmse_after": float(np.mean(cf.val_nrmse)),
        "error_removed": removed,
    }


def _mse(data: FitData, Y: np.ndarray) -> np.ndarray:
    return np.mean((data.Y - Y)[:, data.val] ** 2, axis=1)


def evidence(effect: str, loc: ResidualAnalysis, where: list[str]) -> dict:
    """The residual signature that points to ``effect`` (strength in [0, 1+] and a phrase naming
    the spec's elements), by the effect's rule in :data:`~.candidates.REGISTRY`."""
    return REGISTRY[effect].evidence(loc, where)


def _noise(data: FitData, loc: ResidualAnalysis) -> np.ndarray:
    return np.array([loc.noise_std[c] ** 2 for c in data.channels])


def _score(cf, data: FitData, baseline: PlantFit, loc: ResidualAnalysis) -> None:
    """Set ``cf.score`` (validation MSE reduction minus the parameter penalty) and
    ``cf.excess_removed`` (share of the baseline's validation error above the noise removed)."""
    if cf.result is None:
        cf.score, cf.excess_removed = -np.inf, 0.0
        return
    mse_b = _mse(data, baseline.Y)
    excess_b = np.maximum(mse_b - _noise(data, loc), 0)
    cf.score = float(np.mean((mse_b - cf.val_mse) / mse_b) - PENALTY * cf.n_added)
    cf.excess_removed = float(
        np.sum(np.clip(mse_b - cf.val_mse, 0, None)) / max(np.sum(excess_b), 1e-300)
    )


def _accepted(cf) -> bool:
    return cf.score >= ACCEPT and cf.excess_removed >= EXCESS_SHARE


def unexplained(data: FitData, baseline: PlantFit, loc: ResidualAnalysis) -> float:
    """Mean over channels of the baseline's validation MSE over the noise variance, minus one."""
    return float(np.mean(_mse(data, baseline.Y) / np.maximum(_noise(data, loc), 1e-300) - 1))


def decide_fallback(
    data: FitData, baseline: PlantFit, verdict: Verdict, found, refit, loc: ResidualAnalysis
) -> Verdict:
    """The verdict after the sparse regression ``found`` (and the nonlinear ``refit`` of its terms).

    The formula is reported when its refit passes the same validation test as a named candidate;
    the verdict word is then the §3 word of its leading term, or ``other`` (docs/conventions.md §3:
    physics outside the list, the formula reported with it) when no named effect has that form.
    """
    info = {
        "method": "sindy (STLSQ on output sensitivities)",
        "formula": None,
        "terms": [],
        "val_gain_linearised": found.gain,
        "path": found.path,
    }
    if refit is None:
        verdict.fallback = info
        return verdict
    _score(refit, data, baseline, loc)
    if refit.result is None or not _accepted(refit):
        info["rejected"] = refit.error or f"refit score {refit.score:.4f} below the acceptance test"
        verdict.fallback = info
        return verdict
    res = refit.result
    kept = [
        (lo.name, t, res.values[q], res.stderr.get(q, np.inf), share)
        for lo, t, q, _, share in found.kept
    ]
    info.update(
        formula=formula([k[:4] for k in kept], found.units),
        val_nrmse=float(np.mean(refit.val_nrmse)),
        score=refit.score,
        terms=[
            {
                "location": lo.name,
                "term": t.name,
                "coefficient": res.values[q],
                "stderr": res.estimate(q)["stderr"],
                "stderr_status": res.estimate(q)["stderr_status"],
                "unit": coefficient_unit(t, found.units),
                "effect": t.effect,
                "share": share,
            }
            for lo, t, q, _, share in found.kept
        ],
    )
    before = float(np.mean(baseline.nrmse(data.val)))
    word = found.effect
    named = (
        f"its leading term has the form of {word.replace('_', ' ')}"
        if word
        else "no effect of docs/conventions.md §3 has this form, so the verdict word is 'other': the "
        "residual is not noise, read the formula"
    )
    summary = (
        f"No named candidate explains the residual; sparse regression of the residual force on "
        f"the element library finds {info['formula']}. Refitted as a spec augmentation it lowers "
        f"the validation NRMSE {before:.4f} -> {info['val_nrmse']:.4f}; {named}."
    )
    params = {q: res.estimate(q) for _, _, q, _, _ in found.kept}
    return Verdict(word or "other", summary, params, refit, baseline, res, "medium", info)


def _param_table(res: PlantFit, names: list[str], derived=None) -> dict:
    """Fitted parameters ``names`` and the quantities ``derived(values)`` computes from them."""
    out = {n: res.estimate(n) for n in names}
    if derived is not None:
        out.update(res.derived_estimates(derived))
    return out


def parameter_changes(
    data: FitData, nominal: PlantFit, baseline: PlantFit, base_free: list[FreeParam]
) -> dict[str, dict]:
    """What each refitted spec parameter did, by name, most important first.

    Per parameter: nominal and fitted value (with its checked standard error), the absolute change
    and, when the nominal value is not zero, the relative one; the validation NRMSE (mean over
    channels) of the baseline with this one parameter reset to its nominal value, and ``share``:
    its increase over the baseline's NRMSE as a fraction of the sum over all parameters (how much
    of the improvement nominal -> refit this parameter carries; shares add up to 1).
    """
    plant = baseline.plant
    units = dict(zip(plant.model.param_names, plant.model.param_units, strict=True))
    if not base_free:
        return {}
    P = np.repeat(baseline.p[:, None], len(base_free), axis=1)
    for j, f in enumerate(base_free):
        P[plant.param_names.index(f.name), j] = f.init
    try:
        Ys = plant.simulate_many(P)
    except (RuntimeError, ValueError):
        Ys = [np.full_like(baseline.Y, np.nan)] * len(base_free)
    e_b = float(np.mean(baseline.nrmse(data.val)))
    e_n = float(np.mean(nominal.nrmse(data.val)))
    reset = np.array([float(np.mean(channel_nrmse(data.Y, Y, data.val))) for Y in Ys])
    # a reset that diverges counts as the nominal model's whole error
    up = np.clip(np.where(np.isfinite(reset), reset, max(e_n, e_b)) - e_b, 0.0, None)
    share = up / up.sum() if up.sum() > 0 else np.zeros_like(up)
    out = {}
    for f, r, sh in zip(base_free, reset, share, strict=True):
        v = baseline.values[f.name]
        out[f.name] = {
            **baseline.estimate(f.name),
            "unit": units.get(f.name, ""),
            "nominal": f.init,
            "change": v - f.init,
            "relative_change": (v - f.init) / f.init if f.init else None,
            "val_nrmse_reset": float(r) if np.isfinite(r) else None,
            "share": float(sh),
        }
    return dict(sorted(out.items(), key=lambda kv: -kv[1]["share"]))


def _change_text(n: str, c: dict) -> str:
    """``k3 0 -> 3.79 ± 0.003 V/V^3 (from zero; 71% of the improvement, ...)``."""
    size = (
        "from zero"
        if c["relative_change"] is None
        else ("to zero" if c["value"] == 0 else f"{100 * c['relative_change']:+.1f}%")
    )
    reset = (
        "diverges with it reset"
        if c["val_nrmse_reset"] is None
        else f"validation NRMSE {c['val_nrmse_reset']:.4f} with it reset"
    )
    return (
        f"{n} {c['nominal']:.4g} -> {format_estimate(c)} {c['unit']} ({size}, change {c['change']:+.4g}; "
        f"{100 * c['share']:.0f}% of the improvement: {reset})"
    )


def decide(
    data: FitData,
    nominal: PlantFit,
    baseline: PlantFit,
    fits: list,
    loc: ResidualAnalysis,
    base_free: list[FreeParam],
) -> Verdict:
    """Score and rank ``fits`` in place; return the verdict."""
    for cf in fits:
        _score(cf, data, baseline, loc)
    fits.sort(key=lambda c: -c.score)
    best = fits[0] if fits else None
    if best is not None and _accepted(best):
        names = [f.name for f in best.aug.free]
        params = _param_table(best.result, names, best.aug.derived_values)
        before = float(np.mean(baseline.nrmse(data.val)))
        after = float(np.mean(best.val_nrmse))
        main = ", ".join(f"{n} = {format_estimate(p)}" for n, p in list(params.items())[:4])
        summary = (
            f"{best.effect.replace('_', ' ')} at {', '.join(best.aug.where)}: {main}; validation "
            f"NRMSE {before:.4f} -> {after:.4f} ({100 * best.score:.1f}% of the validation MSE "
            f"explained after the parameter penalty). Evidence: {best.evidence.get('signature', '')}."
        )
        return Verdict(best.effect, summary, params, best, baseline, best.result)
    # no structural candidate: refit alone?
    mse_b, noise = _mse(data, baseline.Y), _noise(data, loc)
    mse_n = _mse(data, nominal.Y)
    gain = float(np.mean((mse_n - mse_b) / mse_n))
    changes = parameter_changes(data, nominal, baseline, base_free)
    moved = {
        n: c
        for n, c in changes.items()
        if c["stderr"] is not None
        and abs(c["change"]) > 3 * c["stderr"]
        and (
            (c["relative_change"] is not None and abs(c["relative_change"]) > PARAM_CHANGE)
            or c["share"] >= SHARE_MIN
        )
    }
    if gain >= NOMINAL_GAIN and moved:
        text = ", ".join(_change_text(n, c) for n, c in moved.items())
        summary = (
            f"the structure fits; parameter values are off: {text}. Refitting them lowers the "
            f"validation NRMSE from {np.mean(nominal.nrmse(data.val)):.4f} to "
            f"{np.mean(baseline.nrmse(data.val)):.4f}; no candidate of the catalogue improves it further."
        )
        return Verdict("parameter_error", summary, moved, None, nominal, baseline)
    excess = float(np.mean(mse_b / np.maximum(noise, 1e-300) - 1))
    confidence = "high" if excess < 1.0 else "low"
    summary = (
        f"nothing missing: after refitting the spec's parameters the validation residual is "
        f"{np.mean(mse_b / np.maximum(noise, 1e-300)):.2f} times the noise variance on average and "
        f"no candidate explains more than {100 * max((c.score for c in fits), default=0):.1f}% of it."
    )
    if confidence == "low":
        summary += (
            " The residual stands above the noise floor, but none of the catalogue's effects "
            "explains it; see the sparse-regression formula."
        )
    return Verdict("none", summary, {}, None, nominal, baseline, confidence)
