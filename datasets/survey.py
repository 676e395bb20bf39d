"""The end-pose survey of the paper (§4.1, fig. 5): the robot's start-to-end pose from six
tape-measured lengths.

Markers are placed on the ground beside the left and right wheel at the start pose (``SL``,
``SR``) and at the end pose (``EL``, ``ER``). Six lengths are measured: the two axle
segments ``SL-SR`` and ``EL-ER``, the two sides ``SL-EL`` and ``SR-ER``, and the two
diagonals ``SL-ER`` and ``SR-EL``. Four points in the plane have five degrees of freedom
after fixing the start frame, so six lengths over-determine them by one: the points are
adjusted by least squares (Gauss-Newton on the length residuals) so that the lengths form a
quadrilateral, and the residuals show how well the measurements agree.

Frames: the start robot frame has its origin midway between ``SL`` and ``SR`` (the robot
origin lies midway between the markers, as the paper assumes), its y axis toward ``SL``
(left) and x forward. The end pose is the same construction on ``EL``, ``ER``, expressed in
the start frame: ``(x_m, y_m, theta_rad)``, ``visiodometry.core.se2`` conventions.

Lengths alone cannot tell whether the end markers lie ahead of or behind the start axle
(mirroring them across the start axle keeps every length). ``prior_end_pose`` (for example
the wheel odometry's end pose) picks the branch; without it the end is taken to be ahead.

The lengths file is CSV with the header ``from,to,length_m``, one row per length::

    from,to,length_m
    SL,SR,0.3312
    EL,ER,0.3308
    SL,EL,0.0841
    SR,ER,0.1210
    SL,ER,0.3950
    SR,EL,0.2904
"""

from __future__ import annotations

import csv
import math
import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt

from visiodometry.core import se2
from visiodometry.core.atomic import write_text_atomic
from visiodometry.core.errors import InputError
from visiodometry.datasets.errors import DataError
from visiodometry.datasets.textio import csv_float, read_text

Array = npt.NDArray[np.float64]

MARKERS = ("SL", "SR", "EL", "ER")
PAIRS: tuple[tuple[str, str], ...] = (
    ("SL", "SR"),
    ("EL", "ER"),
    ("SL", "EL"),
    ("SR", "ER"),
    ("SL", "ER"),
    ("SR", "EL"),
)
SURVEY_HEADER = ("from", "to", "length_m")


def _key(a: str, b: str) -> tuple[str, str]:
    pair = (a, b) if (a, b) in PAIRS else (b, a)
    if pair not in PAIRS:
        raise InputError(
            f"survey: {a}-{b} is not one of the six lengths {[f'{p}-{q}' for p, q in PAIRS]}"
        )
    return pair


@dataclass(frozen=True)
class SurveyLengths:
    """The six measured lengths (metres) keyed by marker pair, and their 1-sigma."""

    lengths_m: Mapping[tuple[str, str], float]
    sigma_m: float = 1.0e-3

    def __post_init__(self) -> None:
        clean: dict[tuple[str, str], float] = {}
        for (a, b), value in self.lengths_m.items():
            v = float(value)
            if not (math.isfinite(v) and v >= 0):
                raise InputError(
                    f"survey: length {a}-{b} must be a finite number >= 0, got {value!r}"
                )
            clean[_key(a, b)] = v
        missing = [f"{a}-{b}" for a, b in PAIRS if (a, b) not in clean]
        if missing:
            raise InputError(f"survey: missing lengths {missing}; expected all six of fig. 5")
        if not self.sigma_m > 0:
            raise InputError(f"survey: sigma_m must be positive, got {self.sigma_m!r}")
        object.__setattr__(self, "lengths_m", clean)

    def vector(self) -> Array:
        """The lengths in :data:`PAIRS` order."""
        return np.array([self.lengths_m[p] for p in PAIRS])

    @classmethod
    def from_points(
        cls, points: Mapping[str, npt.ArrayLike], *, sigma_m: float = 1.0e-3
    ) -> SurveyLengths:
        """The exact lengths between given marker positions (simulation, tests)."""
        p = {k: np.asarray(v, dtype=float) for k, v in points.items()}
        return cls({(a, b): float(np.linalg.norm(p[a] - p[b])) for a, b in PAIRS}, sigma_m)


@dataclass(frozen=True, eq=False)
class SurveyResult:
    """The adjusted survey.

    ``end_pose`` is the robot's end pose in its start frame, ``cov`` its 3x3 covariance
    (from ``sigma_m`` and the geometry, tangent order x, y, theta), ``points`` the adjusted
    marker positions in the start frame, ``residuals_m`` measured minus adjusted length
    per pair of :data:`PAIRS`.
    """

    end_pose: Array
    cov: Array
    points: dict[str, Array]
    residuals_m: Array

    @property
    def rms_m(self) -> float:
        """RMS of the length residuals."""
        return float(np.sqrt(np.mean(self.residuals_m**2)))


def _points(params: Array) -> dict[str, Array]:
    w, elx, ely, erx, ery = params
    return {
        "SL": np.array([0.0, w]),
        "SR": np.array([0.0, -w]),
        "EL": np.array([elx, ely]),
        "ER": np.array([erx, ery]),
    }


def _lengths(params: Array) -> Array:
    p = _points(params)
    return np.array([np.linalg.norm(p[a] - p[b]) for a, b in PAIRS])


def _end_pose(params: Array) -> Array:
    p = _points(params)
    mid = 0.5 * (p["EL"] + p["ER"])
    left = p["EL"] - p["ER"]
    return np.array([mid[0], mid[1], math.atan2(left[1], left[0]) - math.pi / 2.0])


def _trilaterate(d1: float, d2: float, w: float) -> tuple[float, float]:
    """Point at distance d1 from (0, w) and d2 from (0, -w), with x >= 0."""
    y = (d2 * d2 - d1 * d1) / (4.0 * w)
    x2 = d1 * d1 - (y - w) ** 2
    return math.sqrt(max(x2, 0.0)), y


def _jacobian(f: object, x: Array, step: float = 1e-7) -> Array:
    fun = f  # callable Array -> Array
    f0 = fun(x)  # type: ignore[operator]
    J = np.zeros((np.size(f0), x.size))
    for i in range(x.size):
        dx = np.zeros_like(x)
        dx[i] = step
        J[:, i] = (fun(x + dx) - fun(x - dx)) / (2.0 * step)  # type: ignore[operator]
    return J


def survey_end_pose(
    lengths: SurveyLengths, *, prior_end_pose: npt.ArrayLike | None = None
) -> SurveyResult:
    """The robot's end pose in its start frame from the six surveyed lengths (paper §4.1).

    Parameters
    ----------
    lengths
        The six lengths of fig. 5 (see the module docstring).
    prior_end_pose
        A rough end pose ``(x, y, theta)`` in the start frame to choose between the mirror
        solutions (ahead of or behind the start axle); default: ahead.

    Returns
    -------
    SurveyResult
        End pose with covariance, adjusted marker positions and length residuals.
    """
    L = lengths.vector()
    w0 = 0.5 * L[0]
    if w0 <= 0:
        raise InputError("survey: the start axle length SL-SR must be positive")
    ex, ey = _trilaterate(L[2], L[5], w0)  # EL from SL-EL and SR-EL
    rx, ry = _trilaterate(L[4], L[3], w0)  # ER from SL-ER and SR-ER
    prior = None if prior_end_pose is None else np.asarray(prior_end_pose, dtype=float).reshape(3)
    best: tuple[float, Array] | None = None
    for se in (1.0, -1.0):
        for sr in (1.0, -1.0):
            x = np.array([w0, se * ex, ey, sr * rx, ry])
            mismatch = abs(float(np.linalg.norm([x[1] - x[3], x[2] - x[4]])) - L[1])
            if prior is not None:
                mismatch += float(np.linalg.norm(_end_pose(x)[:2] - prior[:2]))
            else:
                mismatch += 0.0 if se > 0 and sr > 0 else 1e-6
            if best is None or mismatch < best[0]:
                best = (mismatch, x)
    assert best is not None
    x = best[1]
    for _ in range(50):
        r = L - _lengths(x)
        J = _jacobian(_lengths, x)
        dx, *_ = np.linalg.lstsq(J, r, rcond=None)
        x = x + dx
        if np.abs(dx).max() < 1e-13:
            break
    J = _jacobian(_lengths, x)
    JtJ = J.T @ J
    if np.linalg.cond(JtJ) > 1e12:
        raise InputError(
            "survey: the lengths do not fix the end pose (markers coincide or are collinear)"
        )
    cov_params = np.linalg.inv(JtJ) * lengths.sigma_m**2
    Jp = _jacobian(_end_pose, x)
    pose = _end_pose(x)
    pose[2] = float(se2.wrap_angle(pose[2]))
    return SurveyResult(
        end_pose=pose,
        cov=Jp @ cov_params @ Jp.T,
        points=_points(x),
        residuals_m=L - _lengths(x),
    )


def survey_to_csv(lengths: SurveyLengths) -> str:
    """The lengths as CSV text (header ``from,to,length_m``)."""
    rows = [",".join(SURVEY_HEADER)]
    rows += [f"{a},{b},{lengths.lengths_m[(a, b)]:.6f}" for a, b in PAIRS]
    return "\n".join(rows) + "\n"


def write_survey(path: str | os.PathLike[str], lengths: SurveyLengths) -> None:
    """Write a survey lengths CSV file atomically."""
    write_text_atomic(Path(path), survey_to_csv(lengths))


def parse_survey(text: str, *, source: str = "survey", sigma_m: float = 1.0e-3) -> SurveyLengths:
    """Parse survey lengths CSV text; errors name ``source`` and the line."""
    reader = csv.reader(text.splitlines())
    header = next(reader, None)
    if header is None or tuple(h.strip() for h in header) != SURVEY_HEADER:
        raise DataError(f"{source}: line 1: expected the header {','.join(SURVEY_HEADER)}")
    values: dict[tuple[str, str], float] = {}
    for lineno, row in enumerate(reader, start=2):
        if not row or all(not c.strip() for c in row):
            continue
        if len(row) != 3:
            raise DataError(
                f"{source}: line {lineno}: expected 3 entries (from,to,length_m), got {len(row)}"
            )
        a, b, text_v = (c.strip() for c in row)
        if a not in MARKERS or b not in MARKERS:
            raise DataError(
                f"{source}: line {lineno}: markers must be among {list(MARKERS)}, got {a}-{b}"
            )
        try:
            key = _key(a, b)
        except InputError as err:
            raise DataError(f"{source}: line {lineno}: {err}") from err
        if key in values:
            raise DataError(f"{source}: line {lineno}: length {a}-{b} given twice")
        # non-finite lengths are refused by SurveyLengths, naming the markers
        values[key] = csv_float(source, lineno, "length_m", text_v, allow_nan=True)
    try:
        return SurveyLengths(values, sigma_m)
    except InputError as err:
        raise DataError(f"{source}: {err}") from err


def read_survey(path: str | os.PathLike[str], *, sigma_m: float = 1.0e-3) -> SurveyLengths:
    """Read a survey lengths CSV file (see the module docstring)."""
    return parse_survey(read_text(path, "survey"), source=str(Path(path)), sigma_m=sigma_m)
