"""The compiled engine kernel (halfcar_opt.engine.native) against CasADi's RK4 on its virtual machine.

The reference is an independent implementation of the same RK4 (CasADi SX expressions of the
derived model, the road evaluated in NumPy, ``compile_c=False``); the kernel evaluates the road
in C (bump exactly, sinusoids by a re-anchored recurrence), so agreement to 1e-12 of each
channel's peak shows the road, the laws, the steps and the channels are the same.
"""

from __future__ import annotations

import os
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

from halfcar_opt.engine import native
from halfcar_opt.engine.dampers import PolynomialDamper, RangeWarning, load_law
from halfcar_opt.engine.excitation import RoadExcitation, SampledExcitation
from halfcar_opt.engine.integrators import IntegrationError, Simulator
from halfcar_opt.engine.model import load_model
from halfcar_opt.engine.roads import BumpRoad, CsvRoad, ISO8608Road, SineRoad
from halfcar_opt.engine.system import ClosedLoop

pytestmark = pytest.mark.skipif(native._compiler() is None, reason="no C compiler")
ROOT = Path(__file__).resolve().parents[1]


def assert_same(a, b, tol: float = 1e-12) -> None:
    """Every state, input, force and channel equal to ``tol`` of its peak."""
    for name in ("X", "U", "F", "Y"):
        A, B = getattr(a, name), getattr(b, name)
        peak = np.max(np.abs(B), axis=1, keepdims=True) + 1e-300
        assert np.max(np.abs(A - B) / peak) <= tol, name


@pytest.fixture(scope="module")
def halfcar():
    return load_model("halfcar")


@pytest.mark.parametrize(
    "road",
    [SineRoad(phases=[0.1, 0.2, 0.3, 0.4, 0.5]), BumpRoad(), ISO8608Road("D", 3)],
    ids=["sine", "bump", "iso8608"],
)
def test_kernel_equals_virtual_machine(halfcar, road):
    system = ClosedLoop(halfcar, load_law("paper"))
    t = np.arange(2001) * 1e-3
    ex = RoadExcitation(halfcar, road)
    fast = Simulator(system, ex, t, "rk4", substeps=2)
    assert fast._native is not None
    slow = Simulator(system, ex, t, "rk4", substeps=2, compile_c=False)
    p = halfcar.params(l_1=1.3)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RangeWarning)
        assert_same(fast.run(p, 9.0), slow.run(p, 9.0))


def test_sampled_inputs_and_csv_road(halfcar, tmp_path):
    """Excitations without a C form are sampled in NumPy at the stage times and passed in."""
    x = np.linspace(0, 40, 801)
    (tmp_path / "road.csv").write_text("x,w\n" + "\n".join(f"{a},{0.01 * np.sin(a)}" for a in x))
    t = np.arange(1001) * 2e-3
    system = ClosedLoop(halfcar, load_law("linear"))
    signals = {"road_front": 0.01 * np.sin(3 * t), "road_rear": 0.005 * np.cos(2 * t)}
    for ex in (
        RoadExcitation(halfcar, CsvRoad(tmp_path / "road.csv")),
        SampledExcitation(halfcar, t, signals),
    ):
        fast = Simulator(system, ex, t, "rk4")
        assert fast._native is not None and fast._native.kind == native.ROAD_TABLE
        assert_same(
            fast.run(speed=10.0), Simulator(system, ex, t, "rk4", compile_c=False).run(speed=10.0)
        )


def test_batch_equals_single_runs(halfcar):
    """One call over runs of different parameters, speeds and states gives each run bit for bit."""
    system = ClosedLoop(halfcar, load_law("paper"))
    t = np.arange(1501) * 1e-3
    sim = Simulator(system, RoadExcitation(halfcar, SineRoad()), t, "rk4")
    P = np.stack([halfcar.params(k=50000.0), halfcar.params(M=900.0), halfcar.params()])
    X0 = np.stack([halfcar.x_equilibrium(p) for p in P])
    X0[2, 4] = 0.1
    speeds = [6.0, 17.0, 25.0]
    for threads in (1, 2):
        batch = sim.run_batch(P, speeds, X0, threads=threads, check_range=False)
        for k, run in enumerate(batch):
            single = sim.run(P[k], speeds[k], X0[k], check_range=False)
            assert np.array_equal(run.Y, single.Y) and np.array_equal(run.X, single.X)
    assert not np.array_equal(batch[0].Y, batch[1].Y)


def test_divergence_is_located(halfcar):
    """A run that blows up (sharp bump, the raw seed polynomial damps negatively) raises with a time."""
    paper = load_law("paper")
    raw = PolynomialDamper(
        coefficients=paper.coefficients, velocity_range=(-0.68, 0.68), outside="formula"
    )
    t = np.arange(4001) * 1e-3
    sim = Simulator(
        ClosedLoop(halfcar, raw), RoadExcitation(halfcar, BumpRoad(0.08, 0.3, 5.0)), t, "rk4"
    )
    assert sim._native is not None
    with warnings.catch_warnings(), pytest.raises(IntegrationError, match="near t ="):
        warnings.simplefilter("ignore")
        sim.run(speed=8.0)


def test_cache_key_and_concurrent_processes(tmp_path, monkeypatch):
    """Flags are part of the key; processes compiling at once all get one whole library."""
    monkeypatch.setenv("HALFCAR_OPT_CACHE", str(tmp_path))
    src = "double f(double x) { return 2 * x; }\n"
    a = native.compile_cached(src, "t")
    assert a is not None and a.parent == tmp_path / "compiled"
    assert native.compile_cached(src, "t") == a
    assert native.compile_cached(src, "t", (*native.CFLAGS, "-DX")) != a
    other = "double g(double x) { return x; }\n"
    code = (
        f"import sys; sys.path.insert(0, {str(ROOT)!r}); from halfcar_opt.engine import native; "
        f"print(native.compile_cached({other!r}, 'c'))"
    )
    env = {**os.environ, "HALFCAR_OPT_CACHE": str(tmp_path / "shared")}
    procs = [
        subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True, env=env)
        for _ in range(4)
    ]
    outs = {p.communicate()[0].strip() for p in procs}
    assert len(outs) == 1 and Path(outs.pop()).exists()
    assert list((tmp_path / "shared" / "compiled" / "tmp").iterdir()) == []


def _dp5_reference(system, excitation, t, p, speed, x0):
    """DP5 at one step per output interval with SciPy's RK45 tableau (an independent source of the
    coefficients), CasADi's closed-loop right-hand side and the road in NumPy at the stage times."""
    import casadi as ca
    from scipy.integrate._ivp.rk import RK45

    f, m = system.functions["rhs"], system.model
    x, h = ca.SX.sym("x", m.nx), ca.SX.sym("h")
    us = [ca.SX.sym(f"u{i}", m.nu) for i in range(6)]
    ks = []
    for i in range(6):
        xs = x + h * sum((RK45.A[i, j] * ks[j] for j in range(i)), ca.SX.zeros(m.nx))
        ks.append(f(xs, us[i], p))
    step = ca.Function("dp5", [x, h, *us], [x + h * sum(RK45.B[i] * ks[i] for i in range(6))])
    hs = np.diff(t)
    U = [excitation.values(t[:-1] + c * hs, speed, p) for c in RK45.C]
    X = np.array(step.mapaccum("dp5_roll", hs.size)(x0, hs[None, :], *U))
    return np.column_stack([x0, X])


@pytest.mark.parametrize(
    "road, grid",
    [
        (SineRoad(phases=[0.1, 0.2, 0.3, 0.4, 0.5]), "uniform"),
        (SineRoad(), "uneven"),
        (BumpRoad(), "uniform"),
    ],
    ids=["sine", "sine-uneven-grid", "bump"],
)
def test_dp5_kernel_equals_independent_dp5(halfcar, road, grid):
    """The dp5 kernel (road by fixed rotations on a uniform grid, sin/cos per point otherwise) is
    the Dormand-Prince 5th-order formula with SciPy's coefficients, to 1e-12 of each state's peak."""
    t = np.arange(2001) * 1e-3
    if grid == "uneven":
        t = np.cumsum(np.r_[0.0, np.tile([0.7e-3, 1.3e-3], 1000)])
    system = ClosedLoop(halfcar, load_law("paper"))
    ex = RoadExcitation(halfcar, road)
    sim = Simulator(system, ex, t, "dp5")
    assert sim._native is not None and sim._native.uniform == (grid == "uniform")
    p = halfcar.params(l_1=1.3)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RangeWarning)
        run = sim.run(p, 9.0)
    X = _dp5_reference(system, ex, t, p, 9.0, halfcar.x_equilibrium(p))
    peak = np.max(np.abs(X), axis=1, keepdims=True)
    assert np.max(np.abs(run.X - X) / peak) <= 1e-12
    _, Y = system.trajectory(X, ex.values(t, 9.0, p), p)
    assert np.max(np.abs(run.Y - Y) / (np.max(np.abs(Y), axis=1, keepdims=True) + 1e-300)) <= 1e-12
    assert run.method == "dp5"


def test_dp5_is_fifth_order(halfcar):
    """Against CVODES at rtol 1e-12: halving the step divides dp5's error by about 2^5 (rk4: 2^4),
    and dp5 at 1 ms beats rk4 at 0.5 ms (why bench picks it)."""
    t = np.arange(3001) * 1e-3
    system = ClosedLoop(halfcar, load_law("paper"))
    ex = RoadExcitation(halfcar, SineRoad())
    acc = halfcar.outputs.index("body_acc")
    ref = Simulator(system, ex, t, "cvodes", rtol=1e-12, atol=1e-14).run(speed=12.5).Y[acc]

    def error(method: str, substeps: int) -> float:
        y = Simulator(system, ex, t, method, substeps=substeps).run(speed=12.5).Y[acc]
        return float(np.max(np.abs(y - ref)))

    dp5_1, dp5_2 = error("dp5", 1), error("dp5", 2)
    assert 20 < dp5_1 / dp5_2 < 45
    assert dp5_1 < error("rk4", 2) / 5


def test_kernel_returns_port_rates(halfcar):
    """The rates the range check uses are the port kinematics of the returned states."""
    t = np.arange(501) * 1e-3
    sim = Simulator(
        ClosedLoop(halfcar, load_law("paper")), RoadExcitation(halfcar, BumpRoad()), t, "dp5"
    )
    p = halfcar.params()
    X, U, _, R, _, status = sim._native.run(
        p[None, :], np.array([5.0]), halfcar.x_equilibrium(p)[None, :]
    )
    dv = halfcar.port_kinematics(X[0].T, U[0].T, p)
    assert np.allclose(R[0].T, dv[1::2], rtol=0, atol=1e-15) and status[0] == -1
