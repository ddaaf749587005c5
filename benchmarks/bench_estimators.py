"""The two output-error estimators side by side on one problem (issue 10: keep the faster one).

Run from the repository root: ``PYTHONPATH=. python benchmarks/bench_estimators.py``.  Silverbox SNLS80mV (means removed), the
shipped ``oscillator`` spec, free m, c, k, k3 from the spec defaults (k3 = 0) and the initial
state, estimation samples 40650-105712, 2 RK4 substeps per sample, median of 5 repetitions:

- ``engine.estimation.Estimator`` (``fit model``): multiple shooting, exact SX Jacobians;
- ``diagnose.fitting.fit`` (``diagnose``): single shooting, batched forward differences.
"""

from __future__ import annotations

import statistics
import time
import warnings
from pathlib import Path

import numpy as np

from halfcar_opt.diagnose import pipeline
from halfcar_opt.diagnose.fitting import FreeParam, Plant, fit
from halfcar_opt.engine.estimation import Estimator, FitOptions
from halfcar_opt.engine.model import load_model
from halfcar_opt.engine.recording import read_recording
from halfcar_opt.engine.system import ClosedLoop

SILVERBOX = Path(__file__).resolve().parents[2] / "shared" / "data" / "silverbox" / "SNLS80mV.csv"
NAMES = ["m", "c", "k", "k3"]


def main(repeats: int = 5) -> None:
    rec = read_recording(SILVERBOX, fs=10**7 / 2**14, rename={"V1": "u", "V2": "y"})
    for c in ("u", "y"):
        rec.channels[c] = rec.channels[c] - rec.channels[c].mean()
    rec = rec.window(66.6, 208.73)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        model = load_model("oscillator")
    n_train = int(np.searchsorted(rec.t, 173.2))
    times_e, times_p = [], []
    for _ in range(repeats):
        est = Estimator(ClosedLoop(model, None), ["y"], NAMES, FitOptions(substeps=2))
        t0 = time.perf_counter()
        r = est.fit(rec, (0, n_train))
        times_e.append(time.perf_counter() - t0)
        data = pipeline.prepare(
            rec, model.inputs, model.outputs, ["y"], (66.6, 173.2), (173.2, 208.73), burn_s=0.0
        )
        t0 = time.perf_counter()
        plant = Plant(model, data, substeps=2)
        p0 = plant.defaults.copy()
        free = [
            FreeParam(
                n, p0[plant.param_names.index(n)], max(abs(p0[plant.param_names.index(n)]), 1e-9)
            )
            for n in NAMES
        ]
        f = fit(plant, p0, [*free, *pipeline._x0_free(plant, p0)], data.est)
        times_p.append(time.perf_counter() - t0)
    rmse_p = float(np.sqrt(np.mean(f.residual[:, data.est] ** 2)))
    print(
        f"Estimator (fit model):    median {statistics.median(times_e):.2f} s, k3 {r.values[3]:.5f}, "
        f"train RMSE {1e3 * r.train.rmse['y']:.4f} mV, {r.iterations} iterations"
    )
    print(
        f"fitting.fit (diagnose):   median {statistics.median(times_p):.2f} s (plant build included), "
        f"k3 {f.values['k3']:.5f}, estimation RMSE {1e3 * rmse_p:.4f} mV, {f.iterations} iterations"
    )
    print(f"ratio {statistics.median(times_p) / statistics.median(times_e):.2f}")


if __name__ == "__main__":
    main()
