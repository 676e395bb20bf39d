"""Errors of the ``datasets`` package (subclasses of the toolkit's one hierarchy)."""

from __future__ import annotations

from visiodometry.core.errors import VisiodometryError


class DataError(VisiodometryError):
    """A recording or data file (bag, folder, trajectory, marks, survey) is missing,
    malformed or inconsistent. The message names the file, the topic or column, and the
    message index, time or line where it went wrong."""
