"""Spot rotations and straight drives, found in the wheel increments.

Paper §3.2 calibrates from known manoeuvres: spot rotations (the robot turns about its
kinematic origin) and straight drives (it moves along its x axis). Both are recognisable
from the wheels alone: on the spot the wheels turn by equal and opposite angles, driving
straight by equal angles. Over a short centred window of intervals (so that one encoder
tick does not decide) the share ``|dphi_L + dphi_R| / (|dphi_L| + |dphi_R|)`` is near 0 on
the spot and ``|dphi_R - dphi_L| / (|dphi_L| + |dphi_R|)`` near 0 driving straight.
Windows that straddle two manoeuvres (a start or a stop into a turn) are neither, so the
transitions drop out by themselves.

The test is on wheel *angles*: with radii differing by a few per cent, "equal angles" is
what the robot's controller commands, not exactly equal distances on the ground. The joint
calibration (``visiodometry.calibration.joint``) has no such approximation.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from visiodometry.core.checks import finite_array
from visiodometry.core.errors import InputError

Array = npt.NDArray[np.float64]

SPOT = "spot"
STRAIGHT = "straight"
CURVE = "curve"
STILL = "still"


@dataclass(frozen=True)
class Manoeuvre:
    """A run of intervals ``[start, stop)`` of one kind: ``"spot"`` or ``"straight"``.

    ``direction`` is +1 for counter-clockwise spot rotations and forward drives, -1 for
    clockwise and backward.
    """

    kind: str
    start: int
    stop: int
    direction: int

    def __len__(self) -> int:
        return self.stop - self.start


def _validated(dphi_left_rad: npt.ArrayLike, dphi_right_rad: npt.ArrayLike) -> tuple[Array, Array]:
    left = finite_array(
        "dphi_left_rad", np.asarray(dphi_left_rad, dtype=float).reshape(-1), (None,)
    )
    right = finite_array(
        "dphi_right_rad", np.asarray(dphi_right_rad, dtype=float).reshape(-1), (len(left),)
    )
    return left, right


def classify_intervals(
    dphi_left_rad: npt.ArrayLike,
    dphi_right_rad: npt.ArrayLike,
    *,
    window: int = 5,
    tolerance: float = 0.1,
    still_rad: float = 1e-6,
) -> npt.NDArray[np.str_]:
    """Label every interval ``"spot"``, ``"straight"``, ``"curve"`` or ``"still"``.

    Parameters
    ----------
    dphi_left_rad, dphi_right_rad
        ``(n,)`` wheel angle increments per interval.
    window
        Intervals summed (centred) before the test; odd numbers centre exactly.
    tolerance
        Largest share (see the module docstring) that still counts as spot or straight.
    still_rad
        Summed wheel motion at or below which the window is ``"still"``.
    """
    left, right = _validated(dphi_left_rad, dphi_right_rad)
    if window < 1:
        raise InputError(f"window: expected a positive integer, got {window!r}")
    if not 0 < tolerance < 1:
        raise InputError(f"tolerance: expected a number in (0, 1), got {tolerance!r}")
    n = len(left)
    cl = np.concatenate([[0.0], np.cumsum(left)])
    cr = np.concatenate([[0.0], np.cumsum(right)])
    half = window // 2
    a = np.clip(np.arange(n) - half, 0, n)
    b = np.clip(np.arange(n) - half + window, 0, n)
    sl, sr = cl[b] - cl[a], cr[b] - cr[a]
    total = np.abs(sl) + np.abs(sr)
    safe = np.where(total > 0, total, 1.0)
    forward_share = np.abs(sl + sr) / safe
    turning_share = np.abs(sr - sl) / safe
    out = np.full(n, CURVE, dtype="<U8")
    out[forward_share < tolerance] = SPOT
    out[turning_share < tolerance] = STRAIGHT
    # the interval itself must move: a window reaching into a pause is not a pause
    own = np.abs(left) + np.abs(right)
    out[(total <= still_rad) | (own <= still_rad)] = STILL
    return out


def find_manoeuvres(
    dphi_left_rad: npt.ArrayLike,
    dphi_right_rad: npt.ArrayLike,
    *,
    window: int = 5,
    tolerance: float = 0.1,
    min_intervals: int = 5,
    still_rad: float = 1e-6,
) -> tuple[Manoeuvre, ...]:
    """Runs of at least ``min_intervals`` spot-rotation or straight-drive intervals.

    See :func:`classify_intervals` for the test; a run also ends where the direction of
    rotation or travel changes.
    """
    left, right = _validated(dphi_left_rad, dphi_right_rad)
    labels = classify_intervals(
        left, right, window=window, tolerance=tolerance, still_rad=still_rad
    )
    sign = np.where(labels == SPOT, np.sign(right - left), np.sign(right + left)).astype(int)
    out: list[Manoeuvre] = []
    k, n = 0, len(labels)
    while k < n:
        kind = str(labels[k])
        if kind not in (SPOT, STRAIGHT):
            k += 1
            continue
        stop = k
        while stop < n and labels[stop] == kind and sign[stop] == sign[k]:
            stop += 1
        if stop - k >= min_intervals:
            out.append(Manoeuvre(kind, k, stop, int(sign[k])))
        k = stop
    return tuple(out)
