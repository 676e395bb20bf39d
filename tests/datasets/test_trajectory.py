"""Trajectory files: TUM as evo reads it (exact 9-decimal stamps, z = 0) and CSV with a
3x3 covariance per pose; round trips and bad input."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from visiodometry.core.errors import InputError
from visiodometry.datasets import (
    DataError,
    Trajectory,
    read_trajectory,
    read_trajectory_csv,
    read_tum,
)
from visiodometry.datasets.trajectory import parse_tum, write_trajectory_csv, write_tum


def make(n: int = 50, seed: int = 0, cov: bool = True) -> Trajectory:
    rng = np.random.default_rng(seed)
    stamps = 1_700_000_000_123_456_789 + np.cumsum(rng.integers(1, 50_000_000, n))
    poses = np.stack(
        [rng.normal(0, 3, n), rng.normal(0, 3, n), rng.uniform(-np.pi, np.pi, n)], axis=1
    )
    c = None
    if cov:
        a = rng.normal(0, 1e-3, (n, 3, 3))
        c = a @ a.transpose(0, 2, 1)
    return Trajectory(stamps, poses, c)


def test_tum_round_trip_keeps_stamps_exactly(tmp_path: Path) -> None:
    traj = make()
    path = tmp_path / "t.tum"
    write_tum(path, traj)
    rows = [ln for ln in path.read_text().splitlines() if not ln.startswith("#")]
    assert all(len(r.split(" ")) == 8 for r in rows)
    first = rows[0].split(" ")
    assert len(first[0].split(".")[1]) == 9  # 9 decimals
    assert first[3] == "0.000000000"  # z
    back = read_tum(path)
    np.testing.assert_array_equal(back.stamps_ns, traj.stamps_ns)
    np.testing.assert_allclose(back.poses[:, :2], traj.poses[:, :2], atol=1e-9)
    dth = np.angle(np.exp(1j * (back.poses[:, 2] - traj.poses[:, 2])))
    np.testing.assert_allclose(dth, 0.0, atol=1e-11)
    # evo reads TUM files with numpy.loadtxt: the same numbers come out
    table = np.loadtxt(path)
    assert table.shape == (50, 8)
    np.testing.assert_allclose(np.linalg.norm(table[:, 4:], axis=1), 1.0, atol=1e-11)


def test_tum_takes_heading_from_a_3d_orientation() -> None:
    # a pose yawed by 0.5 rad and pitched by 0.01 rad: heading 0.5 (approximately)
    from scipy.spatial.transform import Rotation

    q = Rotation.from_euler("ZYX", [0.5, 0.01, 0.0]).as_quat()
    text = f"1.5 1 2 3 {q[0]} {q[1]} {q[2]} {q[3]}\n"
    traj = parse_tum(text)
    assert traj.stamps_ns[0] == 1_500_000_000
    assert traj.poses[0, 2] == pytest.approx(0.5, abs=1e-9)


def test_csv_round_trip_with_covariance(tmp_path: Path) -> None:
    traj = make()
    path = tmp_path / "t.csv"
    write_trajectory_csv(path, traj)
    header = path.read_text().splitlines()[0]
    assert (
        header
        == "stamp_ns,x_m,y_m,theta_rad,cov_xx,cov_xy,cov_xtheta,cov_yy,cov_ytheta,cov_thetatheta"
    )
    back = read_trajectory_csv(path)
    np.testing.assert_array_equal(back.stamps_ns, traj.stamps_ns)
    np.testing.assert_allclose(back.poses, traj.poses, atol=1e-9)
    assert back.cov is not None and traj.cov is not None
    np.testing.assert_allclose(back.cov, traj.cov, rtol=1e-10, atol=1e-20)
    np.testing.assert_allclose(back.cov, back.cov.transpose(0, 2, 1))
    assert read_trajectory(path).cov is not None  # detected by its header


def test_csv_without_covariance(tmp_path: Path) -> None:
    traj = make(cov=False)
    path = tmp_path / "t.csv"
    write_trajectory_csv(path, traj)
    assert read_trajectory_csv(path).cov is None


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("1 2 3 4 5 6 7\n", "line 1: TUM trajectory files must have 8 entries per row"),
        ("# c\n1 2 3 4 0 0 0 1\nx 2 3 4 0 0 0 1\n", "line 3: not a number"),
        ("1 2 3 4 0 0 0 0\n", "zero quaternion"),
        ("1 nan 3 4 0 0 0 1\n", "NaN or infinite"),
        ("2 0 0 0 0 0 0 1\n1 0 0 0 0 0 0 1\n", "line 2: timestamp 1 is not after"),
        ("# only comments\n", "no poses found"),
    ],
)
def test_tum_bad_input(text: str, match: str) -> None:
    with pytest.raises(DataError, match=match):
        parse_tum(text, source="t.txt")


def test_csv_bad_input(tmp_path: Path) -> None:
    p = tmp_path / "t.csv"
    p.write_text("stamp,x\n")
    with pytest.raises(DataError, match="line 1: expected the header"):
        read_trajectory_csv(p)
    good = "stamp_ns,x_m,y_m,theta_rad,cov_xx,cov_xy,cov_xtheta,cov_yy,cov_ytheta,cov_thetatheta\n"
    p.write_text(good + "1,0,0,0,1,0,0,1,0,1\n2,0,0,0,,,,,,\n")
    with pytest.raises(DataError, match="line 3: covariance given on some rows only"):
        read_trajectory_csv(p)
    p.write_text(good + "1.5,0,0,0,,,,,,\n")
    with pytest.raises(DataError, match="line 2: stamp_ns must be an integer"):
        read_trajectory_csv(p)
    with pytest.raises(DataError, match="trajectory file not found"):
        read_tum(tmp_path / "missing.txt")


def test_trajectory_validates_arrays() -> None:
    with pytest.raises(InputError, match="stamps must increase"):
        Trajectory(np.array([2, 1]), np.zeros((2, 3)))
    with pytest.raises(InputError, match="cov must have shape"):
        Trajectory(np.array([1, 2]), np.zeros((2, 3)), np.zeros((2, 2, 2)))
