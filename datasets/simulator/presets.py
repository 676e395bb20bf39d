"""Simulation presets: the paper's two runs, a slip run, a calibration drive, tape images,
and random drives.

=============  =================================================================================
``paper-run1``  paper §4.2 run 1: counter-clockwise square of four 1 m legs, a 90 degree spot
                turn at the end of each (351.3 degrees in all, the paper's ground truth), 1745
                frames per camera in 69.8 s at 25 fps, plain carpet, end-pose survey stored
``paper-run2``  run 2: the same square clockwise and slower (358.0 degrees in all), 2945
                frames per camera (117.8 s)
``slip``        88 s of straights, turns and an arc on gravel with seven labelled slip
                events: spin and slide of either wheel (8 % to a locked wheel), a lateral skid
``calibration`` 78 s of half-turns on the spot both ways, straight drives forwards and
                backwards, arcs both ways: what the joint kinematic-extrinsic calibration
                needs, on carpet
``tape``        still robot, a tape measure laid at several placements crossing both cameras
                (and two oblique ones per camera), one frame per camera and placement, true
                marks and noted readings stored
``random``      a seeded random drive of straights, turns, arcs and stops (about 60 s)
=============  =================================================================================

Every preset uses the same robot: the nominal rig is :func:`visiodometry.core.rig.default_rig`,
the true rig :func:`visiodometry.datasets.simulator.robot.true_rig` with the default
:class:`~visiodometry.datasets.simulator.robot.RigErrors`, so a calibration from ``tape`` and
``calibration`` applies to the other runs.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from visiodometry.core.errors import ConfigError
from visiodometry.datasets.simulator.camera import SensorModel
from visiodometry.datasets.simulator.ground import hash_u64
from visiodometry.datasets.simulator.robot import (
    DT_NS,
    RigErrors,
    Segment,
    SlipEvent,
    arc,
    plan_duration_s,
    still,
    straight,
    turn,
)

PRESETS = ("paper-run1", "paper-run2", "slip", "calibration", "tape", "random")

# Speeds stay within what frame-to-frame phase correlation handles well: at 25 fps, 0.1 m/s
# moves the ground 40 px (0.1 mm/px) between frames, and 0.35 rad/s turns the image by
# 0.8 degrees and moves it up to 34 px (cameras 0.24 m from the centre of a spot turn).

#: Total angle turned in the paper's two runs by its ground truth (§4.2): 351.3 degrees
#: counter-clockwise and 358.0 degrees clockwise. Each of the four turns of the square is a
#: quarter of that (87.8 and 89.5 degrees): nominally 90 degree turns that the robot, like
#: the paper's, did not quite complete, so the run does not end on its start and the
#: end-pose survey (§4.1) is well conditioned.
PAPER_TURN_DEG = (351.3, -358.0)


@dataclass(frozen=True)
class SimConfig:
    """Everything that defines a simulated run (a preset fills it in).

    ``n_frames`` fixes the number of frames per camera (the plan is padded with a still
    end); otherwise the run lasts as long as the plan. ``drop_rate`` is the probability
    that a camera drops a frame; ``tilt_rad`` per camera the (u, v) tilt of its optical
    axis; latencies are how much later than their stamps messages reach the bag.
    """

    name: str
    plan: tuple[Segment, ...]
    seed: int = 0
    ground: str = "carpet"
    fps: float = 25.0
    n_frames: int | None = None
    encoder_rate_hz: float = 50.0
    wheel_units: str = "ticks"
    slip: tuple[SlipEvent, ...] = ()
    drop_rate: float = 0.0
    tilt_rad: tuple[tuple[float, float], ...] = ()
    sensor: SensorModel = field(default_factory=SensorModel)
    rig_errors: RigErrors = field(default_factory=RigErrors)
    image_latency_ms: float = 3.0
    wheel_latency_ms: float = 1.0
    survey: bool = False
    survey_sigma_m: float = 5.0e-4
    tape: bool = False
    start_pose: tuple[float, float, float] = (0.0, 0.0, 0.0)
    supersample: int = 1

    def __post_init__(self) -> None:
        if self.fps <= 0 or self.encoder_rate_hz <= 0:
            raise ConfigError("simulation: fps and encoder_rate_hz must be positive")
        if not 0 <= self.drop_rate < 0.5:
            raise ConfigError("simulation: drop_rate must be in [0, 0.5)")
        if self.wheel_units not in ("ticks", "rad"):
            raise ConfigError(
                f"simulation: wheel_units must be 'ticks' or 'rad', got {self.wheel_units!r}"
            )
        if self.n_frames is not None and self.n_frames < 1:
            raise ConfigError("simulation: n_frames must be >= 1")

    def describe(self) -> dict[str, Any]:
        """Plain data of the configuration (stored with the recording)."""
        e = self.rig_errors
        return {
            "preset": self.name,
            "seed": self.seed,
            "ground": self.ground,
            "fps": self.fps,
            "n_frames": self.n_frames,
            "encoder_rate_hz": self.encoder_rate_hz,
            "wheel_units": self.wheel_units,
            "drop_rate": self.drop_rate,
            "supersample": self.supersample,
            "tilt_rad": [list(t) for t in self.tilt_rad],
            "sensor": {
                "exposure_s": self.sensor.exposure_s,
                "read_noise_dn": self.sensor.read_noise_dn,
                "shot_noise_dn": self.sensor.shot_noise_dn,
                "gain_drift": self.sensor.gain_drift,
                "gain_period_s": self.sensor.gain_period_s,
                "vignetting": self.sensor.vignetting,
            },
            "rig_errors": {
                "radius_left_rel": e.radius_left_rel,
                "radius_right_rel": e.radius_right_rel,
                "wheelbase_rel": e.wheelbase_rel,
                "scale_rel": list(e.scale_rel),
                "yaw_rad": list(e.yaw_rad),
                "origin_offset_m": [list(o) for o in e.origin_offset_m],
                "T_robot_vis_offset": list(e.T_robot_vis_offset),
            },
            "image_latency_ms": self.image_latency_ms,
            "wheel_latency_ms": self.wheel_latency_ms,
            "slip_events": [
                {
                    "start_s": s.start_s,
                    "end_s": s.end_s,
                    "wheel": s.wheel,
                    "kind": s.kind,
                    "ratio": s.ratio,
                }
                for s in self.slip
            ],
            "plan": [
                {k: v for k, v in vars(s).items() if v not in (0.0, None) or k == "kind"}
                for s in self.plan
            ],
        }


def _fit_speed(legs: Sequence[Segment], target_s: float) -> tuple[Segment, ...]:
    """The legs with all speeds scaled so that they take ``target_s`` seconds."""
    lo, hi = 0.05, 20.0
    for _ in range(60):
        mid = math.sqrt(lo * hi)
        if plan_duration_s([s.scaled(mid) for s in legs]) > target_s:
            lo = mid
        else:
            hi = mid
    return tuple(s.scaled(hi) for s in legs)


def _square(total_turn_deg: float, target_s: float) -> tuple[Segment, ...]:
    """Four 1 m legs, each ending with a spot turn of a quarter of ``total_turn_deg``."""
    legs: list[Segment] = []
    for _ in range(4):
        legs += [straight(1.0, 0.1), turn(math.radians(total_turn_deg) / 4, 0.3)]
    return (still(1.0), *_fit_speed(legs, target_s))


def _segment_starts(plan: Sequence[Segment]) -> list[tuple[float, float]]:
    out, t = [], 0.0
    for seg in plan:
        d = plan_duration_s([seg])
        out.append((t, t + d))
        t += d
    return out


def _slip_plan() -> tuple[tuple[Segment, ...], tuple[SlipEvent, ...]]:
    plan = (
        still(1.0),
        straight(2.0, 0.1),
        turn(math.pi / 2, 0.35),
        straight(1.5, 0.1),
        arc(1.2, 1.0, 0.09),
        straight(1.5, 0.1),
        turn(-math.pi / 2, 0.35),
        straight(1.2, 0.1),
        still(1.0),
    )
    spans = _segment_starts(plan)

    def at(
        seg: int, frac: float, length_s: float, wheel: str, kind: str, ratio: float
    ) -> SlipEvent:
        t0, t1 = spans[seg]
        start = t0 + frac * (t1 - t0)
        return SlipEvent(round(start, 3), round(start + length_s, 3), wheel, kind, ratio)

    events = (
        at(1, 0.25, 1.0, "left", "spin", 0.15),
        at(1, 0.65, 0.8, "right", "slide", -0.20),
        at(
            2, 0.30, 0.6, "right", "spin", 0.20
        ),  # counter-clockwise turn: right wheel rolls forward
        at(3, 0.40, 1.5, "both", "lateral", 0.05),
        at(4, 0.40, 0.5, "right", "spin", 0.30),
        at(5, 0.50, 0.6, "left", "slide", -1.0),  # a locked wheel, dragged
        at(7, 0.40, 0.8, "left", "spin", 0.08),
    )
    return plan, events


def _calibration_plan() -> tuple[Segment, ...]:
    return (
        still(1.0),
        turn(math.pi, 0.35),
        still(0.5),
        turn(-math.pi, 0.35),
        still(0.5),
        straight(1.0, 0.08),
        still(0.5),
        straight(-1.0, 0.08),
        still(0.5),
        turn(math.pi / 2, 0.35),
        arc(0.8, 0.6, 0.08),
        arc(0.8, -0.6, 0.08),
        turn(-math.pi / 2, 0.35),
        still(1.0),
    )


def _random_plan(seed: int, duration_s: float) -> tuple[Segment, ...]:
    rng = np.random.default_rng(hash_u64(seed, 0xD41BE))
    plan: list[Segment] = [still(1.0)]
    while plan_duration_s(plan) < duration_s - 1.0:
        kind = rng.choice(["straight", "turn", "arc", "still"], p=[0.4, 0.25, 0.25, 0.1])
        if kind == "straight":
            plan.append(
                straight(
                    float(rng.uniform(0.3, 1.5)) * rng.choice([1.0, 1.0, 1.0, -1.0]),
                    float(rng.uniform(0.04, 0.1)),
                )
            )
        elif kind == "turn":
            plan.append(
                turn(
                    float(rng.uniform(0.3, 3.1)) * rng.choice([-1.0, 1.0]),
                    float(rng.uniform(0.15, 0.35)),
                )
            )
        elif kind == "arc":
            plan.append(
                arc(
                    float(rng.uniform(0.3, 1.5)),
                    float(rng.uniform(0.3, 2.0)) * rng.choice([-1.0, 1.0]),
                    float(rng.uniform(0.04, 0.1)),
                )
            )
        else:
            plan.append(still(float(rng.uniform(0.3, 1.5))))
    plan.append(still(1.0))
    return tuple(plan)


def preset(name: str, *, seed: int = 0, **overrides: Any) -> SimConfig:
    """The configuration of preset ``name`` (see the module docstring); keyword overrides
    replace fields of :class:`SimConfig` (``random`` also takes ``duration_s``)."""
    duration = float(overrides.pop("duration_s", 60.0))
    if name == "paper-run1":
        cfg = SimConfig(
            name,
            _square(PAPER_TURN_DEG[0], 1745 / 25.0 - 2.0),
            seed=seed,
            n_frames=1745,
            survey=True,
        )
    elif name == "paper-run2":
        cfg = SimConfig(
            name,
            _square(PAPER_TURN_DEG[1], 2945 / 25.0 - 2.0),
            seed=seed,
            n_frames=2945,
            survey=True,
        )
    elif name == "slip":
        plan, events = _slip_plan()
        cfg = SimConfig(name, plan, seed=seed, ground="gravel", slip=events)
    elif name == "calibration":
        cfg = SimConfig(name, _calibration_plan(), seed=seed)
    elif name == "tape":
        cfg = SimConfig(name, (still(1.0),), seed=seed, tape=True, fps=1.0)
    elif name == "random":
        cfg = SimConfig(
            name, _random_plan(seed, duration), seed=seed, ground="gravel", drop_rate=0.002
        )
    else:
        raise ConfigError(f"simulation: unknown preset {name!r}; expected one of {list(PRESETS)}")
    try:
        return replace(cfg, **overrides)
    except TypeError as err:
        raise ConfigError(f"simulation: {err}") from err


def duration_ns(cfg: SimConfig) -> int:
    """How long the run lasts: its frames, or its plan."""
    if cfg.n_frames is not None:
        return round(cfg.n_frames * 1e9 / cfg.fps)
    return round(plan_duration_s(cfg.plan) * 1e9 / DT_NS) * DT_NS
