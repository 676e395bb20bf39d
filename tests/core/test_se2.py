"""SE(2) helpers checked against gtsam.Pose2 and by the group laws."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from visiodometry.core import se2

RNG = np.random.default_rng(7)


def random_poses(n: int, scale: float = 2.0) -> np.ndarray:
    p = RNG.normal(size=(n, 3)) * scale
    p[:, 2] = RNG.uniform(-np.pi, np.pi, n)
    return p


def test_expmap_logmap_match_gtsam() -> None:
    for xi in random_poses(50, 1.0):
        ours = se2.expmap(xi)
        theirs = gtsam.Pose2.Expmap(xi)
        np.testing.assert_allclose(ours, [theirs.x(), theirs.y(), theirs.theta()], atol=1e-12)
        np.testing.assert_allclose(se2.logmap(ours), gtsam.Pose2.Logmap(theirs), atol=1e-10)


@pytest.mark.parametrize("w", [0.0, 1e-9, 1e-5, 1e-4, 2e-4, 0.3])
def test_exp_log_roundtrip_near_zero_rotation(w: float) -> None:
    xi = np.array([0.3, -0.1, w])
    np.testing.assert_allclose(se2.logmap(se2.expmap(xi)), xi, atol=1e-14)
    g = gtsam.Pose2.Expmap(xi)
    np.testing.assert_allclose(se2.expmap(xi), [g.x(), g.y(), g.theta()], atol=1e-14)


def test_compose_between_inverse_match_gtsam() -> None:
    a, b = random_poses(30), random_poses(30)
    for pa, pb, c, d in zip(a, b, se2.compose(a, b), se2.between(a, b)):
        ga, gb = gtsam.Pose2(*pa), gtsam.Pose2(*pb)
        gc, gd = ga.compose(gb), ga.between(gb)
        np.testing.assert_allclose(c, [gc.x(), gc.y(), gc.theta()], atol=1e-12)
        np.testing.assert_allclose(d, [gd.x(), gd.y(), gd.theta()], atol=1e-12)
    np.testing.assert_allclose(se2.compose(a, se2.inverse(a)), np.zeros_like(a), atol=1e-12)


def test_adjoint_matches_gtsam_and_conjugation() -> None:
    T = np.array([0.05, 0.24, 0.3])
    np.testing.assert_allclose(se2.adjoint(T), gtsam.Pose2(*T).AdjointMap(), atol=1e-15)
    # Ad_T log(M) = log(T M T^-1)
    xi = np.array([0.01, 0.002, 0.03])
    lhs = se2.adjoint(T) @ xi
    rhs = se2.logmap(se2.conjugate(T, se2.expmap(xi)))
    np.testing.assert_allclose(lhs, rhs, atol=1e-14)


def test_adjoint_is_vectorised() -> None:
    poses = random_poses(50, 0.5)
    stacked = se2.adjoint(poses)
    assert stacked.shape == (50, 3, 3)
    for T, A in zip(poses, stacked):
        np.testing.assert_allclose(A, gtsam.Pose2(*T).AdjointMap(), atol=1e-15)


def test_accumulate_equals_sequential_compose() -> None:
    steps = random_poses(200, 0.05)
    out = se2.accumulate([1.0, 2.0, 0.5], steps)
    p = np.array([1.0, 2.0, 0.5])
    for k, s in enumerate(steps):
        p = se2.compose(p, s)
        np.testing.assert_allclose(out[k + 1], p, atol=1e-10)


def test_cumulative_is_batched_accumulate() -> None:
    steps = random_poses(4 * 30, 0.05).reshape(4, 30, 3)
    got = se2.cumulative(steps)
    assert got.shape == (4, 30, 3)
    for batch, out in zip(steps, got):
        np.testing.assert_allclose(out, se2.accumulate([0.0, 0.0, 0.0], batch)[1:], atol=1e-12)


def test_wrap_angle_range() -> None:
    a = se2.wrap_angle(np.linspace(-20, 20, 1001))
    assert np.all(a >= -np.pi) and np.all(a < np.pi)
    np.testing.assert_allclose(np.cos(a), np.cos(np.linspace(-20, 20, 1001)), atol=1e-12)
