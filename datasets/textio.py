"""Reading the toolkit's small text files: one-line errors naming the file, line and column."""

from __future__ import annotations

import math
import os

from calibration import fileio
from datasets.errors import DataError


def read_text(path: str | os.PathLike[str], what: str) -> str:
    """The UTF-8 text of the ``what`` file at ``path``: not found, a folder, unreadable or
    not UTF-8 (with the line and column) is a one-line :class:`DataError` naming the file."""
    return fileio.read_text(path, what, error=DataError)


def csv_int(source: str | os.PathLike[str], lineno: int, name: str, text: str) -> int:
    """Column ``name`` of line ``lineno`` as an integer."""
    try:
        return int(text)
    except ValueError:
        raise DataError(
            f"{source}: line {lineno}: {name} must be an integer, got {text!r}"
        ) from None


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
