"""User-facing errors (the command line prints their message and exits with code 2) and numerical
warnings gathered for a report."""

import warnings
from collections.abc import Iterator
from contextlib import contextmanager


class UserError(Exception):
    """A mistake in the user's input (file, option, data) with a message that says what to fix."""


@contextmanager
def numerical_warnings(into: list[str]) -> Iterator[None]:
    """Collect floating-point RuntimeWarnings (NumPy's ``overflow encountered in matmul``, ...)
    raised inside the block into ``into``, one entry per distinct message with its count, so a
    report states them in one line instead of the user seeing raw warnings; others pass through."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        yield
    counts: dict[str, int] = {}
    for w in caught:
        if issubclass(w.category, RuntimeWarning):
            counts[str(w.message)] = counts.get(str(w.message), 0) + 1
        else:
            warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    into += [f"{msg} (x{n})" for msg, n in counts.items()]
