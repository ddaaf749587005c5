"""Errors raised for malformed model specs."""


class SpecError(ValueError):
    """A spec file is malformed; the message names the file, key, line and what was expected."""
