"""Exteroceptive motion steps: the input ``fusion`` takes from any odometry source.

A step is the robot's motion between two instants, measured by something other than the
wheels (visiodometry, a scan matcher, ...):

* ``stamp_ns_start``, ``stamp_ns_end``: int64 nanoseconds, ``end > start``;
* ``motion``: ``(dx, dy, dtheta)``, the pose of the robot at ``end`` in the robot frame at
  ``start`` (x forward, y left, counter-clockwise), as ``gtsam.Pose2`` and
  :mod:`visiodometry.core.se2`;
* ``cov``: 3x3 covariance of the motion in GTSAM's local coordinates of ``motion`` (the
  true motion is ``motion * Exp(delta)`` with ``delta ~ N(0, cov)``), which is the noise model
  a ``BetweenFactorPose2`` expects;
* ``valid``: whether the source trusts this step (a failed correlation, a dropped frame);
* ``problem`` (optional): the source's input problem at this step in a few words
  (``"camera frozen: left"``, ``"camera frames missing"``), ``""`` for none: the fusion
  reports stretches of steps with the same problem (:class:`InputStretch`) as input
  problems, apart from slip. A step can be valid and have one (a one-camera step).

Consecutive steps share their stamps (the end of one is the start of the next); each stamp
is one pose of the graph.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from visiodometry.core.errors import InputError

Array = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]


@dataclass(frozen=True, eq=False)
class MotionStep:
    """One exteroceptive step (module docstring gives the conventions)."""

    stamp_ns_start: int
    stamp_ns_end: int
    motion: Array
    cov: Array
    valid: bool = True
    problem: str = ""

    def __post_init__(self) -> None:
        m = np.asarray(self.motion, dtype=float).reshape(-1)
        c = np.asarray(self.cov, dtype=float)
        if m.shape != (3,):
            raise InputError(
                f"motion step: motion must have 3 entries (dx, dy, dtheta), got {m.shape}"
            )
        if c.shape != (3, 3):
            raise InputError(f"motion step: cov must be 3x3, got {c.shape}")
        object.__setattr__(self, "motion", m)
        object.__setattr__(self, "cov", c)
        object.__setattr__(self, "stamp_ns_start", int(self.stamp_ns_start))
        object.__setattr__(self, "stamp_ns_end", int(self.stamp_ns_end))
        object.__setattr__(self, "valid", bool(self.valid))
        object.__setattr__(self, "problem", str(self.problem))


@dataclass(frozen=True, eq=False)
class MotionSteps:
    """A run of exteroceptive steps as arrays (``n`` steps, ``n + 1`` stamps when contiguous)."""

    stamp_ns_start: IntArray
    stamp_ns_end: IntArray
    motion: Array  # (n, 3)
    cov: Array  # (n, 3, 3)
    valid: BoolArray  # (n,)
    problem: tuple[str, ...] | None = None  # (n,) or None: no problems

    def __post_init__(self) -> None:
        s = np.asarray(self.stamp_ns_start)
        e = np.asarray(self.stamp_ns_end)
        for name, a in (("stamp_ns_start", s), ("stamp_ns_end", e)):
            if a.ndim != 1 or not (a.dtype.kind in "iu" or a.size == 0):
                raise InputError(f"motion steps: {name} must be a 1-D integer array (nanoseconds)")
        n = s.shape[0]
        m = np.asarray(self.motion, dtype=float)
        c = np.asarray(self.cov, dtype=float)
        v = np.asarray(self.valid, dtype=bool)
        if e.shape != (n,) or m.shape != (n, 3) or c.shape != (n, 3, 3) or v.shape != (n,):
            raise InputError(
                "motion steps: expected stamp_ns_start (n,), stamp_ns_end (n,), motion (n, 3), "
                f"cov (n, 3, 3), valid (n,); got {s.shape}, {e.shape}, {m.shape}, {c.shape}, "
                f"{v.shape}"
            )
        object.__setattr__(self, "stamp_ns_start", s.astype(np.int64))
        object.__setattr__(self, "stamp_ns_end", e.astype(np.int64))
        object.__setattr__(self, "motion", m)
        object.__setattr__(self, "cov", c)
        object.__setattr__(self, "valid", v)
        if self.problem is not None:
            problem = tuple(str(x) for x in self.problem)
            if len(problem) != n:
                raise InputError(
                    f"motion steps: expected problem (n,) for {n} steps, got {len(problem)}"
                )
            object.__setattr__(self, "problem", problem if any(problem) else None)

    @property
    def problems(self) -> tuple[str, ...]:
        """Each step's input problem (``""`` for none)."""
        return self.problem if self.problem is not None else ("",) * len(self)

    def __len__(self) -> int:
        return int(self.stamp_ns_start.shape[0])

    def __getitem__(self, index: int) -> MotionStep:
        return MotionStep(
            int(self.stamp_ns_start[index]),
            int(self.stamp_ns_end[index]),
            self.motion[index],
            self.cov[index],
            bool(self.valid[index]),
            self.problems[index],
        )

    def __iter__(self) -> Iterator[MotionStep]:
        for i in range(len(self)):
            yield self[i]

    def slice(self, start: int, stop: int) -> MotionSteps:
        """Steps ``start:stop`` (views, no copy)."""
        return MotionSteps(
            self.stamp_ns_start[start:stop],
            self.stamp_ns_end[start:stop],
            self.motion[start:stop],
            self.cov[start:stop],
            self.valid[start:stop],
            None if self.problem is None else self.problem[start:stop],
        )


def covariance_problem(cov: Array) -> str | None:
    """Why ``cov`` cannot be a noise model, or ``None`` if it is symmetric positive definite."""
    if not np.isfinite(cov).all():
        return "covariance has NaN or infinite entries"
    scale = float(np.abs(cov).max())
    if scale == 0.0 or float(np.abs(cov - cov.T).max()) > 1e-9 * scale:
        return "covariance is not symmetric positive definite"
    try:
        np.linalg.cholesky(cov)
    except np.linalg.LinAlgError:
        return "covariance is not symmetric positive definite"
    return None


def covariances_ok(cov: Array) -> npt.NDArray[np.bool_]:
    """Vectorised :func:`covariance_problem` is None over ``(n, 3, 3)``."""
    n = cov.shape[0]
    flat = cov.reshape(n, -1)
    ok: npt.NDArray[np.bool_] = np.asarray(np.isfinite(flat).all(axis=1))
    safe = np.where(ok[:, None, None], cov, np.eye(3))
    scale = np.abs(safe).reshape(n, -1).max(axis=1)
    asym = np.abs(safe - np.transpose(safe, (0, 2, 1))).reshape(n, -1).max(axis=1)
    ok &= (scale > 0) & (asym <= 1e-9 * scale)
    if ok.any():
        sym = 0.5 * (safe[ok] + np.transpose(safe[ok], (0, 2, 1)))
        # Positive definite iff the smallest eigenvalue is positive relative to the scale.
        ev = np.linalg.eigvalsh(sym)[:, 0]
        ok[np.flatnonzero(ok)] = ev > 1e-14 * scale[ok]
    return np.asarray(ok)


def motion_problem(motion: Array, cov: Array) -> str | None:
    """Why an exteroceptive ``(motion, cov)`` is unusable, or ``None``."""
    if not np.all(np.isfinite(motion)):
        return "motion has NaN or infinite entries"
    return covariance_problem(cov)


@dataclass(frozen=True)
class InputStretch:
    """Consecutive steps that the exteroceptive source marked with the same input problem
    (``MotionSteps.problem``): an input problem of the stretch, not slip.

    ``first_step`` and ``last_step`` are step indices of the fused run (as those of
    :class:`visiodometry.fusion.slip.SlipInterval`), ``start_ns`` the first step's start and
    ``end_ns``
    the last's end; ``valid_steps`` how many of them still had a valid exteroceptive
    motion (a one-camera step, say).
    """

    problem: str
    start_ns: int
    end_ns: int
    first_step: int
    last_step: int
    valid_steps: int = 0

    @property
    def steps(self) -> int:
        """Number of steps."""
        return self.last_step - self.first_step + 1

    @property
    def duration_s(self) -> float:
        """Length in seconds."""
        return (self.end_ns - self.start_ns) * 1e-9

    def to_dict(self) -> dict[str, object]:
        """Plain values for JSON."""
        return {
            "problem": self.problem,
            "start_ns": self.start_ns,
            "end_ns": self.end_ns,
            "duration_s": self.duration_s,
            "first_step": self.first_step,
            "last_step": self.last_step,
            "steps": self.steps,
            "valid_steps": self.valid_steps,
        }


@dataclass
class InputProblems:
    """Counts of input problems that were skipped so that a run could go on.

    ``counts`` maps a reason to how often it happened; ``examples`` keeps the first few
    one-line messages (naming the step or sample) for the report.
    """

    counts: dict[str, int] = field(default_factory=dict)
    examples: list[str] = field(default_factory=list)
    max_examples: int = 20

    def note(self, reason: str, message: str) -> None:
        """Count one occurrence of ``reason`` with its one-line ``message``."""
        self.counts[reason] = self.counts.get(reason, 0) + 1
        if len(self.examples) < self.max_examples:
            self.examples.append(message)

    @property
    def total(self) -> int:
        """Number of problems of all kinds."""
        return sum(self.counts.values())

    def merged(self, other: InputProblems) -> InputProblems:
        """A new record holding both records' counts and examples."""
        out = InputProblems(dict(self.counts), list(self.examples), self.max_examples)
        for k, v in other.counts.items():
            out.counts[k] = out.counts.get(k, 0) + v
        out.examples.extend(other.examples[: max(0, out.max_examples - len(out.examples))])
        return out
