"""Shift estimates: one pair's (:class:`ShiftEstimate`), a block of frames' (:class:`ShiftBatch`).

A :class:`ShiftBatch` is the one shape in which a camera's estimates travel and are stored:
the tracker makes it for a block of frames (:meth:`ShiftTracker.track`), a camera worker
process sends it (it pickles), and the pipeline stores its arrays.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

Array = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]


#: How a shift estimate's reason starts when the camera repeated its previous image.
FROZEN = "camera frozen"


@dataclass(frozen=True)
class ShiftEstimate:
    """The shift between two frames with its uncertainty.

    Attributes
    ----------
    shift_px : ndarray, shape (2,)
        ``[du, dv]``: displacement of the content from the previous frame to this one, in
        pixels (u right, v down), of the ground point that is at ``point_px`` midway
        between the two frames (midpoint convention). NaN when no peak could be found.
    cov_px2 : ndarray, shape (2, 2)
        Covariance of ``shift_px`` in px^2 (NaN when no peak could be found).
    valid : bool
        Whether the estimate is trustworthy enough to use.
    quality : float
        Peak-to-sidelobe ratio of the weighted correlation surface (peak minus sidelobe
        mean over sidelobe standard deviation): about 4-6 for unrelated frames, tens to
        hundreds for good ground texture.
    reason : str
        ``""`` when valid, else why not.
    point_px : ndarray, shape (2,)
        ``[u, v]`` offset from the image centre of the point the shift refers to. Phase
        correlation averages the local displacement over the image, weighted by where the
        texture carries information; under rotation the local displacement varies across
        the image, so the estimate is the displacement at this information centroid, not
        at the image centre (they differ by ``theta * |point_px|``: 0.1 px at 1 degree and
        6 px). The motion solve uses this point; ``shift_at_centre`` converts.
    """

    shift_px: Array
    cov_px2: Array
    valid: bool
    quality: float
    reason: str = ""
    point_px: Array = field(default_factory=lambda: np.zeros(2))

    def shift_at_centre(self, rotation_rad: float) -> Array:
        """The shift of the ground point at the image centre, for a content rotation.

        ``rotation_rad`` is the rotation of the image content from the previous frame to
        this one (u towards v); to first order the local displacement at image offset
        ``p`` is ``shift + theta J p`` with ``J`` the quarter turn.
        """
        p = self.point_px
        return np.asarray(self.shift_px - rotation_rad * np.array([-p[1], p[0]]))


def _invalid(reason: str, quality: float = 0.0) -> ShiftEstimate:
    return ShiftEstimate(
        shift_px=np.full(2, np.nan),
        cov_px2=np.full((2, 2), np.nan),
        valid=False,
        quality=quality,
        reason=reason,
    )


@dataclass(frozen=True)
class ShiftBatch:
    """One camera's shift estimates for a block of frames, as arrays.

    Row ``i`` is the estimate of the pair that ends at frame (set) ``index[i]``. Only valid
    estimates carry their shift, covariance and point; an invalid one keeps its quality and
    its reason, and a frame without an estimate (the first after a reset) has neither.

    Attributes
    ----------
    index : ndarray of int64, shape (n,)
        Index of the frame (the pipeline's frame set) each estimate ends at.
    shift_px : ndarray, shape (n, 2)
        ``[du, dv]`` of :attr:`ShiftEstimate.shift_px`, px (u right, v down); NaN where not
        valid.
    cov_px2 : ndarray, shape (n, 2, 2)
        Covariance of ``shift_px``, px^2; the identity where not valid.
    valid : ndarray of bool, shape (n,)
        Whether the estimate is trustworthy enough to use.
    quality : ndarray, shape (n,)
        Peak-to-sidelobe ratio (:attr:`ShiftEstimate.quality`); NaN where there is no
        estimate.
    point_px : ndarray, shape (n, 2)
        ``[u, v]`` offset from the image centre the shift refers to, px
        (:attr:`ShiftEstimate.point_px`); zero where not valid.
    reasons : dict of int to str
        Why each invalid estimate is invalid, by its ``index``.
    """

    index: IntArray
    shift_px: Array
    cov_px2: Array
    valid: BoolArray
    quality: Array
    point_px: Array
    reasons: dict[int, str]

    @staticmethod
    def of(rows: Iterable[tuple[int, ShiftEstimate | None]]) -> ShiftBatch:
        """The batch of ``(index, estimate)`` rows (``None``: no estimate for that frame)."""
        rows = list(rows)
        n = len(rows)
        out = ShiftBatch(
            index=np.array([k for k, _ in rows], dtype=np.int64),
            shift_px=np.full((n, 2), np.nan),
            cov_px2=np.tile(np.eye(2), (n, 1, 1)),
            valid=np.zeros(n, dtype=bool),
            quality=np.full(n, np.nan),
            point_px=np.zeros((n, 2)),
            reasons={},
        )
        for i, (k, est) in enumerate(rows):
            if est is None:
                continue
            out.quality[i] = est.quality
            if est.valid:
                out.shift_px[i] = est.shift_px
                out.cov_px2[i] = est.cov_px2
                out.valid[i] = True
                out.point_px[i] = est.point_px
            else:
                out.reasons[k] = est.reason
        return out

    def __len__(self) -> int:
        return int(self.index.size)


class ShiftBatcher:
    """Collects one camera's estimates, frame by frame, into :class:`ShiftBatch` blocks."""

    def __init__(self) -> None:
        self._rows: list[tuple[int, ShiftEstimate | None]] = []

    def add(self, index: int, est: ShiftEstimate | None) -> None:
        """Add the estimate that ends at frame ``index`` (``None``: none for that frame)."""
        self._rows.append((index, est))

    def __len__(self) -> int:
        return len(self._rows)

    def take(self) -> ShiftBatch:
        """The batch of the estimates added since the last :meth:`take`."""
        rows, self._rows = self._rows, []
        return ShiftBatch.of(rows)
