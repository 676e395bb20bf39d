"""Stored camera messages and streams decoded a layout at a time, as the bag reader
passes them around.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from visiodometry.datasets.errors import DataError
from visiodometry.datasets.storage import BLOCK, MessageTable


def _why(err: BaseException) -> str:
    text = " ".join(str(err).split()) or type(err).__name__
    return text if len(text) < 200 else text[:197] + "..."


@dataclass(frozen=True, slots=True)
class _Located:
    """A camera message in a :class:`visiodometry.datasets.storage.MessageTable`, read when
    decoded."""

    table: MessageTable
    row: int


@dataclass(frozen=True, slots=True)
class _At:
    """A stored camera message (message index in its topic, storage file, payload offset
    and size), read when decoded."""

    message: int
    source: int
    offset: int
    size: int


def _ats(rows: npt.NDArray[np.void]) -> Iterator[_At]:
    """The stored frames of :attr:`FrameLocations.rows` of one camera, made as they are
    read (a list of them would be ten times the rows' size)."""
    for k in range(0, rows.size, BLOCK):
        for m, src, off, size in rows[k : k + BLOCK].tolist():
            yield _At(m, src, off, size)


class _FirstError:
    """The problem of the earliest message (storage order) among several found apart, so
    that a pass decoding streams apart reports what the message-by-message pass would."""

    def __init__(self) -> None:
        self.at: int | None = None
        self.error: DataError | None = None

    def add(self, row: int, error: DataError) -> None:
        if self.at is None or row < self.at:
            self.at, self.error = row, error

    def raise_first(self) -> None:
        if self.error is not None:
            raise self.error


@dataclass
class _Stream:
    """A topic decoded a layout at a time (:meth:`BagRecording._stream`): ``groups`` of
    ``(positions, their strings, field columns)`` and the ``single`` messages deserialised
    on their own, ``(position, message)`` in order."""

    groups: list[
        tuple[npt.NDArray[np.int64], dict[str, str | list[str]], dict[str, npt.NDArray[Any]]]
    ]
    single: list[tuple[int, Any]]


def _names(strings: dict[str, str | list[str]]) -> list[str]:
    names = strings.get("name", [])
    return [names] if isinstance(names, str) else list(names)
