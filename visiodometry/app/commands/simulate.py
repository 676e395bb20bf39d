"""``visiodometry simulate OUT --preset NAME``: a recording with exact ground truth."""

from __future__ import annotations

import argparse

from visiodometry.core.options import ImageFormat, StorageFormat, choices


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from visiodometry.datasets.simulator.presets import PRESETS

    parser.add_argument("output", metavar="OUT", help="recording to write (.bag for bag1)")
    parser.add_argument("--preset", default="paper-run1", choices=list(PRESETS), help="scenario")
    parser.add_argument("--format", default="mcap", choices=choices(StorageFormat), help="storage")
    parser.add_argument("--seed", type=int, default=0, help="ground, noise and events")
    parser.add_argument(
        "--image-format", default="raw", choices=choices(ImageFormat), help="image encoding"
    )
    parser.add_argument(
        "--overwrite",
        action="store_true",
        help="replace what is at OUT: an earlier simulated recording, or (of the same type, "
        "file or folder) anything else but the working directory or a folder holding it",
    )
    parser.add_argument("-q", "--quiet", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    from visiodometry.datasets.simulator.run import simulate

    res = simulate(
        args.output,
        args.preset,
        format=args.format,
        seed=args.seed,
        image_format=args.image_format,
        overwrite=args.overwrite,
        quiet=args.quiet,
    )
    print(
        f"wrote {res.path}: {res.preset}, {res.frames_per_camera} frames per camera, "
        f"{res.duration_s:.1f} s simulated in {res.wall_s:.1f} s "
        f"({res.realtime_factor:.1f}x realtime), {res.size_bytes / 1e6:.0f} MB"
    )
    return 0
