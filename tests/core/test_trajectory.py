"""The core trajectory type: validation, read-only arrays, and its old import path."""

from __future__ import annotations

import numpy as np
import pytest

from visiodometry.core.errors import InputError
from visiodometry.core.trajectory import Trajectory


def test_trajectory_rejects_malformed_arrays() -> None:
    with pytest.raises(InputError, match="2 stamps but 3 poses"):
        Trajectory(np.array([1, 2]), np.zeros((3, 3)))
    with pytest.raises(InputError, match="NaN or infinite"):
        Trajectory(np.array([1, 2]), np.array([[0.0, 0.0, 0.0], [np.nan, 0.0, 0.0]]))
    with pytest.raises(InputError, match="pose 1 is not after pose 0"):
        Trajectory(np.array([2, 2]), np.zeros((2, 3)))
    with pytest.raises(InputError, match=r"cov must have shape \(2, 3, 3\)"):
        Trajectory(np.array([1, 2]), np.zeros((2, 3)), np.zeros((2, 2, 2)))


def test_trajectory_holds_read_only_arrays() -> None:
    traj = Trajectory(np.array([1, 2, 3]), np.zeros(9), np.zeros((3, 3, 3)))
    assert len(traj) == 3
    assert traj.poses.shape == (3, 3)
    assert traj.stamps_ns.dtype == np.int64
    for a in (traj.stamps_ns, traj.poses, traj.cov):
        assert a is not None and not a.flags.writeable


def test_trajectory_is_still_importable_from_datasets() -> None:
    from visiodometry.datasets import Trajectory as FromPackage
    from visiodometry.datasets.trajectory import Trajectory as FromModule

    assert FromPackage is Trajectory
    assert FromModule is Trajectory
