"""The calibrated rig (YAML with uncertainties) and the ROS diff_drive_controller export."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest
import yaml

from tests.calibration.synthetic_tape import synthetic_tape, tape_lines
from visiodometry.calibration.export import (
    calibrated_rig,
    dump_ros_diff_drive,
    ros_diff_drive_parameters,
    save_ros_diff_drive,
)
from visiodometry.calibration.joint import calibrate_joint
from visiodometry.calibration.mounting import calibrate_mounting
from visiodometry.calibration.tape import calibrate_tape
from visiodometry.core.errors import CalibrationWarning, InputError
from visiodometry.core.rig import Wheels, default_rig, load_rig, save_rig
from visiodometry.datasets.simulator.calibration_drive import calibration_drive, perturbed_rig

NOMINAL = default_rig()


def test_calibrated_rig_round_trips_with_uncertainties(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    truth = perturbed_rig(NOMINAL, rng)
    tape = synthetic_tape(truth.cameras, tape_lines(truth.cameras, rng), rng)
    drive = calibration_drive(truth, nominal=NOMINAL, seed=0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", CalibrationWarning)
        t = calibrate_tape(tape.marks, NOMINAL.cameras)
        m = calibrate_mounting(drive.dphi_left_rad, drive.dphi_right_rad, drive.vis_motion)
        j = calibrate_joint(
            drive.dphi_left_rad,
            drive.dphi_right_rad,
            drive.vis_motion,
            vis_covariance=drive.vis_covariance,
            wheel_sigma_rad=drive.wheel_sigma_rad,
        )
    rig = calibrated_rig(NOMINAL, tape=t, mounting=m, joint=j)
    # the joint result wins over the mounting one; encoders stay as configured
    np.testing.assert_allclose(rig.T_robot_vis, j.T_robot_vis)
    assert rig.wheels.wheelbase_m == j.wheels.wheelbase_m
    assert rig.wheels.ticks_per_rev == NOMINAL.wheels.ticks_per_rev
    for key in (
        "wheels.wheelbase_m",
        "T_robot_vis.x_m",
        "cameras[1].origin_m[0]",
        "cameras[0].scale_m_per_px",
    ):
        assert rig.uncertainty[key] > 0, key
    assert rig.uncertainty["T_robot_vis.x_m"] == j.uncertainty["T_robot_vis.x_m"]
    path = tmp_path / "rig.yaml"
    save_rig(rig, path)
    back = load_rig(path)
    assert back.uncertainty == pytest.approx(rig.uncertainty)
    assert back.residuals["tape"]["marks"] == len(tape.marks)
    assert back.residuals["joint"]["outliers"] == j.residual_stats()["outliers"]
    np.testing.assert_allclose(back.cameras[1].pixel_to_ground, t.cameras[1].pixel_to_ground)
    assert back.wheels.radius_left_m == pytest.approx(j.wheels.radius_left_m, rel=1e-12)


def test_uncalibrated_parts_keep_nominal_values() -> None:
    rig = calibrated_rig(NOMINAL)
    assert rig.uncertainty == {} and rig.wheels == NOMINAL.wheels
    np.testing.assert_array_equal(rig.T_robot_vis, NOMINAL.T_robot_vis)


def test_tape_cameras_must_be_the_rigs() -> None:
    rng = np.random.default_rng(1)
    tape = synthetic_tape(NOMINAL.cameras, tape_lines(NOMINAL.cameras, rng), rng)
    t = calibrate_tape(tape.marks, NOMINAL.cameras)
    other = NOMINAL.with_values(cameras=(NOMINAL.cameras[0],))
    with pytest.raises(InputError, match=r"tape calibration's cameras \['left', 'right'\]"):
        calibrated_rig(other, tape=t)


def test_ros_parameters_reproduce_each_radius() -> None:
    w = Wheels(radius_left_m=0.0970, radius_right_m=0.0980, wheelbase_m=0.331, ticks_per_rev=500)
    p = ros_diff_drive_parameters(w)
    assert p["wheel_separation"] == 0.331
    assert p["wheel_radius"] * p["left_wheel_radius_multiplier"] == pytest.approx(0.0970, rel=1e-15)
    assert p["wheel_radius"] * p["right_wheel_radius_multiplier"] == pytest.approx(
        0.0980, rel=1e-15
    )
    assert p["wheel_separation_multiplier"] == 1.0


def test_ros_yaml_for_ros1_and_ros2(tmp_path: Path) -> None:
    w = Wheels(radius_left_m=0.0970, radius_right_m=0.0980, wheelbase_m=0.331, ticks_per_rev=500)
    ros2 = yaml.safe_load(dump_ros_diff_drive(w))
    assert ros2["diff_drive_controller"]["ros__parameters"]["wheel_separation"] == 0.331
    ros1 = yaml.safe_load(dump_ros_diff_drive(w, controller="base_controller", ros2=False))
    assert ros1["base_controller"]["wheel_radius"] == pytest.approx(0.0975)
    out = tmp_path / "controller.yaml"
    save_ros_diff_drive(w, out)
    assert yaml.safe_load(out.read_text())["diff_drive_controller"]["ros__parameters"] == (
        ros_diff_drive_parameters(w)
    )
