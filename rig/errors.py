"""User-facing errors: the CLI prints one line and exits with code 2."""


class RigError(Exception):
    """Something the user can fix (bad input, absent port, unstable model...)."""
