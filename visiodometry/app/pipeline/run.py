"""The streaming pipeline end to end: :func:`run_pipeline` (the package's docstring)."""

from __future__ import annotations

import os
import sys
import time
from collections import Counter
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from visiodometry.app.pipeline.options import PipelineOptions
from visiodometry.app.pipeline.results import PipelineResult, Steps
from visiodometry.app.pipeline.solve import _solve_steps
from visiodometry.app.pipeline.trajectories import (
    _calibration_covariance_blocks,
    _fused_covariances,
    _integrate_vis,
    _integrate_wheels,
    _propagated_keys,
    _rebase,
    _truth_at,
)
from visiodometry.app.pipeline.workers import _track, _Workers
from visiodometry.core.errors import InputError, option_name
from visiodometry.core.rig import Rig
from visiodometry.core.spool import Spool, SpoolColumns, SpoolStrings, read_rows
from visiodometry.datasets.recording import FramePlan, Recording, RecordingSummary

if TYPE_CHECKING:  # visiodometry.fusion.fuse imports gtsam: loaded once the trackers are running
    from visiodometry.fusion.fuse import Fuser, FusionResult

Array = npt.NDArray[np.float64]


def max_shift_px(rig: Rig, frame_period_s: float, max_speed_m_s: float) -> float:
    """The shift search bound for a speed: metres per frame over the coarsest scale, capped
    at 40% of the smallest image side (phase correlation needs overlap)."""
    scales = [float(np.sqrt(abs(np.linalg.det(c.pixel_to_ground)))) for c in rig.cameras]
    side = min(min(c.width_px, c.height_px) for c in rig.cameras)
    bound = max_speed_m_s * frame_period_s / min(scales)
    return float(min(max(bound, 4.0), 0.4 * side))


def run_pipeline(
    recording: Recording,
    rig: Rig,
    *,
    options: PipelineOptions | None = None,
    absolute: Callable[[Fuser], None] | None = None,
    rig_source: str | None = None,
    spool_dir: str | os.PathLike[str] | None = None,
) -> PipelineResult:
    """Process a recording end to end (the docstring of :mod:`visiodometry.app.pipeline`).

    Parameters
    ----------
    recording
        An open :class:`visiodometry.datasets.recording.Recording` with two or more cameras.
    rig
        The calibrated rig; its camera names must match the recording's cameras.
    options
        :class:`PipelineOptions`.
    absolute
        Called with the :class:`visiodometry.fusion.fuse.Fuser` after the last step, to add absolute
        factors (a surveyed end pose, a return-to-start constraint); needs ``mode="full"``.
    rig_source
        Where the rig came from, as messages say it (``"--rig rig.yaml"``, ``"stored in
        the recording"``): each camera's first frame must have the size the rig gives it
        (``width_px``, ``height_px``), else a :class:`visiodometry.datasets.errors.DataError`
        names the camera, the topic, both sizes and this.
    spool_dir
        Where the per-step results go: a :class:`visiodometry.core.spool.Spool` of its own is
        made in this folder (removed with the result); by default in the system's
        temporary folder. A command gives its output's temporary folder.
    """
    opts = options or PipelineOptions()
    t_start = time.perf_counter()
    names = _rig_cameras(recording, rig)
    summary = recording.summary()
    # a ground-truth topic that cannot be chosen fails now, not after tracking the whole run
    _ = recording.ground_truth_topic
    # the plan is built and checked before any warning: a run that fails its check does
    # not warn first
    plan = _frame_plan(recording, rig, rig_source)
    warnings = _coverage_warnings(summary, names, opts)
    period_s = _frame_period_s(summary, recording.camera_topics[names[0]])
    bound = max_shift_px(rig, period_s, opts.max_speed_m_s)

    spool = Spool(spool_dir)
    counts: Counter[str] = Counter()
    counts["frame sets"] = len(plan)
    skipped = plan.skipped()
    if int(skipped.sum()):
        counts["frame periods skipped"] = int(skipped.sum())
    tracker = {"max_shift_px": bound, "windows": opts.windows}
    steps, fuser = _tracked_steps(recording, rig, plan, tracker, opts, spool, counts)
    t_tracked = time.perf_counter()
    fused: FusionResult | None = None
    if fuser is not None:
        if absolute is not None:
            absolute(fuser)
        fused = fuser.result()
        steps = _fusion_counts(fused, steps, counts)
    truth, poses, covs = _trajectories(recording, rig, steps, fused, opts, absolute, spool, counts)
    t_end = time.perf_counter()
    return PipelineResult(
        rig=rig,
        steps=steps,
        poses=poses,
        covariances=covs,
        truth=truth,
        fusion=fused,
        counts=dict(counts),
        timings_s={"tracking": t_tracked - t_start, "total": t_end - t_start},
        warnings=warnings,
        spool=spool,
    )


def _rig_cameras(recording: Recording, rig: Rig) -> list[str]:
    """The rig's camera names, checked: two or more, each with a stream in the recording."""
    names = [c.name for c in rig.cameras]
    if len(names) < 2:
        raise InputError(
            f"{option_name('rig')}: the rig has {len(names)} camera(s); visiodometry needs two "
            "or more to measure rotation"
        )
    missing = [n for n in names if n not in recording.camera_names]
    if missing:
        raise InputError(
            f"{recording.path}: no camera stream for rig camera(s) {missing}; the recording "
            f"has {list(recording.camera_names)} (rename the rig's cameras, or give their "
            f"topics with {option_name('camera_topics')})"
        )
    return names


def _frame_plan(recording: Recording, rig: Rig, rig_source: str | None) -> FramePlan:
    """The recording's frame plan, its image sizes checked against the rig's; two sets or
    more (one motion step)."""
    plan = recording.frame_plan().expecting(
        {c.name: (c.width_px, c.height_px) for c in rig.cameras},
        f"the rig ({rig_source})" if rig_source else "the rig",
    )
    if len(plan) < 2:
        raise InputError(
            f"{recording.path}: {len(plan)} synchronised frame set(s); at least two are "
            "needed for one motion step"
        )
    return plan


def _tracked_steps(
    recording: Recording,
    rig: Rig,
    plan: FramePlan,
    tracker: dict[str, Any],
    opts: PipelineOptions,
    spool: Spool,
    counts: Counter[str],
) -> tuple[Steps, Fuser | None]:
    """Track every camera, solve the steps a block at a time and hand them to the fusion
    (the fuser, ``None`` for visiodometry alone, is returned with the steps)."""
    names = [c.name for c in rig.cameras]
    stamps = plan.set_stamps
    skipped = plan.skipped()
    cols = spool.columns("steps")
    reasons = spool.strings("steps_reason")
    # The trackers start first (forked before fusion and GTSAM are loaded, which happens
    # here while they run).
    count = min(opts.threads, len(names)) if opts.threads > 1 else 0
    workers = _Workers(recording, plan, names, tracker, count, opts.block_steps) if count else None
    bar = None
    try:
        fuser = _fuser(recording, rig, opts, spool)
        bar = _progress(opts.progress, len(plan))
        solved = 0  # steps solved so far; step k ends at set k + 1
        last = len(plan) - 1
        for est in _track(recording, plan, names, tracker, opts, workers):
            ready = int(est.filled.min()) - 1
            if bar is not None:
                bar.update(max(ready + 1 - bar.n, 0))
            while ready - solved >= opts.block_steps or (ready == last and ready > solved):
                k1 = min(ready, solved + opts.block_steps)
                _solve_steps(
                    rig, est, solved, k1, stamps, skipped, opts, cols, reasons, fuser, counts
                )
                solved = k1
                est.drop_before(solved + 1)
    finally:
        if workers is not None:
            workers.close()
        if bar is not None:
            bar.close()
    cols.add(stamps_ns=np.asarray(stamps, dtype=np.int64))
    steps = _steps_from(cols, reasons, len(names))
    cols.close()
    reasons.close()
    if len(steps) != last:
        raise RuntimeError(f"pipeline: {len(steps)} steps for {len(plan)} frame sets")
    return steps, fuser


def _steps_from(cols: SpoolColumns, reasons: SpoolStrings, nc: int) -> Steps:
    """The :class:`Steps` mapped from the spool's columns (``nc`` cameras)."""
    return Steps(
        stamps_ns=cols.get("stamps_ns", (), np.int64),
        shift_px=cols.get("shift_px", (nc, 2)),
        shift_cov_px2=cols.get("shift_cov_px2", (nc, 2, 2)),
        shift_valid=cols.get("shift_valid", (nc,), bool),
        shift_point_px=cols.get("shift_point_px", (nc, 2)),
        quality=cols.get("quality", (nc,)),
        vis_motion=cols.get("vis_motion", (3,)),
        vis_cov=cols.get("vis_cov", (3, 3)),
        robot_motion=cols.get("robot_motion", (3,)),
        robot_cov=cols.get("robot_cov", (3, 3)),
        rigidity_residual_m=cols.get("rigidity_residual_m", ()),
        rigidity_std_m=cols.get("rigidity_std_m", ()),
        valid=cols.get("valid", (), bool),
        reason=reasons.get(),
        skipped_frames=cols.get("skipped", (), np.int64),
        one_camera=cols.get("one_camera", (), bool),
    )


def _fusion_counts(fused: FusionResult, steps: Steps, counts: Counter[str]) -> Steps:
    """Count what the fusion skipped; the steps from its first usable one."""
    if fused.start_skipped:
        # the run starts where it can: every trajectory from the first usable step
        steps = steps.since(fused.start_skipped)
        counts["steps before the start (no usable motion)"] = fused.start_skipped
    if fused.edge_steps:
        counts["steps before the first or after the last wheel reading"] = fused.edge_steps
    for stretch in fused.input_stretches:
        counts[f"steps with input problem: {stretch.problem}"] += stretch.steps
    return steps


def _trajectories(
    recording: Recording,
    rig: Rig,
    steps: Steps,
    fused: FusionResult | None,
    opts: PipelineOptions,
    absolute: Callable[[Fuser], None] | None,
    spool: Spool,
    counts: Counter[str],
) -> tuple[Array | None, dict[str, Array], dict[str, Array]]:
    """``(truth, poses, covariances)``: the trajectories and their covariances, a block of
    steps at a time into the spool."""
    out = spool.columns("trajectories")
    truth = _truth_at(recording.ground_truth, steps.stamps_ns, out)
    start = read_rows(truth, 0, 1)[0] if truth is not None else np.zeros(3)
    poses: dict[str, Array] = {"vis": _integrate_vis(start, steps, counts, out)}
    covs: dict[str, Array] = {}
    if fused is not None:
        poses["wheels"] = _integrate_wheels(start, fused.wheel_motion, out)
        poses["fused"] = _rebase(start, fused.trajectory.poses, out)
        if fused.trajectory.cov is not None:
            # Absolute factors (a surveyed end pose, a return to the start) pin the drift a
            # calibration error causes, which the propagation cannot know: left out then.
            propagate = opts.calibration_uncertainty and absolute is None
            calib = _calibration_covariance_blocks(rig, steps, start) if propagate else None
            covs["fused"] = _fused_covariances(fused.trajectory.cov, calib, poses["fused"], out)
            if calib is not None:
                counts["calibration parameters propagated"] = len(_propagated_keys(rig))
        if len(poses["fused"]) != len(steps.stamps_ns):
            raise InputError(
                "fusion produced a different number of poses than steps; "
                f"{len(poses['fused'])} vs {len(steps.stamps_ns)}"
            )
    out.close()
    return truth, poses, covs


def _coverage_warnings(
    summary: RecordingSummary, names: list[str], opts: PipelineOptions
) -> list[str]:
    """The coverage problems of the streams the run uses: an error with ``opts.strict``,
    else printed on stderr (one line each) and returned."""
    roles = [f"camera {n}" for n in names] + ["ground truth"]
    if opts.fuse:
        roles.append("wheels")
    found = summary.coverage_problems(roles)
    if found and opts.strict:
        raise InputError(
            f"{summary.path}: {found[0]} ({option_name('strict')}: a stream that covers much "
            "less of the recording than the others is an error)"
        )
    for w in found:
        print(f"visiodometry: warning: {summary.path}: {w}", file=sys.stderr)
    return [f"{summary.path}: {w}" for w in found]


def _fuser(recording: Recording, rig: Rig, opts: PipelineOptions, spool: Spool) -> Fuser | None:
    """The fusion layer with the recording's wheel samples (None for visiodometry alone)."""
    wheels = recording.wheels if opts.fuse else None
    if wheels is not None and len(wheels) > 0:
        from visiodometry.fusion.fuse import Fuser

        left, right = wheels.angles(rig.wheels)
        fuser = Fuser(rig.wheels, mode=opts.mode, spool=spool)
        fuser.add_wheel_samples(wheels.stamps_ns, left, right)
        return fuser
    if opts.fuse:
        print(
            f"visiodometry: {recording.path}: no wheel data; visiodometry alone",
            file=sys.stderr,
        )
    return None


def _frame_period_s(summary: RecordingSummary, topic: str) -> float:
    for t in summary.topics:
        if t.topic == topic and t.stamps.rate_hz:
            return 1.0 / float(t.stamps.rate_hz)
    return 0.04


def _progress(enabled: bool, total: int | None) -> Any:
    if not enabled:
        return None
    from tqdm import tqdm

    return tqdm(total=total, desc="frames", unit="set", file=sys.stderr, mininterval=0.5)
