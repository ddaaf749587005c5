"""The engine kernel's metrics mode (``NativeRollout.sums``, ``Simulator.run_sums``): per-run sums
reduced inside the C loop equal the same kernel's full time series reduced in NumPy, and the
headline metrics from them equal :func:`halfcar_opt.engine.run_metrics.headline_metrics`'s; the
weighted channels' sums equal ``scipy.signal.sosfilt`` of the series (ISO 2631 Wk sections).

The reference is the rollout mode of the same kernel (every output kept), reduced by NumPy
(pairwise sums): only the order of summation differs, so 1e-12 relative is the bound; a wrong
channel, a missing output sample, a wrong port or a factor not applied fails it by far more.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from scipy.signal import sosfilt

from halfcar_opt.engine import native
from halfcar_opt.engine.dampers import LinearDamper, RangeWarning, load_law
from halfcar_opt.engine.excitation import RoadExcitation
from halfcar_opt.engine.integrators import Simulator
from halfcar_opt.engine.metrics import iso2631_wk_sos
from halfcar_opt.engine.model import load_model
from halfcar_opt.engine.roads import BumpRoad, SineRoad
from halfcar_opt.engine.run_metrics import headline_from_sums, headline_metrics
from halfcar_opt.engine.system import ClosedLoop

pytestmark = pytest.mark.skipif(native._compiler() is None, reason="no C compiler")
SPEEDS = np.array([4.0, 7.5, 11.0])


@pytest.fixture(scope="module")
def halfcar():
    return load_model("halfcar")


def _close(a: np.ndarray, b: np.ndarray, tol: float = 1e-12) -> None:
    a, b = np.asarray(a, float), np.asarray(b, float)
    assert np.all(np.abs(a - b) <= tol * np.abs(b) + 1e-300), np.max(np.abs(a - b) / np.abs(b))


@pytest.mark.parametrize(
    "road,substeps", [(BumpRoad(), 1), (SineRoad(phases=[0.1, 0.2, 0.3, 0.4, 0.5]), 2)]
)
def test_sums_and_headline_metrics_equal_the_time_series(halfcar, road, substeps):
    road_exc = RoadExcitation(halfcar, road)
    sim = Simulator(ClosedLoop(halfcar, load_law("paper")), road_exc, np.arange(1501) * 2e-3, "rk4",
                    substeps=substeps)  # fmt: skip
    P = np.stack([halfcar.params(k=k) for k in (15000.0, 20000.0, 26000.0)])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RangeWarning)
        runs = sim.run_batch(P, SPEEDS)
    sums = sim.run_sums(P, SPEEDS, threads=2)
    assert sums.n == sim.t.size and sums.finite.all()
    fs = 1.0 / (sim.t[1] - sim.t[0])
    rows = [halfcar.outputs.index(n) for n in ("body_acc", "pitch_acc", "defl_front")]
    weighted = sim.run_sums(P, SPEEDS, weighted=rows, sos=iso2631_wk_sos(fs)).weighted
    for r, res in enumerate(runs):
        _close(weighted[r], np.sum(sosfilt(iso2631_wk_sos(fs), res.Y[rows], axis=1) ** 2, axis=1))
        _close(sums.sumsq[r], np.sum(res.Y**2, axis=1))
        np.testing.assert_array_equal(sums.maximum[r], res.Y.max(axis=1))
        np.testing.assert_array_equal(sums.minimum[r], res.Y.min(axis=1))
        v = halfcar.port_kinematics(res.X, res.U, P[r])[1::2]
        _close(sums.power[r], np.sum(res.F * v, axis=1))
    for r, (res, got) in enumerate(zip(runs, headline_from_sums(sums, halfcar), strict=True)):
        want = headline_metrics(res, halfcar, P[r], road, float(SPEEDS[r]))
        assert {k for k in want if "wk" not in k and "settling" not in k} == set(got)
        for key, value in got.items():
            _close(value, want[key])


def test_scaled_laws_and_threads_change_nothing(halfcar):
    """A per-run factor s on F = 1 * v is the linear law c = s, bit for bit, whatever the split."""
    road_exc = RoadExcitation(halfcar, BumpRoad())
    t = np.arange(301) * 5e-3
    scaled = native.NativeRollout.create(
        ClosedLoop(halfcar, LinearDamper(1.0)), road_exc, t, 1, scaled=True
    )
    assert scaled is not None
    c = np.array([800.0, 2500.0, 6000.0, 2500.0])
    P = np.tile(halfcar.param_defaults, (c.size, 1))
    X0 = np.tile(halfcar.x_equilibrium(halfcar.param_defaults), (c.size, 1))
    speeds = np.full(c.size, 8.0)
    one = scaled.sums(P, speeds, X0, c, threads=1)
    two = scaled.sums(P, speeds, X0, c, threads=3)
    for name in ("sumsq", "maximum", "minimum", "power"):
        np.testing.assert_array_equal(getattr(one, name), getattr(two, name))
    for k in (0, 2):  # each plain law is a library of its own: two of them
        plain = native.NativeRollout.create(ClosedLoop(halfcar, LinearDamper(c[k])), road_exc, t, 1)
        assert plain is not None
        Y = plain.run(P[:1], speeds[:1], X0[:1])[4][0]
        np.testing.assert_array_equal(
            scaled.run(P[k : k + 1], speeds[:1], X0[:1], c[k : k + 1])[4][0], Y
        )
        np.testing.assert_array_equal(one.maximum[k], Y.max(axis=0))


def test_a_run_that_blows_up_has_nan_sums(halfcar):
    road_exc = RoadExcitation(halfcar, BumpRoad())
    rollout = native.NativeRollout.create(
        ClosedLoop(halfcar, LinearDamper(1.0)), road_exc, np.arange(201) * 0.01, 1, scaled=True
    )
    assert rollout is not None
    P = np.tile(halfcar.param_defaults, (2, 1))
    X0 = np.tile(halfcar.x_equilibrium(halfcar.param_defaults), (2, 1))
    sums = rollout.sums(P, [8.0, 8.0], X0, [2000.0, -1e7])
    assert sums.finite.tolist() == [True, False]
    assert np.isfinite(sums.sumsq[0]).all() and np.isnan(sums.sumsq[1]).all()
