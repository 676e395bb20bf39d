"""The shift estimate of one pair of frames, and how an estimate is marked invalid."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

Array = npt.NDArray[np.float64]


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
