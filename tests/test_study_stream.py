"""Streamed studies (``study damping --out FILE.parquet``): the Parquet rows equal the in-memory
run's, the same study on an existing Dask scheduler gives the identical file, the streaming
writer holds at most a row group, the exact Pareto mask equals the brute-force definition, and
the limits and output rules of a streamed study."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
import tracemalloc
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from halfcar_opt.engine import study_runner
from halfcar_opt.engine.study_runner import ChunkRunner, ParquetStream
from halfcar_opt.errors import UserError
from halfcar_opt.optimize.sweep import (
    METRICS,
    SweepSpec,
    best_per_speed,
    pareto_mask,
    run_local,
    run_streamed,
)
from tests.test_optimal_force import _cli

ROOT = Path(__file__).resolve().parents[1]
SMALL = SweepSpec("c", (800.0, 2000.0, 3500.0, 6000.0), (5.0, 10.0), ("bump",), dt=0.01, t_end=2.0)
#: the CLI form of a small grid (two speeds, one compiled Function)
GRID = ["--values", "500:8000:30", "--speeds", "5,10", "--dt", "0.02", "--duration", "1.0"]


def _brute_pareto(pts: np.ndarray) -> np.ndarray:
    """The definition: not dominated (all <= and one <) by any other row."""
    keep = np.ones(len(pts), dtype=bool)
    for i in range(len(pts)):
        dominated = np.all(pts <= pts[i], axis=1) & np.any(pts < pts[i], axis=1)
        keep[i] = not dominated.any()
    return keep


def test_pareto_mask_is_the_definition_with_ties():
    rng = np.random.default_rng(1)
    for _ in range(200):
        n, d = int(rng.integers(1, 80)), int(rng.integers(1, 4))
        pts = rng.integers(0, 6, (n, d)).astype(float)  # many ties and duplicates
        np.testing.assert_array_equal(pareto_mask(pts), _brute_pareto(pts), err_msg=str(pts))
    pts = rng.random((3000, 3))
    np.testing.assert_array_equal(pareto_mask(pts), _brute_pareto(pts))


def test_streamed_rows_are_the_in_memory_table(tmp_path):
    local = run_local(SMALL, threads=2, chunk=3, progress=False)
    path = tmp_path / "s.parquet"
    summary = run_streamed(SMALL, path, ChunkRunner("threads", workers=2), chunk=3, progress=False)
    df = pd.read_parquet(path)
    assert list(df.columns) == ["c", "speed", "road", *METRICS, "feasible"]
    np.testing.assert_array_equal(df[list(METRICS)].to_numpy(), local[list(METRICS)].to_numpy())
    for col in ("c", "speed", "feasible"):
        assert df[col].tolist() == local[col].tolist()
    assert df["road"].astype(str).tolist() == local["road"].tolist()
    pd.testing.assert_frame_equal(
        summary.best_per_speed("c"), best_per_speed(SMALL, local), check_dtype=False
    )
    assert summary.runs == SMALL.size and summary.feasible == int(local["feasible"].sum())
    import pyarrow.parquet as pq

    meta = json.loads(pq.ParquetFile(path).schema_arrow.metadata[b"halfcar_opt"])
    assert meta["command"] == "study damping" and meta["schema_version"] == 1
    assert meta["units"]["comfort"] == "m/s^2" and meta["parameter"] == "c"


def test_writer_holds_one_row_group_and_leaves_nothing_when_interrupted(tmp_path):
    def peak(rows: int) -> int:
        tracemalloc.start()
        with ParquetStream(tmp_path / f"w{rows}.parquet", "test", {}, row_group=1000) as out:
            for k in range(0, rows, 250):
                out.write({"x": np.arange(k, k + 250, dtype=float), "road": "bump"})
        size = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        return size

    small, large = peak(2000), peak(40_000)
    assert large < 1.3 * small, (small, large)  # 20 times the rows, the same memory
    assert pd.read_parquet(tmp_path / "w40000.parquet")["x"].tolist() == list(range(40_000))
    target = tmp_path / "cut.parquet"
    with pytest.raises(KeyboardInterrupt), ParquetStream(target, "test", {}, row_group=10) as out:
        out.write({"x": np.arange(50.0)})
        raise KeyboardInterrupt
    assert list(tmp_path.glob("*cut*")) == []  # no file, no partial


def test_cli_streamed_study_rules(tmp_path, capsys):
    out = tmp_path / "s.parquet"
    js = tmp_path / "s.json"
    assert _cli(["study", "damping", *GRID, "--out", str(out), "--json", str(js)]) == 0
    data = json.loads(js.read_text())
    from halfcar_opt.results import validate

    validate(data)
    assert data["streamed"] and data["pareto_runs"] is None and data["runs"] == 60
    assert len(pd.read_parquet(out)) == 60
    capsys.readouterr()
    # never overwritten
    assert _cli(["study", "damping", *GRID, "--out", str(out)]) == 2
    assert "file exists" in capsys.readouterr().err
    # fronts need every run in memory
    argv = ["study", "damping", *GRID, "--out", str(tmp_path / "t.parquet")]
    assert _cli([*argv, "--plot", str(tmp_path / "t.png")]) == 2
    assert "--plot draws Pareto fronts" in capsys.readouterr().err
    # the in-memory limit points to the streamed mode; the streamed limit is 10^7
    assert _cli(["study", "damping", "--values", "0:9000:60000", "--speeds", "5,10"]) == 2
    assert "--out FILE.parquet" in capsys.readouterr().err
    big = ["study", "damping", "--values", "0:9000:6000000", "--speeds", "5,10"]
    assert _cli([*big, "--out", str(tmp_path / "b.parquet")]) == 2
    assert "12,000,000 runs" in capsys.readouterr().err
    assert not (tmp_path / "t.parquet").exists() and not (tmp_path / "b.parquet").exists()


def test_threads_run_chunks_side_by_side_in_order_with_few_in_flight():
    """Two chunks run at once (each waits for the other at a barrier: one at a time would time
    out), results come back in task order whatever order they finish in, and the runner pulls
    at most IN_FLIGHT_PER_WORKER tasks per thread ahead of the results taken."""
    barrier = threading.Barrier(2, timeout=20)
    pulled = []

    def tasks():
        for k in range(12):
            pulled.append(k)
            yield k

    def fn(k: int) -> int:
        if k < 2:
            barrier.wait()
        time.sleep(0.002 * (k % 3))  # later tasks finish first
        return k * k

    with ChunkRunner("threads", workers=2) as runner:
        got = []
        for res in runner.map(fn, tasks()):
            assert len(pulled) - len(got) <= study_runner.IN_FLIGHT_PER_WORKER * 2
            got.append(res)
    assert got == [k * k for k in range(12)]
    with pytest.raises(RuntimeError, match="outside its `with` block"):
        next(ChunkRunner("threads", workers=2).map(fn, iter([2])))


def test_unreachable_scheduler_is_a_user_error():
    with (
        pytest.raises(UserError, match="cannot reach the Dask scheduler"),
        ChunkRunner("dask", "tcp://127.0.0.1:9"),
    ):
        pass


@pytest.mark.slow
def test_existing_scheduler_gives_the_identical_file(tmp_path):
    """A scheduler and a worker started here as separate processes, as on a cluster."""
    env = {**os.environ, "PYTHONPATH": str(ROOT), "DASK_DISTRIBUTED__WORKER__DAEMON": "False"}
    sched_file = tmp_path / "scheduler.json"
    scheduler = subprocess.Popen(
        [sys.executable, "-m", "distributed.cli.dask_scheduler", "--host", "127.0.0.1",
         "--port", "0", "--no-dashboard", "--scheduler-file", str(sched_file)],
        cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip
    worker = None
    try:
        deadline = time.monotonic() + 60
        while not sched_file.exists() and time.monotonic() < deadline:
            time.sleep(0.2)
        address = json.loads(sched_file.read_text())["address"]
        worker = subprocess.Popen(
            [sys.executable, "-m", "distributed.cli.dask_worker", address, "--nthreads", "1",
             "--no-dashboard", "--no-nanny"],
            cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        )  # fmt: skip
        from dask.distributed import Client

        with Client(address, timeout="30s") as client:
            client.wait_for_workers(1, timeout=60)
        remote, local = tmp_path / "remote.parquet", tmp_path / "local.parquet"
        assert _cli(["study", "damping", *GRID, "--scheduler", address, "--out", str(remote)]) == 0
        assert _cli(["study", "damping", *GRID, "--out", str(local)]) == 0
        import pyarrow.parquet as pq

        a, b = pq.read_table(remote), pq.read_table(local)
        assert a.num_rows == 60 and a.equals(b)  # bit for bit, in the same order
    finally:
        for proc in (worker, scheduler):
            if proc is not None:
                proc.terminate()
                proc.wait(timeout=30)
