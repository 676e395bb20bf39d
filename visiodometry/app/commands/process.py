"""``track``, ``smooth`` and ``slip``: one pipeline run, three kinds of output folder."""

from __future__ import annotations

import argparse
import math
from typing import Any

from visiodometry.app.commands.common import (
    add_overwrite_argument,
    add_quiet_argument,
    add_recording_arguments,
    add_rig_argument,
    config_text,
    default_output,
    load_rig_option,
    open_from_args,
    rig_for,
    run_inputs,
)
from visiodometry.core.options import ShiftWindows, choices


def add_process_arguments(parser: argparse.ArgumentParser, verb: str) -> None:
    add_recording_arguments(parser)
    add_rig_argument(parser)
    parser.add_argument(
        "-o",
        "--output",
        metavar="DIR",
        help=f"output folder (default: <REC name>.{verb}); an earlier '{verb}' output there "
        "is replaced when the new one is complete, anything else is refused",
    )
    add_overwrite_argument(parser)
    parser.add_argument(
        "--max-speed",
        type=float,
        default=0.6,
        metavar="M_S",
        help="fastest plausible ground speed under a camera, bounds the shift search",
    )
    parser.add_argument(
        "--threads",
        type=int,
        default=2,
        help="processes for the cameras' shift trackers (1: all in one)",
    )
    parser.add_argument(
        "--windows",
        choices=choices(ShiftWindows),
        default="aligned",
        help="shift tracker windows: aligned (most accurate, the default) or fixed "
        "(1.25x faster tracking, about 3x the heading error on the paper's runs)",
    )
    if verb != "track":
        parser.add_argument(
            "--calibration-uncertainty",
            action=argparse.BooleanOptionalAction,
            default=True,
            help="add the rig file's calibration uncertainty (its 1-sigma values of the "
            "cameras and the mounting) to the fused covariances (default: on; off with "
            "absolute constraints such as --survey)",
        )
    if verb == "smooth":
        parser.add_argument(
            "--survey",
            metavar="CSV",
            help="end-pose survey lengths (paper 4.1): adds the surveyed end pose to the graph",
        )
        parser.add_argument(
            "--return-to-start",
            action="store_true",
            help="the run ended where it started: add that constraint to the graph",
        )
    parser.add_argument(
        "--strict",
        action="store_true",
        help="fail (exit 1) instead of warning when a stream the run uses (a camera, the "
        "wheels, the ground truth) covers much less of the recording than the others",
    )
    add_quiet_argument(parser)


def run_process(args: argparse.Namespace, verb: str) -> int:
    from visiodometry.app.output_kinds import RUN_KINDS
    from visiodometry.core.atomic import claim_output
    from visiodometry.core.errors import ConfigError

    # PipelineOptions checks its max_speed_m_s too, but names it so
    if not (
        isinstance(args.max_speed, float) and math.isfinite(args.max_speed) and args.max_speed > 0
    ):
        raise ConfigError(f"--max-speed: expected a positive speed in m/s, got {args.max_speed!r}")
    # claimed first: a second run into the same folder refuses now, not after tracking
    with claim_output(
        args.output or default_output(args.recording, verb),
        RUN_KINDS[verb],
        overwrite=args.overwrite,
        inputs=run_inputs(args),
    ) as out:
        return _process(args, verb, out)


def _process(args: argparse.Namespace, verb: str, out: Any) -> int:
    from visiodometry.app.outputs import write_run_folder
    from visiodometry.app.pipeline import METHODS, PipelineOptions, run_pipeline
    from visiodometry.core.errors import ConfigError

    rig = load_rig_option(args.rig)
    survey = getattr(args, "survey", None)
    back_home = bool(getattr(args, "return_to_start", False))
    absolute = None
    if survey or back_home:
        absolute = _absolute_factors(survey, back_home)
    options = PipelineOptions(
        max_speed_m_s=args.max_speed,
        fuse=verb != "track",
        mode="full" if absolute is not None else "fixed_lag",
        threads=args.threads,
        windows=args.windows,
        calibration_uncertainty=bool(getattr(args, "calibration_uncertainty", True)),
        strict=bool(args.strict),
        progress=not args.quiet,
    )
    with open_from_args(args, rig=rig) as rec:
        rig = rig_for(rec, rig)
        if verb != "track" and rec.wheels is None:
            raise ConfigError(
                f"{rec.path}: no wheel data ({rec.summary().wheel_problem or 'no wheel topic'}); "
                f"'{verb}' needs wheel encoders (give --wheel-topic, or use 'track')"
            )
        source = f"--rig {args.rig}" if args.rig else f"stored in {rec.path}"
        # the per-step results go to disk beside the output being made, and go with it
        result = run_pipeline(
            rec,
            rig,
            options=options,
            absolute=absolute,
            rig_source=source,
            spool_dir=out.staging.parent,
        )
    methods = ("vis",) if verb == "track" else METHODS
    report = None
    if verb == "slip":
        report = _slip_report(result, args)
    # what is printed is read from the spool before it goes with the output's temporary
    outcome = _outcome(result, verb)
    path = write_run_folder(
        out,
        result,
        methods=methods,
        command=verb,
        recording=str(args.recording),
        config_yaml=config_text(args),
        slip_report=report,
    )
    print("\n".join([*outcome, f"wrote {path}"]))
    return 0


def _absolute_factors(survey: str | None, back_home: bool) -> Any:
    import numpy as np

    from visiodometry.datasets import read_survey, survey_end_pose

    lengths = read_survey(survey) if survey else None

    def add(fuser: Any) -> None:
        if lengths is not None:
            # the fused estimate so far picks the right one of the survey's mirror solutions
            res = survey_end_pose(lengths, prior_end_pose=fuser.estimate())
            fuser.add_surveyed_end_pose(res.end_pose, res.cov)
        if back_home:
            fuser.add_return_to_start(np.diag([1e-3, 1e-3, np.radians(0.25)]) ** 2)

    return add


def _slip_report(result: Any, args: argparse.Namespace) -> Any:
    from visiodometry.app.slip_report import SlipReport

    if result.fusion is None:
        from visiodometry.core.errors import ConfigError

        raise ConfigError("slip: no wheel data, so no slip report")
    return SlipReport(
        result.fusion,
        title=f"Slip report: {args.recording}",
        config=getattr(args, "_settings", {}),
    )


def _outcome(result: Any, verb: str) -> list[str]:
    """The lines printed after a run: steps, invalid ones and why, input problems, metrics."""
    from visiodometry.core.spool import count_nonzero, read_rows

    s = result.steps
    n_bad = len(s) - count_nonzero(s.valid)
    n = len(s.stamps_ns)
    duration_s = (read_rows(s.stamps_ns, n - 1, n)[0] - read_rows(s.stamps_ns, 0, 1)[0]) * 1e-9
    lines = [
        f"{verb}: {len(s)} steps over {duration_s:.1f} s, "
        f"{n_bad} without a visiodometry estimate"
        + (f"; {len(result.fusion.intervals)} slip interval(s)" if result.fusion else "")
    ]
    invalid = {
        k[len("invalid: ") :]: v for k, v in result.counts.items() if k.startswith("invalid: ")
    }
    if invalid:
        lines.append("  without an estimate: " + ", ".join(f"{k} {v}" for k, v in invalid.items()))
    if result.fusion is not None:
        for x in result.fusion.input_stretches:
            lines.append(
                f"  input problem: {x.problem} for {x.steps} step(s), {x.duration_s:.2f} s "
                f"from t={x.start_ns * 1e-9:.3f} s (no slip inferred there)"
            )
    if result.counts.get("steps before the start (no usable motion)"):
        lines.append(
            f"  the run starts after {result.counts['steps before the start (no usable motion)']}"
            " step(s) with neither a visiodometry estimate nor wheel data"
        )
    for name, m in result.metrics().items():
        lines.append(
            f"  {name:<7} heading error {m.heading_error_pct:6.3f} % of "
            f"{math.degrees(m.total_turned_rad):.1f} deg turned, end pose "
            f"{m.end_translation_m * 1e3:.1f} mm, ATE {m.ate_rmse_m_align_none * 1e3:.1f} mm"
        )
    return lines
