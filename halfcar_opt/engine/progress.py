"""Progress bars with an ETA for long commands: tqdm on stderr, shown on a terminal only.

Off a terminal (logs, CI, pipes) a bar is a silent counter that never imports tqdm, so logs get
no carriage-return noise and a command such as ``derive --check`` needs no progress library; on a
terminal the bar shows the count, rate and remaining time.
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Iterable, Iterator
from typing import Any, TypeVar

T = TypeVar("T")
#: Seconds [s] a command runs before its :class:`Steps` bar appears (short runs stay silent).
DELAY = 5.0


def bar(
    total: int | None = None,
    desc: str = "",
    unit: str = "it",
    enabled: bool = True,
    file: Any = None,
    delay: float = 0.0,
    tty_only: bool = True,
) -> Any:
    """A tqdm bar on ``file`` (default stderr), shown only once ``delay`` seconds [s] have passed;
    a :class:`_Silent` counter off a terminal (unless not ``tty_only``) or when not ``enabled``."""
    out = file or sys.stderr
    if not enabled or (tty_only and not (hasattr(out, "isatty") and out.isatty())):
        return _Silent(total)
    from tqdm import tqdm

    return tqdm(
        total=total,
        desc=desc,
        unit=unit,
        file=out,
        dynamic_ncols=True,
        mininterval=0.5,
        delay=delay,
    )


class _Silent:
    """The bar where none is drawn: it counts (``n``, ``total``) and prints :meth:`write`'s lines,
    the part of tqdm's interface the commands use."""

    def __init__(self, total: int | None) -> None:
        self.total, self.n = total, 0

    def update(self, k: int = 1) -> None:
        self.n += k

    def set_postfix_str(self, *args: Any, **kwargs: Any) -> None:
        """Nothing to draw."""

    set_description = refresh = set_postfix_str

    def write(self, text: str, file: Any = None) -> None:
        print(text, file=file or sys.stdout)

    def close(self) -> None:
        """Nothing to close."""

    def __enter__(self) -> _Silent:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class Steps:
    """Progress of a run of uneven steps whose count grows as it goes (``diagnose``: baseline,
    candidate fits, more rounds): each call begins a step (ending the one before) and may announce
    ``planned`` more steps, this one included; the bar shows the steps done, the current one and
    the remaining time from the mean step time, once the run has taken ``delay`` seconds [s]
    (default :data:`DELAY`).
    ``echo`` also receives every step's text (the command's log lines)."""

    def __init__(
        self,
        desc: str,
        *,
        delay: float | None = None,
        echo: Callable[[str], None] | None = None,
        file: Any = None,
        tty_only: bool = True,
    ) -> None:
        wait = DELAY if delay is None else delay
        self._bar = bar(None, desc, "step", file=file, delay=wait, tty_only=tty_only)
        self._echo = echo
        self._begun = False

    def __call__(self, text: str, planned: int = 0) -> None:
        if self._begun:
            self._bar.update(1)
        self._begun = True
        if planned:
            self._bar.total = (self._bar.total or self._bar.n) + planned
        if self._bar.total is not None and self._bar.n >= self._bar.total:
            self._bar.total = self._bar.n + 1  # more steps than announced: never past 100 %
        self._bar.set_postfix_str(text[:48], refresh=False)
        if self._echo is not None:
            self._echo(text)

    def write(self, text: str) -> None:
        """Print a line on stdout without breaking the bar (it is redrawn below the line)."""
        self._bar.write(text, file=sys.stdout)

    def close(self) -> None:
        """End the last step and the bar."""
        if self._begun:
            self._bar.update(1)
        self._bar.close()

    def __enter__(self) -> Steps:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def track(items: Iterable[T], desc: str, unit: str = "it", total: int | None = None) -> Iterator[T]:
    """Iterate ``items`` with a progress bar (see :func:`bar`)."""
    items = list(items) if total is None else items
    with bar(total if total is not None else len(items), desc, unit) as b:  # type: ignore[arg-type]
        for item in items:
            yield item
            b.update(1)
