"""The one output-error estimator (``engine.estimation``) as ``fit model`` and ``diagnose`` call it.

Run from the repository root: ``python benchmarks/bench_estimators.py``.  Two problems:

- Silverbox SNLS80mV (means removed), the shipped ``oscillator`` spec, free m, c, k, k3 from the
  spec defaults (k3 = 0) and the initial state, estimation samples 40650-105712, 2 RK4 substeps;
- the half-car of ``bench_fit.py``: five parameters (M, I, M_w, k, k_t) and the initial state
  from six channels, 30 s at 500 Hz, 2 substeps.

Each is fitted through ``Estimator.fit`` (``fit model``: noise weights, two passes, scores) and
through ``fit`` on a ``Plant`` (``diagnose``: channel-scale weights, one pass, free-run
prediction); the median of ``--repeat`` runs, building included, is printed with the load
average and the time of a fixed NumPy reference workload measured in the same run.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
import warnings
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "benchmarks")]

from bench_diagnose import reference_seconds  # noqa: E402
from bench_fit import HALFCAR_CHANNELS, HALFCAR_FREE, halfcar_record  # noqa: E402

from halfcar_opt.diagnose import candidates as cands  # noqa: E402
from halfcar_opt.diagnose import pipeline  # noqa: E402
from halfcar_opt.engine.dampers import load_law  # noqa: E402
from halfcar_opt.engine.estimation import Estimator, FitOptions, FreeParam, Plant, fit  # noqa: E402
from halfcar_opt.engine.model import load_model  # noqa: E402
from halfcar_opt.engine.recording import read_recording  # noqa: E402
from halfcar_opt.engine.specedit import model_of, read_spec_data  # noqa: E402
from halfcar_opt.engine.system import ClosedLoop  # noqa: E402

SILVERBOX = ROOT.parent / "shared" / "data" / "silverbox" / "SNLS80mV.csv"


def _plant_fit(model, rec, channels, names, est_window, val_window):
    data = pipeline.prepare(rec, model.inputs, model.outputs, channels, est_window, val_window, 0.0)
    plant = Plant(model, data, substeps=2)
    p0 = plant.defaults.copy()
    free = [
        FreeParam(n, p0[plant.param_names.index(n)], max(abs(p0[plant.param_names.index(n)]), 1e-9))
        for n in names
    ]
    return fit(plant, p0, [*free, *pipeline._x0_free(plant, p0)], data.est)


def _median(fn, repeat: int) -> tuple[float, object]:
    times, out = [], None
    for _ in range(repeat):
        start = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times), out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    warnings.simplefilter("ignore")
    load0, ref0 = os.getloadavg()[0], reference_seconds()
    osc = load_model("oscillator")
    rec = read_recording(SILVERBOX, fs=10**7 / 2**14, rename={"V1": "u", "V2": "y"})
    for c in ("u", "y"):
        rec.channels[c] = rec.channels[c] - rec.channels[c].mean()
    rec = rec.window(66.6, 208.73)
    n_train = int(np.searchsorted(rec.t, 173.2))
    names = ["m", "c", "k", "k3"]
    est = Estimator(ClosedLoop(osc, None), ["y"], names, FitOptions(substeps=2))
    t_e, r = _median(lambda: est.fit(rec, (0, n_train)), args.repeat)
    t_p, f = _median(
        lambda: _plant_fit(osc, rec, ["y"], names, (66.6, 173.2), (173.2, 208.73)), args.repeat
    )
    print(
        f"Silverbox cubic, fit model: {t_e:.2f} s, k3 {r.values[3]:.5f}, train RMSE "
        f"{1e3 * r.train.rmse['y']:.4f} mV, {r.iterations} iterations"
    )
    rmse = float(np.sqrt(np.mean(f.residual[:, f.plant.data.est] ** 2)))
    print(
        f"Silverbox cubic, diagnose:  {t_p:.2f} s, k3 {f.values['k3']:.5f}, estimation RMSE "
        f"{1e3 * rmse:.4f} mV, {f.iterations} iterations"
    )
    hc_rec, _ = halfcar_record()
    hc = load_model("halfcar")
    est = Estimator(
        ClosedLoop(hc, load_law("linear")), HALFCAR_CHANNELS, HALFCAR_FREE, FitOptions(substeps=2)
    )
    t_e, r = _median(lambda: est.fit(hc_rec, (0, hc_rec.t.size)), args.repeat)
    raw, _ = read_spec_data("halfcar")
    base, _ = model_of(cands.baseline_spec(raw, load_law("linear"))[0])
    t_p, f = _median(
        lambda: _plant_fit(base, hc_rec, HALFCAR_CHANNELS, HALFCAR_FREE, None, None), args.repeat
    )
    print(f"half-car 5 parameters, fit model: {t_e:.2f} s, M {r.values[0]:.3f}, {r.iterations} it.")
    print(
        f"half-car 5 parameters, diagnose:  {t_p:.2f} s, M {f.values['M']:.3f}, {f.iterations} it."
    )
    load1, ref1 = os.getloadavg()[0], reference_seconds()
    print(f"load average {load0:.1f} -> {load1:.1f}; reference workload {ref0:.2f} / {ref1:.2f} s")


if __name__ == "__main__":
    main()
