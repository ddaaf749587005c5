"""Errors raised for malformed model specs."""

from derive.names import printable


class SpecError(ValueError):
    """A spec file is malformed; the message names the file, key, line and what was expected.

    The message is one printable line (a file name or key with a newline or control characters
    cannot forge further lines of output)."""

    def __init__(self, message: str):
        super().__init__(printable(message))
