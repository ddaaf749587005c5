"""Progress bars with an ETA for long commands: tqdm on stderr, shown on a terminal only.

``disable=None`` makes tqdm quiet when stderr is not a TTY (logs, CI, pipes), so logs get no
carriage-return noise; on a terminal the bar shows the count, rate and remaining time.
"""

from __future__ import annotations

import sys
from collections.abc import Iterable, Iterator
from typing import Any, TypeVar

T = TypeVar("T")


def bar(
    total: int | None = None,
    desc: str = "",
    unit: str = "it",
    enabled: bool = True,
    file: Any = None,
    delay: float = 0.0,
) -> Any:
    """A tqdm bar on ``file`` (default stderr), None-disabled off a terminal or when not ``enabled``;
    shown only once the work has run ``delay`` seconds."""
    from tqdm import tqdm

    return tqdm(
        total=total,
        desc=desc,
        unit=unit,
        file=file or sys.stderr,
        disable=None if enabled else True,
        dynamic_ncols=True,
        mininterval=0.5,
        delay=delay,
    )


def track(items: Iterable[T], desc: str, unit: str = "it", total: int | None = None) -> Iterator[T]:
    """Iterate ``items`` with a progress bar (see :func:`bar`)."""
    items = list(items) if total is None else items
    with bar(total if total is not None else len(items), desc, unit) as b:  # type: ignore[arg-type]
        for item in items:
            yield item
            b.update(1)
