"""The shift estimates of the cameras between tracking and the step solve: every camera's
estimates of the frame sets not yet solved (:class:`_Estimates`), stored from the blocks the
trackers send (:class:`visiodometry.vision.shifts.ShiftBatch`)."""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt

from visiodometry.vision.shifts import ShiftBatch


class _Estimates:
    """Shift estimates of every camera (a few numbers per set, never frames) for the frame
    sets not yet solved: rows from set ``first`` on, grown as estimates arrive and dropped
    once their steps are solved (:meth:`drop_before`). So it holds the sets between the
    slowest camera and the fastest (at most :data:`_AHEAD_SETS`, see :class:`_Workers`)
    and the block being solved, however long the run."""

    def __init__(self, n_cameras: int) -> None:
        self.n_cameras = n_cameras
        self.first = 0
        self.reasons: dict[tuple[int, int], str] = {}  # (set, camera): why invalid
        self.filled = np.zeros(n_cameras, dtype=np.int64)  # sets done, per camera
        self._fresh(256)

    def _fresh(self, rows: int) -> None:
        nc = self.n_cameras
        self.shift_px = np.full((rows, nc, 2), np.nan)
        self.cov_px2 = np.tile(np.eye(2), (rows, nc, 1, 1))
        self.valid = np.zeros((rows, nc), dtype=bool)
        self.quality = np.full((rows, nc), np.nan)
        self.point_px = np.zeros((rows, nc, 2))

    def _arrays(self) -> tuple[npt.NDArray[Any], ...]:
        return self.shift_px, self.cov_px2, self.valid, self.quality, self.point_px

    def _move(self, first: int, rows: int) -> None:
        """Hold rows from set ``first`` on in arrays of ``rows`` rows."""
        old, held = self._arrays(), int(self.filled.max()) - first
        self._fresh(rows)
        if held > 0:
            for new, a in zip(self._arrays(), old):
                new[:held] = a[first - self.first : first - self.first + held]
        self.first = first

    def rows(self, k0: int, k1: int) -> slice:
        """Where sets ``k0 .. k1 - 1`` are held."""
        return slice(k0 - self.first, k1 - self.first)

    def put(self, c: int, batch: ShiftBatch) -> None:
        """Store camera ``c``'s estimates of ``batch`` (rows by its frame-set index)."""
        k = batch.index
        if not len(k):
            return
        end = int(k[-1]) + 1
        if end - self.first > self.shift_px.shape[0]:
            self._move(self.first, 2 * (end - self.first))
        i = k - self.first
        self.shift_px[i, c] = batch.shift_px
        self.cov_px2[i, c] = batch.cov_px2
        self.valid[i, c] = batch.valid
        self.quality[i, c] = batch.quality
        self.point_px[i, c] = batch.point_px
        for j, r in batch.reasons.items():
            self.reasons[(j, c)] = r
        self.filled[c] = max(int(self.filled[c]), end)

    def drop_before(self, k: int) -> None:
        """Sets before ``k`` are no longer needed (moved out in bulk: O(1) per set)."""
        if k - self.first >= self.shift_px.shape[0] // 2:
            self._move(k, self.shift_px.shape[0])
            self.reasons = {key: r for key, r in self.reasons.items() if key[0] >= k}


#: How many sets a camera's tracker may run ahead of the slowest one before its estimates
#: are left in its pipe (it then waits): the bound of :class:`_Estimates`.
_AHEAD_SETS = 1024
