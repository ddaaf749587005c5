"""User-facing errors: the command line prints their message and exits with code 2."""


class UserError(Exception):
    """A mistake in the user's input (file, option, data) with a message that says what to fix."""
