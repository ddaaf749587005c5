"""Speed of ``diagnose``: a 30 s, 500 Hz rig record with six channels, the whole catalogue.

Run: ``python benchmarks/bench_diagnose.py`` (target: under 5 minutes, aim under 1).
The record comes from the independent truth simulator with 40 N Coulomb friction.
"""

from __future__ import annotations

import time

import numpy as np

from halfcar_opt.diagnose import prove_truth as pt
from halfcar_opt.diagnose.pipeline import diagnose
from halfcar_opt.engine.dampers import load_law
from halfcar_opt.engine.recording import Recording


def main() -> None:
    rng = np.random.default_rng(11)
    t, f, r, _ = pt.rig_road(30.0, 500.0, rng)
    case = pt.TruthCase("coulomb_friction", effect_params={"Fc": 40.0})
    meas = pt.measure(pt.simulate_truth(case, t, f, r), case, rng)
    rec = Recording(t, {"road_front": f, "road_rear": r, **{c: meas[c] for c in pt.CHANNELS}})
    start = time.perf_counter()
    d = diagnose(rec, "halfcar", load_law("linear"))
    total = time.perf_counter() - start
    print(
        f"verdict {d.verdict.effect}; {total:.1f} s for 30 s at 500 Hz, {len(d.data.channels)} channels, "
        f"{len(d.candidates)} candidates"
    )
    for c in d.candidates:
        print(f"  {c.effect:22s} {c.seconds:6.1f} s  score {c.score:.4f}")


if __name__ == "__main__":
    main()
