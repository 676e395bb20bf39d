"""The toolkit's exception hierarchy.

Every package raises subclasses of :class:`VisiodometryError` for problems with the
user's input (a file, a topic, a field, a value). The command line catches exactly these,
prints their one-line message and exits with status 1; anything else is a bug and keeps
its traceback. The root lives here because ``calibration`` is the bottom layer that every
other package may import.
"""

from __future__ import annotations


class VisiodometryError(Exception):
    """Root of all expected, user-facing errors. ``str(err)`` is one line."""


class ConfigError(VisiodometryError):
    """A configuration or rig file is missing, malformed or holds an invalid value."""


class CalibrationError(VisiodometryError):
    """Calibration data cannot determine the requested parameters."""


class InputError(VisiodometryError, ValueError):
    """An array handed to an algorithm has the wrong shape, type or non-finite values."""


class CalibrationWarning(UserWarning):
    """Calibration went ahead, but some data was weak, excluded or not observable.

    Raised through :func:`warnings.warn`; the message is one line that says what is missing
    and which manoeuvre or placement would provide it. Results also keep these messages.
    """


def one_line(message: str) -> str:
    """Collapse whitespace so that an error message stays on one line."""
    return " ".join(message.split())
