"""Generated runs with labelled slip: motion steps, encoder readings and ground truth.

A small, fast generator for the tests and the benchmark of fusion and slip detection (the
simulator in ``visiodometry.datasets.simulator`` renders full recordings; this one produces
only what ``fusion`` consumes, in fusion's own types, which the simulator's layer sits
below). Only tests and ``tests/bench/bench_fusion.py`` use it, so it lives under ``tests/``.
What it models, and why:

* Motion: a random plan of drives (straight or arcs of radius >= 0.67 m, 0.5-3 m long,
  cruising at 0.15 m/s up to ``max_speed_mps`` with 0.4 m/s^2 ramps), spot rotations
  (30-180 degrees at 0.5-1 rad/s) and pauses, integrated exactly at ``internal_hz``.
* Wheels: each wheel's encoder rolls the ground distance under its contact point, times the
  slip factor during an event, plus rolling noise of variance ``k_dist * |ds|`` (the
  :class:`visiodometry.fusion.wheels.WheelNoise` model); true radii differ from the nominal ones by
  a
  small calibration error; readings are taken at ``encoder_hz`` with jitter on the
  encoder's own clock, floored to whole ticks and stored in a wrapping counter.
* Exteroceptive steps: at ``step_hz`` on the camera clock, the true motion between frames
  times ``Exp(xi)``, ``xi ~ N(0, cov)``. ``cov`` is that of a rigid fit to two ground points
  (``track_points_m``, like the default rig's scene origins 0.48 m apart) each measured with
  isotropic noise ``sigma = shift_noise_px * m_per_px`` (drawn per step): about 2-5 um per
  axis and 1e-5 rad of heading per step, like visiodometry's. A fraction of steps is
  marked invalid (their motion is garbage), some frames are dropped (a step spans two
  frame periods).
* Slip events (labels): ``spin`` (encoder rolls ``1 / (1 - s)`` times the ground distance),
  ``slide`` (``1 + s`` times, ``s < 0``) on the left, right or both wheels, and ``lateral``
  skid (sideways speed ``s`` times the forward speed; both contact points skid alike, so its
  wheels are both). Ratios are drawn log-uniformly from ``ratio_range``, durations from
  ``duration_range_s``, and events occur while the affected wheels roll at >= 0.1 m/s (a
  wheel that does not turn cannot slip), at least 1 s apart.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from visiodometry.core import se2
from visiodometry.core.errors import InputError
from visiodometry.core.rig import Wheels, default_rig
from visiodometry.datasets.model import SlipLabel
from visiodometry.fusion.steps import MotionSteps
from visiodometry.fusion.wheels import WheelAngles, WheelNoise

Array = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

KINDS = ("spin", "slide", "lateral")

_DRIVE, _SPIN, _PAUSE = 1, 2, 0


@dataclass(frozen=True, eq=False)
class LabelledRun:
    """A generated run: inputs for fusion plus ground truth and slip labels.

    ``truth_poses[k]`` is the true pose at ``truth_stamps_ns[k]``, the start of step ``k``
    (and the end of step ``k - 1``), in the frame of the first pose.
    """

    steps: MotionSteps
    samples: WheelAngles
    left_ticks: IntArray
    right_ticks: IntArray
    encoder_stamps_ns: IntArray
    wheels: Wheels
    true_wheels: Wheels
    truth_stamps_ns: IntArray
    truth_poses: Array
    events: tuple[SlipLabel, ...]

    @property
    def duration_s(self) -> float:
        """Time from the first to the last step stamp."""
        return float(self.truth_stamps_ns[-1] - self.truth_stamps_ns[0]) * 1e-9

    @property
    def slip_free_duration_s(self) -> float:
        """Duration minus the time covered by slip events."""
        return self.duration_s - sum(e.duration_s for e in self.events)


def _ramp_profile(total: float, peak: float, accel: float, dt: float) -> Array:
    """Per-sample speeds of a trapezoidal (or triangular) profile covering ``total``."""
    total, sign = abs(total), math.copysign(1.0, total)
    if total <= 0:
        return np.zeros(0)
    peak = min(peak, math.sqrt(total * accel))
    t_ramp = peak / accel
    t_cruise = (total - peak * t_ramp) / peak
    duration = 2 * t_ramp + t_cruise
    n = max(2, math.ceil(duration / dt))
    t = (np.arange(n) + 0.5) * (duration / n)
    v = np.minimum.reduce([accel * t, np.full(n, peak), accel * (duration - t)])
    v = np.maximum(v, 0.0)
    v *= total / (v.sum() * dt)  # exact distance on the sample grid
    return np.asarray(sign * v)


def _plan(
    rng: np.random.Generator, duration_s: float, dt: float, max_speed: float
) -> tuple[Array, Array, npt.NDArray[np.int8]]:
    """Commanded forward speed, yaw rate and segment kind per internal sample."""
    vs: list[Array] = []
    ws: list[Array] = []
    ks: list[npt.NDArray[np.int8]] = []
    pad = round(0.5 / dt)
    vs.append(np.zeros(pad))
    ws.append(np.zeros(pad))
    ks.append(np.full(pad, _PAUSE, dtype=np.int8))
    n_total = math.ceil(duration_s / dt) + 2 * pad
    n = pad
    while n < n_total - pad:
        u = rng.random()
        if u < 0.55:
            dist = rng.uniform(0.5, 3.0) * (1 if rng.random() < 0.9 else -1)
            v = _ramp_profile(dist, rng.uniform(0.15, max_speed), 0.4, dt)
            kappa = 0.0 if rng.random() < 0.5 else rng.uniform(-1.5, 1.5)
            vs.append(v)
            ws.append(kappa * v)
            ks.append(np.full(v.size, _DRIVE, dtype=np.int8))
        elif u < 0.8:
            angle = rng.uniform(math.pi / 6, math.pi) * rng.choice([-1.0, 1.0])
            w = _ramp_profile(angle, rng.uniform(0.5, 1.0), 2.0, dt)
            vs.append(np.zeros(w.size))
            ws.append(w)
            ks.append(np.full(w.size, _SPIN, dtype=np.int8))
        else:
            m = int(rng.uniform(0.3, 1.5) / dt)
            vs.append(np.zeros(m))
            ws.append(np.zeros(m))
            ks.append(np.full(m, _PAUSE, dtype=np.int8))
        n += vs[-1].size
    vs.append(np.zeros(pad))
    ws.append(np.zeros(pad))
    ks.append(np.full(pad, _PAUSE, dtype=np.int8))
    return np.concatenate(vs)[:n_total], np.concatenate(ws)[:n_total], np.concatenate(ks)[:n_total]


def _two_point_covariance(points: Array, sigma_m: float) -> Array:
    """Covariance (local coordinates) of a rigid 2-D fit to ground points with iid noise.

    A world-fixed point at ``p`` in the robot frame appears displaced by
    ``m = -delta_xy - delta_theta * J p`` under a perturbation ``Exp(delta)`` of the motion
    (``J`` = 90-degree rotation), so the information is ``sum_i H_i^T H_i / sigma^2`` with
    ``H_i = -[[1, 0, -p_y], [0, 1, p_x]]``.
    """
    info = np.zeros((3, 3))
    for px, py in points:
        H = -np.array([[1.0, 0.0, -py], [0.0, 1.0, px]])
        info += H.T @ H
    return np.asarray(np.linalg.inv(info) * sigma_m**2)


def generate_run(
    *,
    duration_s: float = 60.0,
    seed: int = 0,
    slip: bool = True,
    events_per_minute: float = 4.0,
    kinds: tuple[str, ...] = KINDS,
    ratio_range: tuple[float, float] = (0.05, 0.5),
    duration_range_s: tuple[float, float] = (0.2, 1.5),
    wheels: Wheels | None = None,
    noise: WheelNoise | None = None,
    step_hz: float = 25.0,
    encoder_hz: float | None = None,
    max_speed_mps: float = 0.3,
    shift_noise_px: tuple[float, float] = (0.02, 0.05),
    m_per_px: float = 1.0e-4,
    track_points_m: tuple[tuple[float, float], ...] = ((0.05, 0.24), (0.05, -0.24)),
    ext_noise_scale: float = 1.0,
    invalid_fraction: float = 0.01,
    drop_fraction: float = 0.002,
    radius_error: float = 1.0e-3,
    internal_hz: float = 500.0,
    start_ns: int = 1_700_000_000 * 10**9,
) -> LabelledRun:
    """Generate a labelled run (module docstring describes the model).

    Parameters
    ----------
    duration_s
        Length of the run (the number of steps is about ``duration_s * step_hz``).
    seed
        Seed of every random choice; the same seed with ``slip=False`` gives the same plan
        and noise without slip events (a slip-free twin for comparisons).
    events_per_minute, kinds, ratio_range, duration_range_s
        Slip events: rate, kinds drawn from, slip ratio magnitudes (log-uniform) and
        durations (uniform).
    wheels
        Nominal wheels (what fusion is told); default the default rig's.
    noise
        Wheel noise model whose rolling noise the encoders get (ticks come from ``wheels``).
    encoder_hz
        Encoder sampling rate; default drawn from 50-100 Hz.
    ext_noise_scale
        Multiplies the exteroceptive noise (1: visiodometry-like).
    radius_error
        Relative error of each true wheel radius (random sign per wheel).

    Returns
    -------
    LabelledRun
    """
    if not (duration_s > 1.0 and step_hz > 0 and internal_hz >= 4 * step_hz):
        raise InputError("generate_run: need duration_s > 1, step_hz > 0, internal_hz >= 4*step_hz")
    rng = np.random.default_rng(seed)
    slip_rng = np.random.default_rng([seed, 1])
    wheels = wheels if wheels is not None else default_rig().wheels
    noise = noise if noise is not None else WheelNoise()
    b = wheels.wheelbase_m
    dt = 1.0 / internal_hz
    v, w, kind = _plan(rng, duration_s, dt, max_speed_mps)
    n = v.size
    t_ns = np.round(np.arange(n + 1) * dt * 1e9).astype(np.int64)  # sample boundaries

    ground = np.stack([(v - 0.5 * b * w) * dt, (v + 0.5 * b * w) * dt], axis=1)  # (n, 2)
    factor = np.ones((n, 2))
    lateral = np.zeros(n)

    events: list[SlipLabel] = []
    if slip and events_per_minute > 0:
        n_events = round(events_per_minute * duration_s / 60.0)
        busy = np.zeros(n, dtype=bool)
        speed = np.abs(ground) / dt
        for _ in range(n_events):
            for _attempt in range(200):
                k = str(slip_rng.choice(list(kinds)))
                dur = slip_rng.uniform(*duration_range_s)
                m = round(dur / dt)
                i0 = int(slip_rng.integers(0, max(1, n - m)))
                sl = slice(i0, i0 + m)
                if busy[max(0, i0 - int(1.0 / dt)) : i0 + m + int(1.0 / dt)].any():
                    continue
                if k == "lateral":
                    if not np.all(kind[sl] == _DRIVE) or np.min(np.abs(v[sl])) < 0.1:
                        continue
                    whs: tuple[str, ...] = ("left", "right")
                    ratio = float(slip_rng.uniform(0.05, 0.3)) * float(slip_rng.choice([-1, 1]))
                    lateral[sl] = ratio * np.abs(v[sl]) * dt
                else:
                    u = slip_rng.random()
                    whs = ("left",) if u < 0.425 else ("right",) if u < 0.85 else ("left", "right")
                    cols = [0 if x == "left" else 1 for x in whs]
                    if np.min(speed[sl][:, cols]) < 0.1 or not np.all(kind[sl] != _PAUSE):
                        continue
                    lo, hi = ratio_range
                    mag = float(math.exp(slip_rng.uniform(math.log(lo), math.log(hi))))
                    if k == "spin":
                        ratio, f = mag, 1.0 / (1.0 - mag)
                    else:
                        ratio, f = -mag, 1.0 - mag
                    factor[sl, cols] = f
                busy[sl] = True
                events.append(
                    SlipLabel(
                        int(start_ns + t_ns[i0]),
                        int(start_ns + t_ns[i0 + m]),
                        "both" if len(whs) == 2 else whs[0],
                        k,
                        ratio,
                    )
                )
                break
        events.sort(key=lambda e: e.start_ns)

    # Truth: exact integration of the per-sample twist.
    twist = np.stack([v * dt, lateral, w * dt], axis=1)
    truth = se2.accumulate(np.zeros(3), se2.expmap(twist))  # (n + 1, 3)

    # Encoders: rolled distance with slip and rolling noise, true radii, floored ticks.
    enc = ground * factor
    enc += rng.normal(size=enc.shape) * np.sqrt(noise.distance_var_m2_per_m * np.abs(enc))
    signs = rng.choice([-1.0, 1.0], size=2)
    true_r = np.array([wheels.radius_left_m, wheels.radius_right_m]) * (1.0 + radius_error * signs)
    true_wheels = Wheels(
        float(true_r[0]), float(true_r[1]), b, wheels.ticks_per_rev, wheels.counter_bits
    )
    angle = np.vstack([np.zeros((1, 2)), np.cumsum(enc, axis=0)]) / true_r  # at t_ns
    rate = encoder_hz if encoder_hz is not None else float(rng.uniform(50.0, 100.0))
    period = 1.0 / rate
    t_enc = rng.uniform(0, period) + np.arange(int((n * dt) / period) - 1) * period
    t_enc += rng.uniform(-0.1, 0.1, size=t_enc.size) * period
    t_enc_ns = np.unique(np.round(t_enc * 1e9).astype(np.int64))
    t_enc_ns = t_enc_ns[(t_enc_ns > 0) & (t_enc_ns < t_ns[-1])]
    tick = 2.0 * math.pi / wheels.ticks_per_rev
    ticks = np.stack(
        [np.floor(np.interp(t_enc_ns, t_ns, angle[:, i]) / tick).astype(np.int64) for i in (0, 1)]
    )
    if 0 < wheels.counter_bits < 63:
        ticks = ticks % (np.int64(1) << np.int64(wheels.counter_bits))
    enc_stamps = start_ns + t_enc_ns
    samples = WheelAngles.from_ticks(enc_stamps, ticks[0], ticks[1], wheels=wheels)

    # Camera frames on the internal grid, after the start padding, minus dropped frames.
    per = round(internal_hz / step_hz)
    first = round(0.5 / dt)
    frames = np.arange(first, n - first, per)
    keep = rng.random(frames.size) >= drop_fraction
    keep[0] = keep[-1] = True
    frames = frames[keep]
    stamps = start_ns + t_ns[frames]
    poses = se2.between(truth[frames[0]], truth[frames])
    true_motion = se2.between(poses[:-1], poses[1:])
    m_steps = true_motion.shape[0]
    base = _two_point_covariance(np.asarray(track_points_m, dtype=float), 1.0)
    sig = np.asarray(rng.uniform(*shift_noise_px, size=m_steps)) * m_per_px * ext_noise_scale
    cov = base[None, :, :] * (sig**2)[:, None, None]
    L = np.linalg.cholesky(base)
    xi = (rng.normal(size=(m_steps, 3)) @ L.T) * sig[:, None]
    measured = se2.compose(true_motion, se2.expmap(xi))
    valid = np.asarray(rng.random(m_steps)) >= invalid_fraction
    measured[~valid] = 0.0  # a failed tracker reports nothing useful
    steps = MotionSteps(stamps[:-1], stamps[1:], measured, cov, valid)
    return LabelledRun(
        steps=steps,
        samples=samples,
        left_ticks=ticks[0],
        right_ticks=ticks[1],
        encoder_stamps_ns=enc_stamps,
        wheels=wheels,
        true_wheels=true_wheels,
        truth_stamps_ns=stamps,
        truth_poses=poses,
        events=tuple(events),
    )
