"""The shift estimates of the cameras between tracking and the step solve: one camera's
batch as its tracker sends it (:class:`_Batch`), and every camera's estimates of the frame
sets not yet solved (:class:`_Estimates`)."""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt

from visiodometry.vision.shifts import ShiftEstimate


class _Estimates:
    """Shift estimates of every camera (a few numbers per set, never frames) for the frame
    sets not yet solved: rows from set ``first`` on, grown as estimates arrive and dropped
    once their steps are solved (:meth:`drop_before`). So it holds the sets between the
    slowest camera and the fastest (at most :data:`_AHEAD_SETS`, see :class:`_Workers`)
    and the block being solved, however long the run."""

    def __init__(self, n_cameras: int) -> None:
        self.n_cameras = n_cameras
        self.first = 0
        self.reason: dict[tuple[int, int], str] = {}
        self.filled = np.zeros(n_cameras, dtype=np.int64)  # sets done, per camera
        self._fresh(256)

    def _fresh(self, rows: int) -> None:
        nc = self.n_cameras
        self.shift = np.full((rows, nc, 2), np.nan)
        self.cov = np.tile(np.eye(2), (rows, nc, 1, 1))
        self.valid = np.zeros((rows, nc), dtype=bool)
        self.quality = np.full((rows, nc), np.nan)
        self.point = np.zeros((rows, nc, 2))

    def _arrays(self) -> tuple[npt.NDArray[Any], ...]:
        return self.shift, self.cov, self.valid, self.quality, self.point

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

    def put(self, c: int, batch: dict[str, Any]) -> None:
        k = batch["index"]
        if not len(k):
            return
        end = int(k[-1]) + 1
        if end - self.first > self.shift.shape[0]:
            self._move(self.first, 2 * (end - self.first))
        i = k - self.first
        self.shift[i, c] = batch["shift"]
        self.cov[i, c] = batch["cov"]
        self.valid[i, c] = batch["valid"]
        self.quality[i, c] = batch["quality"]
        self.point[i, c] = batch["point"]
        for j, r in batch["reason"].items():
            self.reason[(j, c)] = r
        self.filled[c] = max(int(self.filled[c]), end)

    def drop_before(self, k: int) -> None:
        """Sets before ``k`` are no longer needed (moved out in bulk: O(1) per set)."""
        if k - self.first >= self.shift.shape[0] // 2:
            self._move(k, self.shift.shape[0])
            self.reason = {key: r for key, r in self.reason.items() if key[0] >= k}


#: How many sets a camera's tracker may run ahead of the slowest one before its estimates
#: are left in its pipe (it then waits): the bound of :class:`_Estimates`.
_AHEAD_SETS = 1024


class _Batch:
    """One camera's estimates, collected to be stored or sent together."""

    def __init__(self) -> None:
        self.rows: list[tuple[int, ShiftEstimate | None]] = []

    def add(self, k: int, est: ShiftEstimate | None) -> None:
        self.rows.append((k, est))

    def take(self) -> dict[str, Any]:
        rows, self.rows = self.rows, []
        n = len(rows)
        out: dict[str, Any] = {
            "index": np.array([k for k, _ in rows], dtype=np.int64),
            "shift": np.full((n, 2), np.nan),
            "cov": np.tile(np.eye(2), (n, 1, 1)),
            "valid": np.zeros(n, dtype=bool),
            "quality": np.full(n, np.nan),
            "point": np.zeros((n, 2)),
            "reason": {},
        }
        for i, (k, est) in enumerate(rows):
            if est is None:
                continue
            out["quality"][i] = est.quality
            if est.valid:
                out["shift"][i] = est.shift_px
                out["cov"][i] = est.cov_px2
                out["valid"][i] = True
                out["point"][i] = est.point_px
            else:
                out["reason"][k] = est.reason
        return out
