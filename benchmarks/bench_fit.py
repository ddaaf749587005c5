"""Benchmark of ``fit model``: five half-car parameters from a 30 s record at 500 Hz (target
< 30 s) and the Silverbox cubic oscillator fit (target < 60 s, test RMSE <= 1.0 mV).

Times are wall-clock of the whole fit (building the CasADi functions, the multiple-shooting
iterations, scoring both windows), median of ``--repeat`` runs.  Writes
``benchmarks/results/fit.json``.  Run: ``python benchmarks/bench_fit.py [--repeat 3]``.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time
import warnings
from pathlib import Path

import numpy as np

from halfcar_opt.engine.dampers import load_law
from halfcar_opt.engine.estimation import Estimator, FitOptions
from halfcar_opt.engine.excitation import RoadExcitation, SampledExcitation
from halfcar_opt.engine.integrators import Simulator
from halfcar_opt.engine.model import load_model
from halfcar_opt.engine.recording import Recording, parse_map, read_recording
from halfcar_opt.engine.roads import parse_road
from halfcar_opt.engine.system import ClosedLoop

ROOT = Path(__file__).resolve().parents[1]
SILVERBOX = ROOT.parent / "shared" / "data" / "silverbox" / "SNLS80mV.csv"
HALFCAR_CHANNELS = [
    "body_acc",
    "pitch_acc",
    "defl_front",
    "defl_rear",
    "wheel_acc_front",
    "wheel_acc_rear",
]
HALFCAR_FREE = ["M", "I", "M_w", "k", "k_t"]


def halfcar_record(duration: float = 30.0, fs: float = 500.0) -> tuple[Recording, np.ndarray]:
    """ISO 8608 class C road at 20 m/s, CVODES simulation, 2 % white noise per channel."""
    m = load_model("halfcar")
    system = ClosedLoop(m, load_law("linear"))
    t = np.arange(int(duration * fs) + 1) / fs
    p_true = m.params(M=900.0, I=1250.0, M_w=45.0, k=48000.0, k_t=130000.0)
    road = RoadExcitation(m, parse_road("iso8608:C", seed=3)).values(t, 20.0, p_true)
    inputs = {"road_front": road[0], "road_rear": road[1]}
    run = Simulator(system, SampledExcitation(m, t, inputs), t, "cvodes").run(p_true)
    rng = np.random.default_rng(2)
    data = {
        c: run.channel(c) + 0.02 * np.std(run.channel(c)) * rng.normal(size=t.size)
        for c in HALFCAR_CHANNELS
    }
    return Recording(t, {**inputs, **data}, source="simulated half-car"), p_true


def bench_halfcar(repeat: int) -> dict:
    m = load_model("halfcar")
    rec, p_true = halfcar_record()
    n = rec.t.size
    train, test = (0, int(0.8 * n)), (int(0.8 * n), n)
    times, result = [], None
    for _ in range(repeat):
        start = time.perf_counter()
        est = Estimator(ClosedLoop(m, load_law("linear")), HALFCAR_CHANNELS, HALFCAR_FREE)
        result = est.fit(rec, train, test)
        times.append(time.perf_counter() - start)
    truth = p_true[[m.index("params", p) for p in HALFCAR_FREE]]
    return {
        "problem": "half-car, 5 parameters (M, I, M_w, k, k_t), 6 channels, 30 s at 500 Hz, "
        "train 24 s / test 6 s, from the spec defaults",
        "seconds_median": statistics.median(times),
        "seconds_all": times,
        "target_seconds": 30,
        "iterations": result.iterations,
        "estimates": dict(zip(HALFCAR_FREE, result.values.tolist(), strict=True)),
        "truth": dict(zip(HALFCAR_FREE, truth.tolist(), strict=True)),
        "z_scores": dict(
            zip(HALFCAR_FREE, ((result.values - truth) / result.stderr).tolist(), strict=True)
        ),
        "test_nrmse": result.test.nrmse,
    }


def bench_silverbox(repeat: int) -> dict:
    m = load_model("oscillator")
    out = {}
    for label, free in (("linear", ["m", "c", "k"]), ("cubic", ["m", "c", "k", "k3"])):
        times, result = [], None
        for _ in range(repeat):
            start = time.perf_counter()
            rec = read_recording(SILVERBOX, fs=1e7 / 2**14, rename=parse_map("V1=u,V2=y"))
            for c in ("u", "y"):
                rec.channels[c] = rec.channels[c] - rec.channels[c].mean()
            est = Estimator(ClosedLoop(m, None), ["y"], free, FitOptions(substeps=2))
            result = est.fit(rec, (40650, 105712), (105712, 127400))
            times.append(time.perf_counter() - start)
        out[label] = {
            "free": free,
            "seconds_median": statistics.median(times),
            "seconds_all": times,
            "iterations": result.iterations,
            "test_rmse_mV": result.test.rmse["y"] * 1e3,
            "train_rmse_mV": result.train.rmse["y"] * 1e3,
            "parameters": result.parameters(),
        }
    out["cubic"]["target_seconds"] = 60
    out["reference_mV"] = {
        "linear_OE": 7.0,
        "physical_cubic": 0.96,
        "LSTM_GRU": 1.5,
        "source": "../shared/data/README.md; Wigren & Schoukens, ECC 2013",
    }
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    warnings.simplefilter("ignore")
    results = {
        "machine": {
            "python": platform.python_version(),
            "processor": platform.processor(),
            "machine": platform.machine(),
        },
        "halfcar": bench_halfcar(args.repeat),
        "silverbox": bench_silverbox(args.repeat),
    }
    hc, sb = results["halfcar"], results["silverbox"]
    print(
        f"half-car 5 parameters, 30 s at 500 Hz: {hc['seconds_median']:.2f} s "
        f"(target < 30 s), z-scores {np.round(list(hc['z_scores'].values()), 2).tolist()}"
    )
    for label in ("linear", "cubic"):
        print(
            f"Silverbox {label}: {sb[label]['seconds_median']:.2f} s, multisine test RMSE "
            f"{sb[label]['test_rmse_mV']:.4f} mV (train {sb[label]['train_rmse_mV']:.4f} mV)"
        )
    out = ROOT / "benchmarks" / "results" / "fit.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(results, indent=2) + "\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
