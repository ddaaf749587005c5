"""The verdict: which augmentation (if any) explains the residual, judged on validation data.

Scores are relative reductions of the validation mean-square error, averaged over channels,
against the baseline refit, minus a penalty per added parameter.  A candidate is named only when
its score clears :data:`ACCEPT` *and* it removes at least :data:`EXCESS_SHARE` of the baseline's
validation error above the noise floor (its confidence: :func:`rank_confidence`, from its lead
over every other candidate on the validation part and in each validation block; rivals it does
not clearly beat are named as near ties, with the excitation that would separate them);
otherwise the verdict is ``parameter_error`` when the
refit of the spec's own parameters explained a clear nominal misfit (a parameter moved by more
than three standard errors, and by more than :data:`PARAM_CHANGE` relative or carrying at least
:data:`SHARE_MIN` of the improvement: see :func:`parameter_changes`), else ``none``.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field

import numpy as np

from halfcar_opt.diagnose.candidates import REGISTRY
from halfcar_opt.diagnose.fitting import (
    FitData,
    FreeParam,
    PlantFit,
    channel_nrmse,
    estimate_entry,
    format_estimate,
    standard_errors,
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
#: Consecutive blocks of the validation samples over which the winner must keep its lead.
VAL_BLOCKS = 6
#: Lead (share of the rival's remaining validation error that the winner removes, see
#: :func:`rival`) for "high" confidence (won in every block) and for "medium" (in 2/3 of them).
LEAD_HIGH = 0.3
LEAD_MEDIUM = 0.1
#: A block counts as won unless the rival's block score is higher by more than this (blocks where
#: neither explains anything, an intermittent effect's quiet blocks, are not coin flips).
BLOCK_TIE = 0.01
#: Correlation of two fitted parameters above which the data fix only their ratio.
CORR_MAX = 0.995
#: Share of the refit's validation improvement that one common factor on every mass, stiffness
#: and damping must carry for the verdict to report the scale ambiguity instead of single
#: parameters (see :func:`common_scale`).
SCALE_SHARE = 0.9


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
    #: rivals the named effect does not clearly beat (see :func:`rival`), closest first
    near_ties: list[dict] = field(default_factory=list)
    #: what the confidence rests on: the closest rival's lead and the blocks won against it
    confidence_basis: dict | None = None
    #: a ``parameter_error`` that is one common factor on masses, stiffnesses and damping
    #: (:func:`common_scale`, with the fixed parameters it is relative to), else None
    scale_ambiguity: dict | None = None


def effect_entry(
    cf, data: FitData, before: PlantFit, first_before: PlantFit, judged: Verdict | None = None
) -> dict:
    """One accepted effect for ``verdict.effects``: word, location, fitted parameters, and the
    validation error it removed (NRMSE before -> after its round; share of the first baseline's
    validation MSE, averaged over channels, that it removed), with its own confidence from
    ``judged``, the decision of its round (:func:`rank_confidence` against that round's other
    candidates on that round's residual: level, basis, near ties with the excitation that
    separates each; null without a decision)."""
    mse0 = _mse(data, first_before.Y)
    removed = float(np.mean((_mse(data, before.Y) - cf.val_mse) / mse0))
    return {
        "confidence": None if judged is None else judged.confidence,
        "confidence_basis": None if judged is None else judged.confidence_basis,
        "near_ties": [] if judged is None else list(judged.near_ties),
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


def val_blocks(data: FitData, blocks: int = VAL_BLOCKS) -> list[np.ndarray]:
    """The validation samples cut into ``blocks`` consecutive pieces of equal size (indices)."""
    return [b for b in np.array_split(np.flatnonzero(data.val), blocks) if b.size]


def block_scores(Y: np.ndarray, data: FitData, baseline: PlantFit, blocks) -> np.ndarray:
    """Per block: mean over channels of the relative reduction of the baseline's MSE by ``Y``."""
    out = []
    for b in blocks:
        mb = np.mean((data.Y - baseline.Y)[:, b] ** 2, axis=1)
        mc = np.mean((data.Y - Y)[:, b] ** 2, axis=1)
        out.append(float(np.mean((mb - mc) / np.maximum(mb, 1e-300))))
    return np.array(out)


def separation(a: str, b: str) -> str | None:
    """The excitation that tells effects ``a`` and ``b`` apart (:attr:`Effect.separates_from`)."""
    ea, eb = REGISTRY.get(a), REGISTRY.get(b)
    return (ea.separates_from.get(b) if ea else None) or (eb.separates_from.get(a) if eb else None)


def rival(best, other, data: FitData, baseline: PlantFit, blocks) -> dict:
    """How clearly ``best`` beats ``other`` (a candidate fit, or None for the baseline itself).

    ``lead``: the share of ``other``'s remaining validation error (1 - its score) that ``best``
    removes, ``(s_best - s_other) / (1 - s_other)`` — 0.40 against 0.34 is a lead of 0.09, 0.98
    against 0.94 one of 0.68; ``blocks_won``: in how many validation blocks ``best`` scores no
    less than :data:`BLOCK_TIE` below ``other``.
    """
    s_o = 0.0 if other is None else other.score
    y_o = baseline.Y if other is None else other.result.Y
    won = (
        block_scores(best.result.Y, data, baseline, blocks)
        >= block_scores(y_o, data, baseline, blocks) - BLOCK_TIE
    )
    return {
        "effect": "none" if other is None else other.effect,
        "where": [] if other is None else list(other.aug.where),
        "score": float(s_o),
        "lead": float((best.score - s_o) / max(1.0 - s_o, 1e-12)),
        "blocks_won": int(np.sum(won)),
        "blocks": len(blocks),
        "separated_by": None if other is None else separation(best.effect, other.effect),
    }


def _level(r: dict) -> int:
    """2 (high), 1 (medium) or 0 (low) for one :func:`rival` comparison."""
    if r["lead"] >= LEAD_HIGH and r["blocks_won"] == r["blocks"]:
        return 2
    if r["lead"] >= LEAD_MEDIUM and 3 * r["blocks_won"] >= 2 * r["blocks"]:
        return 1
    return 0


def rank_confidence(
    best, fits: list, data: FitData, baseline: PlantFit
) -> tuple[str, list[dict], dict]:
    """Confidence of naming ``best`` among the scored ``fits``: the lowest level over its rivals
    (every other fitted candidate, and the baseline: "high" needs a lead of :data:`LEAD_HIGH` and
    every one of :data:`VAL_BLOCKS` validation blocks, "medium" :data:`LEAD_MEDIUM` and 2/3 of
    them, else "low"), the near ties (accepted rivals not beaten at "high"), and the basis."""
    blocks = val_blocks(data)
    rivals = [rival(best, None, data, baseline, blocks)] + [
        rival(best, cf, data, baseline, blocks)
        for cf in fits
        if cf is not best and cf.result is not None and np.isfinite(cf.score)
    ]
    worst = min(rivals, key=lambda r: (_level(r), r["lead"]))
    ties = [
        r
        for r in rivals[1:]
        if r["score"] >= ACCEPT and _level(r) < 2 and r["effect"] != best.effect
    ]
    ties.sort(key=lambda r: r["lead"])
    return ("low", "medium", "high")[_level(worst)], ties, worst


def near_tie_text(best_effect: str, ties: list[dict]) -> str:
    """Sentences naming each near tie, how close it is and what would separate it."""
    out = []
    for r in ties:
        sep = r["separated_by"] or "an excitation where the two laws predict different forces"
        out.append(
            f" Near tie: {r['effect'].replace('_', ' ')} at {', '.join(r['where'])} explains nearly "
            f"as much (score {r['score']:.3f}; {best_effect.replace('_', ' ')} removes "
            f"{100 * r['lead']:.0f}% of its remaining error and is better in {r['blocks_won']} of "
            f"{r['blocks']} validation blocks): this record does not tell them apart. To separate "
            f"them: {sep}."
        )
    return "".join(out)


def flag_inseparable(res: PlantFit) -> list[dict]:
    """Pairs of fitted parameters whose estimates correlate beyond :data:`CORR_MAX` (the data fix
    their ratio, not each one): both lose their standard error (the reason names the partner and
    the ratio, so they are never blamed alone); returns the pairs with correlation and ratio."""
    cov = res.covariance
    names = [f.name for f in res.free]
    if cov is None or len(names) < 2:
        return []
    sd = np.sqrt(np.maximum(np.diag(cov), 0))
    out = []
    for i in range(len(names)):
        for j in range(i + 1, len(names)):
            if not (sd[i] > 0 and sd[j] > 0):
                continue
            rho = float(cov[i, j] / (sd[i] * sd[j]))
            a, b = names[i], names[j]
            vb = res.values[b]
            if abs(rho) < CORR_MAX or a.startswith("x0_") or b.startswith("x0_") or vb == 0:
                continue
            ratio = res.values[a] / vb
            out.append({"a": a, "b": b, "correlation": rho, "ratio": float(ratio)})
            for n, o in ((a, b), (b, a)):
                res.stderr[n] = np.inf
                res.stderr_reasons.setdefault(
                    n,
                    f"not separable from {o} (correlation {rho:+.4f}): the data fix "
                    f"{a}/{b} = {ratio:.5g}",
                )
    return out


def _scales_with_force(unit: str) -> bool:
    """Whether a parameter of ``unit`` scales with every force when all masses, stiffnesses and
    damping are scaled together (a mass, an inertia, or any unit with newtons in it)."""
    tokens = set(re.split(r"[*/^() ]+", unit))
    return "N" in tokens or "kg" in tokens


def common_scale(
    data: FitData, nominal: PlantFit, baseline: PlantFit, base_free: list[FreeParam]
) -> dict | None:
    """One common factor ``s`` on every refitted parameter that scales with force (masses,
    inertias, stiffnesses, damping), fitted by Gauss-Newton on the estimation samples from the
    spec values, the other refitted values kept.  Returns the factor with its standard error,
    the parameters it applies to and the share of the refit's validation improvement (nominal
    -> baseline, mean over channels of the MSE reduction) that it carries; None when fewer than
    two parameters scale."""
    plant = baseline.plant
    units = dict(zip(plant.model.param_names, plant.model.param_units, strict=True))
    group = [f for f in base_free if _scales_with_force(units.get(f.name, "")) and f.init != 0]
    if len(group) < 2:
        return None
    idx = [plant.param_names.index(f.name) for f in group]
    p_nom = np.array([f.init for f in group])
    w = 1.0 / data.scale[:, None]

    def at(s_values: list[float]) -> list[np.ndarray]:
        P = np.repeat(baseline.p[:, None], len(s_values), axis=1)
        for j, sv in enumerate(s_values):
            P[idx, j] = sv * p_nom
        return plant.simulate_many(P)

    ratios = np.array([baseline.values[f.name] / f.init for f in group])
    s = float(np.exp(np.mean(np.log(np.clip(ratios, 1e-6, None)))))
    for _ in range(4):
        Y0, Y1 = at([s, s * (1 + 1e-6)])
        r = ((data.Y - Y0) * w)[:, data.est].ravel()
        J = (((Y1 - Y0) * w)[:, data.est].ravel() / (1e-6 * s))[:, None]
        step = float(J[:, 0] @ r / max(J[:, 0] @ J[:, 0], 1e-300))
        s = max(s + step, 1e-6)
        if abs(step) < 1e-9 * s:
            break
    (Y,) = at([s])
    J = -(((at([s * (1 + 1e-6)])[0] - Y) * w)[:, data.est].ravel() / (1e-6 * s))[:, None]
    r = ((data.Y - Y) * w)[:, data.est]
    se, why, _ = standard_errors(J, [FreeParam("common_scale", s, 1.0)], {"common_scale": s}, [r])
    mse_n, mse_b, mse_s = _mse(data, nominal.Y), _mse(data, baseline.Y), _mse(data, Y)
    gain_b = float(np.mean((mse_n - mse_b) / mse_n))
    gain_s = float(np.mean((mse_n - mse_s) / mse_n))
    return {
        **estimate_entry(s, se["common_scale"], why.get("common_scale")),
        "unit": "1",
        "applies_to": [f.name for f in group],
        "val_nrmse": float(np.mean(channel_nrmse(data.Y, Y, data.val))),
        "share": gain_s / gain_b if gain_b > 0 else 0.0,
    }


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


def _significant_scale(scale: dict) -> bool:
    """The common factor differs from 1 by more than :data:`PARAM_CHANGE` and three errors (a
    factor without a valid standard error counts when it moved by the relative amount)."""
    off = abs(scale["value"] - 1.0)
    return off > PARAM_CHANGE and (scale["stderr"] is None or off > 3 * scale["stderr"])


def _scale_verdict(
    data: FitData,
    nominal: PlantFit,
    baseline: PlantFit,
    scale: dict,
    changes: dict[str, dict],
    fixed: dict[str, str],
) -> Verdict:
    """``parameter_error`` naming the scale ambiguity: one common factor on every mass, stiffness
    and damping relative to the fixed ones, not single parameters; parameters that depart from the
    common factor by more than :data:`PARAM_CHANGE` and three standard errors are named besides."""
    s = scale["value"]
    units = dict(
        zip(baseline.plant.model.param_names, baseline.plant.model.param_units, strict=True)
    )
    held = [n for n in fixed if _scales_with_force(units.get(n, ""))]
    besides = {}
    for n in scale["applies_to"]:
        c = changes[n]
        expect = s * c["nominal"]
        dev = c["value"] - expect
        if (
            c["stderr"] is not None
            and abs(dev) > 3 * c["stderr"]
            and abs(dev) > PARAM_CHANGE * abs(expect)
        ):
            besides[n] = {**c, "ratio_to_common_scale": c["value"] / expect}
    rel = ", ".join(held) or "nothing held fixed"
    summary = (
        f"the structure fits; the spec's masses, stiffnesses and damping are off together "
        f"(scale ambiguity): {', '.join(scale['applies_to'])} are all {format_estimate(scale)} "
        f"times their spec values relative to {rel}"
        + (
            f" (held at the spec value: the response is unchanged when every mass, stiffness and "
            f"damping is scaled by one factor, so the record fixes only their ratios to "
            f"{', '.join(held)}; equivalently {', '.join(held)} is {1 / s:.4g} times its spec value)"
            if held
            else ""
        )
        + f". No single one of them can be blamed: this common factor alone lowers the validation "
        f"NRMSE from {np.mean(nominal.nrmse(data.val)):.4f} to {scale['val_nrmse']:.4f} "
        f"({100 * scale['share']:.0f}% of the improvement of refitting them one by one, "
        f"{np.mean(baseline.nrmse(data.val)):.4f})."
    )
    if besides:
        summary += (
            " Besides the common factor: "
            + ", ".join(
                f"{n} is {c['ratio_to_common_scale']:.4g} times it" for n, c in besides.items()
            )
            + "."
        )
    params = {"common_scale": scale, **besides}
    verdict = Verdict("parameter_error", summary, params, None, nominal, baseline)
    verdict.scale_ambiguity = {**scale, "relative_to": held}
    return verdict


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
    fixed: dict[str, str] | None = None,
) -> Verdict:
    """Score and rank ``fits`` in place; return the verdict (``fixed``: the spec parameters held
    at their values because the data cannot separate them, with the reason)."""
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
        level, ties, basis = rank_confidence(best, fits, data, baseline)
        summary += near_tie_text(best.effect, ties)
        return Verdict(
            best.effect,
            summary,
            params,
            best,
            baseline,
            best.result,
            level,
            near_ties=ties,
            confidence_basis=basis,
        )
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
        scale = common_scale(data, nominal, baseline, base_free)
        if scale is not None and scale["share"] >= SCALE_SHARE and _significant_scale(scale):
            return _scale_verdict(data, nominal, baseline, scale, changes, fixed or {})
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
