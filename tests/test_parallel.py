"""engine.parallel: jobs on forked workers come back in order, from other processes, and run in
this process when one worker is asked for."""

from __future__ import annotations

import os

from halfcar_opt.engine.parallel import map_jobs, workers


def _job(i: int):
    return lambda: (i * i, os.getpid())


def test_results_in_order_from_workers(monkeypatch) -> None:
    monkeypatch.setenv("HALFCAR_OPT_WORKERS", "2")
    done: list[int] = []
    out = map_jobs([_job(i) for i in range(5)], done.append)
    assert [v for v, _ in out] == [0, 1, 4, 9, 16]
    assert done == [0, 1, 2, 3, 4]
    assert all(pid != os.getpid() for _, pid in out)


def test_one_worker_runs_here(monkeypatch) -> None:
    monkeypatch.setenv("HALFCAR_OPT_WORKERS", "1")
    assert workers() == 1
    out = map_jobs([_job(i) for i in range(3)])
    assert [v for v, _ in out] == [0, 1, 4] and {pid for _, pid in out} == {os.getpid()}


def test_results_reach_this_process_as_they_arrive(monkeypatch) -> None:
    """on_result(i, result) runs here (the chain's progress lines and bar), on workers and not."""
    for n in ("2", "1"):
        monkeypatch.setenv("HALFCAR_OPT_WORKERS", n)
        seen: list[tuple[int, int, int]] = []

        def arrived(i: int, r: tuple[int, int], seen: list = seen) -> None:
            seen.append((i, r[0], os.getpid()))

        map_jobs([_job(i) for i in range(4)], on_result=arrived)
        assert seen == [(i, i * i, os.getpid()) for i in range(4)]
