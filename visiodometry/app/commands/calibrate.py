"""``visiodometry calibrate tape|joint``: the rig from tape images and a calibration drive.

``calibrate tape MARKS_OR_IMAGES -o camera.yaml`` calibrates the cameras (paper §3.1 as one
least-squares problem): per-camera scale, pixel aspect, the second camera's pose in V.
``calibrate joint REC --rig camera.yaml -o rig.yaml`` then calibrates the wheel radii,
wheelbase and ``T_robot_vis`` from any drive with turns and straights (spot rotations both
ways and straight drives are best), keeping the cameras; it also writes the wheel values
for ROS's diff_drive_controller beside the rig.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path
from typing import Any

from visiodometry.app.commands.common import (
    add_overwrite_argument,
    add_quiet_argument,
    add_recording_arguments,
    load_rig_option,
    open_from_args,
    rig_for,
    run_inputs,
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="what", metavar="WHAT", required=True)
    tape = sub.add_parser(
        "tape",
        help="cameras from tape-measure marks or images (paper 3.1)",
        description="Calibrate the cameras from a tape measure laid across both views at "
        "several placements and angles: from a marks CSV (placement,camera,u_px,v_px,"
        "reading_m) or a recording of tape images with their tape notes.",
        epilog="example:\n  visiodometry calibrate tape tape_images -o camera.yaml",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    tape.add_argument("source", metavar="MARKS_OR_IMAGES", help="marks CSV or tape recording")
    tape.add_argument(
        "--rig", metavar="FILE", help="nominal rig (default: the recording's, else built-in)"
    )
    tape.add_argument("-o", "--output", required=True, metavar="YAML", help="calibrated rig")
    add_overwrite_argument(tape)
    tape.add_argument(
        "--fixed-aspect",
        action="store_true",
        help="keep the nominal pixel aspect instead of estimating it",
    )
    joint = sub.add_parser(
        "joint",
        help="wheel radii, wheelbase and camera mounting from a drive",
        description="Joint kinematic-extrinsic calibration from a drive: wheel radii, "
        "wheelbase and T_robot_vis, keeping the (tape-calibrated) cameras of --rig.",
        epilog="example:\n  visiodometry calibrate joint calib_drive --rig camera.yaml -o rig.yaml",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_recording_arguments(joint)
    joint.add_argument("--rig", required=True, metavar="FILE", help="tape-calibrated rig")
    joint.add_argument("-o", "--output", required=True, metavar="YAML", help="calibrated rig")
    joint.add_argument(
        "--ros-params",
        metavar="YAML",
        help="diff_drive_controller parameters (default: <output stem>.diff_drive.yaml)",
    )
    add_overwrite_argument(joint, "--output and --ros-params")
    add_quiet_argument(joint)


def run(args: argparse.Namespace) -> int:
    if args.what == "tape":
        return _tape(args)
    return _joint(args)


def _tape(args: argparse.Namespace) -> int:
    from visiodometry.app.calibrate import calibrate_tape_source
    from visiodometry.app.output_kinds import RIG_FILE
    from visiodometry.core.atomic import claim_output
    from visiodometry.core.errors import ConfigError
    from visiodometry.core.rig import default_rig, dump_rig

    source = Path(args.source)
    if not source.exists():
        raise ConfigError(f"{source}: marks file or tape recording not found")
    with claim_output(
        args.output, RIG_FILE, overwrite=args.overwrite, inputs=run_inputs(args)
    ) as out:
        nominal = load_rig_option(args.rig)
        if nominal is None and source.suffix.lower() != ".csv":
            from visiodometry.datasets import open_recording

            with open_recording(source) as rec:
                nominal = rec.rig
        nominal = nominal or default_rig()
        res = calibrate_tape_source(source, nominal, estimate_aspect=not args.fixed_aspect)
        out.staging.write_text(dump_rig(res.rig), encoding="utf-8")
    stats = res.calibration.residual_stats()
    print(
        f"tape: {stats['marks']} marks ({res.marks_source}) in {stats['placements']} "
        f"placements, {stats['outliers']} outliers, residual RMS {stats['rms_px']:.3f} px "
        f"({stats['rms_mm'] * 1e3:.1f} um)"
    )
    for i, cam in enumerate(res.rig.cameras):
        p = cam.parameters()
        sd = res.calibration.uncertainty
        scale_sd = sd.get(f"cameras[{i}].scale_m_per_px", math.nan)
        print(
            f"  {cam.name}: {p['scale_m_per_px'] * 1e6:.4f} +- {scale_sd * 1e6:.4f} um/px, "
            f"aspect {p['aspect']:.5f}, yaw {math.degrees(float(p['yaw_rad'])):.4f} deg, "
            f"origin ({cam.origin_m[0] * 1e3:.3f}, {cam.origin_m[1] * 1e3:.3f}) mm"
        )
    _say(res.notes + res.warnings)
    print(f"wrote {args.output}")
    return 0


def _joint(args: argparse.Namespace) -> int:
    import os

    from visiodometry.app.calibrate import calibrate_joint_recording
    from visiodometry.app.output_kinds import DIFF_DRIVE_FILE, RIG_FILE
    from visiodometry.calibration.export import dump_ros_diff_drive
    from visiodometry.core.atomic import claim_output
    from visiodometry.core.errors import OutputError
    from visiodometry.core.rig import dump_rig

    ros = args.ros_params or str(Path(args.output).with_suffix("")) + ".diff_drive.yaml"
    if os.path.realpath(ros) == os.path.realpath(args.output):
        raise OutputError(f"{ros}: --ros-params and --output name the same file; choose another")
    inputs = run_inputs(args)
    with (
        claim_output(args.output, RIG_FILE, overwrite=args.overwrite, inputs=inputs) as out,
        claim_output(
            ros, DIFF_DRIVE_FILE, overwrite=args.overwrite, inputs=inputs, option="ros_params"
        ) as ros_out,
    ):
        rig = load_rig_option(args.rig)
        with open_from_args(args, rig=rig) as rec:
            rig = rig_for(rec, rig)
            res = calibrate_joint_recording(rec, rig, progress=not args.quiet)
        out.staging.write_text(dump_rig(res.rig), encoding="utf-8")
        ros_out.staging.write_text(dump_ros_diff_drive(res.rig.wheels), encoding="utf-8")
    w, T, unc = res.rig.wheels, res.rig.T_robot_vis, res.joint.uncertainty
    print(f"joint: {res.valid_steps} of {res.steps} steps used")
    print(
        f"  wheel radii  {w.radius_left_m * 1e3:.4f} +- {unc['wheels.radius_left_m'] * 1e3:.4f}"
        f" / {w.radius_right_m * 1e3:.4f} +- {unc['wheels.radius_right_m'] * 1e3:.4f} mm"
    )
    print(f"  wheelbase    {w.wheelbase_m * 1e3:.4f} +- {unc['wheels.wheelbase_m'] * 1e3:.4f} mm")
    print(f"  T_robot_vis  ({T[0] * 1e3:.3f}, {T[1] * 1e3:.3f}) mm, {math.degrees(T[2]):.4f} deg")
    if res.mounting is not None:
        m = res.mounting.T_robot_vis
        print(
            f"  paper 3.2    ({m[0] * 1e3:.3f}, {m[1] * 1e3:.3f}) mm, {math.degrees(m[2]):.4f} deg "
            f"(spot rotations and straight drives, cross-check)"
        )
    _say(res.warnings)
    print(f"wrote {args.output} and {ros}")
    return 0


def _say(lines: Any) -> None:
    for line in lines:
        print(f"  note: {line}", file=sys.stderr)
