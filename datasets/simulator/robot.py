"""The simulated robot: a differential drive with imperfect wheels, encoders and slip.

Motion: a plan of segments (still, straight, spot turn, arc) becomes a body twist
``(v, v_lateral, omega)`` sampled every millisecond with trapezoidal speed profiles; poses
are the exact integral (constant twist per millisecond, ``visiodometry.core.se2``).

Wheels: each wheel's contact point travels the rolling part of that motion,
``visiodometry.core.kinematics.contact_distances`` with the *true* wheelbase; the encoder turns by
that distance over the *true* radius, so a rig with nominal values sees systematic errors.

Slip (the injected truth that fusion must find), per wheel over an interval:

- ``spin`` with ratio ``s > 0``: the encoder rolls ``1 / (1 - s)`` times the ground distance,
- ``slide`` with ratio ``s < 0``: it rolls ``1 + s`` times it (``s = -1``: a locked wheel),

so that ``visiodometry.core.kinematics.slip_ratio(encoder, ground) == s`` for a wheel rolling
forward. The robot's true motion follows the plan; only what the encoders report changes.
``lateral`` skid with ratio ``q`` adds a sideways velocity ``q * |v|`` to the true motion,
which no encoder sees. Every event becomes a :class:`visiodometry.datasets.model.SlipLabel`, its
ratio
measured back with ``kinematics.slip_ratio`` over the interval.

Encoders count ``ticks_per_rev`` per revolution into a counter of ``counter_bits`` bits
(unsigned, wrapping), started at a seeded value close to the wrap so that runs exercise it,
and are sampled at their own rate and phase, not the cameras'.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from visiodometry.core import kinematics, se2
from visiodometry.core.errors import ConfigError
from visiodometry.core.rig import Camera, Rig, Wheels
from visiodometry.datasets.model import SlipLabel

Array = npt.NDArray[np.float64]

DT_NS = 1_000_000  # motion sampling step: 1 ms


@dataclass(frozen=True)
class Segment:
    """One piece of a drive plan.

    ``kind``: ``still`` (``duration_s``), ``straight`` (signed ``distance_m`` at ``speed``),
    ``turn`` (signed ``angle_rad`` on the spot at ``rate``), ``arc`` (signed ``distance_m``
    along a circle of signed ``radius_m``, positive to the left, at ``speed``).
    """

    kind: str
    distance_m: float = 0.0
    angle_rad: float = 0.0
    radius_m: float = 0.0
    duration_s: float = 0.0
    speed: float = 0.1
    rate: float = 0.5

    def __post_init__(self) -> None:
        if self.kind not in ("still", "straight", "turn", "arc"):
            raise ConfigError(f"plan segment: unknown kind {self.kind!r}")
        if self.kind == "arc" and self.radius_m == 0:
            raise ConfigError("plan segment: an arc needs a non-zero radius_m")
        if self.speed <= 0 or self.rate <= 0:
            raise ConfigError("plan segment: speed and rate must be positive")

    def scaled(self, factor: float) -> Segment:
        """The same segment at ``factor`` times the speed."""
        return Segment(
            self.kind,
            self.distance_m,
            self.angle_rad,
            self.radius_m,
            self.duration_s,
            self.speed * factor,
            self.rate * factor,
        )


def still(duration_s: float) -> Segment:
    """Stand still."""
    return Segment("still", duration_s=duration_s)


def straight(distance_m: float, speed: float) -> Segment:
    """Drive straight (negative distance: backwards)."""
    return Segment("straight", distance_m=distance_m, speed=speed)


def turn(angle_rad: float, rate: float) -> Segment:
    """Turn on the spot (positive: counter-clockwise)."""
    return Segment("turn", angle_rad=angle_rad, rate=rate)


def arc(distance_m: float, radius_m: float, speed: float) -> Segment:
    """Drive along a circle (positive radius: turning left)."""
    return Segment("arc", distance_m=distance_m, radius_m=radius_m, speed=speed)


@dataclass(frozen=True)
class SlipEvent:
    """Injected slip: ``kind`` (spin, slide, lateral) of ``wheel`` (left, right; both for
    lateral) with ``ratio`` from ``start_s`` to ``end_s`` (seconds from the run's start)."""

    start_s: float
    end_s: float
    wheel: str
    kind: str
    ratio: float

    def __post_init__(self) -> None:
        if self.end_s <= self.start_s:
            raise ConfigError("slip event: end_s must be after start_s")
        if self.kind == "spin" and not 0 < self.ratio < 1:
            raise ConfigError("slip event: a spin needs 0 < ratio < 1")
        if self.kind == "slide" and not -1 <= self.ratio < 0:
            raise ConfigError("slip event: a slide needs -1 <= ratio < 0")
        if self.kind == "lateral" and self.wheel != "both":
            raise ConfigError("slip event: a lateral skid moves both wheels (wheel 'both')")
        if self.kind in ("spin", "slide") and self.wheel not in ("left", "right"):
            raise ConfigError("slip event: spin and slide need wheel 'left' or 'right'")
        if self.kind not in ("spin", "slide", "lateral"):
            raise ConfigError(f"slip event: unknown kind {self.kind!r}")


def _profile(total: float, peak: float, accel: float) -> Array:
    """Per-millisecond rates of a trapezoidal profile covering ``|total|`` (signed)."""
    dist = abs(total)
    if dist == 0:
        return np.zeros(0)
    vp = min(peak, math.sqrt(dist * accel))
    t_acc = vp / accel
    t_total = 2 * t_acc + (dist - vp * t_acc) / vp
    n = max(math.ceil(t_total / (DT_NS * 1e-9)), 1)
    t = (np.arange(n) + 0.5) * DT_NS * 1e-9
    v = np.minimum(np.minimum(t / t_acc, (t_total - t) / t_acc), 1.0) * vp
    v = np.maximum(v, 0.0)
    v *= dist / (v.sum() * DT_NS * 1e-9)  # cover the distance exactly
    return np.asarray(np.sign(total) * v)


def plan_twists(
    plan: Sequence[Segment], *, accel: float = 0.3, angular_accel: float = 1.5
) -> Array:
    """``(n, 3)`` body twists ``(v, v_lateral, omega)`` per millisecond of a plan."""
    parts = []
    for seg in plan:
        if seg.kind == "still":
            n = round(seg.duration_s / (DT_NS * 1e-9))
            parts.append(np.zeros((n, 3)))
        elif seg.kind == "straight":
            v = _profile(seg.distance_m, seg.speed, accel)
            parts.append(np.stack([v, np.zeros_like(v), np.zeros_like(v)], axis=1))
        elif seg.kind == "turn":
            w = _profile(seg.angle_rad, seg.rate, angular_accel)
            parts.append(np.stack([np.zeros_like(w), np.zeros_like(w), w], axis=1))
        else:
            v = _profile(seg.distance_m, seg.speed, accel)
            parts.append(np.stack([v, np.zeros_like(v), v / seg.radius_m], axis=1))
    return np.concatenate(parts) if parts else np.zeros((0, 3))


def plan_duration_s(plan: Sequence[Segment]) -> float:
    """How long a plan takes."""
    return float(plan_twists(plan).shape[0] * DT_NS * 1e-9)


@dataclass(frozen=True, eq=False)
class Motion:
    """The robot's true motion: twist per millisecond and poses at the millisecond grid.

    ``poses[k]`` is the pose in the world at ``t0_ns + k * DT_NS``; between grid points the
    robot moves with the constant twist ``twists[k]``.
    """

    t0_ns: int
    twists: Array
    poses: Array

    @classmethod
    def from_twists(
        cls, t0_ns: int, twists: Array, start: Sequence[float] = (0.0, 0.0, 0.0)
    ) -> Motion:
        steps = se2.expmap(np.asarray(twists) * (DT_NS * 1e-9))
        return cls(
            int(t0_ns),
            np.asarray(twists, dtype=float),
            se2.accumulate(np.asarray(start, dtype=float), steps),
        )

    @property
    def end_ns(self) -> int:
        """End of the motion."""
        return int(self.t0_ns + self.twists.shape[0] * DT_NS)

    def pose_at(self, t_ns: npt.ArrayLike) -> Array:
        """Poses ``(..., 3)`` at any times within the motion (exact)."""
        t = np.asarray(t_ns, dtype=np.int64)
        rel = np.clip(t - self.t0_ns, 0, self.twists.shape[0] * DT_NS)
        k = np.minimum(rel // DT_NS, max(self.twists.shape[0] - 1, 0))
        frac = (rel - k * DT_NS) * 1e-9
        if self.twists.shape[0] == 0:
            return np.array(np.broadcast_to(self.poses[0], (*t.shape, 3)))
        return se2.compose(self.poses[k], se2.expmap(self.twists[k] * frac[..., None]))


def add_lateral_skid(twists: Array, events: Sequence[SlipEvent]) -> Array:
    """Twists with the lateral skid events added (``v_lateral = ratio * |v|``)."""
    out = np.array(twists, dtype=float)
    for ev in events:
        if ev.kind != "lateral":
            continue
        k0, k1 = int(ev.start_s / (DT_NS * 1e-9)), int(ev.end_s / (DT_NS * 1e-9))
        out[k0:k1, 1] += ev.ratio * np.abs(out[k0:k1, 0])
    return out


@dataclass(frozen=True, eq=False)
class WheelTruth:
    """Cumulative encoder angles (rad) per millisecond, and the ground truth per wheel."""

    enc_left: Array  # (n+1,) encoder angle at the grid times
    enc_right: Array
    ground_left: Array  # (n+1,) distance the contact point rolled (m)
    ground_right: Array


def wheel_truth(motion: Motion, wheels: Wheels, events: Sequence[SlipEvent]) -> WheelTruth:
    """Encoder angles of the true wheels under the motion and the slip events."""
    steps = se2.expmap(motion.twists * (DT_NS * 1e-9))
    dl, dr, _ = kinematics.contact_distances(steps, wheels.wheelbase_m)
    el, er = np.array(dl), np.array(dr)
    for ev in events:
        if ev.kind == "lateral":
            continue
        k0, k1 = int(ev.start_s / (DT_NS * 1e-9)), int(ev.end_s / (DT_NS * 1e-9))
        factor = 1.0 / (1.0 - ev.ratio) if ev.kind == "spin" else 1.0 + ev.ratio
        target = el if ev.wheel == "left" else er
        target[k0:k1] *= factor
    zero = np.zeros(1)
    return WheelTruth(
        enc_left=np.concatenate([zero, np.cumsum(el)]) / wheels.radius_left_m,
        enc_right=np.concatenate([zero, np.cumsum(er)]) / wheels.radius_right_m,
        ground_left=np.concatenate([zero, np.cumsum(dl)]),
        ground_right=np.concatenate([zero, np.cumsum(dr)]),
    )


def slip_labels(
    t0_ns: int, truth: WheelTruth, wheels: Wheels, motion: Motion, events: Sequence[SlipEvent]
) -> tuple[SlipLabel, ...]:
    """The labels of the events, their ratios measured back from the truth."""
    out = []
    for ev in events:
        k0, k1 = int(ev.start_s / (DT_NS * 1e-9)), int(ev.end_s / (DT_NS * 1e-9))
        if ev.kind == "lateral":
            steps = se2.expmap(motion.twists[k0:k1] * (DT_NS * 1e-9))
            fwd = float(np.abs(steps[:, 0]).sum())
            lat = float(steps[:, 1].sum())
            ratio = lat / fwd if fwd > 0 else 0.0
        else:
            enc = truth.enc_left if ev.wheel == "left" else truth.enc_right
            gnd = truth.ground_left if ev.wheel == "left" else truth.ground_right
            r = wheels.radius_left_m if ev.wheel == "left" else wheels.radius_right_m
            ratio = float(kinematics.slip_ratio((enc[k1] - enc[k0]) * r, gnd[k1] - gnd[k0]))
        out.append(SlipLabel(t0_ns + k0 * DT_NS, t0_ns + k1 * DT_NS, ev.wheel, ev.kind, ratio))
    return tuple(out)


def encoder_ticks(angle_rad: Array, wheels: Wheels, start_count: int) -> npt.NDArray[np.int64]:
    """Raw counter values of cumulative wheel angles (floor to whole ticks, wrapped)."""
    counts = (
        np.floor(angle_rad * (wheels.ticks_per_rev / (2.0 * math.pi))).astype(np.int64)
        + start_count
    )
    if 0 < wheels.counter_bits < 63:
        counts = np.mod(counts, np.int64(1) << np.int64(wheels.counter_bits))
    return counts


def sample_on_grid(values: Array, t0_ns: int, t_ns: npt.ArrayLike) -> Array:
    """Linear interpolation of per-millisecond grid values (constant rate in each step)."""
    t = (np.asarray(t_ns, dtype=np.int64) - t0_ns) / DT_NS
    return np.interp(t, np.arange(values.size), values)


# --------------------------------------------------------------------------- the true rig


@dataclass(frozen=True)
class RigErrors:
    """How the simulated robot's true rig differs from the nominal one.

    Relative errors of the wheel radii and wheelbase; per camera a relative scale error;
    camera 2's extra yaw (rad) and origin offset (m) in V; the offset of ``T_robot_vis``
    (camera 1 defines V, so its own mounting error is part of ``T_robot_vis``).
    """

    radius_left_rel: float = 0.003
    radius_right_rel: float = -0.002
    wheelbase_rel: float = 0.012
    scale_rel: tuple[float, ...] = (0.008, -0.006)
    yaw_rad: tuple[float, ...] = (0.0, 0.005)
    origin_offset_m: tuple[tuple[float, float], ...] = ((0.0, 0.0), (0.0015, -0.002))
    T_robot_vis_offset: tuple[float, float, float] = (0.004, -0.003, 0.01)


NO_ERRORS = RigErrors(0.0, 0.0, 0.0, (), (), (), (0.0, 0.0, 0.0))


def true_rig(nominal: Rig, errors: RigErrors = RigErrors()) -> Rig:
    """The simulated robot's true rig: the nominal one with ``errors`` applied."""
    cams = []
    for i, cam in enumerate(nominal.cameras):
        p = cam.parameters()
        scale = float(p["scale_m_per_px"]) * (
            1.0 + (errors.scale_rel[i] if i < len(errors.scale_rel) else 0.0)
        )
        yaw = float(p["yaw_rad"]) + (errors.yaw_rad[i] if i < len(errors.yaw_rad) else 0.0)
        off = errors.origin_offset_m[i] if i < len(errors.origin_offset_m) else (0.0, 0.0)
        cams.append(
            Camera.from_parameters(
                cam.name,
                width_px=cam.width_px,
                height_px=cam.height_px,
                scale_m_per_px=scale,
                aspect=float(p["aspect"]),
                shear=float(p["shear"]),
                yaw_rad=yaw,
                mirrored=bool(p["mirrored"]),
                origin_m=(float(cam.origin_m[0] + off[0]), float(cam.origin_m[1] + off[1])),
            )
        )
    w = nominal.wheels
    wheels = Wheels(
        radius_left_m=w.radius_left_m * (1.0 + errors.radius_left_rel),
        radius_right_m=w.radius_right_m * (1.0 + errors.radius_right_rel),
        wheelbase_m=w.wheelbase_m * (1.0 + errors.wheelbase_rel),
        ticks_per_rev=w.ticks_per_rev,
        counter_bits=w.counter_bits,
    )
    T = np.asarray(nominal.T_robot_vis) + np.asarray(errors.T_robot_vis_offset)
    return Rig(cameras=tuple(cams), T_robot_vis=T, wheels=wheels)
