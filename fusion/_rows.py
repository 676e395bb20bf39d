"""Per-pose rows kept by the smoother while a run grows: recorded poses and factor data.

:class:`Growable` holds the recorded stamps, poses and covariances (amortised growth, the
oldest rows taken away in bulk once final); :class:`Recent` the measurements and
information of the steps still in the fixed-lag window (old rows dropped in bulk). Private
to :mod:`visiodometry.fusion.smoother`.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt

Array = npt.NDArray[np.float64]


class Growable:
    """Amortised append/overwrite of per-pose rows ``first .. n - 1`` (the rows before
    ``first`` were taken away with :meth:`take_before`)."""

    def __init__(self, shape: tuple[int, ...], dtype: Any = float) -> None:
        self.data = np.empty((1024, *shape), dtype=dtype)
        self.first = 0
        self.n = 0

    def _fit(self, end: int) -> None:
        if end - self.first > self.data.shape[0]:
            new = np.empty((2 * (end - self.first), *self.data.shape[1:]), dtype=self.data.dtype)
            held = self.n - self.first
            new[:held] = self.data[:held]
            self.data = new

    def set(self, i: int, value: Any) -> None:
        self._fit(i + 1)
        self.data[i - self.first] = value
        self.n = max(self.n, i + 1)

    def set_rows(self, i: int, rows: npt.NDArray[Any]) -> None:
        end = i + rows.shape[0]
        self._fit(end)
        self.data[i - self.first : end - self.first] = rows
        self.n = max(self.n, end)

    def row(self, i: int) -> Any:
        return self.data[i - self.first]

    def rows(self, i0: int, i1: int) -> npt.NDArray[Any]:
        return self.data[i0 - self.first : i1 - self.first]

    def view(self) -> npt.NDArray[Any]:
        """The rows held (all of them unless some were taken)."""
        return self.data[: self.n - self.first]

    def take_before(self, i: int) -> npt.NDArray[Any]:
        """Remove rows ``first .. i - 1`` and return them."""
        taken: npt.NDArray[Any] = self.data[: i - self.first].copy()
        held = self.n - i
        self.data[:held] = self.data[i - self.first : self.n - self.first].copy()
        self.first = i
        return taken


class Recent:
    """Rows of consecutive indices ``first .. end - 1``; old rows are dropped in bulk."""

    def __init__(self, shape: tuple[int, ...]) -> None:
        self.first = 0
        self.end = 0
        self.buf = np.zeros((256, *shape))

    def put(self, i: int, rows: Array) -> None:
        """Rows from index ``i`` on (anything held from ``i`` on is replaced)."""
        lo = max(0, i - self.first)
        hi = lo + rows.shape[0]
        if hi > self.buf.shape[0]:
            new = np.zeros((2 * hi, *self.buf.shape[1:]))
            new[:lo] = self.buf[:lo]
            self.buf = new
        self.buf[lo:hi] = rows
        self.end = self.first + hi

    def get(self, i0: int, i1: int) -> Array:
        return self.buf[i0 - self.first : i1 - self.first]

    def set(self, i: int, row: Array) -> None:
        self.buf[i - self.first] = row

    def drop_before(self, i: int) -> None:
        n = self.end - i
        if i - self.first >= 512 and n >= 0:
            self.buf[:n] = self.buf[i - self.first : self.end - self.first].copy()
            self.first = i
