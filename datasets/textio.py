"""Reading the toolkit's small text files: one-line errors naming the file, line and column."""

from __future__ import annotations

import math
import os
from pathlib import Path

from datasets.errors import DataError


def read_text(path: str | os.PathLike[str], what: str) -> str:
    """The UTF-8 text of the ``what`` file at ``path`` (errors say which file and why)."""
    p = Path(path)
    try:
        return p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise DataError(f"{p}: {what} file not found") from None
    except IsADirectoryError:
        raise DataError(f"{p}: is a folder; expected a {what} file") from None
    except (OSError, UnicodeDecodeError) as err:
        raise DataError(f"{p}: cannot read {what} file ({err})") from err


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
