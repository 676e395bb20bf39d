"""Reading the toolkit's small text files: one-line errors naming the file, line and column."""

from __future__ import annotations

import math
import os

from visiodometry.core import fileio
from visiodometry.datasets.errors import DataError


def read_text(path: str | os.PathLike[str], what: str) -> str:
    """The UTF-8 text of the ``what`` file at ``path``: not found, a folder, unreadable or
    not UTF-8 (with the line and column) is a one-line :class:`DataError` naming the file."""
    return fileio.read_text(path, what, error=DataError)


#: The integers a CSV column may hold: 64-bit, as the stamps and counters they are.
INT64_MIN, INT64_MAX = -(2**63), 2**63 - 1


def csv_int(source: str | os.PathLike[str], lineno: int, name: str, text: str) -> int:
    """Column ``name`` of line ``lineno`` as an integer (a 64-bit one)."""
    try:
        value = int(text)
    except ValueError:
        raise DataError(
            f"{source}: line {lineno}: {name} must be an integer, got {text!r}"
        ) from None
    if not INT64_MIN <= value <= INT64_MAX:
        raise DataError(
            f"{source}: line {lineno}: {name} {text.strip()!r} is out of range; expected a "
            f"64-bit integer ({INT64_MIN} to {INT64_MAX})"
        )
    return value


def csv_float(
    source: str | os.PathLike[str], lineno: int, name: str, text: str, *, allow_nan: bool = False
) -> float:
    """Column ``name`` of line ``lineno`` as a number, finite unless ``allow_nan``."""
    try:
        v = float(text)
    except ValueError:
        raise DataError(f"{source}: line {lineno}: {name} must be a number, got {text!r}") from None
    if not allow_nan and not math.isfinite(v):
        raise DataError(f"{source}: line {lineno}: {name} must be finite, got {text!r}")
    return v
