"""The ``visiodometry`` command line.

One subcommand per verb. A verb's module is imported only when that verb is used, so
``visiodometry --help`` starts instantly. Each verb module provides
``add_arguments(parser)`` and ``run(args) -> int``.

Expected problems (a missing file, a bad topic, an invalid field, an output path that may
not be written) are :class:`visiodometry.core.errors.VisiodometryError`: they print one line and
exit with status 1. Anything else is a bug and keeps its traceback.

While a verb runs, messages name options by the flags the user types
(``--camera-topics``, not the library's ``camera_topics``): :func:`option_flags` maps each
option's parameter name to its flag, installed with
:func:`visiodometry.core.errors.naming_options`; markers and locks of its outputs name the
command line as typed (:func:`visiodometry.core.atomic.running_command`).

Ctrl-C (SIGINT) and SIGTERM end a command cleanly: the run stops, its tracker processes
end, its outputs stay as they were (the new ones were only staged) and its temporaries
are removed; one line says so and the status is 130 (Ctrl-C) or 143 (SIGTERM): 128 plus
the signal's number, what a shell reports for a command that signal ended, so scripts and
supervisors (systemd, a job queue) read a terminated run as terminated, neither as failed
on bad input (1) nor as stopped by Ctrl-C. Further SIGTERMs while the run cleans up (a
second at most) are ignored.
"""

from __future__ import annotations

import argparse
import importlib
import signal
import sys
import threading
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from types import FrameType
from typing import Any

from visiodometry._version import __version__

# verb -> (module, one-line help, example)
VERBS: dict[str, tuple[str, str, str]] = {
    "inspect": (
        "visiodometry.app.commands.inspect",
        "show what a recording holds and what the toolkit would use",
        "visiodometry inspect run.bag",
    ),
    "simulate": (
        "visiodometry.app.commands.simulate",
        "simulate a recording with exact ground truth",
        "visiodometry simulate run1 --preset paper-run1 --format mcap --seed 0",
    ),
    "calibrate": (
        "visiodometry.app.commands.calibrate",
        "calibrate the cameras (tape) or wheels and mounting (joint)",
        "visiodometry calibrate tape tape_images -o camera.yaml\n"
        "  visiodometry calibrate joint calib_drive --rig camera.yaml -o rig.yaml",
    ),
    "track": (
        "visiodometry.app.commands.track",
        "visiodometry alone: the robot's path from the two ground cameras",
        "visiodometry track run1 --rig rig.yaml -o run1.track",
    ),
    "smooth": (
        "visiodometry.app.commands.smooth",
        "fuse visiodometry with wheel odometry: the smoothed trajectory and its metrics",
        "visiodometry smooth run1 --rig rig.yaml -o run1.smooth --survey lengths.csv",
    ),
    "slip": (
        "visiodometry.app.commands.slip",
        "wheel slip report: when, which wheel, what kind, how much",
        "visiodometry slip run1 --rig rig.yaml -o run1.slip",
    ),
    "evaluate": (
        "visiodometry.app.commands.evaluate",
        "metrics between an estimated and a ground-truth trajectory file",
        "visiodometry evaluate run1.smooth/trajectory_fused.tum --gt run1.smooth/ground_truth.tum",
    ),
    "demo": (
        "visiodometry.app.demo",
        "run the built-in demonstration on built-in data",
        "visiodometry demo -o visiodometry-demo",
    ),
}


def build_parser(verb: str | None = None) -> argparse.ArgumentParser:
    """The argument parser; only ``verb``'s module is imported to add its options."""
    parser = argparse.ArgumentParser(
        prog="visiodometry",
        description="Dual ground-camera visiodometry fused with wheel odometry: trajectory "
        "smoothing, slip reports and joint kinematic-extrinsic calibration.",
    )
    parser.add_argument("--version", action="version", version=f"visiodometry {__version__}")
    sub = parser.add_subparsers(dest="verb", metavar="COMMAND")
    for name, (module, help_text, example) in VERBS.items():
        p = sub.add_parser(
            name,
            help=help_text,
            description=help_text,
            epilog=f"example:\n  {example}",
            formatter_class=argparse.RawDescriptionHelpFormatter,
        )
        p.set_defaults(_module=module)
        if name == verb:
            from visiodometry.app.config import add_config_option

            importlib.import_module(module).add_arguments(p)
            add_config_option(p)
    return parser


def option_flags(parser: argparse.ArgumentParser) -> dict[str, str]:
    """Parameter name -> flag (its long form) of every option of ``parser`` and of its
    sub-commands: ``{"camera_topics": "--camera-topics", "overwrite": "--overwrite"}``."""
    flags: dict[str, str] = {}
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                flags.update(option_flags(sub))
        elif action.option_strings and action.dest not in ("help", "version"):
            long = [o for o in action.option_strings if o.startswith("--")]
            flags[action.dest] = (long or action.option_strings)[0]
    return flags


def chosen_parser(
    parser: argparse.ArgumentParser, args: argparse.Namespace
) -> argparse.ArgumentParser:
    """The (sub-)command parser that ``args`` were parsed by: ``visiodometry smooth``'s for
    ``smooth REC``, ``visiodometry calibrate tape``'s for ``calibrate tape MARKS``."""
    while True:
        subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
        name = getattr(args, subs[0].dest, None) if subs else None
        if name not in (subs[0].choices if subs else {}):
            return parser
        parser = subs[0].choices[name]


class Terminated(BaseException):
    """SIGTERM arrived: the command ends as it does on Ctrl-C. (Not an ``Exception``, so
    that no ``except Exception`` on the way swallows it.)"""


_SIGNALLED: dict[int, bool] = {}


def _on_signal(signum: int, frame: FrameType | None) -> None:
    from visiodometry.core.atomic import cancel_outputs

    exc: BaseException = Terminated() if signum == signal.SIGTERM else KeyboardInterrupt()
    if signum == signal.SIGTERM:
        signal.signal(signal.SIGTERM, signal.SIG_IGN)  # one is enough: let the cleanup finish
    # Python may swallow the exception (raised in an at-fork hook or a __del__) or compiled
    # code turn it into its own error (an import that fails): remembered, and no output of
    # this run is put in place after it
    _SIGNALLED[signum] = True
    cancel_outputs(exc)
    raise exc


def _unraisable(hook: Any) -> None:
    if not isinstance(hook.exc_value, (Terminated, KeyboardInterrupt)):
        sys.__unraisablehook__(hook)  # (ours are remembered: see _on_signal)


@contextmanager
def _signals_end_the_run() -> Iterator[None]:
    """SIGINT and SIGTERM end the run cleanly (module docstring)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    _SIGNALLED.clear()
    saved = {s: signal.signal(s, _on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    hook, sys.unraisablehook = sys.unraisablehook, _unraisable
    try:
        yield
    finally:
        from visiodometry.core.atomic import cancel_outputs

        for s, handler in saved.items():
            signal.signal(s, signal.SIG_DFL if handler is None else handler)
        sys.unraisablehook = hook
        cancel_outputs(None)


def main(argv: Sequence[str] | None = None) -> int:
    args_list = list(sys.argv[1:] if argv is None else argv)
    verb = next((a for a in args_list if not a.startswith("-")), None)
    parser = build_parser(verb if verb in VERBS else None)
    args, unknown = parser.parse_known_args(args_list)
    if unknown:
        # argparse would report them with the top-level usage; the command's says what fits
        chosen_parser(parser, args).error(f"unrecognized arguments: {' '.join(unknown)}")
    if args.verb is None:
        parser.print_help()
        return 2

    import shlex

    from visiodometry.app.config import resolve
    from visiodometry.core.atomic import running_command
    from visiodometry.core.errors import VisiodometryError, naming_options

    err: BaseException | None = None
    try:
        with (
            _signals_end_the_run(),
            naming_options(option_flags(parser)),
            running_command(shlex.join(["visiodometry", *args_list])),
        ):
            args._settings = resolve(args)
            status = int(importlib.import_module(args._module).run(args) or 0)
    except BaseException as caught:
        err = caught
    if isinstance(err, Terminated) or _SIGNALLED.get(signal.SIGTERM):
        print(f"visiodometry {args.verb}: terminated", file=sys.stderr)
        return 143
    if isinstance(err, KeyboardInterrupt) or _SIGNALLED.get(signal.SIGINT):
        print(f"visiodometry {args.verb}: interrupted", file=sys.stderr)
        return 130
    if isinstance(err, VisiodometryError):
        print(f"visiodometry {args.verb}: error: {err}", file=sys.stderr)
        return 1
    if err is not None:
        raise err
    return status


if __name__ == "__main__":
    sys.exit(main())
