"""The rig model: cameras, their mounting, and the wheels.

Everything that turns pixels into metres or wheel angles into motion is defined here, once,
and used by the simulator, the motion solve, fusion and calibration alike.

Frames (DESIGN.md "Conventions"): the robot frame R has x forward, y left, its origin at the
kinematic origin (midpoint of the wheel contact points). The vis frame V is the common frame
of the cameras' scene frames (the paper's §2: camera 1's scene frame, so its origin is camera
1's scene origin). ``T_robot_vis`` is the pose of V in R (the paper's ``Tv2r``).

Camera model (paper §2.1 and §3.1): an affine, downward-looking camera. A pixel ``(u, v)``
(u right, v down, pixel centres at integers) maps to the V-frame point::

    p = origin_m + A @ ((u, v) - centre_px),      centre_px = ((width - 1) / 2, (height - 1) / 2)

``A`` (``pixel_to_ground``, metres per pixel) holds scale, pixel aspect (PAL resampling),
shear, the camera's rotation in V, and the mirror: a camera looking down sees the ground
mirrored relative to a top view, so ``det(A) < 0``. ``A`` factors uniquely as::

    A = R(yaw_rad) @ diag(1, -1 if mirrored else 1) @ scale_m_per_px * [[1, shear], [0, aspect]]
"""

from __future__ import annotations

import math
import os
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from visiodometry.core import kinematics, se2
from visiodometry.core.atomic import write_text_atomic
from visiodometry.core.errors import ConfigError
from visiodometry.core.fileio import load_yaml, number_text_hint
from visiodometry.core.plain import plain

Array = npt.NDArray[np.float64]

RIG_FORMAT = "visiodometry-rig/1"

#: PAL resampling of the paper's Sony DXC-9100P: a 792x582 CCD of square pixels is
#: resampled to 720x576, so a PAL pixel covers 792/720 CCD pixels across and 582/576 down.
PAL_ASPECT = (582.0 / 576.0) / (792.0 / 720.0)


@dataclass(frozen=True, eq=False)
class Camera:
    """One downward-looking camera: image size, pixel-to-ground matrix, scene origin in V."""

    name: str
    width_px: int
    height_px: int
    pixel_to_ground: Array  # 2x2, metres per pixel, maps pixel offsets to V
    origin_m: Array  # (2,), the image centre projected on the ground, in V

    def __post_init__(self) -> None:
        A = np.array(self.pixel_to_ground, dtype=float)
        o = np.array(self.origin_m, dtype=float).reshape(-1)
        if A.shape != (2, 2) or not np.all(np.isfinite(A)):
            raise ConfigError(f"camera {self.name!r}: pixel_to_ground must be a finite 2x2 matrix")
        if o.shape != (2,) or not np.all(np.isfinite(o)):
            raise ConfigError(f"camera {self.name!r}: origin_m must be two finite numbers")
        det = float(np.linalg.det(A))
        if abs(det) < 1e-24 or np.linalg.cond(A) > 1e6:
            raise ConfigError(
                f"camera {self.name!r}: pixel_to_ground is singular (det {det:.3g}); "
                "expected an invertible 2x2 matrix in metres per pixel"
            )
        if self.width_px <= 0 or self.height_px <= 0:
            raise ConfigError(f"camera {self.name!r}: image size must be positive")
        A.setflags(write=False)
        o.setflags(write=False)
        object.__setattr__(self, "pixel_to_ground", A)
        object.__setattr__(self, "origin_m", o)

    @classmethod
    def from_parameters(
        cls,
        name: str,
        *,
        width_px: int = 256,
        height_px: int = 256,
        scale_m_per_px: float,
        aspect: float = 1.0,
        shear: float = 0.0,
        yaw_rad: float = 0.0,
        mirrored: bool = True,
        origin_m: Sequence[float] = (0.0, 0.0),
    ) -> Camera:
        """Build a camera from scale, pixel aspect, shear, yaw in V and the mirror."""
        if not scale_m_per_px > 0:
            raise ConfigError(f"camera {name!r}: scale_m_per_px must be positive")
        if not aspect > 0:
            raise ConfigError(f"camera {name!r}: aspect must be positive")
        mirror = np.diag([1.0, -1.0 if mirrored else 1.0])
        upper = scale_m_per_px * np.array([[1.0, shear], [0.0, aspect]])
        A = se2.rot2(yaw_rad) @ mirror @ upper
        return cls(name, int(width_px), int(height_px), A, np.asarray(origin_m, dtype=float))

    def parameters(self) -> dict[str, float | bool]:
        """Decompose ``pixel_to_ground`` into scale, aspect, shear, yaw and mirror."""
        A = self.pixel_to_ground
        mirrored = bool(np.linalg.det(A) < 0)
        M = np.diag([1.0, -1.0 if mirrored else 1.0])
        # A = R(yaw) M U with U upper triangular, positive diagonal: the first column of A
        # is R(yaw) M (U00, 0), so yaw is the direction of (M applied to) that column.
        col = A[:, 0]
        yaw = math.atan2(col[1], col[0])
        U = M @ se2.rot2(-yaw) @ A
        scale = float(U[0, 0])
        return {
            "scale_m_per_px": scale,
            "aspect": float(U[1, 1] / scale),
            "shear": float(U[0, 1] / scale),
            "yaw_rad": float(yaw),
            "mirrored": mirrored,
        }

    @property
    def centre_px(self) -> Array:
        """Pixel coordinates of the image centre, ``((w - 1) / 2, (h - 1) / 2)``."""
        return np.array([(self.width_px - 1) / 2.0, (self.height_px - 1) / 2.0])

    @property
    def ground_to_pixel(self) -> Array:
        """Inverse of ``pixel_to_ground`` (pixels per metre)."""
        return np.asarray(np.linalg.inv(self.pixel_to_ground))

    def pixel_to_vis(self, uv_px: npt.ArrayLike) -> Array:
        """V-frame points (metres) of pixel coordinates ``(..., 2)``."""
        uv = np.asarray(uv_px, dtype=float)
        return np.asarray(self.origin_m + (uv - self.centre_px) @ self.pixel_to_ground.T)

    def vis_to_pixel(self, xy_m: npt.ArrayLike) -> Array:
        """Pixel coordinates of V-frame points ``(..., 2)``."""
        xy = np.asarray(xy_m, dtype=float)
        return np.asarray(self.centre_px + (xy - self.origin_m) @ self.ground_to_pixel.T)

    def shift_to_metric(self, shift_px: npt.ArrayLike) -> Array:
        """Metric displacement in V of an image shift ``(..., 2)`` in pixels, ``A @ s``."""
        return np.asarray(np.asarray(shift_px, dtype=float) @ self.pixel_to_ground.T)

    def metric_to_shift(self, shift_m: npt.ArrayLike) -> Array:
        """Image shift in pixels of a V-frame displacement ``(..., 2)``."""
        return np.asarray(np.asarray(shift_m, dtype=float) @ self.ground_to_pixel.T)

    def shift_for_motion(self, vis_motion: npt.ArrayLike) -> Array:
        """The image shift (pixels) this camera sees when V moves by ``vis_motion``.

        ``vis_motion`` is ``(..., 3)``: the pose of V at frame k+1 in V at frame k. Phase
        correlation is symmetric in its two frames, so under rotation it measures the
        displacement of the ground point that lies at the scene origin *midway* between
        the frames: at ``O - m/2`` in frame k and ``O + m/2`` in frame k+1 (both in V), with
        ``O - m/2 = R (O + m/2) + t``. Solved for ``m``::

            m = -2 (I + R^T)^-1 (O - R^T (O - t))

        Without rotation this is ``-R^T t`` for every camera, the classic shift; with
        rotation it differs from the displacement at the image centre by about
        ``theta * |m| / 2``. See :func:`midpoint_points` for the inverse use.
        """
        motion = np.asarray(vis_motion, dtype=float)
        th = motion[..., 2]
        c, s = np.cos(th), np.sin(th)
        o = self.origin_m
        dx, dy = o[0] - motion[..., 0], o[1] - motion[..., 1]
        # w = O - R^T (O - t)
        wx = o[0] - (c * dx + s * dy)
        wy = o[1] - (-s * dx + c * dy)
        # (I + R^T) = [[1 + c, s], [-s, 1 + c]], inverse = [[1 + c, -s], [s, 1 + c]] / det
        det = (1.0 + c) ** 2 + s**2
        mx = -2.0 * ((1.0 + c) * wx - s * wy) / det
        my = -2.0 * (s * wx + (1.0 + c) * wy) / det
        return self.metric_to_shift(np.stack([mx, my], axis=-1))

    def midpoint_points(self, shift_px: npt.ArrayLike) -> tuple[Array, Array]:
        """The V-frame points ``(O - m/2, O + m/2)`` of a measured shift, ``m = A s``.

        The first is the point's position in frame k, the second in frame k+1; a V-frame
        motion ``(R, t)`` satisfies ``first = R @ second + t`` for every camera.
        """
        m = self.shift_to_metric(shift_px)
        return self.origin_m - 0.5 * m, self.origin_m + 0.5 * m


@dataclass(frozen=True)
class Wheels:
    """Differential-drive wheels and their encoders."""

    radius_left_m: float
    radius_right_m: float
    wheelbase_m: float
    ticks_per_rev: int
    counter_bits: int = 32

    def __post_init__(self) -> None:
        for key in ("radius_left_m", "radius_right_m", "wheelbase_m"):
            value = getattr(self, key)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ConfigError(
                    f"wheels.{key}: expected a positive number of metres, got {value!r}"
                )
        if not self.ticks_per_rev > 0:
            raise ConfigError(
                f"wheels.ticks_per_rev: expected a positive integer, got {self.ticks_per_rev!r}"
            )
        if not 0 <= self.counter_bits <= 64:
            raise ConfigError(
                f"wheels.counter_bits: expected 0 (no wrap-around) to 64, got {self.counter_bits!r}"
            )

    @property
    def metres_per_tick(self) -> tuple[float, float]:
        """Ground distance of one encoder tick, left and right."""
        k = 2.0 * math.pi / self.ticks_per_rev
        return self.radius_left_m * k, self.radius_right_m * k

    def motion(self, dphi_left_rad: npt.ArrayLike, dphi_right_rad: npt.ArrayLike) -> Array:
        """Robot motion ``(..., 3)`` from wheel angle increments (exact arc)."""
        dl, dr = kinematics.wheel_distances(
            dphi_left_rad, dphi_right_rad, self.radius_left_m, self.radius_right_m
        )
        return kinematics.arc_motion(dl, dr, self.wheelbase_m)

    def contact_distances(self, motion: npt.ArrayLike) -> tuple[Array, Array, Array]:
        """Left and right contact-point arc lengths and lateral skid for robot motions."""
        return kinematics.contact_distances(motion, self.wheelbase_m)

    def angles_for(self, motion: npt.ArrayLike) -> tuple[Array, Array]:
        """Wheel angle increments that produce the rolling part of ``motion``."""
        dl, dr, _ = self.contact_distances(motion)
        return dl / self.radius_left_m, dr / self.radius_right_m


@dataclass(frozen=True, eq=False)
class Rig:
    """Cameras, their common frame's pose on the robot, and the wheels.

    ``uncertainty`` maps dotted keys (``wheels.wheelbase_m``, ``T_robot_vis.x_m``, ...) to
    1-sigma values; ``residuals`` holds free-form statistics of the calibration that produced
    the rig. Both are optional and round-trip through YAML.
    """

    cameras: tuple[Camera, ...]
    T_robot_vis: Array  # (x_m, y_m, yaw_rad): pose of V in the robot frame
    wheels: Wheels
    uncertainty: Mapping[str, float] = field(default_factory=dict)
    residuals: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        T = np.array(self.T_robot_vis, dtype=float).reshape(-1)
        if T.shape != (3,) or not np.all(np.isfinite(T)):
            raise ConfigError("T_robot_vis: expected finite (x_m, y_m, yaw_rad)")
        T.setflags(write=False)
        object.__setattr__(self, "T_robot_vis", T)
        object.__setattr__(self, "cameras", tuple(self.cameras))
        if not self.cameras:
            raise ConfigError("cameras: expected at least one camera")
        names = [c.name for c in self.cameras]
        if len(set(names)) != len(names):
            raise ConfigError(f"cameras: names must be unique, got {names}")

    def camera(self, name: str) -> Camera:
        """The camera called ``name``."""
        for cam in self.cameras:
            if cam.name == name:
                return cam
        raise ConfigError(
            f"rig has no camera {name!r}; cameras are {[c.name for c in self.cameras]}"
        )

    def vis_to_robot_motion(self, vis_motion: npt.ArrayLike) -> Array:
        """Robot motion ``T_robot_vis * V * T_robot_vis^-1`` of V-frame motions (paper eq. 5)."""
        return se2.conjugate(self.T_robot_vis, vis_motion)

    def robot_to_vis_motion(self, robot_motion: npt.ArrayLike) -> Array:
        """V-frame motion of robot motions, the inverse of :meth:`vis_to_robot_motion`."""
        return se2.conjugate(se2.inverse(self.T_robot_vis), robot_motion)

    def scene_origins_robot(self) -> Array:
        """``(n_cameras, 2)`` scene origins in the robot frame."""
        T = self.T_robot_vis
        R = se2.rot2(float(T[2]))
        return np.array([R @ c.origin_m + T[:2] for c in self.cameras])

    def with_values(self, **changes: Any) -> Rig:
        """A copy with fields replaced (``dataclasses.replace``)."""
        return replace(self, **changes)


def perturbed(rig: Rig, key: str, delta: float) -> Rig:
    """A copy of ``rig`` with the parameter named by an ``uncertainty`` key changed by
    ``delta``.

    Keys: ``cameras[i].scale_m_per_px``, ``.aspect``, ``.shear``, ``.yaw_rad``,
    ``cameras[i].origin_m[j]``; ``T_robot_vis.x_m``, ``.y_m``, ``.yaw_rad``;
    ``wheels.radius_left_m``, ``.radius_right_m``, ``.wheelbase_m``.

    Raises
    ------
    ConfigError
        If the key names no such parameter.
    """
    m = re.fullmatch(r"cameras\[(\d+)\]\.(\w+)(?:\[(\d)\])?", key)
    if m:
        i, name, j = int(m.group(1)), m.group(2), m.group(3)
        if i >= len(rig.cameras):
            raise ConfigError(f"{key}: the rig has {len(rig.cameras)} camera(s)")
        cam = rig.cameras[i]
        if name == "origin_m" and j is not None and int(j) < 2:
            origin = np.array(cam.origin_m, dtype=float)
            origin[int(j)] += delta
            new = replace(cam, origin_m=origin)
        elif name in ("scale_m_per_px", "aspect", "shear", "yaw_rad") and j is None:
            params = cam.parameters()
            params[name] = float(params[name]) + delta
            new = Camera.from_parameters(
                cam.name,
                width_px=cam.width_px,
                height_px=cam.height_px,
                origin_m=tuple(float(x) for x in cam.origin_m),
                **params,  # type: ignore[arg-type]
            )
        else:
            raise ConfigError(f"{key}: not a camera parameter")
        cams = list(rig.cameras)
        cams[i] = new
        return replace(rig, cameras=tuple(cams))
    group, _, name = key.partition(".")
    if group == "T_robot_vis" and name in ("x_m", "y_m", "yaw_rad"):
        T = np.array(rig.T_robot_vis, dtype=float)
        T[("x_m", "y_m", "yaw_rad").index(name)] += delta
        return replace(rig, T_robot_vis=T)
    if group == "wheels" and name in ("radius_left_m", "radius_right_m", "wheelbase_m"):
        return replace(rig, wheels=replace(rig.wheels, **{name: getattr(rig.wheels, name) + delta}))
    raise ConfigError(f"{key}: not a rig parameter")


def default_rig() -> Rig:
    """A rig modelled on the paper's robot (§2, §4).

    A Pioneer DXe (wheel diameter 195 mm, wheelbase 330 mm, 500-tick encoders on a 16-bit
    counter: about 1.2 mm of travel per tick), two Sony DXC-9100P cameras on either side,
    about 0.5 m above the ground, giving about 0.1 mm per pixel on 256x256 crops of a PAL
    720x576 image resampled from a 792x582 CCD. Camera 1 (left) defines V; the scene origins
    are 48 cm apart, 5 cm ahead of the axle.
    """
    left = Camera.from_parameters(
        "left", scale_m_per_px=1.0e-4, aspect=PAL_ASPECT, origin_m=(0.0, 0.0)
    )
    right = Camera.from_parameters(
        "right", scale_m_per_px=1.0e-4, aspect=PAL_ASPECT, origin_m=(0.0, -0.48)
    )
    wheels = Wheels(
        radius_left_m=0.0975,
        radius_right_m=0.0975,
        wheelbase_m=0.33,
        ticks_per_rev=500,
        counter_bits=16,
    )
    return Rig(cameras=(left, right), T_robot_vis=np.array([0.05, 0.24, 0.0]), wheels=wheels)


# --------------------------------------------------------------------------- YAML


def _where(source: str, key: str) -> str:
    return f"{source}: {key}" if source else key


def _number(
    node: Mapping[str, Any],
    key: str,
    path: str,
    source: str,
    *,
    positive: bool = False,
    default: float | None = None,
) -> float:
    if key not in node:
        if default is not None:
            return default
        raise ConfigError(f"{_where(source, path + key)}: missing; expected a number")
    value = node[key]
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(
            f"{_where(source, path + key)}: expected a number, got {type(value).__name__} "
            f"{value!r}{number_text_hint(value)}"
        )
    value = float(value)
    if not math.isfinite(value):
        raise ConfigError(f"{_where(source, path + key)}: expected a finite number, got {value!r}")
    if positive and value <= 0:
        raise ConfigError(
            f"{_where(source, path + key)}: expected a positive number, got {value!r}"
        )
    return value


def _integer(
    node: Mapping[str, Any],
    key: str,
    path: str,
    source: str,
    *,
    minimum: int,
    default: int | None = None,
) -> int:
    if key not in node:
        if default is not None:
            return default
        raise ConfigError(f"{_where(source, path + key)}: missing; expected an integer")
    value = node[key]
    if isinstance(value, bool) or not isinstance(value, int):
        hint = number_text_hint(value)
        if isinstance(value, float) and value.is_integer():
            hint = f"; write it as an integer ({int(value)})"
        raise ConfigError(
            f"{_where(source, path + key)}: expected an integer, "
            f"got {type(value).__name__} {value!r}{hint}"
        )
    if value < minimum:
        raise ConfigError(
            f"{_where(source, path + key)}: expected an integer >= {minimum}, got {value}"
        )
    return value


def _mapping(node: Any, path: str, source: str) -> Mapping[str, Any]:
    if not isinstance(node, Mapping):
        raise ConfigError(f"{_where(source, path)}: expected a mapping, got {type(node).__name__}")
    return node


def _vector(node: Mapping[str, Any], key: str, path: str, source: str, n: int) -> list[float]:
    if key not in node:
        raise ConfigError(f"{_where(source, path + key)}: missing; expected {n} numbers")
    value = node[key]
    if not isinstance(value, (list, tuple)) or len(value) != n:
        raise ConfigError(
            f"{_where(source, path + key)}: expected a list of {n} numbers, got {value!r}"
        )
    return [_number({f"{key}[{i}]": v}, f"{key}[{i}]", path, source) for i, v in enumerate(value)]


def _reject_unknown(node: Mapping[str, Any], allowed: set[str], path: str, source: str) -> None:
    # (a key YAML reads as a number, or as null, is unknown too: named as written)
    unknown = sorted((k for k in node if k not in allowed), key=str)
    if unknown:
        raise ConfigError(
            f"{_where(source, path + str(unknown[0]))}: unknown key; expected one of "
            f"{sorted(allowed)}"
        )


#: The largest plausible magnitude of an angle in a rig file: a full turn. More is absurd
#: (degrees written where radians belong, most likely).
MAX_ANGLE_RAD = 2.0 * math.pi


def _angle(
    node: Mapping[str, Any], key: str, path: str, source: str, *, default: float | None = None
) -> float:
    value = _number(node, key, path, source, default=default)
    if abs(value) > MAX_ANGLE_RAD:
        hint = (
            f"; if {value:g} is in degrees, write {math.radians(value):.6g}"
            if abs(value) <= 360.0
            else ""
        )
        raise ConfigError(
            f"{_where(source, path + key)}: {value:g} rad is more than a full turn; expected "
            f"radians within +-2 pi (6.283){hint}"
        )
    return value


_UNCERTAINTY_KEY = re.compile(
    r"cameras\[(?P<camera>\d+)\]\.(?P<cam>scale_m_per_px|aspect|shear|yaw_rad|origin_m\[[01]\])"
    r"|T_robot_vis\.(?P<T>x_m|y_m|yaw_rad)"
    r"|wheels\.(?P<wheel>radius_left_m|radius_right_m|wheelbase_m)"
)
_UNCERTAINTY_KEYS = (
    "cameras[i].scale_m_per_px, .aspect, .shear, .yaw_rad, .origin_m[0] or .origin_m[1]; "
    "T_robot_vis.x_m, .y_m or .yaw_rad; wheels.radius_left_m, .radius_right_m or .wheelbase_m"
)


def _sigma_limit(
    key: re.Match[str], cameras: Sequence[Camera], wheels: Wheels
) -> tuple[float, str, str]:
    """The largest plausible 1-sigma of an ``uncertainty`` key, its unit, and what it is."""
    name = key.group("cam") or key.group("T") or key.group("wheel")
    if name == "yaw_rad":
        return math.pi, " rad", "pi rad, half a turn (degrees written for radians?)"
    if name.startswith("origin_m") or name in ("x_m", "y_m"):
        return 1.0, " m", "a metre"
    if key.group("wheel"):
        value = float(getattr(wheels, name))
        return value, " m", f"the value itself ({value:g} m)"
    if name == "shear":
        return 1.0, "", "1 (a shear of 45 degrees)"
    value = float(cameras[int(key.group("camera"))].parameters()[name])
    unit = " m/px" if name == "scale_m_per_px" else ""
    return value, unit, f"the value itself ({value:g}{unit})"


def _uncertainty(
    node: Mapping[str, Any], cameras: Sequence[Camera], wheels: Wheels, source: str
) -> dict[str, float]:
    """The ``uncertainty:`` mapping: known dotted keys, finite 1-sigma values >= 0 of
    plausible size."""
    out: dict[str, float] = {}
    for raw, value in node.items():
        key = str(raw)
        where = _where(source, f"uncertainty.{key}")
        m = _UNCERTAINTY_KEY.fullmatch(key)
        if m is None:
            raise ConfigError(f"{where}: unknown key; expected {_UNCERTAINTY_KEYS}")
        if m.group("camera") is not None and int(m.group("camera")) >= len(cameras):
            raise ConfigError(f"{where}: the rig has {len(cameras)} camera(s), numbered from 0")
        sigma = _number({key: value}, key, "uncertainty.", source)
        if sigma < 0:
            raise ConfigError(f"{where}: expected a 1-sigma value >= 0, got {sigma:g}")
        limit, unit, what = _sigma_limit(m, cameras, wheels)
        if sigma > limit:
            raise ConfigError(f"{where}: 1-sigma {sigma:g}{unit} is absurd: more than {what}")
        out[key] = sigma
    return out


_CAMERA_PARAMS = {"scale_m_per_px", "aspect", "shear", "yaw_rad", "mirrored"}


def _camera_from_dict(node: Any, index: int, source: str) -> Camera:
    path = f"cameras[{index}]."
    node = _mapping(node, path.rstrip("."), source)
    _reject_unknown(
        node,
        {"name", "width_px", "height_px", "origin_m", "pixel_to_ground"} | _CAMERA_PARAMS,
        path,
        source,
    )
    name = node.get("name", f"camera{index + 1}")
    if not isinstance(name, str) or not name:
        raise ConfigError(f"{_where(source, path + 'name')}: expected a non-empty string")
    width = _integer(node, "width_px", path, source, minimum=1)
    height = _integer(node, "height_px", path, source, minimum=1)
    origin = _vector(node, "origin_m", path, source, 2)
    has_matrix = "pixel_to_ground" in node
    params = _CAMERA_PARAMS & set(node)
    if has_matrix and params:
        raise ConfigError(
            f"{_where(source, path + 'pixel_to_ground')}: give either the matrix or "
            f"{sorted(_CAMERA_PARAMS)}, not both"
        )
    if has_matrix:
        rows = node["pixel_to_ground"]
        if not isinstance(rows, (list, tuple)) or len(rows) != 2:
            raise ConfigError(
                f"{_where(source, path + 'pixel_to_ground')}: expected [[a, b], [c, d]] in m/px"
            )
        A = np.array(
            [_vector({"pixel_to_ground": r}, "pixel_to_ground", path, source, 2) for r in rows]
        )
        det = float(np.linalg.det(A))
        if abs(det) < 1e-24 or np.linalg.cond(A) > 1e6:
            raise ConfigError(
                f"{_where(source, path + 'pixel_to_ground')}: singular matrix (det {det:.3g}); "
                "expected an invertible 2x2 matrix in metres per pixel"
            )
        return Camera(name, width, height, A, np.array(origin))
    mirrored = node.get("mirrored", True)
    if not isinstance(mirrored, bool):
        raise ConfigError(f"{_where(source, path + 'mirrored')}: expected true or false")
    return Camera.from_parameters(
        name,
        width_px=width,
        height_px=height,
        scale_m_per_px=_number(node, "scale_m_per_px", path, source, positive=True),
        aspect=_number(node, "aspect", path, source, positive=True, default=1.0),
        shear=_number(node, "shear", path, source, default=0.0),
        yaw_rad=_angle(node, "yaw_rad", path, source, default=0.0),
        mirrored=mirrored,
        origin_m=origin,
    )


def rig_from_dict(data: Any, *, source: str = "") -> Rig:
    """Validate and build a :class:`Rig` from parsed YAML; errors name ``source`` and the key."""
    data = _mapping(data, "rig", source)
    _reject_unknown(
        data, {"format", "cameras", "T_robot_vis", "wheels", "uncertainty", "residuals"}, "", source
    )
    fmt = data.get("format", RIG_FORMAT)
    if fmt != RIG_FORMAT:
        raise ConfigError(f"{_where(source, 'format')}: expected {RIG_FORMAT!r}, got {fmt!r}")
    if "cameras" not in data:
        raise ConfigError(f"{_where(source, 'cameras')}: missing; expected a list of cameras")
    cams = data["cameras"]
    if not isinstance(cams, list) or not cams:
        raise ConfigError(f"{_where(source, 'cameras')}: expected a non-empty list of cameras")
    cameras = tuple(_camera_from_dict(c, i, source) for i, c in enumerate(cams))
    if "T_robot_vis" not in data:
        raise ConfigError(
            f"{_where(source, 'T_robot_vis')}: missing; expected {{x_m, y_m, yaw_rad}}"
        )
    tnode = _mapping(data["T_robot_vis"], "T_robot_vis", source)
    _reject_unknown(tnode, {"x_m", "y_m", "yaw_rad"}, "T_robot_vis.", source)
    T = np.array(
        [
            _number(tnode, "x_m", "T_robot_vis.", source),
            _number(tnode, "y_m", "T_robot_vis.", source),
            _angle(tnode, "yaw_rad", "T_robot_vis.", source),
        ]
    )
    if "wheels" not in data:
        raise ConfigError(f"{_where(source, 'wheels')}: missing; expected the wheel parameters")
    w = _mapping(data["wheels"], "wheels", source)
    _reject_unknown(
        w,
        {"radius_left_m", "radius_right_m", "wheelbase_m", "ticks_per_rev", "counter_bits"},
        "wheels.",
        source,
    )
    wheels = Wheels(
        radius_left_m=_number(w, "radius_left_m", "wheels.", source, positive=True),
        radius_right_m=_number(w, "radius_right_m", "wheels.", source, positive=True),
        wheelbase_m=_number(w, "wheelbase_m", "wheels.", source, positive=True),
        ticks_per_rev=_integer(w, "ticks_per_rev", "wheels.", source, minimum=1),
        counter_bits=_integer(w, "counter_bits", "wheels.", source, minimum=0, default=32),
    )
    unc = data.get("uncertainty", {}) or {}
    unc = _mapping(unc, "uncertainty", source)
    uncertainty = _uncertainty(unc, cameras, wheels, source)
    residuals = _mapping(data.get("residuals", {}) or {}, "residuals", source)
    return Rig(cameras, T, wheels, uncertainty, dict(residuals))


def rig_to_dict(rig: Rig) -> dict[str, Any]:
    """Plain data for YAML; cameras are written as their matrix (lossless)."""
    cams = []
    for cam in rig.cameras:
        cams.append(
            {
                "name": cam.name,
                "width_px": cam.width_px,
                "height_px": cam.height_px,
                "origin_m": [float(v) for v in cam.origin_m],
                "pixel_to_ground": [[float(v) for v in row] for row in cam.pixel_to_ground],
            }
        )
    out: dict[str, Any] = {
        "format": RIG_FORMAT,
        "cameras": cams,
        "T_robot_vis": {
            "x_m": float(rig.T_robot_vis[0]),
            "y_m": float(rig.T_robot_vis[1]),
            "yaw_rad": float(rig.T_robot_vis[2]),
        },
        "wheels": {
            "radius_left_m": rig.wheels.radius_left_m,
            "radius_right_m": rig.wheels.radius_right_m,
            "wheelbase_m": rig.wheels.wheelbase_m,
            "ticks_per_rev": rig.wheels.ticks_per_rev,
            "counter_bits": rig.wheels.counter_bits,
        },
    }
    if rig.uncertainty:
        out["uncertainty"] = {k: float(v) for k, v in rig.uncertainty.items()}
    if rig.residuals:
        out["residuals"] = plain(rig.residuals)
    return out


def _camera_comment(cam: Camera) -> str:
    p = cam.parameters()
    return (
        f"# {cam.name}: scale {p['scale_m_per_px'] * 1e3:.6f} mm/px, aspect {p['aspect']:.6f}, "
        f"shear {p['shear']:.6f}, yaw {math.degrees(float(p['yaw_rad'])):.4f} deg, "
        f"{'mirrored' if p['mirrored'] else 'NOT mirrored'}"
    )


def dump_rig(rig: Rig) -> str:
    """The rig as YAML text, with the decomposed camera parameters as comments."""
    import yaml

    header = ["# visiodometry rig (units: m, rad; pixel_to_ground in m/px)"]
    header += [_camera_comment(c) for c in rig.cameras]
    body = yaml.safe_dump(rig_to_dict(rig), sort_keys=False, default_flow_style=None)
    return "\n".join(header) + "\n" + body


def load_rig(path: str | os.PathLike[str]) -> Rig:
    """Read and validate a rig YAML file (numbers as :func:`visiodometry.core.fileio.load_yaml`
    reads them: ``3e-1`` is a number)."""
    p = Path(path)
    data = load_yaml(p, "rig")
    if data is None:
        raise ConfigError(f"{p}: empty rig file; expected cameras, T_robot_vis and wheels")
    return rig_from_dict(data, source=str(p))


def save_rig(rig: Rig, path: str | os.PathLike[str]) -> None:
    """Write a rig YAML file atomically (temporary name, then rename)."""
    write_text_atomic(Path(path), dump_rig(rig))
