"""Independent jobs on several processes (fork): diagnosis candidates, prove records.

The jobs are closures inherited by the forked workers (nothing is pickled on the way in); only
their results travel back, pickled.  ``HALFCAR_OPT_WORKERS`` sets the number of workers
(default: the CPU count, at most 4); 1, a single job, a process that is itself a worker (``prove``
running records in parallel) or a platform without ``fork`` runs the jobs in this process, in
order.
"""

from __future__ import annotations

import multiprocessing
import os
from collections.abc import Callable, Sequence
from typing import Any, TypeVar

T = TypeVar("T")

_JOBS: Sequence[Callable[[], Any]] = ()


def workers() -> int:
    """Worker processes to use: ``HALFCAR_OPT_WORKERS``, else the CPU count capped at 4."""
    given = os.environ.get("HALFCAR_OPT_WORKERS", "")
    if given.strip().isdigit() and int(given) >= 1:
        return int(given)
    return max(1, min(os.cpu_count() or 1, 4))


def _run(i: int) -> Any:
    return _JOBS[i]()


def map_jobs(
    jobs: Sequence[Callable[[], T]],
    on_done: Callable[[int], None] | None = None,
    on_result: Callable[[int, T], None] | None = None,
) -> list[T]:
    """The results of ``jobs`` in order; ``on_done(i)`` and ``on_result(i, result)`` are called
    in this process as job ``i``'s result arrives."""
    global _JOBS
    n = min(workers(), len(jobs))
    nested = multiprocessing.parent_process() is not None  # a worker itself: no pool in a pool
    if n <= 1 or nested or "fork" not in multiprocessing.get_all_start_methods():
        out = []
        for i, job in enumerate(jobs):
            out.append(job())
            if on_done:
                on_done(i)
            if on_result:
                on_result(i, out[-1])
        return out
    _JOBS = jobs
    try:
        with multiprocessing.get_context("fork").Pool(n) as pool:
            results = []
            for i, r in enumerate(pool.imap(_run, range(len(jobs)))):
                results.append(r)
                if on_done:
                    on_done(i)
                if on_result:
                    on_result(i, r)
            return results
    finally:
        _JOBS = ()
