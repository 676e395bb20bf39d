"""Tape-measure images for the camera calibration (paper §3.1, fig. 4), with the true marks.

A tape measure lies flat on the ground, under the still robot, crossing the cameras' views.
It is a bright band of ``width_m`` with one straight edge; dark graduation lines every 1 mm
run from that edge into the band, longer every 5 mm and longer still every 10 mm. There
are no printed numerals: a person taking the photographs notes, per image, the reading of
the graduation nearest the image centre, and the simulator stores that note too.

Reading direction (the convention the mark detector relies on): seen from above, the tape
body lies to the right when facing the direction of increasing readings. With readings
increasing along the unit vector ``d`` (V frame, x forward, y left), the body is on the side
of ``n = (d_y, -d_x)``.

True marks: for each graduation in view, the pixel where its centre line meets the straight
edge, computed with the rig's own ``Camera.vis_to_pixel``, and its reading. Rendering is
anti-aliased by ``4 x 4`` point samples per pixel through ``Camera.pixel_to_vis``, over the
simulator's ground, then blurred slightly (optics) and exposed with sensor noise.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np
import numpy.typing as npt

from visiodometry.core import se2
from visiodometry.core.errors import ConfigError
from visiodometry.core.rig import Camera, Rig
from visiodometry.core.tape_marks import TapeMarks
from visiodometry.datasets.simulator.camera import CameraRenderer, Sensor, SensorModel
from visiodometry.datasets.simulator.ground import GroundTexture, hash_u64

Array = npt.NDArray[np.float64]

GRADUATION_M = 1.0e-3


@dataclass(frozen=True)
class TapeStyle:
    """Appearance of the tape (lengths in metres, brightness in [0, 1] of full scale)."""

    width_m: float = 0.016
    line_width_m: float = 1.5e-4
    short_m: float = 2.5e-3
    medium_m: float = 4.0e-3
    long_m: float = 6.0e-3
    tape_brightness: float = 0.82
    line_brightness: float = 0.12
    blur_px: float = 0.5

    def __post_init__(self) -> None:
        for key in ("width_m", "line_width_m", "short_m", "medium_m", "long_m"):
            if not getattr(self, key) > 0:
                raise ConfigError(f"tape style: {key} must be positive")
        if not self.short_m <= self.medium_m <= self.long_m <= self.width_m:
            raise ConfigError("tape style: expected short_m <= medium_m <= long_m <= width_m")


@dataclass(frozen=True)
class TapePlacement:
    """One laying of the tape, in the rig's V frame.

    ``point_m`` is a point on the straight edge whose reading is ``reading_m``; readings
    increase along ``angle_rad`` (direction in V, counter-clockwise from V's x axis).
    """

    point_m: tuple[float, float]
    angle_rad: float
    reading_m: float

    @property
    def direction(self) -> Array:
        """Unit vector of increasing readings."""
        return np.array([math.cos(self.angle_rad), math.sin(self.angle_rad)])

    @property
    def body_normal(self) -> Array:
        """Unit vector from the edge into the tape body (to the right of ``direction``)."""
        d = self.direction
        return np.array([d[1], -d[0]])

    def reading_at(self, xy_m: npt.ArrayLike) -> Array:
        """Reading of the foot of each V-frame point on the edge line."""
        p = np.asarray(xy_m, dtype=float) - np.asarray(self.point_m)
        return np.asarray(self.reading_m + p @ self.direction)

    def across(self, xy_m: npt.ArrayLike) -> Array:
        """Signed distance of each point from the edge, positive into the body."""
        p = np.asarray(xy_m, dtype=float) - np.asarray(self.point_m)
        return np.asarray(p @ self.body_normal)


@dataclass(frozen=True, eq=False)
class TapeViews:
    """Rendered tape images and their truth.

    ``images[p, c]`` is camera ``camera_names[c]``'s 8-bit image of placement ``p``;
    ``marks`` holds the true marks of all images; ``centre_reading_m[p, c]`` is the reading
    of the graduation nearest that image's centre (NaN where the image shows no tape).
    """

    camera_names: tuple[str, ...]
    placements: tuple[TapePlacement, ...]
    images: npt.NDArray[np.uint8]
    marks: TapeMarks
    centre_reading_m: Array
    style: TapeStyle = field(default_factory=TapeStyle)


def _line_length(style: TapeStyle, k: npt.NDArray[np.int64]) -> Array:
    return np.where(k % 10 == 0, style.long_m, np.where(k % 5 == 0, style.medium_m, style.short_m))


def default_placements(
    rig: Rig, *, seed: int = 0, single_camera: bool = True
) -> list[TapePlacement]:
    """Placements crossing the first two cameras at several angles, plus oblique ones.

    Six placements cross both views (the first two cameras), at angles up to the steepest
    that still crosses both 25 mm views, with readings increasing from one camera to the
    other or back. With ``single_camera``, each camera also gets two placements at 45 and
    -30 degrees to that line, crossing its view alone: tape directions that differ by more
    than a few degrees make the pixel aspect observable.
    """
    cams = rig.cameras
    rng = np.random.default_rng(hash_u64(seed, 0x7A9E))
    out: list[TapePlacement] = []
    if len(cams) >= 2:
        o1, o2 = cams[0].origin_m, cams[1].origin_m
        base = o2 - o1
        dist = float(np.hypot(*base))
        u = base / dist
        n = np.array([u[1], -u[0]])
        offsets_mm = [(-5.0, 5.0), (5.0, -5.0), (0.0, 0.0), (-3.0, -6.0), (6.0, 2.0), (2.0, 6.0)]
        for i, (e1, e2) in enumerate(offsets_mm):
            p1 = o1 + n * e1 * 1e-3
            p2 = o2 + n * e2 * 1e-3
            d = (p2 - p1) / float(np.hypot(*(p2 - p1)))
            reverse = i % 2 == 1
            if reverse:
                d = -d
            start = p2 if reverse else p1
            reading = 0.25 + 0.07 * i + float(rng.uniform(0.0, GRADUATION_M))
            out.append(
                TapePlacement((float(start[0]), float(start[1])), math.atan2(d[1], d[0]), reading)
            )
        base_angle = math.atan2(u[1], u[0])
    else:
        base_angle = math.pi / 2
    if single_camera:
        for cam in cams:
            for j, tilt in enumerate((math.radians(45.0), math.radians(-30.0))):
                angle = base_angle + tilt
                d = np.array([math.cos(angle), math.sin(angle)])
                nrm = np.array([d[1], -d[0]])
                p = cam.origin_m - nrm * (2.0e-3 + 2.0e-3 * j)
                reading = 1.1 + 0.05 * j + float(rng.uniform(0.0, GRADUATION_M))
                out.append(TapePlacement((float(p[0]), float(p[1])), angle, reading))
    return out


def true_marks(
    camera: Camera, placement: TapePlacement, *, margin_px: float = 1.0
) -> tuple[Array, Array]:
    """Pixels ``(n, 2)`` and readings ``(n,)`` of the graduations in view of ``camera``.

    A graduation's mark is where its centre line meets the straight edge; kept when it lies
    at least ``margin_px`` inside the image.
    """
    corners = camera.pixel_to_vis(
        np.array(
            [
                [0, 0],
                [camera.width_px - 1, 0],
                [0, camera.height_px - 1],
                [camera.width_px - 1, camera.height_px - 1],
            ],
            dtype=float,
        )
    )
    r = placement.reading_at(corners)
    k0 = math.floor(r.min() / GRADUATION_M) - 1
    k1 = math.ceil(r.max() / GRADUATION_M) + 1
    k = np.arange(k0, k1 + 1)
    readings = k * GRADUATION_M
    pts = (
        np.asarray(placement.point_m)
        + (readings - placement.reading_m)[:, None] * placement.direction
    )
    uv = camera.vis_to_pixel(pts)
    inside = (
        (uv[:, 0] >= margin_px)
        & (uv[:, 0] <= camera.width_px - 1 - margin_px)
        & (uv[:, 1] >= margin_px)
        & (uv[:, 1] <= camera.height_px - 1 - margin_px)
    )
    return uv[inside], np.asarray(readings[inside], dtype=float)


def _tape_layer(
    camera: Camera, placement: TapePlacement, style: TapeStyle, ss: int
) -> tuple[Array, Array]:
    """Per pixel: coverage of the tape body and the mean brightness over the covered part."""
    h, w = camera.height_px, camera.width_px
    off = (np.arange(ss) + 0.5) / ss - 0.5
    v, u = np.mgrid[0:h, 0:w].astype(float)
    ou, ov = np.meshgrid(off, off)
    uu = u[:, :, None] + ou.reshape(1, 1, -1)
    vv = v[:, :, None] + ov.reshape(1, 1, -1)
    xy = camera.pixel_to_vis(np.stack([uu, vv], axis=-1))
    s = placement.reading_at(xy)
    t = placement.across(xy)
    body = (t >= 0.0) & (t <= style.width_m)
    k = np.rint(s / GRADUATION_M).astype(np.int64)
    on_line = (np.abs(s - k * GRADUATION_M) <= 0.5 * style.line_width_m) & (
        t <= _line_length(style, k)
    )
    value = np.where(on_line, style.line_brightness, style.tape_brightness)
    coverage = body.mean(axis=-1)
    bright = np.where(body, value, 0.0).sum(axis=-1)
    return np.asarray(coverage, dtype=float), np.asarray(bright / ss / ss, dtype=float)


def render_tape_views(
    rig: Rig,
    *,
    seed: int = 0,
    placements: Sequence[TapePlacement] | None = None,
    ground: str | GroundTexture = "carpet",
    style: TapeStyle | None = None,
    sensor: SensorModel | None = None,
    supersample: int = 4,
) -> TapeViews:
    """Render every camera's image of every tape placement, with the true marks.

    Parameters
    ----------
    rig
        The rig that takes the images (in a simulation, the *true* rig).
    seed
        Ground, placements (when not given) and noise.
    placements
        Tape placements in V; default :func:`default_placements`.
    ground
        Ground kind or texture under the tape (the same patch of ground in every image of
        one camera, as the robot stands still while the tape is moved).
    style, sensor
        Tape appearance and camera sensor (exposure blur is irrelevant: the robot is still).
    supersample
        Point samples per pixel along each axis for anti-aliasing.

    Returns
    -------
    TapeViews
        Images ``(n_placements, n_cameras, H, W)`` uint8, true marks (placement index,
        camera, pixel, reading) and the reading noted per image.
    """
    style = style or TapeStyle()
    sensor = sensor or SensorModel(gain_drift=0.0)
    if placements is None:
        placements = default_placements(rig, seed=seed)
    placements = tuple(placements)
    if not placements:
        raise ConfigError("tape: expected at least one placement")
    sizes = {(c.height_px, c.width_px) for c in rig.cameras}
    if len(sizes) != 1:
        raise ConfigError("tape: all cameras must have the same image size to stack the images")
    ((h, w),) = sizes
    texture = ground if isinstance(ground, GroundTexture) else GroundTexture(ground, seed=seed)
    robot_pose = np.array([1.5, -0.7, 0.4]) + np.random.default_rng(hash_u64(seed, 0x6A)).uniform(
        -1, 1, 3
    )
    images = np.zeros((len(placements), len(rig.cameras), h, w), dtype=np.uint8)
    centre = np.full((len(placements), len(rig.cameras)), np.nan)
    parts: list[TapeMarks] = []
    for ci, cam in enumerate(rig.cameras):
        T_world_vis = se2.compose(robot_pose, rig.T_robot_vis)  # the still robot's V frame
        background = CameraRenderer(cam, texture).ideal(T_world_vis).astype(np.float64)
        exposer = Sensor(sensor, w, h, seed=seed, index=100 + ci)
        for pi, placement in enumerate(placements):
            coverage, bright = _tape_layer(cam, placement, style, supersample)
            ideal = background * (1.0 - coverage) + bright
            if style.blur_px > 0:
                ideal = np.asarray(
                    cv2.GaussianBlur(ideal, (0, 0), style.blur_px, borderType=cv2.BORDER_REFLECT),
                    dtype=float,
                )
            images[pi, ci] = exposer.expose(ideal.astype(np.float32), t_s=0.0, frame=pi)
            uv, readings = true_marks(cam, placement)
            if readings.size:
                rc = float(placement.reading_at(cam.origin_m))
                centre[pi, ci] = float(readings[np.argmin(np.abs(readings - rc))])
                parts.append(
                    TapeMarks(
                        np.full(readings.size, pi, dtype=np.int64),
                        np.full(readings.size, cam.name),
                        uv[:, 0],
                        uv[:, 1],
                        readings,
                    )
                )
    marks = TapeMarks.concatenate(parts)
    return TapeViews(tuple(c.name for c in rig.cameras), placements, images, marks, centre, style)
