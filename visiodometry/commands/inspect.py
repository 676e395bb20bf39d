"""``visiodometry inspect REC``: what a recording holds and what the toolkit would use."""

from __future__ import annotations

import argparse

from visiodometry.commands.common import add_recording_arguments, open_from_args


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_recording_arguments(parser)


def run(args: argparse.Namespace) -> int:
    with open_from_args(args) as rec:
        print(rec.summary().format_text())
    return 0
