"""Studies in the engine kernel's metrics mode (``study damping``'s default where it applies): the
four metrics of every run equal the compiled CasADi Function's (an independent rollout: CasADi
SX of the derived model, the road sampled in NumPy, reductions in CasADi) to 1e-12 relative, for
the linear, scaled and spec-parameter families, plain and Wk-weighted comfort (with a pitch
term); the CasADi path runs what the kernel cannot."""

from __future__ import annotations

import numpy as np
import pytest

from halfcar_opt.engine import native
from halfcar_opt.optimize import sweep as sw
from halfcar_opt.optimize.ride_problem import RideSpec

pytestmark = pytest.mark.skipif(native._compiler() is None, reason="no C compiler")


def _both(monkeypatch, spec: sw.SweepSpec) -> tuple[np.ndarray, np.ndarray]:
    monkeypatch.setattr(sw, "NATIVE", True)
    fast = sw.run_local(spec, threads=2, chunk=3, progress=False)
    monkeypatch.setattr(sw, "NATIVE", False)
    ref = sw.run_local(spec, threads=2, chunk=3, progress=False)
    return fast[list(sw.METRICS)].to_numpy(), ref[list(sw.METRICS)].to_numpy()


@pytest.mark.parametrize(
    "parameter,values,model,weighting",
    [
        ("c", (800.0, 2000.0, 3500.0, 6000.0), "halfcar", "plain"),
        ("c", (800.0, 2000.0, 6000.0), "halfcar", "wk"),
        ("scale", (0.5, 1.0, 2.0), "halfcar", "plain"),
        ("k", (15000.0, 20000.0, 30000.0), "halfcar", "wk"),
        ("l_1", (1.0, 1.3), "halfcar", "plain"),
        ("c", (900.0, 3000.0), "fullcar", "plain"),
    ],
)
def test_kernel_metrics_equal_the_casadi_function(monkeypatch, parameter, values, model, weighting):
    spec = sw.SweepSpec(
        parameter, values, (5.0, 10.0), ("bump", "sine"), dt=0.01, t_end=1.5, model=model,
        spec=RideSpec(weighting=weighting, pitch_weight=0.5 if weighting == "wk" else 0.0),
    )  # fmt: skip
    task = next(sw.iter_tasks(spec, 1, 3))
    assert sw._native_rollout(task, np.asarray(task["values"])) is not None
    fast, ref = _both(monkeypatch, spec)
    assert np.isfinite(ref).all()
    np.testing.assert_allclose(fast, ref, rtol=1e-12, atol=0)


def test_what_the_kernel_cannot_run_stays_on_casadi():
    coefficient = sw.SweepSpec("law:a_8", (1.0,), (5.0,), ("bump",), dt=0.01, t_end=1.0)
    task = next(sw.iter_tasks(coefficient, 1, 3))
    assert sw._native_rollout(task, np.asarray(task["values"])) is None
