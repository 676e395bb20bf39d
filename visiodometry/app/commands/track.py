"""``visiodometry track``: see :mod:`visiodometry.app.commands.process`."""

from __future__ import annotations

import argparse

from visiodometry.app.commands.process import add_process_arguments, run_process


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_process_arguments(parser, "track")


def run(args: argparse.Namespace) -> int:
    return run_process(args, "track")
