"""Running a simulation: plan -> true motion -> camera frames, encoders, ground truth ->
a recording in any format, streamed to disk.

Per frame ``k`` (stamp ``t_k``, the middle of the exposure) each camera renders the ground
at the true pose of its V frame at ``t_k``, blurred along its motion over the exposure, and
exposes it with noise; encoders are sampled at their own rate; the ground-truth pose is
written at every frame stamp (also where a camera dropped the frame). Messages are written
in bag-time order (stamp plus latency), as a recorder would.

Stored with the recording: the nominal rig (``rig``, what a user has before calibrating),
the true rig (``truth_rig``), slip labels, the end-pose survey lengths (paper presets), the
tape marks and noted readings (``tape``), and the configuration (``extra["simulator"]``).
"""

from __future__ import annotations

import heapq
import math
import os
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from visiodometry.core import se2
from visiodometry.core.rig import Rig, default_rig
from visiodometry.datasets.model import SlipLabel, TapeNote
from visiodometry.datasets.simulator.camera import CameraRenderer, Sensor, image_motion_px
from visiodometry.datasets.simulator.ground import GroundTexture, hash_u64
from visiodometry.datasets.simulator.presets import SimConfig, duration_ns, preset
from visiodometry.datasets.simulator.robot import (
    DT_NS,
    Motion,
    WheelTruth,
    add_lateral_skid,
    encoder_ticks,
    plan_twists,
    sample_on_grid,
    slip_labels,
    true_rig,
    wheel_truth,
)
from visiodometry.datasets.survey import SurveyLengths
from visiodometry.datasets.writers import RecordingWriter

#: Start time of simulated runs: 2023-11-14 22:13:20 UTC, a plausible ROS epoch stamp.
T0_NS = 1_700_000_000_000_000_000


@dataclass(frozen=True)
class SimResult:
    """What a simulation wrote."""

    path: Path
    preset: str
    frames_per_camera: int
    frames_written: dict[str, int]
    duration_s: float
    wall_s: float
    size_bytes: int
    labels: tuple[SlipLabel, ...] = ()
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def realtime_factor(self) -> float:
        """Simulated duration over wall time."""
        return self.duration_s / self.wall_s if self.wall_s > 0 else math.inf


def _size(path: Path) -> int:
    if path.is_file():
        return path.stat().st_size
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file())


def _progress(total: int, desc: str, quiet: bool) -> Any:
    if quiet:
        return None
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="frame", file=sys.stderr, leave=False)


@dataclass(frozen=True, eq=False)
class PreparedRun:
    """Everything about a run except its images (cheap to compute; used by the tests).

    ``frame_t`` are the frame stamps (middle of the exposure), ``enc_t`` the encoder sample
    stamps and ``wheel_left``/``wheel_right`` the encoder values there: raw wrapped counters
    (``ticks``) or whole-tick wheel angles (``rad``), as written to the recording.
    """

    cfg: SimConfig
    truth: Rig
    motion: Motion
    wheels: WheelTruth
    labels: tuple[SlipLabel, ...]
    frame_t: npt.NDArray[np.int64]
    enc_t: npt.NDArray[np.int64]
    wheel_left: npt.NDArray[np.generic]
    wheel_right: npt.NDArray[np.generic]
    start_counts: tuple[int, int]


def prepare(cfg: SimConfig, truth: Rig) -> PreparedRun:
    """True motion, encoder readings, labels and stamps of a run."""
    total_ns = duration_ns(cfg)
    twists = plan_twists(cfg.plan)
    need = math.ceil((total_ns + 1e9) / DT_NS)  # cover the last exposure and beyond
    if twists.shape[0] < need:
        twists = np.concatenate([twists, np.zeros((need - twists.shape[0], 3))])
    twists = add_lateral_skid(twists, cfg.slip)
    motion = Motion.from_twists(T0_NS, twists, cfg.start_pose)
    wt = wheel_truth(motion, truth.wheels, cfg.slip)
    labels = slip_labels(T0_NS, wt, truth.wheels, motion, cfg.slip)
    period_ns = 1e9 / cfg.fps
    n_frames = cfg.n_frames if cfg.n_frames is not None else int(total_ns // period_ns)
    frame_t = T0_NS + np.rint(np.arange(n_frames) * period_ns).astype(np.int64)
    enc_period = 1e9 / cfg.encoder_rate_hz
    rng = np.random.default_rng(hash_u64(cfg.seed, 0xE2C))
    phase = float(rng.uniform(0.0, enc_period))
    n_enc = int((frame_t[-1] + period_ns - T0_NS - phase) // enc_period) + 1
    enc_t = T0_NS + np.rint(phase + np.arange(n_enc) * enc_period).astype(np.int64)
    w = truth.wheels
    span = 1 << w.counter_bits if 0 < w.counter_bits < 63 else 1 << 31
    # counters start 50-400 ticks (6-50 cm of travel) before they wrap: runs exercise it
    starts = (int(span - rng.integers(50, 400)), int(span - rng.integers(50, 400)))
    ang_l = sample_on_grid(wt.enc_left, T0_NS, enc_t)
    ang_r = sample_on_grid(wt.enc_right, T0_NS, enc_t)
    left: npt.NDArray[np.generic]
    right: npt.NDArray[np.generic]
    if cfg.wheel_units == "ticks":
        left = encoder_ticks(ang_l, w, starts[0])
        right = encoder_ticks(ang_r, w, starts[1])
    else:
        # what a driver publishes: whole ticks since the start, unwrapped, as an angle
        k = 2.0 * math.pi / w.ticks_per_rev
        left = np.floor(ang_l / k) * k
        right = np.floor(ang_r / k) * k
    return PreparedRun(cfg, truth, motion, wt, labels, frame_t, enc_t, left, right, starts)


def simulate(
    out: str | os.PathLike[str],
    config: SimConfig | str = "paper-run1",
    *,
    format: str = "mcap",
    seed: int | None = None,
    nominal_rig: Rig | None = None,
    image_format: str = "raw",
    overwrite: bool = False,
    quiet: bool = False,
) -> SimResult:
    """Simulate a run and write it as a recording.

    Parameters
    ----------
    out
        Target path (a ``.bag`` file for ``bag1``, a folder otherwise).
    config
        A preset name (:data:`visiodometry.datasets.simulator.presets.PRESETS`) or a
        :class:`SimConfig`.
    format
        ``mcap``, ``sqlite3``, ``bag1`` or ``folder``.
    seed
        Overrides the configuration's seed (ground, noise, encoders, drops).
    nominal_rig
        The rig the simulated robot was built to; default :func:`default_rig`. The true rig
        is it with the configuration's :class:`~visiodometry.datasets.simulator.robot.RigErrors`.
    image_format
        ``raw`` (fastest), ``png`` or ``jpeg`` images in bags.
    overwrite, quiet
        Replace an existing target; no progress bar.
    """
    cfg = preset(config) if isinstance(config, str) else config
    if seed is not None:
        from dataclasses import replace

        cfg = replace(cfg, seed=int(seed))
    nominal = nominal_rig or default_rig()
    truth = true_rig(nominal, cfg.rig_errors)
    started = time.perf_counter()
    if cfg.tape:
        return _simulate_tape(
            Path(out), cfg, nominal, truth, format, image_format, overwrite, started
        )

    run = prepare(cfg, truth)
    motion, labels, frame_t, enc_t = run.motion, run.labels, run.frame_t, run.enc_t
    n_frames, n_enc = frame_t.size, enc_t.size
    period_ns = 1e9 / cfg.fps
    wheel_l, wheel_r = run.wheel_left, run.wheel_right
    poses_mid = motion.pose_at(frame_t)
    half = int(cfg.sensor.exposure_s * 0.5e9)
    poses_start = motion.pose_at(frame_t - half)
    poses_end = motion.pose_at(frame_t + half)

    cams = truth.cameras
    # Per camera its own renderer, texture and sensor, holding mutable state (the ground
    # window and tile cache, the noise buffer): each is used by one thread, frame by frame.
    renderers = [
        CameraRenderer(
            c,
            GroundTexture(cfg.ground, seed=cfg.seed),
            tilt_rad=cfg.tilt_rad[i] if i < len(cfg.tilt_rad) else (0.0, 0.0),
            supersample=cfg.supersample,
        )
        for i, c in enumerate(cams)
    ]
    sensors = [
        Sensor(cfg.sensor, c.width_px, c.height_px, seed=cfg.seed, index=i)
        for i, c in enumerate(cams)
    ]
    drop_u = np.random.default_rng(hash_u64(cfg.seed, 0xD809)).random((n_frames, len(cams)))
    dropped = drop_u < cfg.drop_rate
    dropped[0] = False
    lat_img = int(cfg.image_latency_ms * 1e6)
    lat_whl = int(cfg.wheel_latency_ms * 1e6)
    jitter = np.random.default_rng(hash_u64(cfg.seed, 0x717)).integers(
        0, 1_000_000, (n_frames, len(cams))
    )

    extra = {
        "simulator": cfg.describe(),
        "frames_dropped": {c.name: int(dropped[:, i].sum()) for i, c in enumerate(cams)},
    }
    writer = RecordingWriter(
        out,
        format=format,
        cameras=[c.name for c in cams],
        wheel_units="ticks" if cfg.wheel_units == "ticks" else "rad",
        image_format=image_format,
        rig=nominal,
        truth_rig=truth,
        overwrite=overwrite,
    )
    bar = _progress(n_frames, cfg.name, quiet)
    # The cameras render in parallel threads (OpenCV and NumPy release the GIL), each with
    # one OpenCV thread: on a shared 2-core machine that beats OpenCV's own splitting.
    # One worker per camera, not a shared pool: a shared pool would start a camera's next
    # frame on the other worker while its previous one still renders, the two then share
    # the camera's state, and the frames depend on the threads' timing. With one worker
    # per camera its frames render one after the other, in order, whatever the timing.
    threads_before = cv2.getNumThreads()
    cv2.setNumThreads(1)
    workers = [
        ThreadPoolExecutor(max_workers=1, thread_name_prefix=f"render-{c.name}") for c in cams
    ]

    def render(i: int, Ts: Any, Tv: Any, Te: Any, t_s: float, k: int) -> Any:
        b = image_motion_px(cams[i], Ts, Tv, Te)
        return sensors[i].expose(renderers[i].ideal(Tv, motion_px=b), t_s=t_s, frame=k)

    heap: list[tuple[int, int, str, int, Any]] = []
    order = 0

    def push(log_ns: int, kind: str, stamp: int, payload: Any) -> None:
        nonlocal order
        heapq.heappush(heap, (log_ns, order, kind, stamp, payload))
        order += 1

    def flush(before_ns: int) -> None:
        while heap and heap[0][0] < before_ns:
            log_ns, _, kind, stamp, payload = heapq.heappop(heap)
            if kind == "wheels":
                writer.write_wheels(stamp, payload[0], payload[1], log_time_ns=log_ns)
            elif kind == "pose":
                writer.write_ground_truth(stamp, payload, log_time_ns=log_ns)
            else:
                writer.write_frame(kind, stamp, payload, log_time_ns=log_ns)

    try:
        with writer:
            writer.metadata.labels = labels
            writer.metadata.extra = extra
            if cfg.survey:
                writer.metadata.survey = survey_lengths(
                    cfg, motion, truth, int(frame_t[0]), int(frame_t[-1])
                )
            T_rv = truth.T_robot_vis
            j = 0
            pending: tuple[int, int, int, list[tuple[int, Any]]] | None = None

            def finish(k: int, t: int, t_next: int, jobs: list[tuple[int, Any]]) -> None:
                for i, job in jobs:
                    push(t + lat_img + int(jitter[k, i]), cams[i].name, t, job.result())
                push(t, "pose", t, poses_mid[k])
                flush(t_next)
                if bar is not None:
                    bar.update(1)

            for k in range(n_frames):
                t = int(frame_t[k])
                t_next = int(frame_t[k + 1]) if k + 1 < n_frames else t + int(period_ns)
                while j < n_enc and enc_t[j] < t_next:
                    if cfg.wheel_units == "ticks":
                        value: tuple[float, float] = (int(wheel_l[j]), int(wheel_r[j]))
                    else:
                        value = (float(wheel_l[j]), float(wheel_r[j]))
                    push(int(enc_t[j]) + lat_whl, "wheels", int(enc_t[j]), value)
                    j += 1
                Tv = se2.compose(poses_mid[k], T_rv)
                Ts = se2.compose(poses_start[k], T_rv)
                Te = se2.compose(poses_end[k], T_rv)
                t_s = (t - T0_NS) * 1e-9
                jobs = [
                    (i, workers[i].submit(render, i, Ts, Tv, Te, t_s, k))
                    for i in range(len(cams))
                    if not dropped[k, i]
                ]
                # write the previous frame while this one renders
                if pending is not None:
                    finish(*pending)
                pending = (k, t, t_next, jobs)
            if pending is not None:
                finish(*pending)
            flush(2**62)
    finally:
        for worker in workers:
            worker.shutdown(wait=True, cancel_futures=True)
        cv2.setNumThreads(threads_before)
        if bar is not None:
            bar.close()
    path = Path(out)
    written = {c.name: int(n_frames - dropped[:, i].sum()) for i, c in enumerate(cams)}
    return SimResult(
        path,
        cfg.name,
        n_frames,
        written,
        n_frames / cfg.fps,
        time.perf_counter() - started,
        _size(path),
        labels,
        extra,
    )


def survey_lengths(
    cfg: SimConfig, motion: Motion, truth: Rig, start_ns: int, end_ns: int
) -> SurveyLengths:
    """The end-pose survey of a run (paper §4.1): markers at the true wheel contact points
    at ``start_ns`` and ``end_ns``, six lengths with ``cfg.survey_sigma_m`` tape noise."""
    rng = np.random.default_rng(hash_u64(cfg.seed, 0x5042))
    half = truth.wheels.wheelbase_m / 2.0
    pts = {}
    for tag, t in (("S", start_ns), ("E", end_ns)):
        pose = motion.pose_at(t)
        for side, y in (("L", half), ("R", -half)):
            pts[tag + side] = se2.compose(pose, np.array([0.0, y, 0.0]))[:2]
    exact = SurveyLengths.from_points(pts, sigma_m=cfg.survey_sigma_m)
    noisy = {k: v + float(rng.normal(0.0, cfg.survey_sigma_m)) for k, v in exact.lengths_m.items()}
    return SurveyLengths(noisy, cfg.survey_sigma_m)


def _simulate_tape(
    out: Path,
    cfg: SimConfig,
    nominal: Rig,
    truth: Rig,
    format: str,
    image_format: str,
    overwrite: bool,
    started: float,
) -> SimResult:
    """The ``tape`` preset: one frame per camera per placement, the robot standing still."""
    from visiodometry.datasets.simulator.tape import render_tape_views

    views = render_tape_views(truth, seed=cfg.seed, ground=cfg.ground, sensor=cfg.sensor)
    period = round(1e9 / cfg.fps)
    notes = []
    pose = np.asarray(cfg.start_pose, dtype=float)
    n = len(views.placements)
    with RecordingWriter(
        out,
        format=format,
        cameras=list(views.camera_names),
        wheel_units="ticks" if cfg.wheel_units == "ticks" else "rad",
        image_format=image_format,
        rig=nominal,
        truth_rig=truth,
        overwrite=overwrite,
    ) as writer:
        for p in range(n):
            t = T0_NS + p * period
            writer.write_wheels(t, 0, 0)
            for ci, name in enumerate(views.camera_names):
                writer.write_frame(name, t, views.images[p, ci])
                if not math.isnan(views.centre_reading_m[p, ci]):
                    notes.append(TapeNote(p, name, t, float(views.centre_reading_m[p, ci])))
            writer.write_ground_truth(t, pose)
        writer.metadata.tape_marks = views.marks
        writer.metadata.tape_notes = tuple(notes)
        writer.metadata.extra = {
            "simulator": cfg.describe(),
            "tape_placements": [
                {"point_m": list(pl.point_m), "angle_rad": pl.angle_rad, "reading_m": pl.reading_m}
                for pl in views.placements
            ],
        }
    return SimResult(
        out,
        cfg.name,
        n,
        {c: n for c in views.camera_names},
        n / cfg.fps,
        time.perf_counter() - started,
        _size(out),
    )
