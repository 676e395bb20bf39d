"""Trajectory files: TUM (as evo reads it) and CSV with a 3x3 covariance per pose.

TUM: one pose per line, ``t x y z qx qy qz qw``, separated by single spaces, ``t`` in
seconds printed with exactly 9 decimals (the int64 nanosecond stamp, digit for digit), the
planar pose as ``z = 0`` and a rotation about z. Lines starting with ``#`` are comments.
Reading takes the heading from the quaternion (rotation about z); ``z`` and the other
rotations are ignored.

CSV: the header ``stamp_ns,x_m,y_m,theta_rad,cov_xx,cov_xy,cov_xtheta,cov_yy,cov_ytheta,
cov_thetatheta`` and one row per pose; the six entries are the upper triangle of the pose's
3x3 covariance in its tangent space, ordered ``(x, y, theta)`` as ``gtsam.Pose2``'s
(perturbations in the pose's own frame: ``pose * Expmap(delta)``). Empty covariance
entries mean "no covariance".

The :class:`~visiodometry.core.trajectory.Trajectory` type itself lives in the core (fusion
makes trajectories without reading files); it is re-exported here, where it was defined
before, so ``from visiodometry.datasets.trajectory import Trajectory`` keeps working.
"""

from __future__ import annotations

import csv
import math
import os
from decimal import Decimal, InvalidOperation
from pathlib import Path

import numpy as np
import numpy.typing as npt

from visiodometry.core.atomic import write_text_atomic
from visiodometry.core.trajectory import Trajectory as Trajectory  # re-exported
from visiodometry.datasets.errors import DataError
from visiodometry.datasets.textio import csv_float, csv_int, read_text

Array = npt.NDArray[np.float64]

CSV_HEADER = (
    "stamp_ns",
    "x_m",
    "y_m",
    "theta_rad",
    "cov_xx",
    "cov_xy",
    "cov_xtheta",
    "cov_yy",
    "cov_ytheta",
    "cov_thetatheta",
)
_UPPER = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))


def yaw_from_quaternion(x: float, y: float, z: float, w: float) -> float:
    """Rotation about z (rad) of a quaternion: the planar heading of a 3-D orientation.

    The quaternion need not be of unit length (a file's rounded digits): the formula is
    homogeneous, the heading of the normalised quaternion, as evo reads it.
    """
    return math.atan2(2.0 * (w * z + x * y), w * w + x * x - y * y - z * z)


def quaternion_from_yaw(theta_rad: float) -> tuple[float, float, float, float]:
    """``(qx, qy, qz, qw)`` of a rotation by ``theta_rad`` about z."""
    return 0.0, 0.0, math.sin(theta_rad / 2.0), math.cos(theta_rad / 2.0)


def format_stamp(stamp_ns: int) -> str:
    """Seconds with exactly 9 decimals, exact for any int64 nanosecond stamp."""
    sign = "-" if stamp_ns < 0 else ""
    s, ns = divmod(abs(int(stamp_ns)), 1_000_000_000)
    return f"{sign}{s}.{ns:09d}"


def parse_stamp(text: str) -> int:
    """Nanoseconds of a decimal seconds string, exactly (no float rounding)."""
    try:
        value = Decimal(text)
    except InvalidOperation:
        raise ValueError(f"not a number: {text!r}") from None
    if not value.is_finite():
        raise ValueError(f"not finite: {text!r}")
    # a stamp is a 64-bit count of nanoseconds: +-292 years about 1970
    if value.copy_abs() >= _STAMP_LIMIT_S:
        raise ValueError(f"stamp {text!r} is out of range; expected seconds within +-9.2e9")
    return int((value * 1_000_000_000).to_integral_value())


_STAMP_LIMIT_S = Decimal(2**63) / 1_000_000_000


# --------------------------------------------------------------------------- TUM


def tum_text(traj: Trajectory) -> str:
    """The trajectory as TUM text (see the module docstring)."""
    lines = ["# timestamp tx ty tz qx qy qz qw"]
    for t, (x, y, th) in zip(traj.stamps_ns, traj.poses):
        qx, qy, qz, qw = quaternion_from_yaw(float(th))
        lines.append(
            f"{format_stamp(int(t))} {x:.9f} {y:.9f} 0.000000000 "
            f"{qx:.12f} {qy:.12f} {qz:.12f} {qw:.12f}"
        )
    return "\n".join(lines) + "\n"


def write_tum(path: str | os.PathLike[str], traj: Trajectory) -> None:
    """Write a TUM trajectory file atomically."""
    write_text_atomic(Path(path), tum_text(traj))


def parse_tum(text: str, *, source: str = "trajectory") -> Trajectory:
    """Parse TUM text; errors name ``source`` and the line, as evo's do."""
    stamps: list[int] = []
    poses: list[tuple[float, float, float]] = []
    for lineno, line in enumerate(text.splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.replace(",", " ").split()
        if len(parts) != 8:
            raise DataError(
                f"{source}: line {lineno}: TUM trajectory files must have 8 entries per row "
                f"(t x y z qx qy qz qw), got {len(parts)}"
            )
        try:
            t = parse_stamp(parts[0])
            x, y, _z, qx, qy, qz, qw = (float(v) for v in parts[1:])
        except ValueError as err:
            raise DataError(f"{source}: line {lineno}: {err}") from None
        values = (x, y, qx, qy, qz, qw)
        if not all(math.isfinite(v) for v in values):
            raise DataError(f"{source}: line {lineno}: NaN or infinite value")
        if qx * qx + qy * qy + qz * qz + qw * qw < 1e-12:
            raise DataError(f"{source}: line {lineno}: zero quaternion")
        if stamps and t <= stamps[-1]:
            raise DataError(
                f"{source}: line {lineno}: timestamp {parts[0]} is not after the previous one"
            )
        stamps.append(t)
        poses.append((x, y, yaw_from_quaternion(qx, qy, qz, qw)))
    if not stamps:
        raise DataError(f"{source}: no poses found; expected lines of 't x y z qx qy qz qw'")
    return Trajectory(np.array(stamps, dtype=np.int64), np.array(poses))


def read_tum(path: str | os.PathLike[str]) -> Trajectory:
    """Read a TUM trajectory file."""
    return parse_tum(read_text(path, "trajectory"), source=str(path))


# --------------------------------------------------------------------------- CSV


def csv_text(traj: Trajectory) -> str:
    """The trajectory as CSV with covariances (see the module docstring)."""
    lines = [",".join(CSV_HEADER)]
    for i, (t, (x, y, th)) in enumerate(zip(traj.stamps_ns, traj.poses)):
        cov = [""] * 6 if traj.cov is None else [f"{traj.cov[i][a, b]:.12g}" for a, b in _UPPER]
        lines.append(",".join([str(int(t)), f"{x:.9f}", f"{y:.9f}", f"{th:.12f}", *cov]))
    return "\n".join(lines) + "\n"


def write_trajectory_csv(path: str | os.PathLike[str], traj: Trajectory) -> None:
    """Write a trajectory CSV file atomically."""
    write_text_atomic(Path(path), csv_text(traj))


def parse_trajectory_csv(text: str, *, source: str = "trajectory") -> Trajectory:
    """Parse trajectory CSV text; errors name ``source``, the line and the column."""
    reader = csv.reader(text.splitlines())
    header = next(reader, None)
    if header is None or tuple(h.strip() for h in header) != CSV_HEADER:
        raise DataError(f"{source}: line 1: expected the header {','.join(CSV_HEADER)}")
    stamps: list[int] = []
    poses: list[list[float]] = []
    covs: list[Array] = []
    have_cov: bool | None = None
    for lineno, row in enumerate(reader, start=2):
        if not row or all(not c.strip() for c in row):
            continue
        if len(row) != len(CSV_HEADER):
            raise DataError(
                f"{source}: line {lineno}: trajectory CSV files must have {len(CSV_HEADER)} "
                f"entries per row, got {len(row)}"
            )
        cells = [c.strip() for c in row]
        t = csv_int(source, lineno, "stamp_ns", cells[0])
        pose = [
            csv_float(source, lineno, name, cell) for name, cell in zip(CSV_HEADER[1:4], cells[1:4])
        ]
        row_has_cov = any(cells[4:])
        if have_cov is None:
            have_cov = row_has_cov
        elif have_cov != row_has_cov:
            raise DataError(f"{source}: line {lineno}: covariance given on some rows only")
        if row_has_cov:
            c = np.zeros((3, 3))
            for name, cell, (a, b) in zip(CSV_HEADER[4:], cells[4:], _UPPER):
                c[a, b] = c[b, a] = csv_float(source, lineno, name, cell, allow_nan=True)
            if not np.all(np.isfinite(c)):
                raise DataError(f"{source}: line {lineno}: covariance must be finite")
            if np.linalg.eigvalsh(c)[0] <= 0:
                raise DataError(
                    f"{source}: line {lineno}: covariance is not positive definite (a "
                    "variance of 0 or less, or correlations beyond 1)"
                )
            covs.append(c)
        if stamps and t <= stamps[-1]:
            raise DataError(f"{source}: line {lineno}: stamp_ns {t} is not after the previous one")
        stamps.append(t)
        poses.append(pose)
    if not stamps:
        raise DataError(f"{source}: no poses found")
    return Trajectory(
        np.array(stamps, dtype=np.int64), np.array(poses), np.array(covs) if have_cov else None
    )


def read_trajectory_csv(path: str | os.PathLike[str]) -> Trajectory:
    """Read a trajectory CSV file."""
    return parse_trajectory_csv(read_text(path, "trajectory"), source=str(path))


def read_trajectory(path: str | os.PathLike[str]) -> Trajectory:
    """Read a trajectory file: CSV when it starts with the CSV header, otherwise TUM."""
    text = read_text(path, "trajectory")
    if text.lstrip().startswith(CSV_HEADER[0] + ","):
        return parse_trajectory_csv(text, source=str(path))
    return parse_tum(text, source=str(path))
