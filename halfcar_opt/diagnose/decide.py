"""The verdict: which augmentation (if any) explains the residual, judged on validation data.

Scores are relative reductions of the validation mean-square error, averaged over channels,
against the baseline refit, minus a penalty per added parameter.  A candidate is named only when
its score clears :data:`ACCEPT` *and* it removes at least :data:`EXCESS_SHARE` of the baseline's
validation error above the noise floor; otherwise the verdict is ``parameter_error`` when the
refit of the spec's own parameters explained a clear nominal misfit (a parameter moved by more
than :data:`PARAM_CHANGE` and by more than three standard errors), else ``none``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from halfcar_opt.diagnose.fitting import FitData, FitResult, FreeParam
from halfcar_opt.diagnose.locate import Location
from halfcar_opt.diagnose.sindy import coefficient_unit, formula

PENALTY = 0.002
ACCEPT = 0.02
EXCESS_SHARE = 0.2
PARAM_CHANGE = 0.05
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
    before: FitResult | None = None
    after: FitResult | None = None
    confidence: str = "high"
    fallback: dict | None = None


def _mse(data: FitData, Y: np.ndarray) -> np.ndarray:
    return np.mean((data.Y - Y)[:, data.val] ** 2, axis=1)


def evidence(effect: str, loc: Location, where: list[str]) -> dict:
    """The residual signature that points to ``effect`` (strength in [0, 1+] and a phrase)."""
    cond = loc.conditioning

    def best(prefix: str, key: str = "eta2") -> tuple[float, str]:
        items = [(v[key], k) for k, v in cond.items() if k.startswith(prefix)]
        return max(items) if items else (0.0, "")

    if effect == "coulomb_friction":
        s, k = best("sign_v_")
        return {"strength": s, "signature": f"residual steps with the sign of {k[7:] or 'v'} (eta^2 {s:.2f})"}
    if effect == "asymmetric_damping":
        s, k = best("v_")
        return {"strength": s, "signature": f"residual depends on deflection velocity {k[2:]} (eta^2 {s:.2f})"}
    if effect in ("progressive_spring", "bump_stop"):
        s, k = best("d_spring", "tail_power_ratio") if any(c.startswith("d_spring") for c in cond) else best("d_", "tail_power_ratio")
        return {"strength": (s - 1) / 10, "signature": f"residual power {s:.1f}x larger in the 5% largest deflections of {k[2:]}"}
    if effect == "tyre_liftoff":
        s, k = best("load_", "tail_power_ratio")
        return {"strength": (s - 1) / 10, "signature": f"residual power {s:.1f}x larger at extreme tyre load ({k[5:]})"}
    if effect == "time_varying_damping":
        s = cond.get("time", {}).get("eta2", 0.0)
        return {"strength": s, "signature": f"residual changes along the record (eta^2 on time {s:.2f})"}
    if effect in ("tyre_damping", "mount_compliance", "unmodelled_mode", "hysteresis"):
        band = loc.bands[0] if loc.bands else None
        text = (f"residual spectrum above the noise in {band['f0']:.3g}-{band['f1']:.3g} Hz, peak "
                f"{loc.peak_frequency:.3g} Hz" if band else "no band above the noise")
        return {"strength": (band["excess"] / 100) if band else 0.0, "signature": text}
    if effect == "sensor_delay":
        worst = max(loc.input_correlation.values(), key=lambda v: abs(v["max_abs_rho"]), default={})
        return {"strength": abs(worst.get("max_abs_rho", 0.0)),
                "signature": f"residual correlates with input at lag {worst.get('lag', 0)} samples "
                             f"(rho {worst.get('max_abs_rho', 0.0):.2f})"}
    if effect == "sensor_offset":
        return {"strength": 0.0, "signature": "per-channel bias and gain"}
    return {"strength": 0.0, "signature": ""}


def _noise(data: FitData, loc: Location) -> np.ndarray:
    return np.array([loc.noise_std[c] ** 2 for c in data.channels])


def _score(cf, data: FitData, baseline: FitResult, loc: Location) -> None:
    """Set ``cf.score`` (validation MSE reduction minus the parameter penalty) and
    ``cf.excess_removed`` (share of the baseline's validation error above the noise removed)."""
    if cf.result is None:
        cf.score, cf.excess_removed = -np.inf, 0.0
        return
    mse_b = _mse(data, baseline.Y)
    excess_b = np.maximum(mse_b - _noise(data, loc), 0)
    cf.score = float(np.mean((mse_b - cf.val_mse) / mse_b) - PENALTY * cf.n_added)
    cf.excess_removed = float(np.sum(np.clip(mse_b - cf.val_mse, 0, None)) / max(np.sum(excess_b), 1e-300))


def _accepted(cf) -> bool:
    return cf.score >= ACCEPT and cf.excess_removed >= EXCESS_SHARE


def unexplained(data: FitData, baseline: FitResult, loc: Location) -> float:
    """Mean over channels of the baseline's validation MSE over the noise variance, minus one."""
    return float(np.mean(_mse(data, baseline.Y) / np.maximum(_noise(data, loc), 1e-300) - 1))


def decide_fallback(data: FitData, baseline: FitResult, verdict: Verdict, found, refit, loc: Location) -> Verdict:
    """The verdict after the sparse regression ``found`` (and the nonlinear ``refit`` of its terms).

    The formula is reported when its refit passes the same validation test as a named candidate;
    the verdict word is then the §3 word of its leading term, or ``none`` with confidence
    ``low`` when no named effect has that form (the formula says what was found).
    """
    info = {"method": "sindy (STLSQ on output sensitivities)", "formula": None, "terms": [],
            "val_gain_linearised": found.gain, "path": found.path}
    if refit is None:
        verdict.fallback = info
        return verdict
    _score(refit, data, baseline, loc)
    if refit.result is None or not _accepted(refit):
        info["rejected"] = refit.error or f"refit score {refit.score:.4f} below the acceptance test"
        verdict.fallback = info
        return verdict
    res = refit.result
    kept = [(lo.name, t, res.values[q], res.stderr.get(q, float("nan")), share)
            for lo, t, q, _, share in found.kept]
    info.update(formula=formula([k[:4] for k in kept], found.units), val_nrmse=float(np.mean(refit.val_nrmse)),
                score=refit.score,
                terms=[{"location": lo, "term": t.name, "coefficient": v, "stderr": se,
                        "unit": coefficient_unit(t, found.units), "effect": t.effect, "share": share}
                       for lo, t, v, se, share in kept])
    before = float(np.mean(baseline.nrmse(data.val)))
    word = found.effect
    named = (f"its leading term has the form of {word.replace('_', ' ')}" if word else
             "no effect of docs/conventions.md §3 has this form, so the verdict word is 'none' with low "
             "confidence: the residual is not noise, read the formula")
    summary = (f"No named candidate explains the residual; sparse regression of the residual force on "
               f"the element library finds {info['formula']}. Refitted as a spec augmentation it lowers "
               f"the validation NRMSE {before:.4f} -> {info['val_nrmse']:.4f}; {named}.")
    params = {q: {"value": res.values[q], "stderr": res.stderr.get(q, float("nan"))} for _, _, q, _, _ in found.kept}
    return Verdict(word or "none", summary, params, refit, baseline, res,
                   "medium" if word else "low", info)


def _param_table(res: FitResult, names: list[str], derived: dict[str, float] | None = None) -> dict:
    out = {n: {"value": res.values[n], "stderr": res.stderr.get(n, float("nan"))} for n in names}
    for n, v in (derived or {}).items():
        out[n] = {"value": v, "stderr": float("nan"), "derived": True}
    return out


def decide(data: FitData, nominal: FitResult, baseline: FitResult, fits: list, loc: Location,
           base_free: list[FreeParam]) -> Verdict:
    """Score and rank ``fits`` in place; return the verdict."""
    for cf in fits:
        _score(cf, data, baseline, loc)
    fits.sort(key=lambda c: -c.score)
    best = fits[0] if fits else None
    if best is not None and _accepted(best):
        names = [f.name for f in best.aug.free]
        derived = best.aug.derived_values(best.result.values) if best.aug.derived_values else {}
        params = _param_table(best.result, names, derived)
        before = float(np.mean(baseline.nrmse(data.val)))
        after = float(np.mean(best.val_nrmse))
        main = ", ".join(f"{n} = {p['value']:.4g} ± {p['stderr']:.2g}" for n, p in list(params.items())[:4])
        summary = (f"{best.effect.replace('_', ' ')} at {', '.join(best.aug.where)}: {main}; validation "
                   f"NRMSE {before:.4f} -> {after:.4f} ({100 * best.score:.1f}% of the validation MSE "
                   f"explained after the parameter penalty). Evidence: {best.evidence.get('signature', '')}.")
        return Verdict(best.effect, summary, params, best, baseline, best.result)
    # no structural candidate: refit alone?
    mse_b, noise = _mse(data, baseline.Y), _noise(data, loc)
    mse_n = _mse(data, nominal.Y)
    gain = float(np.mean((mse_n - mse_b) / mse_n))
    moved = {}
    for f in base_free:
        v = baseline.values[f.name]
        se = baseline.stderr.get(f.name, np.inf)
        rel = (v - f.init) / f.init if f.init else 0.0
        if abs(rel) > PARAM_CHANGE and abs(v - f.init) > 3 * se:
            moved[f.name] = {"value": v, "stderr": se, "nominal": f.init, "relative_change": rel}
    if gain >= NOMINAL_GAIN and moved:
        order = sorted(moved, key=lambda n: -abs(moved[n]["relative_change"]))
        text = ", ".join(f"{n} {100 * moved[n]['relative_change']:+.1f}% ({moved[n]['nominal']:.4g} -> "
                         f"{moved[n]['value']:.4g} ± {moved[n]['stderr']:.2g})" for n in order)
        summary = (f"the structure fits; parameter values are off: {text}. Refitting them lowers the "
                   f"validation NRMSE from {np.mean(nominal.nrmse(data.val)):.4f} to "
                   f"{np.mean(baseline.nrmse(data.val)):.4f}; no candidate of the catalogue improves it further.")
        return Verdict("parameter_error", summary, {n: moved[n] for n in order}, None, nominal, baseline)
    excess = float(np.mean(mse_b / np.maximum(noise, 1e-300) - 1))
    confidence = "high" if excess < 1.0 else "low"
    summary = (f"nothing missing: after refitting the spec's parameters the validation residual is "
               f"{np.mean(mse_b / np.maximum(noise, 1e-300)):.2f} times the noise variance on average and "
               f"no candidate explains more than {100 * max((c.score for c in fits), default=0):.1f}% of it.")
    if confidence == "low":
        summary += (" The residual stands above the noise floor, but none of the catalogue's effects "
                    "explains it; see the sparse-regression formula.")
    return Verdict("none", summary, {}, None, nominal, baseline, confidence)
