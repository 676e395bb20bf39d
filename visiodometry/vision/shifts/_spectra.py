"""One frame's transform, its windowed and whitened spectrum, and its information centroid."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from visiodometry.core.errors import InputError
from visiodometry.vision.shifts._geometry import _Geometry
from visiodometry.vision.shifts._windows import _Window

Array = npt.NDArray[np.float64]


_MIN_SIZE = 16
#: Largest accepted magnitude of a float pixel: a float32 transform of a frame sums up to
#: millions of them.
_MAX_GREY = 1e30
#: Pixel types passed to cv2 as they are; others are converted to float32 first.
_CV_TYPES: frozenset[np.dtype[Any]] = frozenset(
    np.dtype(t) for t in (np.uint8, np.uint16, np.int16, np.float32, np.float64)
)


def _check_frame(frame: npt.ArrayLike) -> npt.NDArray[Any]:
    """The frame as a 2-D array of a type cv2 handles (uint8, uint16, int16, float32,
    float64 as given; other numeric types converted to float32), or an InputError."""
    if not isinstance(frame, np.ndarray):
        try:
            frame = np.asarray(frame)
        except (TypeError, ValueError) as err:
            raise InputError(f"frame: expected a 2-D array, got {type(frame).__name__}") from err
    if frame.ndim != 2:
        raise InputError(f"frame: expected a 2-D grey-level array, got shape {frame.shape}")
    if frame.size == 0 or min(frame.shape) < _MIN_SIZE:
        raise InputError(
            f"frame: expected at least {_MIN_SIZE}x{_MIN_SIZE} pixels, got shape {frame.shape}"
        )
    if frame.dtype.kind not in "uif":
        raise InputError(f"frame: expected uint8, uint16 or float pixels, got {frame.dtype}")
    if frame.dtype not in _CV_TYPES:
        frame = np.asarray(frame, dtype=np.float32)
    if frame.dtype.kind == "f":
        import cv2

        if not math.isfinite(float(frame.sum(dtype=np.float64))):
            # NaN or infinity anywhere makes the sum non-finite (so does overflow near 1e308).
            raise InputError("frame: NaN or infinite pixel values; expected finite grey levels")
        lo, hi, _, _ = cv2.minMaxLoc(frame)
        if max(-lo, hi) > _MAX_GREY:
            raise InputError(
                f"frame: pixel values up to {max(-lo, hi):.3g}; expected grey levels within "
                f"+-{_MAX_GREY:g} (the transforms are float32)"
            )
    return frame


@dataclass(frozen=True)
class _Frame:
    """One frame's transform: its unwindowed spectrum around the band (frequency order,
    ``mh + 2M`` rows from ``-(mh // 2) - M`` and ``th + 2M`` columns from ``-M``; the mean
    removed), to which every window it needs is applied (:func:`_spectrum`)."""

    Ur: npt.NDArray[np.float32]
    Ui: npt.NDArray[np.float32]
    mean: float


@dataclass
class _Spectrum:
    """What one frame contributes to every pair it is part of (computed once)."""

    X: npt.NDArray[np.float32]  # sqrt(W) F / |F| on the half-plane fu >= 0, (Re, Im) pairs
    energy: float  # spectral energy of the windowed zero-mean frame in the band
    textureless: bool  # below a millionth of the grey level everywhere
    info: Array  # (7,) moments of the frame's shift information, see _spectrum


def _transform(img: npt.NDArray[Any], geom: _Geometry) -> _Frame:
    """The one transform of a frame (cv2's real transform, packed CCS layout, for even
    sizes; its complex transform otherwise)."""
    import cv2

    from visiodometry.vision import _kernels

    # The exact mean is removed in the spectrum (F(0, 0) = 0); removing the plain mean
    # first keeps the float32 transform's rounding down.
    mean = float(cv2.mean(img)[0])
    g = np.empty((geom.h, geom.w), dtype=np.float32)
    _kernels.centred(np.ascontiguousarray(img), mean, g)
    M = geom.series
    mh, th = len(geom.rows), geom.newton.th
    Ur = np.empty((mh + 2 * M, th + 2 * M), dtype=np.float32)
    Ui = np.empty_like(Ur)
    v0, u0 = -(mh // 2) - M, -M
    if geom.fast_dft:
        _kernels.band_from_ccs(cv2.dft(g), v0, u0, Ur, Ui)
    else:
        F = cv2.dft(g, flags=cv2.DFT_COMPLEX_OUTPUT).view(np.complex64)[..., 0]
        _kernels.band_from_complex(np.ascontiguousarray(F), v0, u0, Ur, Ui)
    return _Frame(Ur, Ui, mean)


def _spectrum(frame: _Frame, geom: _Geometry, window: _Window | None = None) -> _Spectrum:
    """Window and whiten one frame in the frequency domain, and measure where its
    information lies. ``window`` is a window for this frame; default the geometry's fixed,
    centred one."""
    import cv2

    from visiodometry.vision import _kernels

    win = geom.window if window is None else window
    mh, mw = len(geom.rows), len(geom.cols)
    th = geom.newton.th
    X = np.empty((mh, 2 * th), dtype=np.float32)  # the half-plane fu >= 0, (Re, Im) pairs
    tr = np.empty((frame.Ur.shape[0], th), dtype=np.float32)
    ti = np.empty_like(tr)
    energy = _kernels.window_whiten(frame.Ur, frame.Ui, win.tv, win.tu, geom.sqrt_w_half, tr, ti, X)
    # The whitened gradient, d/du in the real part and d/dv in the imaginary part (both
    # spectra are Hermitian): its outer product is the local shift information; its
    # moments (sums of I and of I times the column and row index) locate it.
    ih, iw = geom.info_band
    XG = np.empty((ih, iw, 2), dtype=np.float32)
    _kernels.info_gradient(X, geom.band_mirror, mw, geom.grad_info, XG)
    m = _kernels.info_moments(np.asarray(cv2.idft(XG), dtype=np.float32))
    su, sv = geom.w / iw, geom.h / ih  # info grid spacing, px
    cu, cv_ = (geom.w - 1) / 2.0, (geom.h - 1) / 2.0
    # sum I, and sum I x about the image centre with x = index * spacing - centre
    info = np.array(
        [
            m[0],
            m[1],
            m[2],
            sv * m[6] - cv_ * m[0],
            su * m[4] - cu * m[1],
            sv * m[7] - cv_ * m[1],
            su * m[5] - cu * m[2],
        ]
    )
    # Parseval: a frame whose windowed deviations stay below 1e-6 of its grey level.
    floor = geom.h * geom.w * win.sq_sum * (1e-6 * (1.0 + abs(frame.mean))) ** 2
    return _Spectrum(X=X, energy=energy, textureless=energy <= floor, info=info)


def _info_point(info: Array) -> Array:
    """Image offset at which a linear (rotation) displacement field is measured.

    With local information ``I(x)`` the estimate is ``(sum I)^-1 sum I(x) d(x)``; for
    ``d(x) = s + theta J x`` that is ``s + theta J p`` with
    ``J p = (sum I)^-1 sum I(x) J x``.
    """
    suu, suv, svv, suu_v, suv_u, suv_v, svv_u = info
    m1u, m1v = -suu_v + suv_u, -suv_v + svv_u
    det = suu * svv - suv * suv
    if not det > 0:
        return np.zeros(2)
    gu = (svv * m1u - suv * m1v) / det  # J p = M0^-1 M1
    gv = (suu * m1v - suv * m1u) / det
    return np.array([gv, -gu])
