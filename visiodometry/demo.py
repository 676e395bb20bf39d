"""``visiodometry demo``: placeholder until the shift benchmark lands."""

from __future__ import annotations

import argparse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("-o", "--output", default="visiodometry-demo", help="report folder")


def run(args: argparse.Namespace) -> int:
    from calibration.rig import default_rig

    rig = default_rig()
    print(f"default rig: {len(rig.cameras)} cameras, wheelbase {rig.wheels.wheelbase_m} m")
    return 0
