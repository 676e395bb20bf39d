"""Tape marks with known truth, as clicked by hand: the test suite's and the calibration
benchmark's input to the tape calibration (paper §3.1) without rendering images.

Each mark is where a graduation meets the tape's edge, projected through the true camera
(``Camera.vis_to_pixel``), with Gaussian localisation noise in pixels and, optionally,
misread graduations (a reading one pitch off, the typical blunder). The rendered
counterpart, tape images and their true marks, is
:mod:`visiodometry.datasets.simulator.tape`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from visiodometry.core.errors import InputError
from visiodometry.core.rig import Camera
from visiodometry.core.tape_marks import TapeMarks

Array = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

#: Tape graduation pitch (1 mm), as on any metric measuring tape.
TAPE_PITCH_M = 1e-3


@dataclass(frozen=True, eq=False)
class SyntheticTape:
    """Tape marks with their truth.

    ``lines`` holds each placement's ``(x_m, y_m, angle_rad)`` in V: the point at reading
    ``anchor_reading_m`` and the direction of increasing readings. ``misread`` lists the
    rows of ``marks`` whose reading was corrupted (one pitch off).
    """

    marks: TapeMarks
    cameras: tuple[Camera, ...]
    lines: Array
    anchor_reading_m: Array
    misread: IntArray


def tape_lines(
    cameras: Sequence[Camera],
    rng: np.random.Generator,
    *,
    n_across: int = 4,
    single_angles_deg: Sequence[float] = (45.0, 90.0),
) -> Array:
    """Tape placements ``(x_m, y_m, angle_rad)`` in V that a person would lay.

    ``n_across`` placements per further camera run from camera 1's view to that camera's
    (they can differ in angle only by the views' width over the baseline, a few degrees);
    for every camera, one placement per ``single_angles_deg`` crosses only its view, at
    that angle to the across direction, which is what makes the pixel aspect observable.
    """
    out = []
    o0 = cameras[0].origin_m
    half_view = 0.5 * min(
        cameras[0].width_px * abs(cameras[0].pixel_to_ground[0, 0]),
        cameras[0].height_px * abs(cameras[0].pixel_to_ground[1, 1]),
    )
    for cam in cameras[1:]:
        base = cam.origin_m - o0
        ang = math.atan2(base[1], base[0])
        normal = np.array([-math.sin(ang), math.cos(ang)])
        for _ in range(n_across):
            a = o0 + normal * rng.uniform(-0.5, 0.5) * half_view
            b = cam.origin_m + normal * rng.uniform(-0.5, 0.5) * half_view
            d = b - a
            theta = math.atan2(d[1], d[0]) + (math.pi if rng.uniform() < 0.5 else 0.0)
            out.append((*(0.5 * (a + b)), theta))
    for cam in cameras:
        if len(cameras) > 1:
            other = cameras[1] if cam is cameras[0] else cameras[0]
            base = other.origin_m - cam.origin_m
            ang = math.atan2(base[1], base[0])
        else:
            ang = 0.0
        for extra in single_angles_deg:
            p = cam.origin_m + rng.uniform(-0.3, 0.3, 2) * half_view
            out.append((*p, ang + math.radians(extra)))
    return np.array(out, dtype=float)


def synthetic_tape(
    cameras: Sequence[Camera],
    lines: npt.ArrayLike,
    rng: np.random.Generator,
    *,
    mark_sigma_px: float = 0.15,
    pitch_m: float = TAPE_PITCH_M,
    n_misread: int = 0,
    margin_px: float = 3.0,
) -> SyntheticTape:
    """The marks every camera sees of every placement, with localisation noise.

    Each mark is where a graduation (every ``pitch_m``) meets the tape's edge, projected
    through the true camera (``Camera.vis_to_pixel``), kept when at least ``margin_px``
    inside the image, plus isotropic Gaussian noise of ``mark_sigma_px``. ``n_misread``
    marks get a reading one pitch off.
    """
    L = np.asarray(lines, dtype=float).reshape(-1, 3)
    cols: dict[str, list[npt.NDArray[np.generic]]] = {k: [] for k in ("p", "c", "u", "v", "r")}
    anchors = np.round(rng.uniform(0.2, 1.5, len(L)) / pitch_m) * pitch_m
    for j, (x, y, th) in enumerate(L):
        d = np.array([math.cos(th), math.sin(th)])
        k = np.arange(-1500, 1501)
        r = anchors[j] + k * pitch_m
        pts = np.array([x, y]) + np.outer(k * pitch_m, d)
        for cam in cameras:
            uv = cam.vis_to_pixel(pts)
            ok = (
                (uv[:, 0] >= margin_px)
                & (uv[:, 0] <= cam.width_px - 1 - margin_px)
                & (uv[:, 1] >= margin_px)
                & (uv[:, 1] <= cam.height_px - 1 - margin_px)
            )
            n = int(np.count_nonzero(ok))
            if n == 0:
                continue
            noisy = uv[ok] + rng.normal(0.0, mark_sigma_px, (n, 2))
            cols["p"].append(np.full(n, f"p{j + 1}"))
            cols["c"].append(np.full(n, cam.name))
            cols["u"].append(noisy[:, 0])
            cols["v"].append(noisy[:, 1])
            cols["r"].append(r[ok])
    if not cols["u"]:
        raise InputError("synthetic tape: no placement crosses any camera's view")
    reading = np.concatenate(cols["r"]).astype(float)
    misread = np.sort(rng.choice(len(reading), size=n_misread, replace=False)).astype(np.int64)
    reading[misread] += pitch_m * rng.choice([-1.0, 1.0], size=n_misread)
    marks = TapeMarks(
        placement=np.concatenate(cols["p"]),
        camera=np.concatenate(cols["c"]),
        u_px=np.concatenate(cols["u"]).astype(float),
        v_px=np.concatenate(cols["v"]).astype(float),
        reading_m=reading,
    )
    return SyntheticTape(marks, tuple(cameras), L, anchors, misread)
