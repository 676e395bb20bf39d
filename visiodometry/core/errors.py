"""The toolkit's exception hierarchy.

Every package raises subclasses of :class:`VisiodometryError` for problems with the
user's input (a file, a topic, a field, a value). The command line catches exactly these,
prints their one-line message and exits with status 1; anything else is a bug and keeps
its traceback. The root lives here because ``calibration`` is the bottom layer that every
other package may import.

A message that tells the user which option to set names it with :func:`option_name`: a
Python caller reads the parameter's name (``camera_topics``), a command-line user the flag
they type (``--camera-topics``), which the command line installs with
:func:`naming_options` while it runs a command. One mechanism for every message, raised at
once or kept and shown later (a recording's summary says why it could not choose a topic).
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from contextvars import ContextVar


class VisiodometryError(Exception):
    """Root of all expected, user-facing errors. ``str(err)`` is one line."""


class ConfigError(VisiodometryError):
    """A configuration or rig file is missing, malformed or holds an invalid value."""


class CalibrationError(VisiodometryError):
    """Calibration data cannot determine the requested parameters."""


class InputError(VisiodometryError, ValueError):
    """An array handed to an algorithm has the wrong shape, type or non-finite values."""


class OutputError(VisiodometryError):
    """An output cannot go where it was asked to (the path holds something else, is an input
    of the run, the working directory or one of its parents, or another run is writing it),
    or cannot be written (the disk, the quota or the file-size limit is full)."""


class WorkerError(VisiodometryError):
    """A helper process of a run (a camera's shift tracker) ended before its work was done:
    killed, or out of memory."""


class CalibrationWarning(UserWarning):
    """Calibration went ahead, but some data was weak, excluded or not observable.

    Raised through :func:`warnings.warn`; the message is one line that says what is missing
    and which manoeuvre or placement would provide it. Results also keep these messages.
    """


_OPTION_NAMES: ContextVar[Mapping[str, str] | None] = ContextVar(
    "visiodometry_option_names", default=None
)


def option_name(parameter: str, python: str | None = None) -> str:
    """How a message names the option ``parameter``.

    Parameters
    ----------
    parameter
        The Python parameter name (``camera_topics``, ``overwrite``).
    python
        How to write it for Python callers, when more than the bare name helps
        (``overwrite=True``); default ``parameter``.

    Returns
    -------
    str
        The name installed by :func:`naming_options` (a command-line flag), else ``python``
        or ``parameter``.
    """
    names = _OPTION_NAMES.get()
    default = python or parameter
    return default if names is None else names.get(parameter, default)


@contextmanager
def naming_options(names: Mapping[str, str]) -> Iterator[None]:
    """Within the block, :func:`option_name` names parameters as ``names`` maps them
    (parameter -> what the user types, for the command line ``{"overwrite": "--overwrite"}``)."""
    token = _OPTION_NAMES.set(dict(names))
    try:
        yield
    finally:
        _OPTION_NAMES.reset(token)
