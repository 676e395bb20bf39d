"""The recording data model: what a recording holds, as plain arrays and small records.

Time is int64 nanoseconds (``stamp_ns``) throughout; poses are ``(x_m, y_m, theta_rad)``
(``visiodometry.core.se2`` conventions, the same as ``gtsam.Pose2``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import numpy.typing as npt

from visiodometry.core import kinematics, se2
from visiodometry.core.errors import InputError
from visiodometry.core.rig import Wheels

Array = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
Frame = npt.NDArray[np.generic]

WheelUnits = Literal["rad", "ticks"]
WHEEL_UNITS = ("rad", "ticks")
WHEEL_NAMES = ("left", "right", "both")
SLIP_KINDS = ("spin", "slide", "lateral")


def _int64(name: str, values: npt.ArrayLike) -> IntArray:
    a = np.asarray(values)
    if a.size and not np.issubdtype(a.dtype, np.integer):
        raise InputError(f"{name}: expected integer nanoseconds, got dtype {a.dtype}")
    return np.asarray(a, dtype=np.int64).reshape(-1)


@dataclass(frozen=True, eq=False)
class WheelSamples:
    """Wheel encoder samples: stamps and the left and right wheel readings.

    ``units`` is ``"ticks"`` (raw encoder counters, which wrap around every
    ``2**counter_bits`` counts; int64 arrays) or ``"rad"`` (wheel angles, e.g.
    ``sensor_msgs/JointState`` positions; float64 arrays). :meth:`angles` turns either into
    wheel angles in radians given the rig's :class:`visiodometry.core.rig.Wheels`.
    """

    stamps_ns: IntArray
    left: npt.NDArray[np.generic]
    right: npt.NDArray[np.generic]
    units: WheelUnits
    topic: str = ""
    names: tuple[str, str] = ("left", "right")

    def __post_init__(self) -> None:
        if self.units not in WHEEL_UNITS:
            raise InputError(
                f"wheel samples: units must be one of {WHEEL_UNITS}, got {self.units!r}"
            )
        stamps = _int64("wheel samples: stamps_ns", self.stamps_ns)
        dtype = np.int64 if self.units == "ticks" else np.float64
        left = np.asarray(self.left, dtype=dtype).reshape(-1)
        right = np.asarray(self.right, dtype=dtype).reshape(-1)
        if not left.size == right.size == stamps.size:
            raise InputError(
                f"wheel samples: {stamps.size} stamps but {left.size} left and {right.size} "
                "right values"
            )
        for a in (stamps, left, right):
            a.setflags(write=False)
        object.__setattr__(self, "stamps_ns", stamps)
        object.__setattr__(self, "left", left)
        object.__setattr__(self, "right", right)

    def __len__(self) -> int:
        return int(self.stamps_ns.size)

    @classmethod
    def empty(cls, units: WheelUnits = "rad", topic: str = "") -> WheelSamples:
        """No samples."""
        return cls(np.zeros(0, dtype=np.int64), np.zeros(0), np.zeros(0), units, topic)

    def between(self, after_ns: int | None, until_ns: int) -> WheelSamples:
        """The samples with ``after_ns < stamp <= until_ns`` (``after_ns=None``: from the start)."""
        lo = 0 if after_ns is None else int(np.searchsorted(self.stamps_ns, after_ns, side="right"))
        hi = int(np.searchsorted(self.stamps_ns, until_ns, side="right"))
        return WheelSamples(
            self.stamps_ns[lo:hi],
            self.left[lo:hi],
            self.right[lo:hi],
            self.units,
            self.topic,
            self.names,
        )

    def angles(self, wheels: Wheels) -> tuple[Array, Array]:
        """Wheel angles (rad) of the left and right wheel, relative to the first sample.

        Ticks are unwrapped (counter width ``wheels.counter_bits``) and scaled by
        ``2 pi / wheels.ticks_per_rev`` with :func:`visiodometry.core.kinematics.ticks_to_angle`;
        angles are returned as given, minus the first one.
        """
        if self.units == "ticks":
            return (
                kinematics.ticks_to_angle(self.left, wheels.ticks_per_rev, wheels.counter_bits),
                kinematics.ticks_to_angle(self.right, wheels.ticks_per_rev, wheels.counter_bits),
            )
        left = np.asarray(self.left, dtype=float)
        right = np.asarray(self.right, dtype=float)
        if left.size == 0:
            return np.zeros(0), np.zeros(0)
        return left - left[0], right - right[0]


@dataclass(frozen=True, eq=False)
class PoseSeries:
    """Planar poses ``(x_m, y_m, theta_rad)`` over time (ground truth or a reference)."""

    stamps_ns: IntArray
    poses: Array
    topic: str = ""

    def __post_init__(self) -> None:
        stamps = _int64("poses: stamps_ns", self.stamps_ns)
        poses = np.asarray(self.poses, dtype=float).reshape(-1, 3)
        if poses.shape[0] != stamps.size:
            raise InputError(f"poses: {stamps.size} stamps but {poses.shape[0]} poses")
        stamps.setflags(write=False)
        poses.setflags(write=False)
        object.__setattr__(self, "stamps_ns", stamps)
        object.__setattr__(self, "poses", poses)

    def __len__(self) -> int:
        return int(self.stamps_ns.size)

    def at(self, stamps_ns: npt.ArrayLike) -> Array:
        """Poses at ``stamps_ns`` by interpolation along the motion between neighbours.

        Between two samples the pose moves along the SE(2) geodesic (constant twist), so a
        turn interpolates as a turn. Outside the covered time the error names the range.
        """
        t = np.asarray(stamps_ns, dtype=np.int64).reshape(-1)
        if len(self) == 0:
            raise InputError("poses: no samples to interpolate")
        if t.size and (t.min() < self.stamps_ns[0] or t.max() > self.stamps_ns[-1]):
            raise InputError(
                f"poses{' ' + self.topic if self.topic else ''}: requested times outside "
                f"[{self.stamps_ns[0]}, {self.stamps_ns[-1]}] ns"
            )
        if len(self) == 1:
            return np.repeat(self.poses[:1], t.size, axis=0)
        i = np.clip(np.searchsorted(self.stamps_ns, t, side="right") - 1, 0, len(self) - 2)
        t0 = self.stamps_ns[i]
        t1 = self.stamps_ns[i + 1]
        frac = ((t - t0) / np.maximum(t1 - t0, 1)).astype(float)
        rel = se2.between(self.poses[i], self.poses[i + 1])
        return se2.compose(self.poses[i], se2.expmap(se2.logmap(rel) * frac[:, None]))


@dataclass(frozen=True)
class SlipLabel:
    """One injected slip interval (ground truth of the simulator's slip events).

    ``wheel`` is ``left``, ``right`` or ``both``; ``kind`` is ``spin`` (the encoder rolls
    more than the ground moved, ``slip_ratio > 0``), ``slide`` (less, ``slip_ratio < 0``) or
    ``lateral`` (sideways skid of the whole robot; ``wheel`` is ``both`` and ``slip_ratio``
    is the lateral displacement per metre of forward travel). The ratio of spin and slide
    is ``visiodometry.core.kinematics.slip_ratio(ds_encoder, ds_ground)`` over the interval.
    """

    start_ns: int
    end_ns: int
    wheel: str
    kind: str
    slip_ratio: float

    def __post_init__(self) -> None:
        if self.end_ns <= self.start_ns:
            raise InputError(
                f"slip label: end_ns {self.end_ns} must be after start_ns {self.start_ns}"
            )
        if self.wheel not in WHEEL_NAMES:
            raise InputError(f"slip label: wheel must be one of {WHEEL_NAMES}, got {self.wheel!r}")
        if self.kind not in SLIP_KINDS:
            raise InputError(f"slip label: kind must be one of {SLIP_KINDS}, got {self.kind!r}")
        if self.kind == "lateral" and self.wheel != "both":
            raise InputError("slip label: a lateral skid moves both wheels (wheel 'both')")
        if not np.isfinite(self.slip_ratio):
            raise InputError("slip label: slip_ratio must be finite")

    @property
    def duration_s(self) -> float:
        """Length of the interval in seconds."""
        return (self.end_ns - self.start_ns) * 1e-9

    @property
    def wheels(self) -> tuple[str, ...]:
        """The wheels involved, as slip intervals name them (``both``: left and right)."""
        return ("left", "right") if self.wheel == "both" else (self.wheel,)


@dataclass(frozen=True)
class TapeNote:
    """What a person noted for one tape image: the reading of the graduation nearest the
    image centre, for camera ``camera`` at ``placement`` (the frame at ``stamp_ns``)."""

    placement: int
    camera: str
    stamp_ns: int
    reading_m: float


@dataclass(frozen=True, eq=False)
class FrameSet:
    """One synchronised set of camera frames, with the wheel samples since the last set.

    ``frames[i]`` is camera ``cameras[i]``'s frame (2-D grey image, uint8 or uint16) taken
    at ``stamps_ns[i]``; ``stamp_ns`` is their mean. ``wheels`` holds the wheel samples
    with ``previous set's stamp_ns < stamp <= stamp_ns`` (all samples up to ``stamp_ns``
    for the first set). ``skipped`` counts the camera periods missing between the previous
    set and this one (dropped or unmatched frames): 0 for consecutive frames.
    """

    index: int
    stamp_ns: int
    cameras: tuple[str, ...]
    stamps_ns: tuple[int, ...]
    frames: tuple[Frame, ...]
    wheels: WheelSamples | None
    skipped: int = 0

    def frame(self, camera: str) -> Frame:
        """The frame of ``camera``."""
        try:
            return self.frames[self.cameras.index(camera)]
        except ValueError:
            raise InputError(
                f"frame set has no camera {camera!r}; cameras are {list(self.cameras)}"
            ) from None


@dataclass(frozen=True)
class StampProblems:
    """Time-stamp statistics of one stream (what ``summary()`` reports)."""

    count: int = 0
    first_ns: int = 0
    last_ns: int = 0
    period_ns: int = 0
    duplicates: int = 0
    first_duplicate: str = ""
    backward: int = 0
    first_backward: str = ""
    gaps: int = 0
    missing: int = 0
    longest_gap_ns: int = 0
    longest_gap_at_ns: int = 0

    @property
    def rate_hz(self) -> float:
        """Mean message rate."""
        if self.count < 2 or self.last_ns <= self.first_ns:
            return 0.0
        return (self.count - 1) / ((self.last_ns - self.first_ns) * 1e-9)


def stamp_problems(
    stamps_ns: npt.ArrayLike, *, describe: Sequence[str] | None = None
) -> StampProblems:
    """Duplicates, backward steps and gaps of a stream of stamps (in message order).

    A gap is an interval longer than 1.5 nominal periods (the median positive interval);
    ``missing`` counts the periods it skips. ``describe[i]`` names message ``i`` in the
    first duplicate and first backward step found.
    """
    t = np.asarray(stamps_ns, dtype=np.int64)
    if t.size == 0:
        return StampProblems()
    d = np.diff(t)
    pos = d[d > 0]
    period = int(np.median(pos)) if pos.size else 0
    dup = np.flatnonzero(d == 0)
    back = np.flatnonzero(d < 0)

    def name(i: int) -> str:
        if describe is not None:
            return describe[i]
        return f"message {i}"

    gaps = np.flatnonzero(d > 1.5 * period) if period else np.zeros(0, dtype=np.int64)
    missing = int(np.sum(np.rint(d[gaps] / period) - 1)) if gaps.size else 0
    longest = int(gaps[np.argmax(d[gaps])]) if gaps.size else -1
    return StampProblems(
        count=int(t.size),
        first_ns=int(t.min()),
        last_ns=int(t.max()),
        period_ns=period,
        duplicates=int(dup.size),
        first_duplicate=name(int(dup[0]) + 1) if dup.size else "",
        backward=int(back.size),
        first_backward=name(int(back[0]) + 1) if back.size else "",
        gaps=int(gaps.size),
        missing=missing,
        longest_gap_ns=int(d[longest]) if longest >= 0 else 0,
        longest_gap_at_ns=int(t[longest]) if longest >= 0 else 0,
    )


@dataclass
class WarningCounter:
    """Counted warnings where a run can go on: kind -> count, with the first example."""

    counts: dict[str, int] = field(default_factory=dict)
    examples: dict[str, str] = field(default_factory=dict)

    def add(self, kind: str, example: str, n: int = 1) -> None:
        """Count ``n`` warnings of ``kind``; keep the first example message."""
        if n <= 0:
            return
        self.counts[kind] = self.counts.get(kind, 0) + n
        self.examples.setdefault(kind, example)

    def __len__(self) -> int:
        return sum(self.counts.values())

    def lines(self) -> list[str]:
        """One line per kind: ``kind: count (first: example)``."""
        return [f"{k}: {n} (first: {self.examples[k]})" for k, n in sorted(self.counts.items())]
