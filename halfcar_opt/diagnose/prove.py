"""``prove``: a benchmark of rig recordings with concealed effects, diagnosed blind.

Each case is simulated by :mod:`halfcar_opt.diagnose.prove_truth` (hand-written equations, its own
integrator), measured with sensor noise, written as a CSV, and given to
:func:`halfcar_opt.diagnose.pipeline.diagnose` with the nominal half-car spec and the linear
damper, without the truth.  The confusion matrix, parameter recovery and fit improvement are
printed and saved.
"""

from __future__ import annotations

from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from halfcar_opt.diagnose import prove_truth as pt
from halfcar_opt.diagnose.candidates import REGISTRY, VERDICT_WORDS
from halfcar_opt.diagnose.report import report_problems
from halfcar_opt.plots.figures import save_figure, subplots
from halfcar_opt.results import write_json


@dataclass
class Case:
    """A benchmark record: truth and the parameter whose recovery is scored (truth name, value)."""

    name: str
    truth: pt.TruthCase
    recover: tuple[str, float] | None = None


def cases(rng: np.random.Generator, energy: float) -> list[Case]:
    """One record per class of docs/conventions.md §3: ``none``, ``parameter_error`` and every candidate
    effect of the registry, switched on in the truth simulator by its entry's truth switch
    (effects sized to change the global fit modestly).

    ``energy`` [J] is the energy the nominal front damper dissipates over the record (for fade).
    """
    nom = dict(pt.NOMINAL)
    c_err = dict(nom, c_r=nom["c_r"] * 1.3)
    out = [
        Case("none", pt.TruthCase("none", params=dict(nom))),
        Case(
            "parameter_error",
            pt.TruthCase("parameter_error", params=c_err),
            ("c_damper_rear", c_err["c_r"]),
        ),
    ]
    for effect in REGISTRY.values():
        sw = effect.truth(nom, energy)
        truth = pt.TruthCase(
            effect.name,
            params=dict(nom),
            effect_params=dict(sw.effect_params),
            delay=dict(sw.delay),
            bias=dict(sw.bias),
            gain=dict(sw.gain),
        )
        out.append(Case(effect.name, truth, sw.recover))
    return out


def make_records(out: Path, duration: float, fs: float, seed: int) -> list[tuple[Case, Path]]:
    """Simulate, measure and write every case's CSV into ``out``; returns (case, path) pairs."""
    from halfcar_opt.engine.recording import Recording

    rng = np.random.default_rng(seed)
    t, front, rear, _events = pt.rig_road(duration, fs, rng)
    nominal = pt.simulate_truth(pt.TruthCase("none"), t, front, rear)
    v = np.gradient(nominal["defl_front"], t)
    energy = float(np.trapezoid(pt.NOMINAL["c_f"] * v**2, t))
    out.mkdir(parents=True, exist_ok=True)
    made = []
    for case in cases(rng, energy):
        clean = pt.simulate_truth(case.truth, t, front, rear)
        meas = pt.measure(clean, case.truth, rng)
        chans = {
            "road_front": front + pt.NOISE["road_front"] * rng.standard_normal(t.size),
            "road_rear": rear + pt.NOISE["road_rear"] * rng.standard_normal(t.size),
            **{c: meas[c] for c in pt.CHANNELS},
        }
        path = out / f"{case.name}.csv"
        Recording(t, chans, source=str(path)).save(path)
        made.append((case, path))
    return made


def _diagnose_one(path: str) -> dict:
    from halfcar_opt.diagnose.pipeline import diagnose
    from halfcar_opt.diagnose.report import to_json
    from halfcar_opt.engine.dampers import load_law
    from halfcar_opt.engine.recording import read_recording

    d = diagnose(read_recording(path), "halfcar", load_law("linear"))
    return to_json(d)


def run(
    out: Path, duration: float = 15.0, fs: float = 250.0, seed: int = 7, workers: int = 2
) -> dict:
    """Generate the benchmark, diagnose every record blind, score; results saved into ``out``."""
    made = make_records(out, duration, fs, seed)
    with ProcessPoolExecutor(max_workers=workers) as pool:
        results = list(pool.map(_diagnose_one, [str(p) for _, p in made]))
    rows = []
    for (case, path), res in zip(made, results, strict=True):
        got = res["verdict"]["effect"]
        row = {
            "record": path.name,
            "truth": case.truth.effect,
            "verdict": got,
            "before_val_nrmse": res["fit"]["before"]["val_nrmse"],
            "after_val_nrmse": res["fit"]["after"]["val_nrmse"],
            "seconds": res["seconds"],
            "numerical_warnings": res["numerical_warnings"],
            "report_problems": report_problems(res),
        }
        if case.recover:
            name, true = case.recover
            fitted = res["verdict"]["parameters"].get(name, {}).get("value")
            row["parameter"] = {
                "name": name,
                "true": true,
                "fitted": fitted,
                "relative_error": None if fitted is None else (fitted - true) / true,
            }
        rows.append(row)
        write_json(out / f"{case.name}.diagnosis.json", "diagnose", res)
    labels = list(VERDICT_WORDS)
    matrix = np.zeros((len(labels), len(labels)), int)
    for r in rows:
        matrix[labels.index(r["truth"]), labels.index(r["verdict"])] += 1
    summary = {
        "records": rows,
        "labels": labels,
        "confusion": matrix.tolist(),
        "accuracy": float(np.trace(matrix) / max(len(rows), 1)),
        "duration_s": duration,
        "fs_Hz": fs,
        "seed": seed,
    }
    write_json(out / "prove.json", "prove", summary)
    _plot_confusion(matrix, labels, out / "confusion.png")
    return summary


def format_summary(summary: dict) -> str:
    """The results as a plain-text table."""
    lines = [
        f"{'truth':22s} {'verdict':22s} {'val NRMSE before':>17s} {'after':>8s}  parameter recovery"
    ]
    for r in summary["records"]:
        rec = ""
        if "parameter" in r and r["parameter"]["fitted"] is not None:
            p = r["parameter"]
            rec = f"{p['name']}: true {p['true']:.4g}, fitted {p['fitted']:.4g} ({100 * p['relative_error']:+.1f}%)"
        lines.append(
            f"{r['truth']:22s} {r['verdict']:22s} {r['before_val_nrmse']:17.4f} "
            f"{r['after_val_nrmse']:8.4f}  {rec}"
        )
    bad = [r["record"] for r in summary["records"] if r.get("report_problems")]
    lines.append(
        f"reports: {len(summary['records']) - len(bad)}/{len(summary['records'])} without NaN, "
        f"inf or a standard error below 1e-12 relative"
        + (f" (not: {', '.join(bad)})" if bad else "")
    )
    noisy = [r["record"] for r in summary["records"] if r.get("numerical_warnings")]
    if noisy:
        lines.append(
            f"numerical warnings (overflowing trial points, rejected) in {len(noisy)} record(s): "
            f"{', '.join(noisy)}; see their .diagnosis.json"
        )
    lines.append(
        f"accuracy {100 * summary['accuracy']:.0f}% ({sum(r['truth'] == r['verdict'] for r in summary['records'])}"
        f"/{len(summary['records'])})"
    )
    return "\n".join(lines)


def _plot_confusion(matrix: np.ndarray, labels: list[str], path: Path) -> None:

    fig, ax = subplots(figsize=(8, 7))
    ax.imshow(matrix, cmap="Blues")
    ax.set_xticks(range(len(labels)), labels, rotation=70, ha="right", fontsize=8)
    ax.set_yticks(range(len(labels)), labels, fontsize=8)
    for i in range(len(labels)):
        for j in range(len(labels)):
            if matrix[i, j]:
                ax.text(j, i, str(matrix[i, j]), ha="center", va="center", fontsize=8)
    ax.set_xlabel("verdict of diagnose")
    ax.set_ylabel("concealed effect (truth)")
    ax.set_title("prove: confusion matrix")
    save_figure(fig, path)
