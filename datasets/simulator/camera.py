"""Rendering the ground through the rig's camera model.

A pixel ``(u, v)`` sees the V-frame point ``Camera.pixel_to_vis((u, v))`` (the rig's affine
model: scale, PAL aspect, shear, yaw, the downward camera's mirror, the scene origin), which
the robot's pose carries to the world and the ground texture turns into brightness. The
renderer composes these maps into one 3x3 matrix per frame and resamples the texture in one
OpenCV warp, so the geometry is exactly the rig's.

Band-limited sampling (what keeps sub-pixel shifts unbiased): the texture is stored at half
the camera's pixel size and holds no content above the camera's Nyquist frequency, and it
already includes the pixel's aperture (a blur of the variance of a one-pixel box, see
:mod:`visiodometry.datasets.simulator.ground`); bilinear interpolation of such a texture is
accurate, so
each pixel samples it once, at its centre. ``supersample=k`` averages ``k x k`` samples
spread over the pixel's footprint instead (exact box integration, ``k**2`` times the
work). ``tests/datasets/test_render.py`` measures the remaining bias.

Motion blur: the exposure of ``exposure_s`` is centred on the frame's stamp; the image is
blurred along the straight path that the scene origin's ground point travels in the image
during the exposure (a symmetric line kernel, so it spreads but never shifts the image).
The rotation during the exposure (about 0.15 degrees at the paper's turning rates, at most
0.3 px at the image corners) is not blurred.

Optional tilt: a camera whose optical axis is tilted by small angles sees the ground
through a homography instead of the affine map: ``uv -> c + q / (1 + g . q)`` with
``q = uv - c`` and ``g = tan(tilt) / f_px``, ``f_px = height / scale``. The rig model does
not include this; it is the model error a real camera mount has.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt

from visiodometry.core import se2
from visiodometry.core.errors import ConfigError
from visiodometry.core.rig import Camera
from visiodometry.datasets.simulator.ground import FloatImage, GroundTexture, hash_u64

Array = npt.NDArray[np.float64]
U8Image = npt.NDArray[np.uint8]

_ZERO = np.zeros(1)
_ONE = np.ones(1)


@dataclass(frozen=True)
class SensorModel:
    """Exposure, noise and lighting of a camera (8-bit, grey levels ``DN`` 0-255).

    The noise of a pixel of signal ``S`` (DN) is Gaussian with variance
    ``read_noise_dn**2 + shot_noise_dn * S`` (read noise plus photon shot noise).
    Lighting changes slowly: the gain is ``1 + gain_drift * sin(2 pi t / gain_period_s +
    phase)`` with a phase per camera. ``vignetting`` is the relative fall-off at the image
    corners (a fixed pattern that does not move with the ground).
    """

    exposure_s: float = 0.004
    read_noise_dn: float = 0.6
    shot_noise_dn: float = 0.005
    gain_drift: float = 0.03
    gain_period_s: float = 40.0
    vignetting: float = 0.0

    def __post_init__(self) -> None:
        for key in ("exposure_s", "read_noise_dn", "shot_noise_dn", "gain_drift", "vignetting"):
            value = getattr(self, key)
            if not (math.isfinite(value) and value >= 0):
                raise ConfigError(f"sensor.{key}: expected a number >= 0, got {value!r}")
        if not self.gain_period_s > 0:
            raise ConfigError(f"sensor.gain_period_s: expected > 0, got {self.gain_period_s!r}")

    def gain(self, t_s: float, phase_rad: float) -> float:
        """The lighting gain at time ``t_s`` (seconds)."""
        return 1.0 + self.gain_drift * math.sin(
            2.0 * math.pi * t_s / self.gain_period_s + phase_rad
        )


def blur_kernel(
    motion_px: npt.ArrayLike, *, min_length_px: float = 0.05, min_points: int = 4
) -> npt.NDArray[np.float32] | None:
    """A point-symmetric line kernel of length ``|motion_px|``; ``None`` below
    ``min_length_px``.

    Points spread evenly along the segment ``[-b/2, b/2]`` (four per pixel of length, at
    least ``min_points``) are splatted bilinearly; their symmetry about the centre makes
    the kernel symmetric, so it has zero phase (no shift).
    """
    b = np.asarray(motion_px, dtype=float)
    length = float(np.hypot(b[0], b[1]))
    if length < min_length_px:
        return None
    half = math.ceil(length / 2.0) + 1
    size = 2 * half + 1
    k = np.zeros((size, size), dtype=np.float64)
    n = max(min_points, math.ceil(length * 4.0))
    t = (np.arange(n) + 0.5) / n - 0.5
    px = half + t * b[0]
    py = half + t * b[1]
    x0 = np.floor(px).astype(int)
    y0 = np.floor(py).astype(int)
    fx = px - x0
    fy = py - y0
    np.add.at(k, (y0, x0), (1 - fx) * (1 - fy))
    np.add.at(k, (y0, x0 + 1), fx * (1 - fy))
    np.add.at(k, (y0 + 1, x0), (1 - fx) * fy)
    np.add.at(k, (y0 + 1, x0 + 1), fx * fy)
    k /= k.sum()
    return k.astype(np.float32)


def _apply(T: npt.ArrayLike, p: npt.ArrayLike) -> Array:
    """The point ``p`` of frame T carried to T's parent frame."""
    x, y, th = (float(v) for v in np.asarray(T, dtype=float))
    c, s = math.cos(th), math.sin(th)
    px, py = (float(v) for v in np.asarray(p, dtype=float))
    return np.array([x + c * px - s * py, y + s * px + c * py])


def image_motion_px(
    camera: Camera,
    T_world_vis_start: npt.ArrayLike,
    T_world_vis_mid: npt.ArrayLike,
    T_world_vis_end: npt.ArrayLike,
) -> Array:
    """Image displacement (px) during an exposure of the ground point at the scene origin.

    The ground point seen at the scene origin at mid-exposure is carried to its pixel at
    the start and at the end of the exposure by the rig's own map (``Camera.vis_to_pixel``).
    """
    g = _apply(T_world_vis_mid, camera.origin_m)
    start = camera.vis_to_pixel(_apply(se2.inverse(T_world_vis_start), g))
    end = camera.vis_to_pixel(_apply(se2.inverse(T_world_vis_end), g))
    return np.asarray(end - start)


class CameraRenderer:
    """Renders one camera's view of a :class:`GroundTexture`.

    Parameters
    ----------
    camera
        The camera model (the *true* one in a simulation).
    ground
        The ground texture.
    supersample
        Point samples per pixel along each axis (1: one at the pixel centre; k > 1: box
        integration over the pixel's footprint).
    tilt_rad
        Small tilts of the optical axis toward +u and +v (perspective); ``(0, 0)`` renders
        the rig's affine model exactly.
    height_m
        Height of the camera above the ground, used only for the tilt's perspective
        (focal length in pixels = height / pixel size, the pixel size being
        ``sqrt(|det pixel_to_ground|)``).

    Notes
    -----
    A renderer keeps the ground window of its last frame (and ``ground`` its tiles): one
    renderer, with its own ground, serves one thread, which renders its frames in order.
    """

    def __init__(
        self,
        camera: Camera,
        ground: GroundTexture,
        *,
        supersample: int = 1,
        tilt_rad: Sequence[float] = (0.0, 0.0),
        height_m: float = 0.5,
    ) -> None:
        if supersample < 1:
            raise ConfigError(f"renderer: supersample must be >= 1, got {supersample}")
        self.camera = camera
        self.ground = ground
        self.k = int(supersample)
        scale = math.sqrt(abs(float(np.linalg.det(camera.pixel_to_ground))))
        f_px = height_m / scale
        tu, tv = (float(v) for v in tilt_rad)
        self.g = np.array([math.tan(tu), math.tan(tv)]) / f_px
        self.tilted = bool(np.any(self.g != 0.0))
        # Pixel -> V as a 3x3 affine matrix, read off the rig's own map.
        o = camera.pixel_to_vis(np.zeros(2))
        ex = camera.pixel_to_vis(np.array([1.0, 0.0])) - o
        ey = camera.pixel_to_vis(np.array([0.0, 1.0])) - o
        self._P = np.array([[ex[0], ey[0], o[0]], [ex[1], ey[1], o[1]], [0.0, 0.0, 1.0]])
        self._window: FloatImage | None = None
        self._win_origin = (0, 0)

    def _tilt_matrix(self) -> Array:
        cu, cv = self.camera.centre_px
        gu, gv = self.g
        gc = gu * cu + gv * cv
        return np.array(
            [
                [1.0 + cu * gu, cu * gv, -cu * gc],
                [cv * gu, 1.0 + cv * gv, -cv * gc],
                [gu, gv, 1.0 - gc],
            ]
        )

    def pixel_to_world_matrix(self, T_world_vis: npt.ArrayLike) -> Array:
        """3x3 (projective) map from image pixels to world metres at pose ``T_world_vis``."""
        x, y, th = (float(v) for v in np.asarray(T_world_vis, dtype=float))
        c, s = math.cos(th), math.sin(th)
        W = np.array([[c, -s, x], [s, c, y], [0.0, 0.0, 1.0]])
        M = W @ self._P
        if self.tilted:
            M = M @ self._tilt_matrix()
        return np.asarray(M, dtype=float)

    def _fetch(self, c0: int, r0: int, c1: int, r1: int) -> tuple[FloatImage, int, int]:
        """Texels from ``(oc, or)`` on, covering [c0, c1) x [r0, r1), and ``oc, or``.

        The origin is the tile corner at or before ``(c0, r0)``, whichever window holds the
        texels: the warp of a frame, and so its image, is the same whether the window was
        made for it or reused from earlier frames (frames do not depend on their order).
        """
        T = self.ground.tile
        w = self._window
        wc, wr = self._win_origin
        if not (
            w is not None
            and c0 >= wc
            and r0 >= wr
            and c1 <= wc + w.shape[1]
            and r1 <= wr + w.shape[0]
        ):
            # Tile-aligned, with a quarter tile to spare: the view moves a few percent of a
            # tile per frame, and no tile is made that the view does not come near.
            spare = T // 4
            wc = ((c0 - spare) // T) * T
            wr = ((r0 - spare) // T) * T
            we = -((-(c1 + spare)) // T) * T
            he = -((-(r1 + spare)) // T) * T
            w = self.ground.region(wc, wr, we - wc, he - wr)
            self._window, self._win_origin = w, (wc, wr)
        oc, orow = (c0 // T) * T, (r0 // T) * T
        return w[orow - wr :, oc - wc :], oc, orow

    def ideal(
        self, T_world_vis: npt.ArrayLike, *, motion_px: npt.ArrayLike = (0.0, 0.0)
    ) -> FloatImage:
        """The noise-free image (ground brightness, float32) at pose ``T_world_vis``.

        ``T_world_vis`` is the pose of the V frame in the world at the middle of the
        exposure; ``motion_px`` the image motion during the exposure
        (:func:`image_motion_px`).
        """
        cam = self.camera
        kern = blur_kernel(motion_px)
        m = 0 if kern is None else kern.shape[0] // 2 + 1
        W, H = cam.width_px + 2 * m, cam.height_px + 2 * m
        k = self.k
        # supersample (i, j) -> image pixel (i + 0.5) / k - 0.5 - m
        S = np.array(
            [[1.0 / k, 0.0, 0.5 / k - 0.5 - m], [0.0, 1.0 / k, 0.5 / k - 0.5 - m], [0, 0, 1.0]]
        )
        tex = 1.0 / self.ground.texel_m
        M = np.diag([tex, tex, 1.0]) @ self.pixel_to_world_matrix(T_world_vis) @ S
        corners = np.array(
            [[0, 0, 1], [k * W - 1, 0, 1], [0, k * H - 1, 1], [k * W - 1, k * H - 1, 1]],
            dtype=float,
        )
        q = corners @ M.T
        q = q[:, :2] / q[:, 2:3]
        c0, r0 = (math.floor(v) - 2 for v in q.min(axis=0))
        c1, r1 = (math.ceil(v) + 3 for v in q.max(axis=0))
        win, wc, wr = self._fetch(c0, r0, c1, r1)
        M = np.array([[1.0, 0.0, -wc], [0.0, 1.0, -wr], [0.0, 0.0, 1.0]]) @ M
        flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
        if self.tilted:
            fine = cv2.warpPerspective(win, M, (k * W, k * H), flags=flags)
        else:
            fine = cv2.warpAffine(win, M[:2], (k * W, k * H), flags=flags)
        img = cv2.resize(fine, (W, H), interpolation=cv2.INTER_AREA) if k > 1 else fine
        if kern is not None:
            img = cv2.filter2D(img, -1, kern, borderType=cv2.BORDER_REFLECT)
            img = img[m : m + cam.height_px, m : m + cam.width_px]
        return np.ascontiguousarray(img, dtype=np.float32)


class Sensor:
    """Turns ideal brightness into 8-bit camera frames with noise, lighting and vignetting.

    The noise of a frame depends only on ``(seed, index, frame)``. A sensor draws it into a
    buffer of its own: one sensor serves one thread.
    """

    def __init__(
        self, model: SensorModel, width_px: int, height_px: int, *, seed: int, index: int
    ) -> None:
        self.model = model
        self.seed = int(seed)
        self.index = int(index)
        self.phase = 2.0 * math.pi * ((hash_u64(seed, index, 0x11647) & 0xFFFF) / 65536.0)
        self._noise = np.empty((height_px, width_px), dtype=np.float32)
        if model.vignetting > 0:
            v = np.linspace(-1.0, 1.0, height_px)[:, None]
            u = np.linspace(-1.0, 1.0, width_px)[None, :]
            self._vignette: FloatImage | None = (
                1.0 - 0.5 * model.vignetting * (u * u + v * v)
            ).astype(np.float32)
        else:
            self._vignette = None

    def expose(self, ideal: FloatImage, *, t_s: float, frame: int) -> U8Image:
        """The 8-bit frame of ``ideal`` at time ``t_s``; noise seeded by ``frame``."""
        m = self.model
        signal = ideal * np.float32(255.0 * m.gain(t_s, self.phase))
        if self._vignette is not None:
            signal *= self._vignette
        # in place: sigma = sqrt(read^2 + shot * max(signal, 0)); out = signal + sigma * n
        sigma = np.maximum(signal, np.float32(0.0))
        sigma *= np.float32(m.shot_noise_dn)
        sigma += np.float32(m.read_noise_dn**2)
        np.sqrt(sigma, out=sigma)
        cv2.setRNGSeed(int(hash_u64(self.seed, self.index, frame) & 0x7FFFFFFF))
        cv2.randn(self._noise, _ZERO, _ONE)
        sigma *= self._noise
        signal += sigma
        signal += np.float32(0.5)
        np.clip(signal, 0.0, 255.0, out=signal)
        return np.asarray(signal, dtype=np.uint8)
