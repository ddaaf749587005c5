"""Several recordings of one machine diagnosed together: one verdict that explains all of them.

Each record is diagnosed on its own (its own baseline fit, initial state and candidate fits: the
records may start anywhere and be excited differently); the joint verdict is the effect every
record names, with its per-record scores and fitted parameters side by side, combined by
inverse-variance weighting and checked for agreement (the same machine should give the same
friction force on every record).  A fit with parameters shared across records and per-record
initial states is the next step (docs/diagnose.md, "Several records").
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from halfcar_opt.diagnose.pipeline import Diagnosis, diagnose
from halfcar_opt.engine.recording import Recording
from halfcar_opt.errors import UserError

#: Spread of a parameter across records, in units of its standard errors (reduced chi square,
#: square root), above which the records disagree on its value.
AGREEMENT = 3.0


@dataclass
class RecordsDiagnosis:
    """The diagnoses of each record and the joint verdict (see :func:`joint_verdict`)."""

    sources: list[str]
    diagnoses: list[Diagnosis]
    verdict: dict
    seconds: float
    notes: list[str] = field(default_factory=list)


def check_records(recs: list[Recording], channels: list[str] | None) -> None:
    """Every record has the columns of the first (or at least ``channels``), in the same units;
    UserError naming the file and the columns otherwise."""
    if len(recs) < 2:
        raise UserError("diagnosing records together needs at least two recordings")
    first = recs[0]
    names = [str(r.source) for r in recs if not str(r.source).startswith("<")]
    if len(set(names)) < len(names):
        dup = sorted({n for n in names if names.count(n) > 1})
        raise UserError(f"the same recording is given twice: {', '.join(dup)}")
    for rec in recs[1:]:
        if channels is not None:
            missing = [c for c in channels if c not in rec.channels]
            if missing:
                raise UserError(f"{rec.source}: no column(s) {missing} (--channels)")
            continue
        missing = [c for c in first.channels if c not in rec.channels]
        extra = [c for c in rec.channels if c not in first.channels]
        if missing or extra:
            raise UserError(
                f"{rec.source}: its columns differ from {first.source}'s"
                + (f"; missing {missing}" if missing else "")
                + (f"; extra {extra}" if extra else "")
                + ": records diagnosed together must measure the same channels (select the "
                "common ones with --channels or rename with --map)"
            )
    for rec in recs[1:]:
        for c, unit in rec.units.items():
            other = first.units.get(c)
            if other is not None and unit != other:
                raise UserError(
                    f"{rec.source}: column {c!r} is in {unit}, in {first.source} in {other}: "
                    "records diagnosed together need the same units"
                )


def diagnose_records(
    recs: list[Recording],
    spec: str | Path,
    law,
    *,
    progress: Callable[..., None] | None = None,
    **options,
) -> RecordsDiagnosis:
    """Diagnose each record (``options`` as for :func:`~.pipeline.diagnose`), then the joint
    verdict of all of them."""
    start = time.perf_counter()
    check_records(recs, options.get("channels"))
    say = progress or (lambda *_: None)
    out = []
    for k, rec in enumerate(recs):
        name = Path(str(rec.source)).name

        def tagged(text: str, planned: int = 0, _k=k, _name=name) -> None:
            say(f"[{_k + 1}/{len(recs)} {_name}] {text}", planned)

        try:
            out.append(diagnose(rec, spec, law, progress=tagged, **options))
        except UserError as exc:
            msg = str(exc)
            raise UserError(msg if str(rec.source) in msg else f"{rec.source}: {msg}") from None
    sources = [str(r.source) for r in recs]
    return RecordsDiagnosis(sources, out, joint_verdict(sources, out), time.perf_counter() - start)


def _words(d: Diagnosis) -> list[str]:
    return [e["effect"] for e in d.verdict.effects] or [d.verdict.effect]


def _scores(d: Diagnosis) -> dict[str, float | None]:
    return {c.effect: (float(c.score) if np.isfinite(c.score) else None) for c in d.candidates}


def _effect_confidence(d: Diagnosis, word: str) -> str | None:
    """The confidence one record gives ``word``: that of its entry in the verdict's effects (the
    decision of the round that accepted it), None when the record does not name it."""
    for e in d.verdict.effects:
        if e["effect"] == word:
            return e.get("confidence")
    return d.verdict.confidence if d.verdict.effect == word else None


def _effect_parameters(d: Diagnosis, word: str) -> dict[str, dict]:
    """The fitted parameters of ``word`` on one record: from its entry in the verdict's effects,
    else from that candidate's fit (a record that does not name it)."""
    for e in d.verdict.effects:
        if e["effect"] == word:
            return e["parameters"]
    if d.verdict.effect == word:
        return d.verdict.parameters
    for c in d.candidates:
        if c.effect == word and c.result is not None:
            return {f.name: c.result.estimate(f.name) for f in c.aug.free}
    return {}


def combine(values: list[float], stderrs: list[float | None]) -> dict:
    """Inverse-variance mean of per-record estimates, its standard error and the agreement: the
    spread in units of the standard errors (``sqrt`` of the reduced chi square; ``None`` without
    valid errors) and the relative spread (std / |mean|)."""
    x = np.asarray(values, float)
    se = np.array([np.nan if s is None else s for s in stderrs], float)
    rel = float(np.std(x, ddof=1) / abs(np.mean(x))) if x.size > 1 and np.mean(x) else None
    if np.all(np.isfinite(se) & (se > 0)):
        w = 1 / se**2
        mean = float(np.sum(w * x) / np.sum(w))
        spread = float(np.sqrt(np.sum(w * (x - mean) ** 2) / max(x.size - 1, 1)))
        return {
            "value": mean,
            "stderr": float(np.sqrt(1 / np.sum(w))),
            "spread_in_stderr": spread,
            "relative_spread": rel,
            "agree": bool(spread <= AGREEMENT),
        }
    return {
        "value": float(np.mean(x)),
        "stderr": None,
        "spread_in_stderr": None,
        "relative_spread": rel,
        "agree": None,
    }


def joint_fit(diagnoses: list[Diagnosis], word: str) -> dict | None:
    """The model of the first record that names ``word`` first, fitted to every record at once:
    its physical and sensor parameters shared, each record's initial state its own
    (:class:`~halfcar_opt.engine.estimation.Plant` on several records).  Per record the
    validation NRMSE (mean over channels) and the fitted initial state; None when no record
    has such a model or the joint fit fails."""
    from halfcar_opt.engine.estimation import FreeParam, Plant, fit

    first = next(
        (d for d in diagnoses if d.verdict.effect == word and d.verdict.chosen is not None), None
    )
    if first is None:
        return None
    after = first.verdict.after
    try:
        plant = Plant(
            after.plant.model,
            [d.data for d in diagnoses],
            measurement=after.plant.measurement,
            substeps=after.plant.substeps,
        )
        p = plant.parameters(
            {
                n: after.values.get(n, after.value(n))
                for n in after.plant.param_names
                if not n.startswith("x0_")
            }
        )
        free = [
            FreeParam(f.name, after.values[f.name], f.scale, f.lower, f.upper)
            for f in after.free
            if not f.name.startswith("x0_") and f.name in plant.param_names
        ]
        # the parameters of effects accepted in earlier rounds are held by the last round's fit:
        # refitted here too (from their fitted values), so every named effect is shared
        named = [n for e in first.verdict.effects for n in e["parameters"]]
        held = [n for n in dict.fromkeys(named) if n in plant.param_names]
        for n in held:
            if all(f.name != n for f in free):
                v = float(p[plant.param_names.index(n)])
                free.append(FreeParam(n, v, max(abs(v), 1e-12)))
        for k, d in enumerate(diagnoses):
            own = {f.name: f for f in d.baseline.free if f.name.startswith("x0_")}
            rec_after = d.verdict.after or d.baseline
            for name in plant.x0_names_by_record[k]:
                bare = name.removesuffix(plant.suffixes[k])
                if bare in rec_after.plant.param_names:
                    p[plant.param_names.index(name)] = rec_after.value(bare)
                if bare in own:
                    free.append(FreeParam(name, p[plant.param_names.index(name)], own[bare].scale))
        res = fit(plant, p, free, [d.data.est for d in diagnoses], max_iter=12)
    except (UserError, RuntimeError, ValueError, np.linalg.LinAlgError):
        return None
    if not all(np.all(np.isfinite(Y)) for Y in res.Ys):
        return None
    names = [n for n in held if n in res.values]
    return {
        "model_from": first.data.source,
        "parameters": {n: res.estimate(n) for n in names},
        "records": [
            {
                "source": str(r["source"]),
                "val_nrmse": None if r["val_nrmse"] is None else float(np.mean(r["val_nrmse"])),
                "initial_state": {k.removesuffix(plant.suffixes[i]): v for k, v in r["x0"].items()},
            }
            for i, r in enumerate(res.per_record())
        ],
    }


def joint_verdict(sources: list[str], diagnoses: list[Diagnosis]) -> dict:
    """The one verdict for all records.

    The effects named on every record, ordered by their mean share of the validation error
    removed; the first is ``effect``.  Confidence ``high`` when every record names it first with
    high confidence, ``medium`` when every record names it but not all first or not all with high
    confidence, ``low`` when no effect is named on every record (then the effect with the best
    mean candidate score, and the summary says which record named what).  Per effect its
    parameters per record and combined (:func:`combine`).
    """
    words = [_words(d) for d in diagnoses]
    first = [w[0] for w in words]
    common = [w for w in words[0] if all(w in ws for ws in words[1:])]

    def removed(word: str) -> float:
        vals = [
            e["error_removed"] for d in diagnoses for e in d.verdict.effects if e["effect"] == word
        ]
        return float(np.mean(vals)) if vals else 0.0

    common.sort(key=lambda w: -removed(w))
    per_record = "; ".join(
        f"{Path(s).name}: {', '.join(w)}" for s, w in zip(sources, words, strict=True)
    )
    if common:
        effect = common[0]
        agree_first = all(f == effect for f in first)
        high = all(d.verdict.confidence == "high" for d in diagnoses)
        confidence = "high" if agree_first and high else "medium"
    else:
        scores: dict[str, list[float]] = {}
        for d in diagnoses:
            for k, v in _scores(d).items():
                scores.setdefault(k, []).append(-np.inf if v is None else v)
        full = {k: float(np.mean(v)) for k, v in scores.items() if len(v) == len(diagnoses)}
        effect = max(full, key=lambda k: full[k]) if full else first[0]
        confidence = "low"
    effects = []
    for word in common or [effect]:
        params_rec = [_effect_parameters(d, word) for d in diagnoses]
        names = [n for n in params_rec[0] if all(n in p for p in params_rec[1:])]
        effects.append(
            {
                "effect": word,
                "named_on": [s for s, w in zip(sources, words, strict=True) if word in w],
                "parameters": {
                    n: {
                        **combine(
                            [p[n]["value"] for p in params_rec],
                            [p[n].get("stderr") for p in params_rec],
                        ),
                        "per_record": [p[n] for p in params_rec],
                    }
                    for n in names
                },
                "error_removed_mean": removed(word),
                "confidence_per_record": [_effect_confidence(d, word) for d in diagnoses],
            }
        )
    main = effects[0]
    ptext = ", ".join(
        f"{n} = {p['value']:.4g}"
        + ("" if p["stderr"] is None else f" ± {p['stderr']:.2g}")
        + " (per record "
        + ", ".join(f"{q['value']:.4g}" for q in p["per_record"])
        + (
            ""
            if p["agree"] is None
            else "; they agree"
            if p["agree"]
            else "; they disagree beyond their errors"
        )
        + ")"
        for n, p in list(main["parameters"].items())[:4]
    )
    if effect in ("none", "parameter_error") and common:
        summary = f"every record: {effect.replace('_', ' ')} ({per_record})."
    elif common:
        summary = (
            f"{effect.replace('_', ' ')} on every one of the {len(sources)} records"
            + (f": {ptext}" if ptext else "")
            + f". Per record: {per_record}."
        )
        others = [w for w in common[1:]]
        if others:
            summary += f" Also on every record: {', '.join(others)}."
    else:
        summary = (
            f"the records disagree, no effect is named on every one ({per_record}); the best mean "
            f"candidate score over the records is {effect.replace('_', ' ')}"
            + (f" ({ptext})" if ptext else "")
            + ". Record the machine with an excitation that separates them, or compare the "
            "per-record reports."
        )
    joint = joint_fit(diagnoses, effect) if common else None
    if joint is not None:
        summary += (
            " Fitted to all records at once (shared parameters, per-record initial states): "
            + ", ".join(
                f"{n} = {e['value']:.4g}" + ("" if e["stderr"] is None else f" ± {e['stderr']:.2g}")
                for n, e in list(joint["parameters"].items())[:4]
            )
            + "; validation NRMSE per record "
            + ", ".join(
                "-" if r["val_nrmse"] is None else f"{r['val_nrmse']:.4f}" for r in joint["records"]
            )
            + "."
        )
    return {
        "effect": effect,
        "effects": effects,
        "confidence": confidence,
        "summary": summary,
        "joint_fit": joint,
        "records": [
            {
                "source": s,
                "effect": d.verdict.effect,
                "effects": _words(d),
                "confidence": d.verdict.confidence,
                "scores": _scores(d),
                "val_nrmse_before": float(np.mean(d.verdict.before.nrmse(d.data.val)))
                if d.verdict.before is not None
                else None,
                "val_nrmse_after": float(
                    np.mean((d.verdict.after or d.baseline).nrmse(d.data.val))
                ),
                "initial_state": {n: d.baseline.value(n) for n in d.baseline.plant.x0_names},
                "time_grid": d.time_grid,
                "seconds": d.seconds,
            }
            for s, d in zip(sources, diagnoses, strict=True)
        ],
    }


def to_json(r: RecordsDiagnosis) -> dict:
    """The machine-readable joint diagnosis; each record's full diagnosis under ``diagnoses``."""
    from halfcar_opt.diagnose.report import to_json as one

    return {
        "verdict": r.verdict,
        "records": r.sources,
        "diagnoses": [one(d) for d in r.diagnoses],
        "seconds": r.seconds,
    }


def write_report(r: RecordsDiagnosis, folder: Path) -> Path:
    """``report.md`` with the joint verdict and a table per record, and each record's own
    report in ``record_<k>_<name>/``."""
    from halfcar_opt.diagnose.report import write_report as one

    v = r.verdict
    effects = sorted({k for rec in v["records"] for k in rec["scores"]})
    lines = [
        f"# Diagnosis of {len(r.sources)} records together",
        "",
        f"Verdict: **{v['effect']}** (confidence {v['confidence']}). {v['summary']}",
        "",
        "| record | verdict | effects | val NRMSE before -> after | " + " | ".join(effects) + " |",
        "|---|---|---|---|" + "---|" * len(effects),
    ]
    for k, rec in enumerate(v["records"]):
        sub = f"record_{k + 1}_{Path(rec['source']).stem}"
        one(r.diagnoses[k], folder / sub)
        scores = " | ".join(
            "failed" if rec["scores"].get(e) is None else f"{rec['scores'][e]:.3f}" for e in effects
        )
        before = rec["val_nrmse_before"]
        lines.append(
            f"| [{Path(rec['source']).name}]({sub}/report.md) | {rec['effect']} | "
            f"{', '.join(rec['effects'])} | "
            f"{'-' if before is None else f'{before:.4f}'} -> {rec['val_nrmse_after']:.4f} | "
            f"{scores} |"
        )
    lines += ["", "Scores: validation MSE reduction minus the parameter penalty, per record.", ""]
    for e in v["effects"]:
        lines += [f"## {e['effect']}", "", "| parameter | combined | per record | agree |"]
        lines.append("|---|---|---|---|")
        for n, p in e["parameters"].items():
            se = "" if p["stderr"] is None else f" ± {p['stderr']:.2g}"
            per = ", ".join(f"{q['value']:.4g}" for q in p["per_record"])
            lines.append(f"| {n} | {p['value']:.4g}{se} | {per} | {p['agree']} |")
        lines.append("")
    path = folder / "report.md"
    path.write_text("\n".join(lines), encoding="utf-8")
    return path
