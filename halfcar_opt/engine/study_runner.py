"""Run a study's chunks in order on threads or a Dask cluster, and stream their rows to Parquet.

A study is a sequence of picklable chunk tasks, each one batched call of a compiled function.
:class:`ChunkRunner` maps a function over them and yields the results **in task order** with a
bounded number of tasks in flight, so a study of any size holds only a few chunks' results:

- ``threads``: the chunks on ``workers`` threads of this process, each chunk one call that
  releases the GIL (the engine kernel through ``ctypes``, or a CasADi Function), so that one
  thread's Python (inputs, metrics, Parquet) overlaps the other's compiled code;
- ``dask``: the chunks as tasks of a ``dask.distributed`` ``LocalCluster`` (``workers``
  processes, one thread each), or of an existing scheduler given by address.

:class:`ParquetStream` writes rows (a dict of equal-length columns per chunk) to a Parquet file
in row groups of :data:`ROW_GROUP` rows, with a JSON header in its metadata, through
:func:`halfcar_opt.outputs.atomic_file` (an interrupted study leaves no half-written file under
the real name).
"""

from __future__ import annotations

import os
from collections import deque
from collections.abc import Callable, Iterable, Iterator, Mapping
from concurrent.futures import ThreadPoolExecutor
from contextlib import ExitStack
from pathlib import Path
from types import TracebackType
from typing import Any, TypeVar

import numpy as np

from halfcar_opt.errors import UserError
from halfcar_opt.outputs import atomic_file
from halfcar_opt.results import dumps

T = TypeVar("T")
R = TypeVar("R")

RUNNERS = ("threads", "dask")
#: Rows per Parquet row group (the writer keeps one group's rows, about 4 MB for 8 columns).
ROW_GROUP = 65_536
#: Chunk tasks in flight per worker (enough to keep it busy while results come back).
IN_FLIGHT_PER_WORKER = 3


class ChunkRunner:
    """Maps a function over chunk tasks on ``runner`` (``threads`` or ``dask``); a context manager.

    ``workers``: with ``threads``, the threads running chunks side by side; with ``dask``, the
    worker processes of a local cluster (one thread each); 0: the CPU count; ignored with
    ``scheduler`` (the cluster's workers are used).
    """

    def __init__(self, runner: str = "threads", scheduler: str | None = None, workers: int = 0):
        if scheduler:
            runner = "dask"
        if runner not in RUNNERS:
            raise UserError(f"unknown runner '{runner}': expected one of {', '.join(RUNNERS)}")
        if workers < 0:
            raise UserError(f"--workers must be >= 0, got {workers}")
        self.runner, self.scheduler = runner, scheduler
        self.workers = workers or os.cpu_count() or 1
        self._stack = ExitStack()
        self._client: Any = None

    def __enter__(self) -> ChunkRunner:
        if self.runner == "dask":
            self._client = self._stack.enter_context(self._connect())
        elif self.workers > 1:
            self._client = self._stack.enter_context(
                ThreadPoolExecutor(self.workers, thread_name_prefix="chunk")
            )
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self._stack.close()
        self._client = None

    def _connect(self) -> Any:
        try:
            from dask.distributed import Client, LocalCluster
        except ImportError:
            raise UserError(
                "the Dask runner needs dask[distributed]: pip install 'halfcar_opt[dask]'"
            ) from None
        if self.scheduler:
            try:
                client = Client(self.scheduler, timeout="10s")
            except (OSError, TimeoutError, ValueError) as exc:
                raise UserError(
                    f"cannot reach the Dask scheduler at {self.scheduler!r} ({exc})"
                ) from None
            self.workers = max(1, len(client.scheduler_info().get("workers", {})))
            return client
        cluster = self._stack.enter_context(
            LocalCluster(
                n_workers=self.workers,
                threads_per_worker=1,
                processes=True,
                dashboard_address=None,
            )
        )
        return Client(cluster)

    @property
    def threads_per_task(self) -> int:
        """Threads a chunk's call may use: 1 (the runner's threads or processes run chunks side
        by side)."""
        return 1

    def describe(self) -> str:
        """``threads``, ``dask (local cluster, N workers)`` or ``dask (ADDRESS, N workers)``."""
        if self.runner == "threads":
            return f"threads ({self.workers})"
        where = self.scheduler or "local cluster"
        return f"dask ({where}, {self.workers} worker{'s' if self.workers != 1 else ''})"

    def map(self, fn: Callable[[T], R], tasks: Iterable[T]) -> Iterator[R]:
        """``fn(task)`` for every task, yielded in task order; ``tasks`` is consumed lazily (at
        most :data:`IN_FLIGHT_PER_WORKER` per worker submitted ahead)."""
        if self._client is None:
            if self.runner == "dask" or self.workers > 1:
                raise RuntimeError(
                    f"ChunkRunner.map with {self.describe()} outside its `with` block"
                )
            yield from map(fn, tasks)
            return
        window = IN_FLIGHT_PER_WORKER * self.workers
        dask = self.runner == "dask"
        pending: deque[Any] = deque()
        for task in tasks:
            pending.append(
                self._client.submit(fn, task, pure=False) if dask else self._client.submit(fn, task)
            )
            if len(pending) >= window:
                yield pending.popleft().result()
        while pending:
            yield pending.popleft().result()


class ParquetStream:
    """Append chunks of rows to a Parquet file (pyarrow), atomically; a context manager.

    ``metadata`` (for a study: ``units``, column -> unit or None for text, and what was run) goes
    into the file's schema metadata under the key ``halfcar_opt``, as the strict JSON document
    of ``command`` (:func:`halfcar_opt.results.dumps`).
    """

    def __init__(
        self,
        path: Path,
        command: str,
        metadata: Mapping[str, Any],
        row_group: int | None = None,
    ):
        try:
            import pyarrow  # noqa: F401
        except ImportError:
            raise UserError(
                "Parquet output needs pyarrow: pip install 'halfcar_opt[formats]'"
            ) from None
        self.path = Path(path)
        self.row_group = row_group or ROW_GROUP
        self.metadata = {"halfcar_opt": dumps(command, metadata)}
        self.rows = 0
        self._buffer: list[dict[str, np.ndarray]] = []
        self._buffered = 0
        self._writer: Any = None
        self._stack = ExitStack()

    def __enter__(self) -> ParquetStream:
        self._tmp = self._stack.enter_context(atomic_file(self.path))
        return self

    def write(self, columns: Mapping[str, Any]) -> None:
        """Append one chunk: equal-length columns (arrays, or scalars repeated)."""
        n = max(np.size(v) for v in columns.values())
        self._buffer.append({k: np.broadcast_to(np.asarray(v), (n,)) for k, v in columns.items()})
        self._buffered += n
        self.rows += n
        if self._buffered >= self.row_group:
            self._flush()

    def _flush(self) -> None:
        import pyarrow as pa
        import pyarrow.parquet as pq

        if not self._buffer:
            return
        names = list(self._buffer[0])
        arrays = []
        for name in names:
            data = np.concatenate([part[name] for part in self._buffer])
            arrays.append(pa.array(data).dictionary_encode() if data.dtype.kind in "OU" else data)
        table = pa.table(dict(zip(names, arrays, strict=True)))
        if self._writer is None:
            schema = table.schema.with_metadata(self.metadata)
            self._writer = pq.ParquetWriter(str(self._tmp), schema, compression="zstd")
        self._writer.write_table(table.replace_schema_metadata(self.metadata))
        self._buffer, self._buffered = [], 0

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        try:
            if exc_type is None:
                self._flush()
        finally:
            if self._writer is not None:
                self._writer.close()
            self._stack.__exit__(exc_type, exc, tb)
