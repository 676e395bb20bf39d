"""``visiodometry inspect REC``: what a recording holds and what the toolkit would use."""

from __future__ import annotations

import argparse

from visiodometry.app.commands.common import add_recording_arguments, open_from_args


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_recording_arguments(parser)
    parser.add_argument(
        "--strict",
        action="store_true",
        help="exit with status 1 when the recording has problems (a stream that covers "
        "much less of the recording than the others, stamp problems, gaps)",
    )


def run(args: argparse.Namespace) -> int:
    from visiodometry.core.errors import InputError

    with open_from_args(args) as rec:
        summary = rec.summary()
        print(summary.format_text())
    if args.strict and summary.problems:
        raise InputError(
            f"{summary.path}: {len(summary.problems)} problem(s) (--strict), the first: "
            f"{summary.problems[0]}"
        )
    return 0
