"""User-facing errors: the CLI prints these as one line and exits non-zero, no traceback."""


class UserError(Exception):
    """Bad input from the user (unknown name, invalid value, missing/corrupt file).

    The message must say what is wrong and what to do about it, in one line.
    """

    exit_code = 2


class SimulatorError(UserError):
    """The simulator failed in a way the user can act on (missing assets, dead worker)."""

    exit_code = 3
