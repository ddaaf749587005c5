"""``prove``: an error-rate benchmark of ``diagnose`` on rig recordings with concealed effects.

Each case is simulated by :mod:`halfcar_opt.diagnose.prove_truth` (hand-written equations, its own
integrator), measured with sensor noise, written as a CSV, and given to
:func:`halfcar_opt.diagnose.pipeline.diagnose` with the nominal half-car spec and the linear
damper, without the truth.  The plan (:func:`plan`) mixes clean records (false positives), a
ladder of effect sizes per effect (detection-rate curves), the catalogue size (top-1 accuracy,
confusion matrix, parameter recovery), pairs of effects (all-effects accuracy), truth laws of a
different form from the candidates, effects at one corner, nominal parameters off by a few
percent, and out-of-catalogue physics.  Every record has its own seed (road and noise).  The
rates are computed from the outcome table by the pure functions :func:`score` and its helpers.
"""

from __future__ import annotations

import multiprocessing
import os
import time
import warnings
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from halfcar_opt.diagnose import prove_truth as pt
from halfcar_opt.diagnose.candidates import REGISTRY, VERDICT_WORDS, TruthSwitch
from halfcar_opt.diagnose.prove_settings import DEFAULT, Settings
from halfcar_opt.diagnose.report import report_problems
from halfcar_opt.engine.progress import bar
from halfcar_opt.plots.prove import plot_confusion, plot_detection
from halfcar_opt.results import write_json

#: Detection rate a size must reach (and keep at every larger rung) to count as "found" [-].
FOUND_RATE = 0.9
#: Targets of the issue: top-1 accuracy at the catalogue size, false positives on clean records.
TOP1_TARGET, FP_TARGET = 0.90, 0.05
#: Truth parameters an effect's size does not scale (shapes, widths, switches, positions).
FIXED_KEYS = {"veps", "gap", "liftoff", "l_e", "vs", "x_bw", "d_pw", "gap_ss", "w_ss"}
#: Truth parameters whose effect shrinks as they grow (a stiffness in series).
INVERSE_KEYS = {"k_m"}
#: Road inputs of the lift-off record scaled by this (at 1 the wheels of some seeds never lift).
LIFTOFF_ROAD = 1.4
#: Scored fitted parameters (by name prefix) that do not scale with the size, or scale inversely.
RECOVER_FIXED, RECOVER_INVERSE = ("gc_",), ("km_",)


@dataclass
class Case:
    """A benchmark record: truth, the words a right verdict names, and what is scored.

    ``recover``: (fitted parameter, true value) whose recovery is scored; ``group``: clean,
    catalogue, ladder, pair, form, corner, detuned or open; ``scale``: effect size relative to
    the catalogue size; ``rung``: the ladder's target size [noise multiples] (None off the
    ladder); ``seed``: the record's road and noise; ``size``: the measured size, filled when
    simulated (RMS change of the most affected channel over its noise standard deviation);
    ``road_gain``: the rig's road inputs scaled (lift-off needs rougher roads than the rest).
    """

    name: str
    truth: pt.TruthCase
    recover: tuple[str, float] | None = None
    words: tuple[str, ...] = ()
    group: str = "catalogue"
    scale: float = 1.0
    rung: float | None = None
    seed: int = 0
    size: float | None = None
    road_gain: float = 1.0

    def expected(self) -> tuple[str, ...]:
        """The effect words a right verdict names (``("none",)`` for a clean record)."""
        return self.words or (self.truth.effect,)


#: Pairs of effects in one record, in the order they enter a run.
PAIRS = (
    ("coulomb_friction", "sensor_offset"),
    ("progressive_spring", "sensor_offset"),
    ("tyre_damping", "sensor_delay"),
    ("asymmetric_damping", "bump_stop"),
    ("mount_compliance", "coulomb_friction"),
)


def scaled(sw: TruthSwitch, s: float) -> TruthSwitch:
    """The truth switch with its effect ``s`` times as large (amounts, delays, biases, gain
    errors scaled; shapes of :data:`FIXED_KEYS` kept; :data:`INVERSE_KEYS` divided); the scored
    parameter follows."""
    params = {
        k: v if k in FIXED_KEYS else v / s if k in INVERSE_KEYS else v * s
        for k, v in sw.effect_params.items()
    }
    rec = sw.recover
    if rec is not None and not rec[0].startswith(RECOVER_FIXED):
        rec = (rec[0], rec[1] / s if rec[0].startswith(RECOVER_INVERSE) else rec[1] * s)
    return TruthSwitch(
        params,
        delay={k: v * s for k, v in sw.delay.items()},
        bias={k: v * s for k, v in sw.bias.items()},
        gain={k: 1 + (v - 1) * s for k, v in sw.gain.items()},
        recover=rec,
    )


def effect_case(
    effect: str, nom: dict[str, float], energy: float, s: float = 1.0, **kw: Any
) -> Case:
    """One effect (or ``parameter_error``) at ``s`` times its catalogue size."""
    if effect == "parameter_error":
        c_r = nom["c_r"] * (1 + 0.3 * s)
        truth = pt.TruthCase("parameter_error", params=dict(nom, c_r=c_r))
        return Case(effect, truth, ("c_damper_rear", c_r), scale=s, **kw)
    if effect == "tyre_liftoff" and s != 1.0:
        raise ValueError("tyre_liftoff has no size to scale")
    sw = scaled(REGISTRY[effect].truth(nom, energy), s)
    truth = pt.TruthCase(
        effect,
        params=dict(nom),
        effect_params=dict(sw.effect_params),
        delay=dict(sw.delay),
        bias=dict(sw.bias),
        gain=dict(sw.gain),
    )
    road = LIFTOFF_ROAD if effect == "tyre_liftoff" else 1.0
    return Case(effect, truth, sw.recover, scale=s, road_gain=road, **kw)


def cases(rng: np.random.Generator, energy: float) -> list[Case]:
    """One record per class of docs/conventions.md §3 at its catalogue size: ``none``,
    ``parameter_error`` and every candidate effect of the registry, switched on in the truth
    simulator by its entry's truth switch.

    ``energy`` [J] is the energy the nominal front damper dissipates over the record (for fade).
    """
    nom = dict(pt.NOMINAL)
    out = [Case("none", pt.TruthCase("none", params=dict(nom)), group="clean")]
    return out + [effect_case(e, nom, energy) for e in ("parameter_error", *REGISTRY)]


def combined(name: str, parts: list[Case], group: str = "pair") -> Case:
    """One record holding every effect of ``parts`` (their truths merged; first part scored)."""
    t = parts[0].truth
    truth = pt.TruthCase(
        "+".join(p.truth.effect for p in parts),
        params=dict(t.params),
        effect_params={k: v for p in parts for k, v in p.truth.effect_params.items()},
        delay={k: v for p in parts for k, v in p.truth.delay.items()},
        bias={k: v for p in parts for k, v in p.truth.bias.items()},
        gain={k: v for p in parts for k, v in p.truth.gain.items()},
    )
    words = tuple(w for p in parts for w in p.expected())
    return Case(name, truth, parts[0].recover, words=words, group=group)


def form_cases(nom: dict[str, float]) -> list[Case]:
    """Truth laws of a different form from the candidates, scored as the word they belong to."""

    def case(name: str, word: str, params: dict[str, float], recover=None) -> Case:
        truth = pt.TruthCase(word, params=dict(nom), effect_params=params, note=name)
        return Case(name, truth, recover, words=(word,), group="form")

    k = nom["k_f"]
    return [
        case("stribeck_friction", "coulomb_friction", {"Fc": 25.0, "Fs": 45.0, "vs": 0.01}),
        case(
            "lugre_friction",
            "coulomb_friction",
            {"Fc": 30.0, "Fs": 45.0, "vs": 0.01, "lugre_s0": 1e5, "lugre_s1": 300.0},
        ),
        case("bouc_wen", "hysteresis", {"F_bw": 40.0, "x_bw": 0.002}),
        case("piecewise_spring", "progressive_spring", {"k_pw": 1.0 * k, "d_pw": 0.02}),
        case("smooth_stop", "bump_stop", {"k_ss": 3 * k, "gap_ss": 0.035, "w_ss": 0.003}),
    ]


def extra_cases(nom: dict[str, float], energy: float) -> list[Case]:
    """Effects at one corner, nominal parameters a few percent off, out-of-catalogue physics."""
    out = []
    for effect in ("coulomb_friction", "progressive_spring"):
        c = effect_case(effect, nom, energy, group="corner")
        c.truth.corners = ("r",)
        c.name = f"{effect}_rear_only"
        if c.recover:  # the rear corner's parameter is the one to recover
            c.recover = (c.recover[0].replace("_front", "_rear"), c.recover[1])
        out.append(c)
    off = dict(nom, k_f=nom["k_f"] * 1.03, c_f=nom["c_f"] * 0.97, k_r=nom["k_r"] * 0.98)
    for effect in ("coulomb_friction", "sensor_delay"):
        c = effect_case(effect, off, energy, group="detuned")
        c.name = f"{effect}_nominal_off"
        out.append(c)
    if "free_play" not in REGISTRY:  # else it is on the ladder with the registry's switch
        truth = pt.TruthCase("free_play", params=dict(nom), effect_params={"play_rear": 0.002})
        out.append(Case("free_play", truth, words=("free_play",), group="open"))
    truth = pt.TruthCase("other", params=dict(nom), effect_params={"c2": 3000.0}, note="c2 v|v|")
    out.append(Case("quadratic_damping", truth, words=("other",), group="open"))
    return out


def plan(settings: Settings) -> list[Case]:
    """Every record of a run (sizes on the ladder are set from their measured size later)."""
    nom = dict(pt.NOMINAL)
    effects = list(settings.only) or ["parameter_error", *REGISTRY]
    out = [
        Case(f"clean_{i + 1}", pt.TruthCase("none", params=dict(nom)), group="clean")
        for i in range(settings.clean)
    ]
    for e in effects:  # the energy of fade is set per record in simulate_case
        out.append(effect_case(e, nom, 1.0))
        if e == "tyre_liftoff":
            continue
        for target in settings.ladder:
            for k in range(settings.seeds):  # each its own seed (road and noise)
                c = effect_case(e, nom, 1.0, group="ladder", rung=target)
                c.name = f"{e}_at_{target:g}" + (f"_{k + 1}" if settings.seeds > 1 else "")
                out.append(c)
    pool = {e: effect_case(e, nom, 1.0) for e in REGISTRY}
    pairs = [p for p in PAIRS if all(e in pool for e in p)][: settings.pairs]
    out += [combined(f"{a}+{b}", [pool[a], pool[b]]) for a, b in pairs]
    if settings.forms:
        out += form_cases(nom)
    if settings.extras:
        out += extra_cases(nom, 1.0)
    for i, c in enumerate(out):
        c.seed = settings.seed * 1000 + i
    return out


def _with_energy(case: Case, energy: float) -> Case:
    """Fade's truth switch needs the record's damper energy: rebuild it for this record."""
    if "beta" not in case.truth.effect_params:
        return case
    sw = REGISTRY["time_varying_damping"].truth(pt.NOMINAL, energy)
    params = dict(case.truth.effect_params, beta=sw.effect_params["beta"] * case.scale)
    return replace(case, truth=replace(case.truth, effect_params=params))


def _size(clean: dict[str, np.ndarray], ref: dict[str, np.ndarray], case: pt.TruthCase) -> float:
    """RMS change of the most affected channel over its noise standard deviation [-]."""
    return max(
        float(
            np.sqrt(
                np.mean((case.gain.get(c, 1.0) * clean[c] + case.bias.get(c, 0.0) - ref[c]) ** 2)
            )
            / pt.NOISE[c]
        )
        for c in pt.CHANNELS
    )


def simulate_case(case: Case, duration: float, fs: float) -> tuple[Case, dict[str, np.ndarray]]:
    """The record's measured channels (its own road and noise); a ladder case is first resized
    so that its measured size is the rung's target (sizes scale about linearly)."""
    rng = np.random.default_rng(case.seed)
    t, front, rear, _events = pt.rig_road(duration, fs, rng)
    front, rear = case.road_gain * front, case.road_gain * rear
    ref = pt.simulate_truth(pt.TruthCase("none", params=dict(pt.NOMINAL)), t, front, rear)
    energy = case_energy(ref, t)
    case = _with_energy(case, energy)
    clean = pt.simulate_truth(case.truth, t, front, rear)
    size = _size(clean, ref, case.truth) if case.truth.effect != "none" else 0.0
    if case.rung is not None and size > 0:
        nom = dict(pt.NOMINAL)
        for _ in range(2):  # the secant on the measured size, twice
            s = case.scale * case.rung / size
            resized = effect_case(case.truth.effect, nom, 1.0, s, group="ladder", rung=case.rung)
            case = _with_energy(
                replace(resized, name=case.name, seed=case.seed, road_gain=case.road_gain), energy
            )
            clean = pt.simulate_truth(case.truth, t, front, rear)
            size = _size(clean, ref, case.truth)
    case.size = size
    meas = pt.measure(clean, case.truth, rng)
    chans = {
        "road_front": front + pt.NOISE["road_front"] * rng.standard_normal(t.size),
        "road_rear": rear + pt.NOISE["road_rear"] * rng.standard_normal(t.size),
        **{c: meas[c] for c in pt.CHANNELS},
    }
    return case, {"t": t, **chans}


def case_energy(ref: dict[str, np.ndarray], t: np.ndarray) -> float:
    """Energy the nominal front damper dissipates over the record [J]."""
    v = np.gradient(ref["defl_front"], t)
    return float(np.trapezoid(pt.NOMINAL["c_f"] * v**2, t))


def write_record(case: Case, out: Path, settings: Settings) -> tuple[Case, Path]:
    """Simulate and measure ``case``, write its CSV into ``out``: (the case with its measured
    size, the CSV's path)."""
    from halfcar_opt.engine.recording import Recording

    case, chans = simulate_case(case, settings.duration, settings.fs)
    path = out / f"{case.name}.csv"
    t = chans.pop("t")
    Recording(t, chans, source=str(path)).save(path)
    return case, path


def _cpu() -> float:
    """CPU time of this process and its finished children (compilers) so far [s]."""
    import resource

    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return time.process_time() + kids.ru_utime + kids.ru_stime


def _counted(caught: list[warnings.WarningMessage]) -> list[str]:
    """Distinct warnings as ``"Category: message (xN)"``, in order of first appearance."""
    counts: dict[str, int] = {}
    for w in caught:
        key = f"{w.category.__name__}: {w.message}"
        counts[key] = counts.get(key, 0) + 1
    return [f"{k} (x{n})" for k, n in counts.items()]


def _record_job(case: Case, out: Path, settings: Settings) -> dict:
    """One record, in a worker process: simulate and write it, diagnose it blind.  Returns the
    case (with its size), the CSV path, the diagnosis (JSON-ready; ``error`` instead when it
    raised), the time split [s] and every warning raised on the way (a worker's warnings would
    otherwise only reach its stderr)."""
    from halfcar_opt.diagnose.pipeline import diagnose
    from halfcar_opt.diagnose.report import to_json
    from halfcar_opt.engine.dampers import load_law
    from halfcar_opt.engine.recording import read_recording

    t0, c0 = time.perf_counter(), _cpu()
    res, error = None, None
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        case, path = write_record(case, out, settings)
        t1, c1 = time.perf_counter(), _cpu()
        try:
            effects = list(settings.candidates) or None
            d = diagnose(read_recording(path), "halfcar", load_law("linear"), effects=effects)
            res = to_json(d)
        except Exception as exc:  # a record that breaks diagnose is reported, not fatal
            error = f"{type(exc).__name__}: {exc}"
    t2, c2 = time.perf_counter(), _cpu()
    timing = {
        "simulate_s": t1 - t0,
        "diagnose_s": t2 - t1,
        "simulate_cpu_s": c1 - c0,
        "diagnose_cpu_s": c2 - c1,
    }
    return {"case": case, "path": path, "result": res, "error": error, "time": timing,
            "warnings": _counted(caught)}  # fmt: skip


#: Order in which groups take turns when records are started (the costly ones early, so that
#: the cheap clean and ladder records fill the end; each group represented under a budget).
GROUP_ORDER = ("pair", "form", "catalogue", "corner", "detuned", "open", "ladder", "clean")


def schedule(cases: list[Case]) -> list[Case]:
    """The cases in the order they are started: the groups of :data:`GROUP_ORDER` take turns
    (one record each per turn), each group in plan order."""
    queues = [[c for c in cases if c.group == g] for g in GROUP_ORDER]
    queues.append([c for c in cases if c.group not in GROUP_ORDER])
    out: list[Case] = []
    while any(queues):
        for q in queues:
            if q:
                out.append(q.pop(0))
    return out


class _Clock:
    """Expected wall time of a record [s]: the mean of the finished records of its group, else
    of all finished records (0 before the first)."""

    def __init__(self) -> None:
        self.spent: dict[str, list[float]] = {}

    def add(self, group: str, seconds: float) -> None:
        self.spent.setdefault(group, []).append(seconds)

    def expect(self, case: Case) -> float:
        mine = self.spent.get(case.group) or [s for v in self.spent.values() for s in v]
        return float(np.mean(mine)) if mine else 0.0


def named(res: dict) -> list[str]:
    """The effect words a diagnosis names, most important first (``[]`` for ``none``)."""
    v = res["verdict"]
    words = [e["effect"] for e in v.get("effects") or []] or [v["effect"]]
    return [w for w in words if w != "none"]


def _fitted(res: dict, name: str) -> float | None:
    v = res["verdict"]
    for params in [v.get("parameters") or {}, *(e["parameters"] for e in v.get("effects") or [])]:
        if name in params and params[name].get("value") is not None:
            return params[name]["value"]
    return None


def outcome(case: Case, path: Path, res: dict) -> dict:
    """One row of the outcome table: the truth, what diagnose named, sizes, fit, recovery."""
    row: dict[str, Any] = {
        "record": path.name,
        "group": case.group,
        "truth": case.expected()[0],
        "truth_words": list(case.expected()),
        "law": case.truth.note or case.truth.effect,
        "verdict": res["verdict"]["effect"],
        "named": named(res),
        "scale": case.scale,
        "rung": case.rung,
        "size": case.size,
        "seed": case.seed,
        "before_val_nrmse": res["fit"]["before"]["val_nrmse"],
        "after_val_nrmse": res["fit"]["after"]["val_nrmse"],
        "seconds": res["seconds"],
        "numerical_warnings": res["numerical_warnings"],
        "report_problems": report_problems(res),
    }
    if case.recover:
        name, true = case.recover
        fitted = _fitted(res, name)
        row["parameter"] = {
            "name": name,
            "true": true,
            "fitted": fitted,
            "relative_error": None if fitted is None else (fitted - true) / true,
        }
    return row


# -- rates from the outcome table (pure) -----------------------------------------------------
#: Normal quantile of the two-sided 95 % Wilson score interval.
Z95 = 1.959963984540054


def wilson(hits: int, n: int, z: float = Z95) -> tuple[float, float] | None:
    """Wilson score interval of a rate of ``hits`` in ``n`` (95 % by default); None when n = 0.

    Unlike the normal approximation it stays inside [0, 1] and is not empty at 0 or n hits
    (0 of 10 gives [0, 0.28])."""
    if n == 0:
        return None
    p = hits / n
    mid = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z / (1 + z * z / n) * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    lo = 0.0 if hits == 0 else max(0.0, float(mid - half))  # exact ends (no rounding residue)
    return lo, 1.0 if hits == n else min(1.0, float(mid + half))


def _rate(hits: list[bool]) -> dict:
    """Count, hits, rate and its 95 % Wilson interval ``ci95`` (None without records)."""
    n, k = len(hits), int(sum(hits))
    ci = wilson(k, n)
    return {
        "n": n,
        "hits": k,
        "rate": k / n if n else None,
        "ci95": None if ci is None else list(ci),
    }


def top1(rows: list[dict]) -> dict:
    """Top-1 accuracy on single-effect records at the catalogue size or of another form
    (groups catalogue, form, corner, detuned): the first word named is the truth."""
    sel = [r for r in rows if r["group"] in ("catalogue", "form", "corner", "detuned")]
    return _rate([r["verdict"] == r["truth"] for r in sel])


def false_positives(rows: list[dict]) -> dict:
    """Share of clean records on which diagnose names any effect (``parameter_error`` too)."""
    return _rate([bool(r["named"]) for r in rows if r["group"] == "clean"])


def all_effects(rows: list[dict]) -> dict:
    """Pairs: share of records whose named words include every truth word (``rate``), and
    share naming exactly those words (``exact``)."""
    sel = [r for r in rows if r["group"] == "pair"]
    out = _rate([set(r["truth_words"]) <= set(r["named"]) for r in sel])
    out["exact"] = _rate([set(r["truth_words"]) == set(r["named"]) for r in sel])["rate"]
    return out


def detection_curves(rows: list[dict]) -> dict[str, dict]:
    """Per effect: detection rate (truth word among the named ones) per size rung, from the
    ladder and catalogue records, and the smallest size found at least :data:`FOUND_RATE` of
    the time at it and every larger rung (None if no rung is)."""
    by: dict[str, dict[float, list[dict]]] = {}
    for r in rows:
        if r["group"] in ("ladder", "catalogue") and r["size"] is not None:
            key = r["rung"] if r["rung"] is not None else float("inf")
            by.setdefault(r["truth"], {}).setdefault(key, []).append(r)
    curves = {}
    for effect, rungs in by.items():
        points = []
        for key in sorted(rungs):
            rs = rungs[key]
            hits = [r["truth"] in r["named"] for r in rs]
            points.append(
                {
                    "rung": None if key == float("inf") else key,
                    "size": float(np.median([r["size"] for r in rs])),
                    **_rate(hits),
                }
            )
        points.sort(key=lambda p: p["size"])
        found = None
        for p in reversed(points):
            if p["rate"] < FOUND_RATE:
                break
            found = p["size"]
        curves[effect] = {"points": points, "found_90_size": found}
    return curves


def confusion(rows: list[dict], labels: list[str]) -> np.ndarray:
    """Counts of (truth, first word named) over clean and single-effect records, rows and
    columns in ``labels`` order; a word outside ``labels`` is counted under ``other``."""
    m = np.zeros((len(labels), len(labels)), int)
    for r in rows:
        if r["group"] == "pair":
            continue

        def idx(w: str) -> int:
            return labels.index(w if w in labels else "other")

        m[idx(r["truth"]), idx(r["verdict"])] += 1
    return m


def recovery(rows: list[dict]) -> dict[str, dict]:
    """Per scored parameter on catalogue and ladder records: median and worst relative error."""
    by: dict[str, list[float]] = {}
    for r in rows:
        p = r.get("parameter")
        ok = p and p["relative_error"] is not None and r["truth"] in r["named"]
        if r["group"] in ("catalogue", "ladder") and ok:
            by.setdefault(p["name"], []).append(abs(p["relative_error"]))
    return {
        k: {"n": len(v), "median_abs": float(np.median(v)), "max_abs": float(np.max(v))}
        for k, v in by.items()
    }


def score(rows: list[dict]) -> dict:
    """Every rate of the benchmark from the outcome table."""
    labels = list(VERDICT_WORDS)
    for r in rows:
        for w in r["truth_words"]:
            if w not in labels:
                labels.append(w)
    groups = sorted({r["group"] for r in rows})
    return {
        "top1": top1(rows),
        "false_positives": false_positives(rows),
        "all_effects": all_effects(rows),
        "curves": detection_curves(rows),
        "recovery": recovery(rows),
        "by_group": {
            g: _rate(
                [
                    set(r["truth_words"]) <= set(r["named"]) if r["named"] else r["truth"] == "none"
                    for r in rows
                    if r["group"] == g
                ]
            )
            for g in groups
        },
        "labels": labels,
        "confusion": confusion(rows, labels).tolist(),
    }


def plan_table(settings: Settings) -> str:
    """The plan as text: records per group, records per cell of each rate, and the 95 % Wilson
    interval each cell allows when every record is right and when one is not (no simulation)."""
    cases = plan(settings)
    count = {g: sum(c.group == g for c in cases) for g in dict.fromkeys(c.group for c in cases)}
    n_top1 = sum(count.get(g, 0) for g in ("catalogue", "form", "corner", "detuned"))
    rungs = {(c.truth.effect, c.rung) for c in cases if c.group == "ladder"}
    per_rung = sum(c.group == "ladder" for c in cases) // max(len(rungs), 1)

    def ci(hits: int, n: int) -> str:
        w = wilson(hits, n)
        return "-" if w is None or hits < 0 else f"{100 * w[0]:.0f}-{100 * w[1]:.0f} %"

    lines = [
        f"{len(cases)} records ({settings.duration:g} s at {settings.fs:g} Hz): "
        + ", ".join(f"{g} {n}" for g, n in count.items()),
        f"{'rate (95 % Wilson interval)':50s} {'records':>7s}  {'if all right':>12s}  "
        f"{'if one wrong':>12s}",
    ]
    n_ladder = per_rung if rungs else 0
    cells = [  # (rate, records, hits when all are right)
        ("false-positive rate (clean records)", count.get("clean", 0), 0),
        ("top-1 accuracy (catalogue, form, corner, detuned)", n_top1, n_top1),
        ("all-effects accuracy (pairs)", count.get("pair", 0), count.get("pair", 0)),
        ("detection rate per effect and ladder rung", n_ladder, n_ladder),
        ("detection rate per effect at catalogue size", min(count.get("catalogue", 0), 1), 1),
    ]
    for name, n, right in cells:
        wrong = right + 1 if right == 0 else right - 1
        lines.append(f"{name:50s} {n:7d}  {ci(right, n):>12s}  {ci(wrong, n) if n else '-':>12s}")
    return "\n".join(lines)


def run(
    out: Path,
    settings: Settings = DEFAULT,
    workers: int = 2,
    say: Callable[[str], None] = print,
    budget_s: float | None = None,
) -> dict:
    """Generate the benchmark, diagnose every record blind, score; results saved into ``out``.

    Each record (simulation, CSV, diagnosis) is one job on ``workers`` processes, started in
    :func:`schedule` order while fewer than ``workers`` run.  With ``budget_s`` [s], a record
    starts only if it is expected to end within the budget (:class:`_Clock`); the others are
    listed under ``dropped`` and left out of every rate."""
    t0 = time.time()
    out.mkdir(parents=True, exist_ok=True)
    pending = schedule(plan(settings))
    total = len(pending)
    clock = _Clock()
    done: list[dict] = []
    failed: list[dict] = []
    running: dict[Future, tuple[Case, float]] = {}
    fork = multiprocessing.get_context("fork")
    with (
        ProcessPoolExecutor(max_workers=workers, mp_context=fork) as pool,
        bar(total, "prove", "record") as b,
    ):

        def start() -> None:
            for case in list(pending):
                if len(running) >= workers:
                    return
                now = time.time() - t0
                if budget_s is not None and now + clock.expect(case) > budget_s:
                    continue
                pending.remove(case)
                running[pool.submit(_record_job, case, out, settings)] = (case, time.time())

        def eta() -> float:
            now = time.time()
            left = sum(clock.expect(c) for c in pending) + sum(
                max(clock.expect(c) - (now - began), 0.0) for c, began in running.values()
            )
            return left / workers

        start()
        while running:
            finished, _ = wait(list(running), return_when=FIRST_COMPLETED)
            for fut in finished:
                case, _began = running.pop(fut)
                job = fut.result()
                seconds = job["time"]["simulate_s"] + job["time"]["diagnose_s"]
                cpu = job["time"]["simulate_cpu_s"] + job["time"]["diagnose_cpu_s"]
                clock.add(case.group, seconds)
                b.update(1)
                if job["error"] is not None:
                    failed.append({"record": case.name, "group": case.group, "error": job["error"]})
                    words = f"FAILED ({job['error'][:80]})"
                else:
                    write_json(out / f"{case.name}.diagnosis.json", "diagnose", job["result"])
                    done.append(job)
                    words = ", ".join(named(job["result"])) or "none"
                k, spent = len(done) + len(failed), time.time() - t0
                say(
                    f"[{k}/{total}] {case.name}: {words} ({seconds:.0f} s, {cpu:.0f} s CPU; elapsed "
                    f"{spent / 60:.1f} min, ETA {eta() / 60:.1f} min)"
                )
            start()
    dropped = [{"record": c.name, "group": c.group} for c in pending]
    if dropped:
        say(f"prove: budget of {budget_s / 60:.1f} min reached; {len(dropped)} record(s) not run")
    order = {c.name: i for i, c in enumerate(plan(settings))}
    done.sort(key=lambda j: order[j["case"].name])
    rows = [
        dict(outcome(j["case"], j["path"], j["result"]), time=j["time"], warnings=j["warnings"])
        for j in done
    ]
    rates = score(rows)
    t_fig = time.time()
    plot_confusion(np.array(rates["confusion"]), rates["labels"], out / "confusion.png")
    if rates["curves"]:
        plot_detection(rates["curves"], out / "detection.png", FOUND_RATE)
    summary = {
        "records": rows,
        **rates,
        "accuracy": rates["top1"]["rate"],
        "duration_s": settings.duration,
        "fs_Hz": settings.fs,
        "seed": settings.seed,
        "settings": {
            "clean": settings.clean,
            "ladder": list(settings.ladder),
            "seeds": settings.seeds,
            "pairs": settings.pairs,
            "forms": settings.forms,
            "extras": settings.extras,
            "only": list(settings.only),
            "candidates": list(settings.candidates),
            "workers": workers,
            "budget_s": budget_s,
        },
        "planned": total,
        "dropped": dropped,
        "failed": failed,
        "timing": timing(rows, time.time() - t_fig),
        "warnings": warnings_by_message(rows),
        "wall_seconds": time.time() - t0,
        "load_average": list(os.getloadavg()),
    }
    write_json(out / "prove.json", "prove", summary)
    return summary


def timing(rows: list[dict], figures_s: float) -> dict:
    """Where the run's time went [s]: sums and medians of the per-record split, figures."""

    def total(key: str) -> float:
        return float(sum(r["time"][key] for r in rows))

    per = [r["time"]["simulate_s"] + r["time"]["diagnose_s"] for r in rows]
    return {
        "simulate_s": total("simulate_s"),
        "diagnose_s": total("diagnose_s"),
        "simulate_cpu_s": total("simulate_cpu_s"),
        "diagnose_cpu_s": total("diagnose_cpu_s"),
        "figures_s": figures_s,
        "record_median_s": float(np.median(per)) if per else None,
        "record_max_s": float(np.max(per)) if per else None,
    }


def warnings_by_message(rows: list[dict]) -> dict[str, list[str]]:
    """Every distinct warning (diagnose's numerical notes and the worker's own warnings, counts
    stripped) with the records it was raised on."""
    out: dict[str, list[str]] = {}
    for r in rows:
        for w in [*r.get("numerical_warnings", []), *r.get("warnings", [])]:
            key = w.rsplit(" (x", 1)[0]
            out.setdefault(key, []).append(r["record"])
    return out


def format_summary(summary: dict) -> str:
    """The results as plain text: the outcome table (with each record's time), the rates with
    their 95 % Wilson intervals against their targets, curves, warnings, dropped records, time."""
    lines = [f"{'record':34s} {'group':9s} {'size':>7s} {'time':>6s}  {'named':34s} recovery"]
    for r in summary["records"]:
        rec = ""
        p = r.get("parameter")
        if p and p["fitted"] is not None:
            rec = f"{p['name']} {p['true']:.4g} -> {p['fitted']:.4g} ({100 * p['relative_error']:+.1f}%)"
        ok = "ok " if set(r["truth_words"]) <= set(r["named"] or ["none"]) else "MISS"
        size = "" if r["size"] is None else f"{r['size']:7.2f}"
        t = r.get("time")
        spent = "" if t is None else f"{t['simulate_s'] + t['diagnose_s']:5.0f}s"
        lines.append(
            f"{r['record'][:-4]:34s} {r['group']:9s} {size:>7s} {spent:>6s}  "
            f"{ok} {', '.join(r['named']) or 'none':30s} {rec}"
        )

    def pct(d: dict) -> str:
        if d["rate"] is None:
            return "n/a"
        lo, hi = d["ci95"]
        return (
            f"{100 * d['rate']:.0f}% ({d['hits']}/{d['n']}; 95% CI {100 * lo:.0f}-{100 * hi:.0f}%)"
        )

    t1, fp, pa = summary["top1"], summary["false_positives"], summary["all_effects"]
    met = lambda ok: "" if ok is None else (" - target met" if ok else " - TARGET MISSED")  # noqa: E731
    lines += [
        f"top-1 accuracy (catalogue size, other forms, one corner, nominal off): {pct(t1)}, "
        f"target >= {100 * TOP1_TARGET:.0f}%"
        + met(None if t1["rate"] is None else t1["rate"] >= TOP1_TARGET),
        f"false positives on clean records: {pct(fp)}, target <= {100 * FP_TARGET:.0f}%"
        + met(None if fp["rate"] is None else fp["rate"] <= FP_TARGET),
        f"pairs, every effect named: {pct(pa)}"
        + ("" if pa["exact"] is None else f"; exactly the two: {100 * pa['exact']:.0f}%"),
        "by group (every truth word named): "
        + ", ".join(f"{g} {pct(d)}" for g, d in summary["by_group"].items()),
    ]
    for effect, c in summary["curves"].items():
        pts = ", ".join(f"{p['size']:.2g}:{p['hits']}/{p['n']}" for p in c["points"])
        f90 = "not reached" if c["found_90_size"] is None else f"{c['found_90_size']:.2g} x noise"
        lines.append(f"detection {effect}: size:found {pts}; found 90%: {f90}")
    bad = [r["record"] for r in summary["records"] if r.get("report_problems")]
    lines.append(
        f"reports: {len(summary['records']) - len(bad)}/{len(summary['records'])} without NaN, "
        f"inf or a standard error below 1e-12 relative"
        + (f" (not: {', '.join(bad)})" if bad else "")
    )
    for msg, where in (summary.get("warnings") or {}).items():
        lines.append(f"warning on {len(where)} record(s): {msg} ({', '.join(where)})")
    for key, what in (("dropped", "not run (budget)"), ("failed", "FAILED")):
        for d in summary.get(key) or []:
            lines.append(
                f"{what}: {d['record']} ({d['group']})"
                + (f": {d['error']}" if "error" in d else "")
            )
    tm = summary.get("timing")
    if tm and tm["record_median_s"] is not None:
        lines.append(
            f"time per record: median {tm['record_median_s']:.0f} s, longest "
            f"{tm['record_max_s']:.0f} s; summed over records: truth simulation "
            f"{tm['simulate_s']:.0f} s ({tm['simulate_cpu_s']:.0f} s CPU), diagnose "
            f"{tm['diagnose_s']:.0f} s ({tm['diagnose_cpu_s']:.0f} s CPU); figures {tm['figures_s']:.1f} s"
        )
    lines.append(
        f"wall time {summary['wall_seconds'] / 60:.1f} min, load average "
        + " ".join(f"{x:.1f}" for x in summary["load_average"])
    )
    return "\n".join(lines)
