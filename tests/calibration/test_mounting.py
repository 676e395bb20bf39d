"""Manoeuvre detection from wheel increments and ``T_robot_vis`` from them (paper §3.2).

Truth: the simulator's calibration drives
(``visiodometry.datasets.simulator.calibration_drive``: 0.03 px shift noise, 500-tick
encoders). The robot origin in V comes from about 800 spot-rotation steps of about 1 degree:
1-sigma near 0.06 mm; the heading from about 350 straight steps: near 0.001 degrees. With equal
wheel radii the commanded spot rotation turns exactly about the kinematic origin; with radii
differing by ``d`` its centre sits ``b d / 4`` to the side, which the test checks too. The
robot's speed ripple (2 % by default) moves the centre the same way at random, by about 0.2 mm
over these drives; the accuracy tests drive without ripple to testthe method alone.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import replace

import numpy as np
import pytest

from visiodometry.calibration.manoeuvres import classify_intervals, find_manoeuvres
from visiodometry.calibration.mounting import calibrate_mounting
from visiodometry.core.errors import CalibrationError, CalibrationWarning, InputError
from visiodometry.core.rig import Rig, default_rig
from visiodometry.datasets.simulator.calibration_drive import calibration_drive, perturbed_rig

NOMINAL = default_rig()


def _truth(seed: int, *, equal_radii: bool) -> Rig:
    truth = perturbed_rig(NOMINAL, np.random.default_rng(seed))
    if equal_radii:
        r = truth.wheels.radius_left_m
        truth = truth.with_values(wheels=replace(truth.wheels, radius_right_m=r))
    return truth


def test_manoeuvres_match_the_driven_plan() -> None:
    drive = calibration_drive(_truth(0, equal_radii=False), nominal=NOMINAL, seed=0)
    found = find_manoeuvres(drive.dphi_left_rad, drive.dphi_right_rad)
    planned = [(k, a, b) for k, a, b in drive.segments if k in ("spot", "straight")]
    for kind, a, b in planned:
        inside = [m for m in found if m.kind == kind and a <= m.start and m.stop <= b]
        covered = sum(len(m) for m in inside)
        # the window of 5 intervals trims the ramps at both ends; the rest is found
        assert covered > 0.85 * (b - a), (kind, a, b, covered)
    for m in found:
        assert any(k == m.kind and a <= m.start and m.stop <= b for k, a, b in planned), m
    spots = [m for m in found if m.kind == "spot"]
    assert {m.direction for m in spots} == {1, -1}
    labels = classify_intervals(drive.dphi_left_rad, drive.dphi_right_rad)
    arcs = [(a, b) for k, a, b in drive.segments if k == "arc"]
    a, b = arcs[0]
    assert np.mean(labels[a:b] == "curve") > 0.9
    pause = next((a, b) for k, a, b in drive.segments if k == "pause")
    assert np.all(labels[pause[0] : pause[1]] == "still")


@pytest.mark.parametrize("seed", [1, 2])
def test_recovers_mounting_with_equal_radii(seed: int) -> None:
    truth = _truth(seed, equal_radii=True)
    drive = calibration_drive(truth, nominal=NOMINAL, seed=seed, speed_ripple=0.0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", CalibrationWarning)
        res = calibrate_mounting(drive.dphi_left_rad, drive.dphi_right_rad, drive.vis_motion)
    err = res.T_robot_vis - truth.T_robot_vis
    sd = np.sqrt(np.diag(res.covariance))
    assert np.hypot(err[0], err[1]) < 3e-4  # 0.3 mm
    assert abs(err[2]) < math.radians(0.01)
    assert np.all(np.abs(err) < 5 * sd), err / sd
    assert set(res.uncertainty) == {"T_robot_vis.x_m", "T_robot_vis.y_m", "T_robot_vis.yaw_rad"}
    np.testing.assert_allclose(
        res.origin_in_vis,
        -(np.linalg.inv(_rot(truth.T_robot_vis[2])) @ truth.T_robot_vis[:2]),
        atol=3e-4,
    )


def _rot(a: float) -> np.ndarray:
    return np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])


def test_unequal_radii_move_the_spot_rotation_centre_as_predicted() -> None:
    truth = _truth(3, equal_radii=True)
    w = truth.wheels
    d = 0.02  # right wheel 2 % larger
    truth = truth.with_values(wheels=replace(w, radius_right_m=w.radius_left_m * (1 + d)))
    drive = calibration_drive(truth, nominal=NOMINAL, seed=3, speed_ripple=0.0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", CalibrationWarning)
        res = calibrate_mounting(drive.dphi_left_rad, drive.dphi_right_rad, drive.vis_motion)
    # the centre of rotation lies b (r_R - r_L) / (2 (r_R + r_L)) to the left of the origin:
    # seen from the robot, V's position appears shifted by that much to the right
    shift = w.wheelbase_m * d / (2 * (2 + d))
    err_robot = res.T_robot_vis[:2] - truth.T_robot_vis[:2]
    assert err_robot[1] == pytest.approx(-shift, abs=2e-4)
    assert abs(err_robot[0]) < 2e-4


def test_no_spot_rotation_is_named() -> None:
    drive = calibration_drive(
        _truth(4, equal_radii=True),
        nominal=NOMINAL,
        seed=4,
        plan=(("straight", 1.0), ("pause", 0.5), ("arc", (0.5, math.pi / 2))),
    )
    with pytest.raises(CalibrationError, match="needs spot rotations"):
        calibrate_mounting(drive.dphi_left_rad, drive.dphi_right_rad, drive.vis_motion)


def test_no_straight_drive_is_named() -> None:
    drive = calibration_drive(
        _truth(5, equal_radii=True),
        nominal=NOMINAL,
        seed=5,
        plan=(("spot", math.pi), ("pause", 0.5), ("spot", -math.pi)),
    )
    with pytest.raises(CalibrationError, match="needs straight drives"):
        calibrate_mounting(drive.dphi_left_rad, drive.dphi_right_rad, drive.vis_motion)


def test_nan_motions_are_skipped_and_bad_shapes_refused() -> None:
    drive = calibration_drive(_truth(6, equal_radii=True), nominal=NOMINAL, seed=6)
    vis = drive.vis_motion.copy()
    vis[100] = np.nan
    with pytest.warns(CalibrationWarning) as caught:
        res = calibrate_mounting(drive.dphi_left_rad, drive.dphi_right_rad, vis)
    assert "skipped 1 intervals with NaN" in str(caught[0].message)
    assert list(res.warnings) == [str(w.message) for w in caught]
    with pytest.raises(InputError, match=r"vis_motion: expected shape \(n, 3\)"):
        calibrate_mounting(drive.dphi_left_rad, drive.dphi_right_rad, vis[:, :2])
    with pytest.raises(InputError, match="dphi_left_rad: NaN or infinite value at index 3"):
        left = drive.dphi_left_rad.copy()
        left[3] = np.inf
        calibrate_mounting(left, drive.dphi_right_rad, drive.vis_motion)
    with pytest.raises(InputError, match="tolerance: expected a number in"):
        classify_intervals(drive.dphi_left_rad, drive.dphi_right_rad, tolerance=2.0)
