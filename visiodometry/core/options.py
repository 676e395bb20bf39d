"""Option values that are a closed set: one ``Literal`` type each, checked in one place.

A closed set of option values (the smoother's mode, the shift tracker's windows, a storage
format, an image encoding, an alignment) is written once here, as a ``Literal`` type.
Options records annotate their fields with it (type checkers see a misspelt value),
:func:`check_choice` refuses a value outside it with one message for every option, naming
the option as the user sets it (:func:`visiodometry.core.errors.option_name`: the parameter
for a Python caller, the flag on the command line), and the command line takes its
``choices`` from :func:`choices`, so that the flags, the configuration files (whose values
are checked against the flags' choices) and the checks cannot disagree. The library layers
keep their own tuples of the same values (``MODES``, ``WINDOWS``, ``FORMATS``,
``IMAGE_FORMATS``, ``ALIGNMENTS``); ``tests/core/test_options.py`` holds them equal.
"""

from __future__ import annotations

from typing import Any, Literal, get_args

from visiodometry.core.errors import InputError, option_name

#: The smoother's mode: ``fixed_lag`` (bounded memory, any length) or ``full`` (the whole
#: graph; needed for absolute factors such as a surveyed end pose).
SmootherMode = Literal["fixed_lag", "full"]
#: The shift tracker's windows: ``aligned`` (most accurate) or ``fixed`` (fastest).
ShiftWindows = Literal["aligned", "fixed"]
#: How a recording is stored: rosbag2 (mcap, sqlite3), rosbag1, or a folder of files.
StorageFormat = Literal["mcap", "sqlite3", "bag1", "folder"]
#: How a recording's camera images are encoded.
ImageFormat = Literal["raw", "png", "jpeg"]
#: How an estimate is aligned to the truth before ATE and RPE, as evo's flags say it
#: (:data:`visiodometry.fusion.metrics.EVO_ALIGNMENT_FLAGS`).
Alignment = Literal["none", "origin", "se2", "sim2", "scale"]
#: The unit of an RPE pair's distance (``evaluate --delta-unit``): metres only.
DeltaUnit = Literal["m"]


def choices(kind: Any) -> tuple[str, ...]:
    """The values of the closed set ``kind`` (a ``Literal`` type of this module), in order.

    Parameters
    ----------
    kind
        A ``Literal`` type such as :data:`ShiftWindows`.

    Returns
    -------
    tuple of str
        Its values: ``("aligned", "fixed")``.
    """
    return tuple(str(v) for v in get_args(kind))


def check_choice(parameter: str, value: object, kind: Any) -> None:
    """Refuse ``value`` of option ``parameter`` unless it is one of the closed set ``kind``.

    Parameters
    ----------
    parameter
        The Python parameter name of the option (``windows``); messages name it through
        :func:`visiodometry.core.errors.option_name` (``--windows`` on the command line).
    value
        The value given.
    kind
        The option's ``Literal`` type (:data:`ShiftWindows`).

    Raises
    ------
    visiodometry.core.errors.InputError
        ``windows: expected 'aligned' or 'fixed', got 'sliding'``.
    """
    allowed = choices(kind)
    if value not in allowed:
        quoted = [repr(v) for v in allowed]
        either = quoted[0] if len(quoted) == 1 else f"{', '.join(quoted[:-1])} or {quoted[-1]}"
        raise InputError(f"{option_name(parameter)}: expected {either}, got {value!r}")
