"""The dual-camera motion solve: exact recovery, the paper's system, covariance against
Monte Carlo, the rigidity check, invalid cameras and bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest

from visiodometry.core import se2
from visiodometry.core.errors import InputError
from visiodometry.core.rig import Camera, Rig, default_rig
from visiodometry.vision import motion as mo
from visiodometry.vision.shifts import ShiftEstimate


def _random_rig(rng: np.random.Generator, n_cameras: int = 2) -> Rig:
    cams = []
    for i in range(n_cameras):
        cams.append(
            Camera.from_parameters(
                f"cam{i}",
                scale_m_per_px=rng.uniform(5e-5, 2e-4),
                aspect=rng.uniform(0.8, 1.2),
                shear=rng.uniform(-0.05, 0.05),
                yaw_rad=rng.uniform(-math.pi, math.pi),
                mirrored=bool(rng.random() < 0.7),
                origin_m=(0.0, 0.0) if i == 0 else tuple(rng.uniform(-0.5, 0.5, 2)),
            )
        )
    T = np.array([rng.uniform(-0.3, 0.3), rng.uniform(-0.3, 0.3), rng.uniform(-math.pi, math.pi)])
    return Rig(tuple(cams), T, default_rig().wheels)


def _random_motion(rng: np.random.Generator) -> np.ndarray:
    # Up to 2 mm and 1.5 degrees per step, either sign.
    return np.array(
        [rng.uniform(-2e-3, 2e-3), rng.uniform(-2e-3, 2e-3), rng.uniform(-0.026, 0.026)]
    )


def _centre_model_shifts(rig: Rig, vm: np.ndarray) -> np.ndarray:
    R = se2.rot2(float(vm[2]))
    return np.stack(
        [c.metric_to_shift(R.T @ (c.origin_m - vm[:2]) - c.origin_m) for c in rig.cameras]
    )


def test_midpoint_model_recovers_exact_motions_for_random_rigs() -> None:
    rng = np.random.default_rng(0)
    for _ in range(100):
        rig = _random_rig(rng, n_cameras=int(rng.integers(2, 4)))
        vm = _random_motion(rng)
        s = np.stack([c.shift_for_motion(vm) for c in rig.cameras])
        r = mo.solve_vis_motion(rig, s)
        assert r.valid, r.reason
        assert np.allclose(r.motion, vm, atol=1e-13, rtol=0)
        assert abs(r.rigidity_residual_m) < 1e-13


def test_robot_motion_recovered_through_T_robot_vis() -> None:
    rng = np.random.default_rng(1)
    for _ in range(50):
        rig = _random_rig(rng)
        robot = _random_motion(rng)
        vm = rig.robot_to_vis_motion(robot)
        s = np.stack([c.shift_for_motion(vm) for c in rig.cameras])
        got, _ = mo.robot_motion(rig, mo.solve_vis_motion(rig, s))
        assert np.allclose(got, robot, atol=1e-13, rtol=0)


def test_centre_model_and_paper_system_agree_exactly() -> None:
    rng = np.random.default_rng(2)
    for _ in range(100):
        rig = _random_rig(rng)
        vm = _random_motion(rng)
        s = _centre_model_shifts(rig, vm)
        procrustes = mo.solve_vis_motion(rig, s, model="centre").motion
        paper = mo.paper_linear_solve(rig, s)
        assert np.allclose(procrustes, vm, atol=1e-13, rtol=0)
        assert np.allclose(paper, procrustes, atol=1e-13, rtol=0)


def test_centre_model_is_biased_under_rotation_and_midpoint_is_not() -> None:
    # The paper's first-order model is off by about theta * |m| / 2 per camera.
    rig = default_rig()
    vm = np.array([2.5e-3, 0.0, math.radians(1.0)])
    s = np.stack([c.shift_for_motion(vm) for c in rig.cameras])
    assert np.allclose(mo.solve_vis_motion(rig, s).motion, vm, atol=1e-14)
    centre = mo.paper_linear_solve(rig, s)
    assert np.abs(centre[:2] - vm[:2]).max() > 1e-6  # over 0.01 px at 0.1 mm/px


def test_covariance_matches_monte_carlo() -> None:
    rng = np.random.default_rng(3)
    rig = default_rig()
    vm = np.array([1.0e-3, -0.4e-3, 0.01])
    s0 = np.stack([c.shift_for_motion(vm) for c in rig.cameras])
    C = np.array([[[4e-4, 3e-5], [3e-5, 9e-4]], [[2.5e-3, 0.0], [0.0, 4e-4]]])
    n = 20000
    noise = np.einsum("cij,ncj->nci", np.linalg.cholesky(C), rng.normal(size=(n, 2, 2)))
    b = mo.solve_vis_motion_batch(rig, s0[None] + noise, np.broadcast_to(C, (n, 2, 2, 2)))
    xi = se2.logmap(se2.between(vm, b.motion))
    emp = np.cov(xi.T)
    pred = mo.solve_vis_motion(rig, s0, C).cov
    # Sample variances of n = 20000 draws scatter by sqrt(2 / n) = 1%: allow 5%.
    assert np.allclose(np.diag(emp), np.diag(pred), rtol=0.05)
    corr_e = emp / np.sqrt(np.outer(np.diag(emp), np.diag(emp)))
    corr_p = pred / np.sqrt(np.outer(np.diag(pred), np.diag(pred)))
    assert np.allclose(corr_e, corr_p, atol=0.03)  # correlations scatter by 1/sqrt(n)
    # The rigidity residual's predicted spread, likewise.
    assert b.rigidity_residual_m.std() == pytest.approx(b.rigidity_std_m[0], rel=0.05)
    # Robot-frame covariance through the adjoint, against the same samples.
    robot = rig.vis_to_robot_motion(b.motion)
    robot0 = rig.vis_to_robot_motion(vm)
    emp_r = np.cov(se2.logmap(se2.between(robot0, robot)).T)
    _, pred_r = mo.robot_motion(rig, mo.solve_vis_motion(rig, s0, C))
    assert np.allclose(np.diag(emp_r), np.diag(pred_r), rtol=0.05)


def test_rigidity_residual_flags_a_wrong_scale() -> None:
    rig = default_rig()
    # Motion along the baseline (the cameras are 0.48 m apart in y), where a scale error
    # changes the distance between the two points: 2% of 2 mm is 40 um, against a predicted
    # standard deviation of about 1.4 um for 0.01 px shifts.
    vm = np.array([0.0, 2e-3, 0.002])
    s = np.stack([c.shift_for_motion(vm) for c in rig.cameras])
    s[1] *= 1.02  # camera 2's scale 2% off
    r = mo.solve_vis_motion(rig, s, np.broadcast_to(np.eye(2) * 1e-4, (2, 2, 2)))
    assert abs(r.rigidity_residual_m) > 5 * r.rigidity_std_m


def test_points_px_move_the_measured_point() -> None:
    # A shift measured at image offset p is the displacement of the ground point there.
    rng = np.random.default_rng(4)
    rig = _random_rig(rng)
    vm = _random_motion(rng)
    pts = rng.uniform(-8, 8, (2, 2))
    shifted = []
    for cam, p in zip(rig.cameras, pts):
        moved = Camera(
            cam.name,
            cam.width_px,
            cam.height_px,
            cam.pixel_to_ground,
            cam.origin_m + cam.pixel_to_ground @ p,
        )
        shifted.append(moved.shift_for_motion(vm))
    s = np.stack(shifted)
    assert np.allclose(mo.solve_vis_motion(rig, s, points_px=pts).motion, vm, atol=1e-13)
    assert not np.allclose(mo.solve_vis_motion(rig, s).motion, vm, atol=1e-9)


def test_solve_from_estimates() -> None:
    rig = default_rig()
    vm = np.array([1e-3, 2e-4, -0.005])
    ests = [
        ShiftEstimate(c.shift_for_motion(vm), np.eye(2) * 1e-4, True, 100.0) for c in rig.cameras
    ]
    assert np.allclose(mo.solve_from_estimates(rig, ests).motion, vm, atol=1e-14)
    ests[1] = ShiftEstimate(np.full(2, np.nan), np.full((2, 2), np.nan), False, 0.0, "textureless")
    r = mo.solve_from_estimates(rig, ests)
    assert not r.valid and "right" in r.reason
    r = mo.solve_from_estimates(rig, [ests[0], None])
    assert not r.valid
    with pytest.raises(InputError, match="one per camera"):
        mo.solve_from_estimates(rig, ests[:1])


def test_one_invalid_camera_gives_an_invalid_step() -> None:
    rig = default_rig()
    s = np.array([[1.0, 2.0], [1.5, 2.5]])
    r = mo.solve_vis_motion(rig, s, valid=[True, False])
    assert not r.valid and "not observable" in r.reason
    assert np.all(np.isnan(r.motion)) and np.all(np.isnan(r.cov))
    # A NaN shift is an unusable camera, not a crash.
    r = mo.solve_vis_motion(rig, np.array([[np.nan, 0.0], [1.0, 1.0]]))
    assert not r.valid and "left" in r.reason


def test_three_cameras_with_one_invalid_still_solve() -> None:
    rng = np.random.default_rng(5)
    rig = _random_rig(rng, n_cameras=3)
    vm = _random_motion(rng)
    s = np.stack([c.shift_for_motion(vm) for c in rig.cameras])
    s[2] = (np.nan, np.nan)
    r = mo.solve_vis_motion(rig, s)
    assert r.valid and np.allclose(r.motion, vm, atol=1e-13)


def test_batch_matches_single_steps() -> None:
    rng = np.random.default_rng(6)
    rig = default_rig()
    vms = np.array([_random_motion(rng) for _ in range(20)])
    s = np.stack([[c.shift_for_motion(v) for c in rig.cameras] for v in vms])
    s += rng.normal(0, 0.02, s.shape)
    C = np.broadcast_to(np.diag([4e-4, 9e-4]), (20, 2, 2, 2))
    valid = np.ones((20, 2), bool)
    valid[7, 0] = False
    b = mo.solve_vis_motion_batch(rig, s, C, valid=valid)
    for k in range(20):
        one = mo.solve_vis_motion(rig, s[k], C[k], valid=valid[k])
        assert one.valid == b.valid[k]
        assert np.allclose(one.motion, b.motion[k], equal_nan=True)
        assert np.allclose(one.cov, b.cov[k], equal_nan=True)
    m, cov = mo.robot_motion_batch(rig, b)
    assert m.shape == (20, 3) and cov.shape == (20, 3, 3)


def test_integrate_follows_paper_eq5() -> None:
    steps = np.array([[0.1, 0.0, math.pi / 2]] * 4)
    poses = mo.integrate((0.0, 0.0, 0.0), steps)
    assert np.allclose(poses[-1], (0.0, 0.0, 0.0), atol=1e-12)  # a square back to start
    with pytest.raises(InputError, match=r"motions\[1\]"):
        mo.integrate((0, 0, 0), [[0, 0, 0], [np.nan, 0, 0]])


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"shifts_px": np.zeros((3, 2))}, "shape"),
        ({"shifts_px": "x"}, "numbers"),
        ({"shifts_px": np.zeros((2, 2)), "covs_px2": np.zeros((2, 2))}, "covs_px2"),
        ({"shifts_px": np.zeros((2, 2)), "covs_px2": np.zeros((2, 2, 2))}, "positive definite"),
        ({"shifts_px": np.zeros((2, 2)), "points_px": np.full((2, 2), np.nan)}, "points_px"),
        ({"shifts_px": np.zeros((2, 2)), "model": "exact"}, "model"),
        ({"shifts_px": np.zeros((2, 2)), "valid": [True]}, "valid"),
    ],
)
def test_bad_input_raises(kwargs: dict[str, object], match: str) -> None:
    with pytest.raises(InputError, match=match):
        mo.solve_vis_motion(default_rig(), **kwargs)  # type: ignore[arg-type]


def test_paper_solve_rejects_nan() -> None:
    with pytest.raises(InputError, match="NaN"):
        mo.paper_linear_solve(default_rig(), [[np.nan, 0.0], [0.0, 0.0]])


def test_end_to_end_from_rendered_frames() -> None:
    # Two mirrored square-pixel cameras see rendered ground; their tracked shifts, with the
    # points they refer to, give the V-frame motion. A mirrored camera sees the content
    # turn by +theta (u towards v) when V turns by +theta.
    pytest.importorskip("skimage")
    from visiodometry.datasets.simulator import pairs
    from visiodometry.vision.shifts import estimate_shift

    cams = (
        Camera.from_parameters("left", scale_m_per_px=1e-4, origin_m=(0.0, 0.0)),
        Camera.from_parameters("right", scale_m_per_px=1e-4, origin_m=(0.0, -0.48)),
    )
    rig = Rig(cams, np.array([0.05, 0.24, 0.0]), default_rig().wheels)
    # A turn on the spot of 0.5 degree (each camera moves about 21 px) and a forward arc.
    for robot in (np.array([0.0, 0.0, math.radians(0.5)]), np.array([1.2e-3, 0.0, -0.004])):
        vm = rig.robot_to_vis_motion(robot)
        ests = []
        for cam, tex in zip(rig.cameras, ("gravel", "grass")):
            spec = pairs.PairSpec(
                tex, tuple(cam.shift_for_motion(vm)), float(vm[2]), noise_dn=1.0, seed=1
            )
            ests.append(estimate_shift(*pairs.render_pair(spec)))
        r = mo.solve_from_estimates(rig, ests)
        assert r.valid
        # Shift errors of about 0.02 px are 2 um; over the 0.48 m baseline that is 1e-5 rad.
        assert np.abs(r.motion[:2] - vm[:2]).max() < 10e-6
        assert abs(r.motion[2] - vm[2]) < 5e-5
        # and the error is consistent with the reported covariance (3 sigma, per axis)
        assert np.all(np.abs(r.motion - vm) < 3 * np.sqrt(np.diag(r.cov)) + 1e-6)


def test_one_camera_step_is_exact_at_the_true_rotation_and_says_nothing_of_it() -> None:
    # One camera's shift fixes its ground point's motion: at the true rotation the
    # one-camera motion is the true one; at any other it is the member of the family that
    # keeps the camera's equation, and the covariance's information along the family is
    # the 1 / s^2 given, with no coupling to the camera's two directions.
    rng = np.random.default_rng(3)
    s_rad = mo.ONE_CAMERA_ROTATION_STD_RAD
    for _ in range(50):
        rig = _random_rig(rng)
        vm = _random_motion(rng)
        for i, cam in enumerate(rig.cameras):
            shift = cam.shift_for_motion(vm)
            cov = np.diag([0.02, 0.03]) ** 2
            for tau in (vm[2], vm[2] + rng.uniform(-0.01, 0.01)):
                r = mo.solve_one_camera_batch(rig, [i], shift[None], cov[None], [tau])
                assert r.valid.all() and np.isnan(r.rigidity_residual_m).all()
                m, c = r.motion[0], r.cov[0]
                assert m[2] == pytest.approx(tau, abs=1e-15)
                a, b = cam.midpoint_points(shift)
                assert np.allclose(se2.rot2(m[2]) @ b + m[:2], a, atol=1e-15, rtol=0)
                if tau == vm[2]:
                    assert np.allclose(m, vm, atol=1e-15, rtol=0)
                u = np.array([-b[1], b[0]])  # moving along the family: xi = (-u, 1) delta
                along = np.linalg.solve(c, np.array([-u[0], -u[1], 1.0]))
                # (to 1e-4 of 1 / s^2: the covariance's condition number is about 1e11; a
                # wheel step holds about 1e5 rad^-2 on the rotation)
                assert np.allclose(along, [0.0, 0.0, s_rad**-2], atol=1e-4 * s_rad**-2)


def test_one_camera_covariance_matches_monte_carlo() -> None:
    # At a fixed rotation the motion's spread is the camera's alone: the covariance minus
    # its rotation part must match the Monte Carlo spread of the translations (5 %).
    rng = np.random.default_rng(4)
    rig = _random_rig(rng)
    vm = _random_motion(rng)
    shift = rig.cameras[1].shift_for_motion(vm)
    cov = np.array([[0.03**2, 0.0002], [0.0002, 0.02**2]])
    n = 20_000
    noisy = shift + rng.multivariate_normal(np.zeros(2), cov, n)
    r = mo.solve_one_camera_batch(
        rig, np.ones(n), noisy, np.repeat(cov[None], n, 0), np.full(n, vm[2])
    )
    xi = se2.logmap(se2.between(np.repeat(vm[None], n, 0), r.motion))
    emp = np.cov(xi[:, :2].T)
    _, b = rig.cameras[1].midpoint_points(noisy[0])  # the point of sample 0's covariance
    u = np.array([-b[1], b[0]])
    model = r.cov[0, :2, :2] - mo.ONE_CAMERA_ROTATION_STD_RAD**2 * np.outer(u, u)
    for i, j in [(0, 0), (1, 1), (0, 1)]:
        assert abs(emp[i, j] - model[i, j]) < 0.05 * math.sqrt(model[i, i] * model[j, j])
