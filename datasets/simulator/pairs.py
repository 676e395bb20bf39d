"""Synthetic frame pairs with exactly known sub-pixel shifts (the shift benchmark, tests).

A pair is rendered from a ground texture (a real photograph that scikit-image ships, or a
procedural one) as a camera would see it: the continuous ground (the texture under bicubic
interpolation) is warped at ``oversample`` times the output resolution with
``cv2.warpAffine``, optionally motion-blurred with a symmetric line kernel, and then
area-averaged down to the output pixels, so each output pixel integrates the ground over
its own footprint. Area averaging over many sub-samples removes the position-dependent
interpolation bias that a direct sub-pixel warp would put into the shifts (measured by
``tests/vision/test_shifts.py::test_generator_interpolation_bias_below_5_millipixels``).
The motion blur is the simulator's line kernel (:func:`.camera.blur_kernel`), applied at
the oversampled resolution.

The textures are not the simulator's ground (:mod:`.ground`): that one is metric (texels
of a given size, the photographs upsampled twice and blurred by the pixel aperture, tiled
without end), while a pair is cut from one texture image at its own resolution, in grey
levels 0-255; the shift benchmark's figures are defined on these.

Ground truth follows the midpoint model (``visiodometry.core.rig.Camera.shift_for_motion``): the
ground point that lies at the image centre midway between the two frames is at
``c - s/2`` in frame a and at ``c + s/2`` in frame b, and the content turns by ``rotation``
from a to b about that point. Pixel coordinates are ``(u, v)``: u right, v down, pixel
centres at integers, image centre ``c = ((w - 1) / 2, (h - 1) / 2)``.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import numpy.typing as npt

from visiodometry.core.errors import InputError
from visiodometry.datasets.simulator.camera import blur_kernel

Array = npt.NDArray[np.float64]

#: Textures available: the three photographs scikit-image ships, a plain carpet made from
#: one of them, and procedural stand-ins used where scikit-image is missing.
PHOTO_TEXTURES = ("grass", "gravel", "brick")
TEXTURES = (*PHOTO_TEXTURES, "carpet", "procedural", "procedural-carpet")

#: Standard deviation of the plain carpet in grey levels (the paper's fig. 6 surface: a plain,
#: low-pile carpet shows only a few grey levels of texture).
CARPET_STD_DN = 2.5


def have_photo_textures() -> bool:
    """Whether scikit-image (the ``sim`` extra) is installed, for the photographs."""
    try:
        import skimage.data  # noqa: F401
    except ImportError:
        return False
    return True


def _procedural(seed: int, size: int = 512) -> Array:
    """Band-limited random texture with a 1/f amplitude spectrum, like natural ground."""
    rng = np.random.default_rng(seed)
    f = np.fft.fftfreq(size)
    r = np.hypot(f[:, None], f[None, :])
    r[0, 0] = 1.0
    amp = 1.0 / r * np.exp(-((r / 0.35) ** 2))
    amp[0, 0] = 0.0
    spec = amp * np.exp(2j * np.pi * rng.random((size, size)))
    img = np.real(np.fft.ifft2(spec))
    img = (img - img.mean()) / img.std()
    return np.asarray(118.0 + 38.0 * img)


def _carpet_from(base: Array) -> Array:
    """A plain carpet: ``base`` low-pass filtered to ``CARPET_STD_DN`` grey levels."""
    import cv2

    low = cv2.GaussianBlur(base.astype(np.float64), (0, 0), 1.5)
    low = (low - low.mean()) / low.std()
    return np.asarray(128.0 + CARPET_STD_DN * low)


@lru_cache(maxsize=8)
def _texture_cached(name: str) -> Array:
    if name in PHOTO_TEXTURES or name == "carpet":
        if not have_photo_textures():
            raise InputError(
                f"texture {name!r} needs scikit-image (pip install 'visiodometry[sim]'); "
                "use 'procedural' or 'procedural-carpet' without it"
            )
        import skimage.data

        photo = getattr(skimage.data, "gravel" if name == "carpet" else name)()
        img = np.asarray(photo, dtype=np.float64)
        out = _carpet_from(img) if name == "carpet" else img
    elif name == "procedural":
        out = _procedural(1)
    elif name == "procedural-carpet":
        out = _carpet_from(_procedural(2))
    else:
        raise InputError(f"unknown texture {name!r}; expected one of {list(TEXTURES)}")
    out = np.ascontiguousarray(out, dtype=np.float64)
    out.setflags(write=False)
    return out


def texture(name: str) -> Array:
    """The ground texture ``name`` (one of :data:`TEXTURES`) as a float image in grey levels."""
    return _texture_cached(name)


def render_frame(
    ground: Array,
    *,
    centre_px: npt.ArrayLike,
    angle_rad: float,
    size_px: tuple[int, int] = (256, 256),
    blur_px: npt.ArrayLike = (0.0, 0.0),
    oversample: int = 4,
) -> Array:
    """One noise-free frame of ``ground``, as float grey levels.

    The frame's pixel ``p`` sees the ground point ``centre_px + R(angle_rad) (p - c)``
    (ground texture pixel coordinates, ``c`` the image centre), integrated over the pixel's
    footprint; ``blur_px`` is the displacement (output pixels) of the content during the
    exposure, centred on the frame's instant.
    """
    import cv2

    w, h = int(size_px[0]), int(size_px[1])
    X0 = np.asarray(centre_px, dtype=float)
    c = np.array([(w - 1) / 2.0, (h - 1) / 2.0])
    ca, sa = math.cos(angle_rad), math.sin(angle_rad)
    R = np.array([[ca, -sa], [sa, ca]])
    # Hi-res pixel q covers frame position p = (q + 0.5) / U - 0.5.
    U = int(oversample)
    M = np.empty((2, 3))
    M[:, :2] = R / U
    M[:, 2] = X0 + R @ (np.full(2, 0.5 / U - 0.5) - c)
    hi = cv2.warpAffine(
        np.asarray(ground, dtype=np.float32),
        M,
        (w * U, h * U),
        flags=cv2.INTER_CUBIC | cv2.WARP_INVERSE_MAP,
        borderMode=cv2.BORDER_REFLECT,
    )
    # Short blurs sampled at 8 points at least, and blurred from 1e-6 px on: the kernels
    # the shift benchmark's figures were measured with.
    kernel = blur_kernel(np.asarray(blur_px, dtype=float) * U, min_length_px=1e-6, min_points=8)
    if kernel is not None:
        hi = cv2.filter2D(hi, -1, kernel, borderType=cv2.BORDER_REFLECT)
    lo = cv2.resize(hi, (w, h), interpolation=cv2.INTER_AREA)
    return np.asarray(lo, dtype=np.float64)


@dataclass(frozen=True)
class PairSpec:
    """What a synthetic pair shows: the true shift (midpoint model) and the disturbances."""

    texture: str
    shift_px: tuple[float, float]
    rotation_rad: float = 0.0
    blur_px: tuple[float, float] = (0.0, 0.0)
    noise_dn: float = 1.0
    lighting: float = 0.0  # fractional brightness change from frame a to frame b
    lighting_angle_rad: float = 0.0  # direction of the brightness gradient
    centre_px: tuple[float, float] | None = None  # ground point at the midpoint (texture px)
    seed: int = 0


def true_shift_at(spec: PairSpec, point_px: npt.ArrayLike) -> Array:
    """Exact displacement, frame a to b, of the ground point at image offset ``point_px``
    (from the image centre) midway between the frames; ``(0, 0)`` gives ``spec.shift_px``.

    From a to b the content moves by ``p_b - c = R (p_a - c) + t`` with ``R`` the rotation
    and ``t = (I + R) s / 2``; the point whose midpoint ``(p_a + p_b) / 2`` is ``c + p``
    starts at ``p_a - c = (I + R)^-1 (2 p - t)`` and moves by ``(R - I)(p_a - c) + t``.
    """
    p = np.asarray(point_px, dtype=float)
    s = np.asarray(spec.shift_px, dtype=float)
    c, sn = math.cos(spec.rotation_rad), math.sin(spec.rotation_rad)
    R = np.array([[c, -sn], [sn, c]])
    eye = np.eye(2)
    t = (eye + R) @ s / 2.0
    q = np.linalg.solve(eye + R, 2.0 * p - t)
    return np.asarray((R - eye) @ q + t)


def _finish(img: Array, noise_dn: float, rng: np.random.Generator) -> npt.NDArray[np.uint8]:
    noisy = img + rng.normal(0.0, noise_dn, img.shape) if noise_dn > 0 else img
    return np.clip(np.rint(noisy), 0, 255).astype(np.uint8)


def render_pair(
    spec: PairSpec,
    *,
    size_px: tuple[int, int] = (256, 256),
    oversample: int = 4,
) -> tuple[npt.NDArray[np.uint8], npt.NDArray[np.uint8]]:
    """Frames a and b (uint8) of ``spec``; the content moves by ``spec.shift_px`` from a to b.

    Frame a is taken at ground angle ``+rotation/2`` and frame b at ``-rotation/2`` about the
    midpoint ground point, so the content turns by ``+rotation`` (u towards v) from a to b
    and the ground point at the image centre midway is displaced by exactly ``shift_px``.
    Lighting: frame b's brightness is scaled by ``1 + lighting * (0.5 + 0.5 g)`` with ``g``
    a unit ramp across the frame, i.e. a change between 0 and ``lighting`` with a gradient.
    """
    ground = texture(spec.texture)
    rng = np.random.default_rng(spec.seed)
    s = np.asarray(spec.shift_px, dtype=float)
    if spec.centre_px is None:
        Xs = np.array([(ground.shape[1] - 1) / 2.0, (ground.shape[0] - 1) / 2.0])
    else:
        Xs = np.asarray(spec.centre_px, dtype=float)
    half = spec.rotation_rad / 2.0
    frames = []
    for phi, sign in ((half, -1.0), (-half, 1.0)):
        c, sn = math.cos(phi), math.sin(phi)
        R = np.array([[c, -sn], [sn, c]])
        # The midpoint ground point Xs must appear at c + sign * s / 2.
        X0 = Xs - R @ (sign * s / 2.0)
        frames.append(
            render_frame(
                ground,
                centre_px=X0,
                angle_rad=phi,
                size_px=size_px,
                blur_px=spec.blur_px,
                oversample=oversample,
            )
        )
    a, b = frames
    if spec.lighting:
        w, h = size_px
        uu, vv = np.meshgrid(np.linspace(-1, 1, w), np.linspace(-1, 1, h))
        ca, sa = math.cos(spec.lighting_angle_rad), math.sin(spec.lighting_angle_rad)
        g = np.clip((ca * uu + sa * vv) / math.sqrt(2.0), -1.0, 1.0)
        b = b * (1.0 + spec.lighting * (0.5 + 0.5 * g))
    return _finish(a, spec.noise_dn, rng), _finish(b, spec.noise_dn, rng)


def random_specs(
    texture_name: str,
    n: int,
    *,
    seed: int,
    max_shift_px: float = 20.0,
    max_rotation_deg: float = 1.0,
    max_blur_px: float = 5.0,
    noise_dn: tuple[float, float] = (0.5, 1.5),
    lighting: float = 0.03,
    size_px: tuple[int, int] = (256, 256),
) -> list[PairSpec]:
    """``n`` random pairs: shift uniform in the disk of ``max_shift_px``, rotation uniform in
    ``±max_rotation_deg``, blur along the shift of length uniform in ``[0, max_blur_px]``,
    noise sigma uniform in ``noise_dn`` grey levels, lighting change ``lighting`` with a
    random gradient direction, and a random place on the ground away from its edges.
    """
    rng = np.random.default_rng(seed)
    ground = texture(texture_name)
    gh, gw = ground.shape
    # Room for the rotated frame's corners plus the shift.
    reach = 0.5 * math.hypot(*size_px) + max_shift_px / 2.0 + 4.0
    free_u, free_v = gw / 2.0 - reach, gh / 2.0 - reach
    specs = []
    for i in range(n):
        r = max_shift_px * math.sqrt(rng.random())
        a = rng.uniform(-math.pi, math.pi)
        shift = (r * math.cos(a), r * math.sin(a))
        blur_len = rng.uniform(0.0, max_blur_px)
        blur = (blur_len * math.cos(a), blur_len * math.sin(a))
        centre = (
            (gw - 1) / 2.0 + rng.uniform(-1, 1) * max(free_u, 0.0),
            (gh - 1) / 2.0 + rng.uniform(-1, 1) * max(free_v, 0.0),
        )
        specs.append(
            PairSpec(
                texture=texture_name,
                shift_px=shift,
                rotation_rad=math.radians(rng.uniform(-max_rotation_deg, max_rotation_deg)),
                blur_px=blur,
                noise_dn=float(rng.uniform(*noise_dn)),
                lighting=lighting,
                lighting_angle_rad=float(rng.uniform(-math.pi, math.pi)),
                centre_px=centre,
                seed=int(rng.integers(2**31)) + i,
            )
        )
    return specs


def frame_sequence(
    texture_name: str,
    n_frames: int,
    *,
    step_px: tuple[float, float] = (3.3, -1.7),
    size_px: tuple[int, int] = (256, 256),
    noise_dn: float = 1.0,
    seed: int = 0,
) -> Iterator[npt.NDArray[np.uint8]]:
    """Frames of a camera translating by ``step_px`` per frame over the (reflected) ground.

    For streaming and speed tests: the content moves by ``step_px`` from each frame to the
    next. The path starts in the middle of the texture and wraps around inside it so that
    any number of frames can be made; at a wrap (after about ``100 / |step|`` frames for
    the 512 px photographs) the content jumps.
    """
    ground = texture(texture_name)
    gh, gw = ground.shape
    rng = np.random.default_rng(seed)
    step = np.asarray(step_px, dtype=float)
    span = np.array([gw - size_px[0] - 8.0, gh - size_px[1] - 8.0])
    start = np.array([size_px[0] / 2.0 + 4.0, size_px[1] / 2.0 + 4.0])
    for k in range(n_frames):
        # Content moving by +step means the camera's view moves by -step over the ground.
        pos = start + np.mod(span / 2.0 - k * step, span)
        img = render_frame(ground, centre_px=pos, angle_rad=0.0, size_px=size_px, oversample=2)
        yield _finish(img, noise_dn, rng)
