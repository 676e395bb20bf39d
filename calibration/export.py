"""Calibration results as a rig, and the wheels under ROS diff_drive_controller's names.

:func:`calibrated_rig` puts whatever was calibrated (cameras from the tape, ``T_robot_vis``
from the mounting or the joint calibration, wheels from the joint calibration) into the
nominal rig, with the 1-sigma values in ``Rig.uncertainty`` under dotted names
(``wheels.wheelbase_m``, ``T_robot_vis.x_m``, ``cameras[1].origin_m[0]``, ...) and the
residual statistics in ``Rig.residuals``; ``visiodometry.core.rig.save_rig`` writes it.

ROS's ``diff_drive_controller`` (ROS 1 and ROS 2 alike) describes the wheels by
``wheel_separation``, ``wheel_radius`` and per-wheel multipliers of that radius
(``left_wheel_radius_multiplier``, ``right_wheel_radius_multiplier``; the actual radius is
their product). :func:`ros_diff_drive_parameters` uses the mean radius and the two ratios.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from visiodometry.calibration.joint import JointCalibration
from visiodometry.calibration.mounting import MountingCalibration
from visiodometry.calibration.tape import TapeCalibration
from visiodometry.core.atomic import write_text_atomic
from visiodometry.core.errors import InputError
from visiodometry.core.rig import Rig, Wheels


def calibrated_rig(
    nominal: Rig,
    *,
    tape: TapeCalibration | None = None,
    mounting: MountingCalibration | None = None,
    joint: JointCalibration | None = None,
) -> Rig:
    """``nominal`` with the calibrated values, their 1-sigma and residual statistics.

    The joint calibration's ``T_robot_vis`` takes precedence over the mounting one (it has
    no spot-rotation approximation). Values that were not calibrated keep the nominal value
    and get no uncertainty entry.
    """
    if tape is not None:
        names = [c.name for c in nominal.cameras]
        if [c.name for c in tape.cameras] != names:
            raise InputError(
                f"calibrated rig: the tape calibration's cameras {[c.name for c in tape.cameras]} "
                f"are not the rig's {names}"
            )
    uncertainty: dict[str, float] = {}
    residuals: dict[str, Any] = {}
    cameras = nominal.cameras
    T = nominal.T_robot_vis
    wheels = nominal.wheels
    if tape is not None:
        cameras = tape.cameras
        uncertainty.update(tape.uncertainty)
        residuals["tape"] = tape.residual_stats()
    if mounting is not None:
        T = mounting.T_robot_vis
        uncertainty.update(mounting.uncertainty)
        residuals["mounting"] = {
            "spot_steps": mounting.spot_steps,
            "straight_steps": mounting.straight_steps,
            "dropped_steps": mounting.dropped_steps,
            "spot_rms_mm": mounting.spot_rms_m * 1e3,
            "straight_rms_deg": mounting.straight_rms_rad * 57.29577951308232,
        }
    if joint is not None:
        T = joint.T_robot_vis
        w = joint.wheels
        wheels = Wheels(
            radius_left_m=w.radius_left_m,
            radius_right_m=w.radius_right_m,
            wheelbase_m=w.wheelbase_m,
            ticks_per_rev=nominal.wheels.ticks_per_rev,
            counter_bits=nominal.wheels.counter_bits,
        )
        uncertainty.update(joint.uncertainty)
        stats: dict[str, Any] = dict(joint.residual_stats())
        if joint.scale_rel_sigma == 0:
            stats["note"] = (
                "radii, wheelbase and the position of V scale with the camera scale; "
                "their uncertainty excludes the scale's"
            )
        residuals["joint"] = stats
    return nominal.with_values(
        cameras=cameras, T_robot_vis=T, wheels=wheels, uncertainty=uncertainty, residuals=residuals
    )


#: First line of :func:`dump_ros_diff_drive`'s files (how an earlier one is recognised).
ROS_DIFF_DRIVE_HEADER = "# wheel geometry from visiodometry's joint calibration (metres)\n"


def ros_diff_drive_parameters(wheels: Wheels) -> dict[str, float]:
    """The wheels as ROS ``diff_drive_controller`` parameters.

    ``wheel_radius`` is the mean radius; the multipliers make each wheel's radius exact;
    ``wheel_separation_multiplier`` is 1 (the separation is given exactly).
    """
    mean = 0.5 * (wheels.radius_left_m + wheels.radius_right_m)
    return {
        "wheel_separation": float(wheels.wheelbase_m),
        "wheel_radius": float(mean),
        "left_wheel_radius_multiplier": float(wheels.radius_left_m / mean),
        "right_wheel_radius_multiplier": float(wheels.radius_right_m / mean),
        "wheel_separation_multiplier": 1.0,
    }


def dump_ros_diff_drive(
    wheels: Wheels, *, controller: str = "diff_drive_controller", ros2: bool = True
) -> str:
    """A parameter YAML file for the controller named ``controller``.

    ROS 2 nests the values under ``ros__parameters``; ROS 1 puts them under the controller's
    name directly.
    """
    import yaml

    params: Mapping[str, Any] = ros_diff_drive_parameters(wheels)
    body = {controller: {"ros__parameters": dict(params)} if ros2 else dict(params)}
    return ROS_DIFF_DRIVE_HEADER + yaml.safe_dump(body, sort_keys=False)


def save_ros_diff_drive(
    wheels: Wheels,
    path: str | os.PathLike[str],
    *,
    controller: str = "diff_drive_controller",
    ros2: bool = True,
) -> None:
    """Write :func:`dump_ros_diff_drive` to ``path`` atomically."""
    write_text_atomic(Path(path), dump_ros_diff_drive(wheels, controller=controller, ros2=ros2))
