"""Sub-pixel image shifts between consecutive frames of one camera (phase correlation).

The paper (§2.1) estimates the translation between consecutive ground images with
normalised phase correlation (Kuglin and Hines, 1975) to the nearest pixel. This module
keeps the method and makes it sub-pixel, honest about its uncertainty and robust:

1. Each frame: the spectrum computed once (cv2's real transform), with the mean removed,
   and kept on the band of frequencies the weighting uses; a window (Hann by default, so
   the image edges do not correlate) applied to it in the frequency domain, where a
   periodic window is a short filter (3 taps for Hann) that costs far less than another
   transform, for each window the frame needs; whitened (phase normalisation of the
   cross-power spectrum is separable into the two frames); and the frame's shift
   information (outer products of the whitened image's gradient) summarised by its first
   moments.
2. Each pair: the weighted, phase-normalised cross-power spectrum
   ``Q = W(f) C(f) / |C(f)|``, ``C = F_b conj(F_a)``, with ``W`` a Gaussian in spatial
   frequency that suppresses the high frequencies where noise, blur and rotation destroy
   the phase.
3. The best sample of the correlation surface (the band's inverse transform) within
   ``max_shift_px`` of zero (or ``search_radius_px`` of a predicted shift): periodic
   textures and wrap-around cannot give a large wrong shift.
4. Newton's method maximises the band-limited correlation
   ``S(d) = Re sum_f Q(f) exp(+2 pi i f.d)`` at continuous ``d``, evaluated exactly in the
   frequency domain (no interpolation of the surface, no peak-shape assumption).
5. Covariance: a sandwich estimate ``H^-1 B H^-1`` from the per-frequency residual phases
   ``r_f = arg P(f) + 2 pi f.d``, with ``H`` the Hessian of ``S`` and ``B`` the covariance
   of its gradient, inflated for the correlation of neighbouring frequencies that the
   window causes.
6. The point the shift refers to: the estimate is the information-weighted average of
   the local displacement, so under rotation it is the displacement at the frames'
   information centroid ``point_px``, computed from the moments of step 1.

A frozen camera (a stalled driver repeating its last image) is flagged before any of this:
a live sensor's consecutive frames always differ by its noise (shot and read noise, at
least about 0.5 grey levels RMS at 8 bits, so a mean absolute difference of 0.4 or more),
even when the robot stands still; frames that are bit-identical, or differ by far less
than that, are a repeated image (:data:`FROZEN`).

Conventions: a shift ``[du, dv]`` (pixels, u right, v down) is the displacement of image
content from the previous frame to this one. Phase correlation is symmetric in its two
frames, so it measures the displacement of the ground point that is at ``point_px``
midway between the frames (the midpoint model of
``visiodometry.core.rig.Camera.shift_for_motion``, at that point).
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from visiodometry.core.errors import InputError

Array = npt.NDArray[np.float64]
CArray = npt.NDArray[np.complex64]

_MIN_SIZE = 16
#: How a shift estimate's reason starts when the camera repeated its previous image.
FROZEN = "camera frozen"
#: Every this many rows and columns are compared to tell a repeated frame (a 256x256
#: frame: 4096 pixels, against noise that changes about every second pixel by a level).
_FROZEN_STRIDE = 4
#: Largest accepted magnitude of a float pixel: a float32 transform of a frame sums up to
#: millions of them.
_MAX_GREY = 1e30
#: Pixel types passed to cv2 as they are; others are converted to float32 first.
_CV_TYPES: frozenset[np.dtype[Any]] = frozenset(
    np.dtype(t) for t in (np.uint8, np.uint16, np.int16, np.float32, np.float64)
)


@dataclass(frozen=True)
class ShiftEstimate:
    """The shift between two frames with its uncertainty.

    Attributes
    ----------
    shift_px : ndarray, shape (2,)
        ``[du, dv]``: displacement of the content from the previous frame to this one, in
        pixels (u right, v down), of the ground point that is at ``point_px`` midway
        between the two frames (midpoint convention). NaN when no peak could be found.
    cov_px2 : ndarray, shape (2, 2)
        Covariance of ``shift_px`` in px^2 (NaN when no peak could be found).
    valid : bool
        Whether the estimate is trustworthy enough to use.
    quality : float
        Peak-to-sidelobe ratio of the weighted correlation surface (peak minus sidelobe
        mean over sidelobe standard deviation): about 4-6 for unrelated frames, tens to
        hundreds for good ground texture.
    reason : str
        ``""`` when valid, else why not.
    point_px : ndarray, shape (2,)
        ``[u, v]`` offset from the image centre of the point the shift refers to. Phase
        correlation averages the local displacement over the image, weighted by where the
        texture carries information; under rotation the local displacement varies across
        the image, so the estimate is the displacement at this information centroid, not
        at the image centre (they differ by ``theta * |point_px|``: 0.1 px at 1 degree and
        6 px). The motion solve uses this point; ``shift_at_centre`` converts.
    """

    shift_px: Array
    cov_px2: Array
    valid: bool
    quality: float
    reason: str = ""
    point_px: Array = field(default_factory=lambda: np.zeros(2))

    def shift_at_centre(self, rotation_rad: float) -> Array:
        """The shift of the ground point at the image centre, for a content rotation.

        ``rotation_rad`` is the rotation of the image content from the previous frame to
        this one (u towards v); to first order the local displacement at image offset
        ``p`` is ``shift + theta J p`` with ``J`` the quarter turn.
        """
        p = self.point_px
        return np.asarray(self.shift_px - rotation_rad * np.array([-p[1], p[0]]))


@dataclass
class _Spectrum:
    """What one frame contributes to every pair it is part of (computed once)."""

    X: npt.NDArray[np.float32]  # sqrt(W) F / |F| on the half-plane fu >= 0, (Re, Im) pairs
    energy: float  # spectral energy of the windowed zero-mean frame in the band
    textureless: bool  # below a millionth of the grey level everywhere
    info: Array  # (7,) moments of the frame's shift information, see _spectrum


#: Each window kind as a cosine series ``w(x) = sum_m a_|m| exp(2 pi i m (x - c) / n)``
#: peaking at ``c``: ``(a_0, a_1, ...)``. Centred (``c = n/2 - 1/2``) Hann is
#: ``sin^2(pi (x + 1/2) / n)`` and Blackman ``0.42 - 0.5 cos(2 pi x') + 0.08 cos(4 pi x')``
#: with ``x' = (x + 1/2) / n``.
_SERIES = {"hann": (0.5, 0.25), "blackman": (0.42, 0.25, 0.04), "none": (1.0,)}


def _series(kind: str) -> tuple[float, ...]:
    try:
        return _SERIES[kind]
    except KeyError:
        raise InputError(f"window: expected 'hann', 'blackman' or 'none', got {kind!r}") from None


def _window(kind: str, h: int, w: int) -> npt.NDArray[np.float32]:
    """The centred spatial window of ``kind``, its cosine series evaluated on the pixels."""

    def one(n: int) -> Array:
        a = _series(kind)
        theta = 2.0 * np.pi * (np.arange(n) - 0.5 * (n - 1)) / n
        w = np.full(n, a[0])
        for m in range(1, len(a)):
            w += 2.0 * a[m] * np.cos(m * theta)
        return w

    return np.outer(one(h), one(w)).astype(np.float32)


@dataclass(frozen=True)
class _Window:
    """A separable window ``v(y) u(x)`` applied in the frequency domain: per axis the taps
    ``t[m] = a_|m| exp(-2 pi i m c / n)`` of its cosine series (``_SERIES``), so that the
    windowed spectrum is ``sum_m t[m] F(k - m)``; and the window's sum of squares."""

    tv: npt.NDArray[np.float32]  # (2, 2M + 1): real and imaginary parts
    tu: npt.NDArray[np.float32]
    sq_sum: float

    @staticmethod
    def at(kind: str, h: int, w: int, cv: float, cu: float) -> _Window:
        """The window of ``kind`` peaking at pixel ``(cu, cv)`` (circularly)."""
        a = np.array(_series(kind))
        m = np.arange(-(len(a) - 1), len(a))
        coef = a[np.abs(m)]

        def taps(c: float, n: int) -> npt.NDArray[np.float32]:
            t = coef * np.exp(-2j * np.pi * m * c / n)
            return np.ascontiguousarray(np.stack([t.real, t.imag]), dtype=np.float32)

        # Parseval for a cosine series: sum_x w(x)^2 = n sum_m a_|m|^2.
        energy = float(np.sum(coef**2))
        return _Window(taps(cv, h), taps(cu, w), h * energy * w * energy)


def _aligned_pair(geom: _Geometry, p: tuple[int, int]) -> tuple[_Window, _Window]:
    """Windows for a pair whose content moved by about ``p = (pu, pv)`` pixels.

    Frame a's window is centred on the part of the image whose content is still in view in
    frame b, and frame b's on the same ground, ``p`` further on: ``w_b(x) = w_a(x - p)``,
    so both weight the same ground points alike and the correlation has no pull towards
    zero shift (a fixed, centred window weights content that moved by ``d`` by
    ``w(x) w(x + d)``, which biases the peak by 0.03-0.15 % of the shift, depending on
    the texture). The windows are of the tracker's kind (Hann by default), of the full
    frame size and periodic, so that they apply to the frame's one spectrum as short
    filters (``_Window``; 3 taps for Hann); the strip that enters or leaves the view is
    where they are close to zero (a Hann window stays below 2 % there at the paper's 21 px
    per frame).
    """
    hit = geom.aligned.pop(p, None)
    if hit is not None:
        geom.aligned[p] = hit  # most recently used last
        return hit

    def centres(n: int, d: int) -> tuple[float, float]:
        lo, hi = max(0, -d), n - max(0, d)  # frame a's pixels whose content stays in view
        c = 0.5 * (lo + hi - 1)
        return c, c + d

    (au, bu), (av, bv) = centres(geom.w, p[0]), centres(geom.h, p[1])
    out = (
        _Window.at(geom.window_kind, geom.h, geom.w, av, au),
        _Window.at(geom.window_kind, geom.h, geom.w, bv, bu),
    )
    while len(geom.aligned) >= 64:
        geom.aligned.pop(next(iter(geom.aligned)))
    geom.aligned[p] = out
    return out


#: Calibration of the sandwich covariance, measured on pairs (seeds 11-14 of
#: ``synthetic.random_specs``) disjoint from the benchmark's and the tests': the factor that
#: brings the mean normalised squared error to 2. The residual phases also carry what is not
#: noise (rotation, blur, the content entering and leaving the frame), which the sandwich
#: counts as noise; this factor takes that back on average.
_COVARIANCE_SCALE = 0.56


def _window_inflation(window: npt.NDArray[np.float32]) -> float:
    """Variance inflation of sums over frequencies caused by the window's spectral leakage.

    Windowing multiplies the image by ``w``, which convolves its spectrum with the window's
    transform, so neighbouring frequency bins are no longer independent. The factor is the
    window's equivalent noise bandwidth in bins, ``N sum w^2 / (sum w)^2`` (1.5 for Hann),
    per axis (the standard variance inflation of spectral estimates from windowed data),
    times ``_COVARIANCE_SCALE``. The covariance calibration tests check the result.
    """
    w = np.asarray(window, dtype=np.float64)
    col = w[:, w.shape[1] // 2]
    row = w[w.shape[0] // 2, :]

    def enbw(x: Array) -> float:
        return float(len(x) * np.sum(x * x) / np.sum(x) ** 2)

    return enbw(col) * enbw(row) * _COVARIANCE_SCALE


def _window_curvature(window: npt.NDArray[np.float32]) -> tuple[float, float]:
    """Curvature ``-d^2/ds^2 log R(s)`` at ``s = 0`` of the window's autocorrelation
    ``R(s) = sum_x w(x) w(x + s)`` along u and along v (the window is separable)."""

    def one(x: Array) -> float:
        n = len(x)
        r = np.real(np.fft.ifft(np.abs(np.fft.fft(x, 4 * n)) ** 2))  # linear, not circular
        return float(-(np.log(r[1]) + np.log(r[-1]) - 2.0 * np.log(r[0])))

    w = np.asarray(window, dtype=np.float64)
    return one(w[w.shape[0] // 2, :]), one(w[:, w.shape[1] // 2])


def _band(n: int, sigma: float, *, reach: float = 3.5) -> npt.NDArray[np.intp]:
    """FFT-order indices of the frequencies kept: ``|f| <= reach sigma`` (3.5: where the
    Gaussian weight has fallen to 2e-3 of its peak), rounded up to a fast transform size.

    The information image (where a frame's shift information lies, for ``point_px``) needs
    less: 2.5 sigma, where the weight is 4 % of its peak, gives the same accuracy (measured
    on the benchmark pairs; 1.8 sigma does not) at about half the cost.
    """
    import cv2

    k = math.ceil(reach * sigma * n)
    m = int(cv2.getOptimalDFTSize(2 * k))
    if m >= n:
        return np.arange(n)
    half = m // 2
    return np.concatenate([np.arange(0, m - half), np.arange(n - half, n)])


@dataclass
class _Geometry:
    """Per frame-size constants: window, the kept frequency band, weighting, search set.

    Everything after the forward transform works on the band of frequencies where the
    Gaussian weight is not negligible; its inverse transforms are correspondingly smaller
    and sample the correlation surface and the information image at ``h / mh`` by
    ``w / mw`` pixels.
    """

    h: int
    w: int
    window: _Window  # the fixed, centred window
    rows: npt.NDArray[np.intp]  # FFT-order row indices of the band
    cols: npt.NDArray[np.intp]
    sqrt_weight: npt.NDArray[np.float32]  # (mh, mw)
    sqrt_w_half: npt.NDArray[np.float32]  # (mh, th): its half-plane fu >= 0
    grad: CArray  # 2 pi i (fu + i fv): spectrum operator of d/du + i d/dv
    tfu: Array  # (mw,) 2 pi fu, radians per pixel
    tfv: Array  # (mh,)
    inflation: float
    window_curvature: tuple[float, float]  # -d^2/ds^2 log R_w at 0 along u and v, px^-2
    newton: _NewtonConstants
    band_mirror: npt.NDArray[np.intp]  # band row of -fv for each band row, -1 if none
    grad_info: CArray  # grad on the information band
    window_kind: str
    series: int  # M: the windows' taps run over m = -M .. M
    fast_dft: bool  # even sizes: the spectrum from cv2's real (packed CCS) transform
    ccs_surface: bool  # even band: the surface's inverse transform from a packed spectrum
    info_band: tuple[int, int]  # rows and columns of the band the information image uses
    candidates: dict[float, tuple[npt.NDArray[np.intp], ...]] = field(default_factory=dict)
    aligned: dict[tuple[int, int], tuple[_Window, _Window]] = field(default_factory=dict)


def _geometry(h: int, w: int, window: str, weight_sigma: float) -> _Geometry:
    win = _window(window, h, w)
    rows, cols = _band(h, weight_sigma), _band(w, weight_sigma)
    fu = np.fft.fftfreq(w)[cols]
    fv = np.fft.fftfreq(h)[rows]
    r2 = fv[:, None] ** 2 + fu[None, :] ** 2
    weight = np.exp(-0.5 * r2 / weight_sigma**2)
    # The mean carries no shift, and the window spreads what is left of it over its own
    # half-width of bins around DC (1 for Hann, 2 for Blackman): leave those out.
    reach = {"hann": 1, "blackman": 2, "none": 0}[window]
    near_dc = (np.abs(np.round(fv * h))[:, None] <= reach) & (
        np.abs(np.round(fu * w))[None, :] <= reach
    )
    weight[near_dc] = 0.0
    # Nyquist frequencies have no sign information, and a frequency whose mirror -f is not
    # in the band has no Hermitian partner: leave both out, so that sums over the band are
    # exactly twice the real part of sums over its half-plane (used by _newton).
    weight[~np.isin(-np.round(fv * h), np.round(fv * h)) | (np.abs(fv) >= 0.5), :] = 0.0
    weight[:, ~np.isin(-np.round(fu * w), np.round(fu * w)) | (np.abs(fu) >= 0.5)] = 0.0
    mh, mw = len(rows), len(cols)
    tp = 2.0 * np.pi
    grad = (1j * tp * (fu[None, :] + 1j * fv[:, None])).astype(np.complex64)
    ih, iw = len(_band(h, weight_sigma, reach=2.5)), len(_band(w, weight_sigma, reach=2.5))
    ih, iw = min(ih, mh), min(iw, mw)

    def central(m: int, k: int) -> npt.NDArray[np.intp]:  # central k of m FFT-order bins
        return np.concatenate([np.arange(k - k // 2), np.arange(m - k // 2, m)]).astype(np.intp)

    fv_i = np.round(fv * h).astype(np.int64)
    pos = {int(f): j for j, f in enumerate(fv_i)}
    band_mirror = np.array([pos.get(-int(f), -1) for f in fv_i], dtype=np.intp)
    return _Geometry(
        h=h,
        w=w,
        window=_Window.at(window, h, w, 0.5 * (h - 1), 0.5 * (w - 1)),
        rows=rows,
        cols=cols,
        sqrt_weight=np.sqrt(weight).astype(np.float32),
        sqrt_w_half=np.ascontiguousarray(np.sqrt(weight)[:, : mw - mw // 2], dtype=np.float32),
        grad=grad,
        tfu=np.asarray(tp * fu, dtype=np.float64),
        tfv=np.asarray(tp * fv, dtype=np.float64),
        inflation=_window_inflation(win),
        window_curvature=_window_curvature(win),
        newton=_newton_constants(
            h, w, np.asarray(tp * fu, np.float64), np.asarray(tp * fv, np.float64), mh, mw
        ),
        band_mirror=band_mirror,
        grad_info=np.ascontiguousarray(grad[np.ix_(central(mh, ih), central(mw, iw))]),
        window_kind=window,
        series=len(_series(window)) - 1,
        fast_dft=(h % 2 == 0 and w % 2 == 0),
        ccs_surface=(mh % 2 == 0 and mw % 2 == 0),
        info_band=(ih, iw),
    )


#: The tracker's window modes (see :class:`ShiftTracker`), the default first.
WINDOWS = ("aligned", "fixed")


class ShiftTracker:
    """Streaming sub-pixel shift estimation between consecutive frames of one camera.

    Feed frames one at a time with :meth:`push`; each returns the shift from the previous
    frame (``None`` for the first frame and after :meth:`reset`). Each frame is transformed
    once; with ``windows="fixed"`` its windowed spectrum is reused for the next pair, with
    the default aligned windows each pair windows it anew. One instance is safe to use from
    several threads (a lock serialises its state), but two trackers in two threads run no
    faster than in one: the Python between the transforms holds the interpreter lock (use
    processes, as :mod:`visiodometry.app.pipeline` does).

    Parameters
    ----------
    max_shift_px : float, optional
        Bound on the plausible shift magnitude (from the maximum speed): the correlation
        peak is searched only within this radius of zero, so a periodic texture or the
        FFT's wrap-around cannot produce a large wrong shift. Default: a quarter of the
        smaller frame dimension.
    search_radius_px : float
        With a predicted shift, the peak is searched within this radius of the prediction
        (and still within ``max_shift_px`` of zero).
    window : {'hann', 'blackman', 'none'}
        Apodisation window (periodic, of the frame's size).
    weight_sigma : float
        Standard deviation, in cycles per pixel, of the Gaussian spectral weighting.
    min_quality : float
        Smallest peak-to-sidelobe ratio accepted as valid.
    max_std_px : float
        Largest accepted standard deviation (square root of the larger eigenvalue of the
        covariance) for a valid estimate.
    windows : {'aligned', 'fixed'}
        ``aligned`` (default): each pair is windowed so that both frames weight the same
        ground (frame a where its content stays in view, frame b the same ground one
        predicted shift on; the prediction is ``predicted_shift_px``, else the previous
        shift, and is refined once when it was more than ``realign_px`` off). There is
        then no pull of the window towards zero shift, and no model of it is needed: the
        remaining bias is within 0.01 % of the shift, and the scatter on textured ground
        drops three- to sixfold. Each frame's spectrum is windowed once per pair it is in.
        ``fixed``: one centred window per frame, reused for both pairs (faster), with the
        pull removed by a model (:func:`_unshrink`) that leaves a texture-dependent bias
        of up to 0.15 % of the shift.
    realign_px : float
        Largest accepted difference between the aligned windows' offset and the shift.
    frozen_grey : float
        A frame whose mean absolute difference from the previous one (on every 4th row and
        column) is below this many grey levels repeats it: the camera is frozen, and the
        estimate is invalid with a reason starting with :data:`FROZEN`, as is the next
        one (its predecessor's content is older than its stamp says). Grey levels are
        the pixels' own units (counts) for integer pixels, where a live sensor's noise
        gives 0.4 or more (module docstring); for float pixels, whose grey scale the
        tracker cannot know, only an exact repeat counts. A frame of one constant grey
        level is textureless, not frozen. ``0`` turns the test off.

    References
    ----------
    Kuglin and Hines (1975), "The phase correlation image alignment method". Zaman and
    Illingworth, "A Novel Dual Camera Method for Odometric Exteroceptive Relative
    Localisation", §2.1.
    """

    def __init__(
        self,
        *,
        max_shift_px: float | None = None,
        search_radius_px: float = 4.0,
        window: str = "hann",
        weight_sigma: float = 0.07,
        min_quality: float = 10.0,
        max_std_px: float = 0.5,
        windows: str = "aligned",
        realign_px: float = 2.0,
        frozen_grey: float = 0.05,
    ) -> None:
        if max_shift_px is not None and not (
            isinstance(max_shift_px, (int, float))
            and math.isfinite(max_shift_px)
            and max_shift_px >= 1.0
        ):
            raise InputError(f"max_shift_px: expected a number >= 1 px, got {max_shift_px!r}")
        if not (math.isfinite(search_radius_px) and search_radius_px >= 1.0):
            raise InputError(
                f"search_radius_px: expected a number >= 1 px, got {search_radius_px!r}"
            )
        if not (math.isfinite(weight_sigma) and 0.0 < weight_sigma <= 0.5):
            raise InputError(
                f"weight_sigma: expected 0 < sigma <= 0.5 cycles/px, got {weight_sigma!r}"
            )
        if not math.isfinite(min_quality):
            raise InputError(f"min_quality: expected a finite number, got {min_quality!r}")
        if not (math.isfinite(max_std_px) and max_std_px > 0):
            raise InputError(f"max_std_px: expected a positive number, got {max_std_px!r}")
        _window(window, 2, 2)  # validates the name
        if windows not in WINDOWS:
            raise InputError(f"windows: expected 'aligned' or 'fixed', got {windows!r}")
        if not (math.isfinite(realign_px) and realign_px >= 0.5):
            raise InputError(f"realign_px: expected a number >= 0.5 px, got {realign_px!r}")
        if not (math.isfinite(frozen_grey) and frozen_grey >= 0):
            raise InputError(
                f"frozen_grey: expected a number of grey levels >= 0, got {frozen_grey!r}"
            )
        self.frozen_grey = float(frozen_grey)
        self.windows = windows
        self.realign_px = float(realign_px)
        self.max_shift_px = None if max_shift_px is None else float(max_shift_px)
        self.search_radius_px = float(search_radius_px)
        self.window = window
        self.weight_sigma = float(weight_sigma)
        self.min_quality = float(min_quality)
        self.max_std_px = float(max_std_px)

        self._lock = threading.Lock()
        self._geom: _Geometry | None = None
        self._prev: _Spectrum | None = None
        self._prev_frame: _Frame | None = None  # aligned windows: the previous transform
        self._shape: tuple[int, ...] | None = None  # the previous frame's, if one is kept
        self._last_shift: Array | None = None
        self._last_change: Array = np.zeros(2)
        self._prev_sample: npt.NDArray[Any] | None = None  # the previous frame, subsampled
        self._repeated = False  # the previous frame repeated the one before it

    def reset(self) -> None:
        """Forget the previous frame; the next :meth:`push` returns ``None``."""
        with self._lock:
            self._prev = None
            self._prev_frame = None
            self._shape = None
            self._last_shift = None
            self._last_change = np.zeros(2)
            self._prev_sample = None
            self._repeated = False

    def push(
        self, frame: npt.ArrayLike, *, predicted_shift_px: npt.ArrayLike | None = None
    ) -> ShiftEstimate | None:
        """Add the next frame; return the shift from the previous frame, or ``None``.

        Parameters
        ----------
        frame : array, 2-D
            uint8, uint16, int16 or float grey levels (other numeric types are converted
            to float32), the same size as the previous frame.
        predicted_shift_px : array (2,), optional
            Expected shift (e.g. from wheel odometry or the previous step); the peak is then
            searched within ``search_radius_px`` of it. Useful on periodic ground whose
            period is shorter than ``max_shift_px``.

        Raises
        ------
        InputError
            If the frame is not a 2-D numeric array of at least 16x16 pixels, holds NaN,
            infinity or magnitudes over 1e30, or differs in size from the previous frame
            (call :meth:`reset` first to change size), or if the prediction is not two
            finite numbers. The tracker's state is unchanged by a rejected frame.
        """
        img = _check_frame(frame)
        pred = None
        if predicted_shift_px is not None:
            try:
                pred = np.asarray(predicted_shift_px, dtype=float).reshape(-1)
            except (TypeError, ValueError) as err:
                raise InputError("predicted_shift_px: expected two numbers [du, dv]") from err
            if pred.shape != (2,) or not np.all(np.isfinite(pred)):
                raise InputError(
                    "predicted_shift_px: expected two finite numbers [du, dv] in pixels, "
                    f"got {predicted_shift_px!r}"
                )
        with self._lock:
            prev_shape = self._shape
            if prev_shape is not None and prev_shape != img.shape:
                raise InputError(
                    f"frame: size {img.shape[1]}x{img.shape[0]} differs from the previous "
                    f"frame's {prev_shape[1]}x{prev_shape[0]}; call reset() "
                    "before changing the frame size"
                )
            geom = self._geom
            if geom is None or (geom.h, geom.w) != img.shape:
                geom = _geometry(img.shape[0], img.shape[1], self.window, self.weight_sigma)
                self._geom = geom
            self._shape = img.shape
            frozen = self._frozen(img)
            if frozen is not None:
                # Nothing of this frame is kept: the next pairs with the frame it repeats,
                # and is invalid too.
                self._repeated = True
                self._last_shift, self._last_change = None, np.zeros(2)
                return frozen
            after_repeat, self._repeated = self._repeated, False
            if self.windows == "fixed":
                spec = _spectrum(_transform(img, geom), geom)
                prev, self._prev = self._prev, spec
                if prev is None:
                    return None
                if after_repeat:
                    return _invalid(_AFTER_REPEAT)
                return _estimate(prev, spec, geom, self, pred)
            # Aligned windows: keep the transform for the next pair.
            prev_frame, self._prev_frame = self._prev_frame, _transform(img, geom)
            if prev_frame is None:
                return None
            if after_repeat:
                return _invalid(_AFTER_REPEAT)
            # The windows follow the shift's recent trend (constant acceleration of the
            # robot), which keeps them within realign_px through starts and stops.
            last = self._last_shift
            guess = pred if pred is not None else None if last is None else last + self._last_change
            est = _estimate_aligned(prev_frame, self._prev_frame, geom, self, pred, guess)
            if est.valid:
                if last is not None:
                    self._last_change = est.shift_px - last
                self._last_shift = est.shift_px.copy()
            else:
                self._last_shift, self._last_change = None, np.zeros(2)
            return est

    def _frozen(self, img: npt.NDArray[Any]) -> ShiftEstimate | None:
        """The invalid estimate of a frame that repeats the previous one, else ``None``
        (remembers the frame's subsample for the next)."""
        import cv2

        sample = np.ascontiguousarray(img[::_FROZEN_STRIDE, ::_FROZEN_STRIDE])
        prev, self._prev_sample = self._prev_sample, sample
        if prev is None or self.frozen_grey <= 0:
            return None
        mad = float(cv2.mean(cv2.absdiff(sample, prev))[0])
        below = 0.0 if sample.dtype.kind == "f" else self.frozen_grey
        if not (mad < below or mad == 0.0):
            return None
        lo, hi, _, _ = cv2.minMaxLoc(sample)
        if lo == hi:
            return None  # one grey level: textureless (a dark or saturated view), not frozen
        return _invalid(
            f"{FROZEN}: the frame repeats the previous one (mean absolute difference "
            f"{mad:.3g} grey levels, where a live sensor's noise alone gives 0.4 or more)"
        )


_AFTER_REPEAT = (
    f"{FROZEN}: the previous frame repeated an older one, so this step spans an unknown time"
)


def _estimate_aligned(
    a: _Frame,
    b: _Frame,
    geom: _Geometry,
    opts: ShiftTracker,
    pred: Array | None,
    guess: Array | None,
) -> ShiftEstimate:
    """:func:`_estimate` with windows aligned on ``guess`` (refined once if far off).

    ``a`` and ``b`` are the frames' transforms: a refinement only windows them again.
    """
    p = (0, 0) if guess is None else (round(float(guess[0])), round(float(guess[1])))
    est = _invalid("no estimate")
    for _ in range(2):
        wa, wb = _aligned_pair(geom, p)
        sa = _spectrum(a, geom, wa)
        sb = _spectrum(b, geom, wb)
        est = _estimate(sa, sb, geom, opts, pred, aligned=True)
        d = est.shift_px
        if not np.all(np.isfinite(d)):
            return est
        if max(abs(d[0] - p[0]), abs(d[1] - p[1])) <= opts.realign_px:
            return est
        p = (round(float(d[0])), round(float(d[1])))
    return est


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


def _invalid(reason: str, quality: float = 0.0) -> ShiftEstimate:
    return ShiftEstimate(
        shift_px=np.full(2, np.nan),
        cov_px2=np.full((2, 2), np.nan),
        valid=False,
        quality=quality,
        reason=reason,
    )


def _estimate(
    a: _Spectrum,
    b: _Spectrum,
    geom: _Geometry,
    opts: ShiftTracker,
    pred: Array | None,
    *,
    aligned: bool = False,
) -> ShiftEstimate:
    """The shift between two frames' spectra. Aligned windows need no correction for the
    window's pull (:func:`_unshrink`)."""
    import cv2

    from visiodometry.vision import _kernels

    h, w = geom.h, geom.w
    # A constant frame has nothing to correlate.
    if a.textureless or b.textureless:
        return _invalid("textureless frame: constant grey level, nothing to correlate")

    mh, mw = len(geom.rows), len(geom.cols)
    Q = np.empty((mh, geom.newton.th, 2), dtype=np.float32)  # W C / |C| on the half-plane
    _kernels.cross_power(a.X, b.X, Q)
    if geom.ccs_surface:
        full = np.empty((mh, mw), dtype=np.float32)
        _kernels.pack_ccs(Q, full)
    else:
        full = np.empty((mh, mw, 2), dtype=np.float32)
        _kernels.hermitian_band(Q, geom.band_mirror, full)
    surf = np.asarray(cv2.idft(full, flags=cv2.DFT_REAL_OUTPUT), dtype=np.float32)

    # Start: the best surface sample within the plausible set (a disk around zero or around
    # the prediction); samples are h/mh by w/mw px apart, well inside the peak's cap.
    max_shift = opts.max_shift_px if opts.max_shift_px is not None else 0.25 * min(h, w)
    max_shift = min(max_shift, 0.5 * min(h, w) - 2.0)
    if pred is None:
        cand = geom.candidates.get(max_shift)
        if cand is None:
            cand = _candidates(geom, np.zeros(2), max_shift, max_shift)
            geom.candidates[max_shift] = cand
    else:
        cand = _candidates(geom, pred, opts.search_radius_px, max_shift)
    if len(cand[0]) == 0:
        return _invalid(
            f"predicted shift {[round(float(x), 2) for x in pred] if pred is not None else 0} "
            f"is farther than max_shift_px={max_shift:g} from zero"
        )
    vals = surf.ravel().take(cand[2])
    k = int(np.argmax(vals))
    iv, iu = int(cand[0][k]), int(cand[1][k])
    d0 = _start(surf, iu, iv, geom)
    quality = _psr(surf, iu, iv, float(vals[k]), 5.0 * mw / w, 5.0 * mh / h)

    d, H, peak, converged = _newton(Q, geom, d0)
    if not converged:
        return _invalid("sub-pixel fit did not converge at the correlation peak", quality)
    cov = _sandwich(Q, d, geom, H)
    if not aligned:
        d = _unshrink(d, H, peak, geom)
    point = _info_point(a.info + b.info)

    def result(valid: bool, reason: str) -> ShiftEstimate:
        return ShiftEstimate(d, cov, valid, quality, reason, point)

    if quality < opts.min_quality:
        return result(
            False,
            f"no distinct correlation peak (peak-to-sidelobe {quality:.1f} < "
            f"{opts.min_quality:g}): too little texture or too much change between frames",
        )
    if math.hypot(d[0], d[1]) > max_shift + 0.5:
        return result(False, f"shift beyond max_shift_px={max_shift:g}")
    half_tr, c01 = 0.5 * (cov[0, 0] + cov[1, 1]), cov[0, 1]
    ev_max = half_tr + math.sqrt(max((0.5 * (cov[0, 0] - cov[1, 1])) ** 2 + c01 * c01, 0.0))
    std = math.sqrt(max(float(ev_max), 0.0))
    if not std <= opts.max_std_px:
        return result(
            False, f"uncertain shift (standard deviation {std:.2f} px > {opts.max_std_px:g} px)"
        )
    return result(True, "")


def _unshrink(d: Array, H: Array, peak: float, geom: _Geometry) -> Array:
    """Remove the window's pull towards zero shift.

    Both frames are windowed at the same image position, so content that moved by ``d``
    is weighted by ``w(x) w(x + d)``: the correlation surface is the content's peak times
    the window's autocorrelation ``R_w(s)``, which peaks at zero. With the curvatures
    ``L_w = -grad^2 log R_w(0)`` (known from the window) and
    ``L = -H / S`` (measured: the whole peak's), the content's own is ``L_K = L - L_w`` and
    the maximum lies at ``s = (L_K + L_w)^-1 L_K d``; hence ``d = s + L_K^-1 L_w s``. This
    is 0.1-0.2% of the shift (0.02-0.04 px at 20 px, more under blur, which flattens the
    content's peak).
    """
    if not peak > 0:
        return d
    lw_u, lw_v = geom.window_curvature
    k00, k01, k11 = -H[0, 0] / peak - lw_u, -H[0, 1] / peak, -H[1, 1] / peak - lw_v
    det = k00 * k11 - k01 * k01
    if not (k00 > 0 and det > 0):
        return d
    au, av = lw_u * d[0], lw_v * d[1]
    return np.array([d[0] + (k11 * au - k01 * av) / det, d[1] + (k00 * av - k01 * au) / det])


def _start(surf: npt.NDArray[np.float32], iu: int, iv: int, geom: _Geometry) -> Array:
    """Shift (px) of surface sample ``(iu, iv)`` refined by a parabola through 3 samples per
    axis: the start for Newton's method only, so the parabola's known bias does not matter.
    """
    mh, mw = surf.shape
    c = float(surf[iv, iu])
    out = [0.0, 0.0]
    pairs = (
        (float(surf[iv, iu - 1 if iu else mw - 1]), float(surf[iv, (iu + 1) % mw])),
        (float(surf[iv - 1 if iv else mh - 1, iu]), float(surf[(iv + 1) % mh, iu])),
    )
    for axis, (lo, hi) in enumerate(pairs):
        den = lo - 2.0 * c + hi
        if den < 0:
            out[axis] = min(max(0.5 * (lo - hi) / den, -0.5), 0.5)
    su = iu - mw if iu >= (mw + 1) // 2 else iu
    sv = iv - mh if iv >= (mh + 1) // 2 else iv
    return np.array([(su + out[0]) * geom.w / mw, (sv + out[1]) * geom.h / mh])


def _candidates(
    geom: _Geometry, centre: Array, radius: float, max_shift: float
) -> tuple[npt.NDArray[np.intp], npt.NDArray[np.intp], npt.NDArray[np.intp]]:
    """Band-grid (row, column, flat) indices of surface samples within ``radius`` of ``centre``
    and within ``max_shift`` of zero (pixels)."""
    mh, mw = len(geom.rows), len(geom.cols)
    su, sv = geom.w / mw, geom.h / mh
    lo_u, hi_u = math.floor((centre[0] - radius) / su), math.ceil((centre[0] + radius) / su)
    lo_v, hi_v = math.floor((centre[1] - radius) / sv), math.ceil((centre[1] + radius) / sv)
    nu, nv = np.meshgrid(np.arange(lo_u, hi_u + 1), np.arange(lo_v, hi_v + 1))
    pu, pv = nu * su, nv * sv
    # Half a sample of slack, so the sample next to a shift on the boundary is kept.
    slack = 0.5 * math.hypot(su, sv)
    keep = ((pu - centre[0]) ** 2 + (pv - centre[1]) ** 2 <= (radius + slack) ** 2) & (
        pu**2 + pv**2 <= (max_shift + slack) ** 2
    )
    rows = np.mod(nv[keep], mh).astype(np.intp)
    cols = np.mod(nu[keep], mw).astype(np.intp)
    return rows, cols, rows * mw + cols


def _psr(
    surf: npt.NDArray[np.float32], iu: int, iv: int, peak: float, ru: float, rv: float
) -> float:
    """Peak minus sidelobe mean over sidelobe std; the sidelobe is all but the samples
    within ``(ru, rv)`` of the peak (5 px)."""
    import cv2

    kr, kc = math.ceil(rv), math.ceil(ru)
    block = (
        surf.take(range(iv - kr, iv + kr + 1), axis=0, mode="wrap")
        .take(range(iu - kc, iu + kc + 1), axis=1, mode="wrap")
        .astype(np.float64)
    )
    mean_all, std_all = cv2.meanStdDev(surf)
    n_all = surf.size
    n = n_all - block.size
    m_all, s_all = float(mean_all[0, 0]), float(std_all[0, 0])
    s1 = m_all * n_all - float(block.sum())
    s2 = (s_all**2 + m_all**2) * n_all - float(np.vdot(block, block))
    mean = s1 / n
    var = max(s2 / n - mean * mean, 1e-300)
    return float((peak - mean) / math.sqrt(var))


def _newton(
    Q: npt.NDArray[np.float32], geom: _Geometry, d0: Array
) -> tuple[Array, Array, float, bool]:
    """Maximise ``S(d) = Re sum_f Q(f) exp(2 pi i f.d)`` from the start ``d0``.

    ``Q`` is the band's cross-power spectrum, real and imaginary parts last. Over the
    half-plane ``fu >= 0`` (each column ``fu > 0`` stands for its Hermitian mirror too),
    ``T = Q exp(2 pi i f.d)`` gives the value, gradient and Hessian as the weighted sums
    ``Re sum T``, ``Re sum T (2 pi i f)`` and ``Re sum T (2 pi i f)(2 pi i f)^T``
    (:func:`visiodometry.vision._kernels.newton_sums`): the band-limited correlation is evaluated
    exactly at continuous ``d``, with no interpolation of a sampled surface and no assumed
    peak shape. Returns the shift, the Hessian and the value of ``S`` there, and whether
    it converged.
    """
    from visiodometry.vision import _kernels

    c = geom.newton
    d = d0.copy()
    H = np.full((2, 2), np.nan)
    for _ in range(12):
        z = _kernels.newton_sums(Q, c.tfu, c.tfv, c.mirror, float(d[0]), float(d[1]))
        g0, g1 = z[1], z[2]
        H = np.array([[z[3], z[4]], [z[4], z[5]]])
        det = z[3] * z[5] - z[4] * z[4]
        if not (z[3] < 0 and det > 0):
            return d, H, float(z[0]), False
        step = np.array([z[5] * g0 - z[4] * g1, z[3] * g1 - z[4] * g0]) / -det
        # Bound the step to stay on the peak's concave cap; the next iteration decides.
        n = float(max(abs(step[0]), abs(step[1])))
        if n > 0.5:
            step *= 0.5 / n
        d = d + step
        if math.hypot(d[0] - d0[0], d[1] - d0[1]) > c.reach:
            return d, H, float(z[0]), False
        if n < 0.1:
            # The correlation peak is symmetric to third order, so from within 0.1 px one
            # Newton step leaves an error of order 0.1^3: stop.
            return d, H, float(z[0]), True
    return d, H, float("nan"), False


@dataclass
class _NewtonConstants:
    """Half-plane constants of :func:`_newton` and :func:`_sandwich` for one geometry."""

    th: int  # columns 0 .. th-1 of the band hold fu >= 0
    tfu: Array  # (th,) 2 pi fu
    tfv: Array  # (mh,) 2 pi fv
    mirror: Array  # (th,) 1 for fu = 0, 2 elsewhere
    reach: float


def _newton_constants(
    h: int, w: int, tfu_band: Array, tfv_band: Array, mh: int, mw: int
) -> _NewtonConstants:
    th = mw - mw // 2
    mirror = np.full(th, 2.0)
    mirror[0] = 1.0
    return _NewtonConstants(
        th=th,
        tfu=np.ascontiguousarray(tfu_band[:th], dtype=np.float64),
        tfv=np.ascontiguousarray(tfv_band, dtype=np.float64),
        mirror=mirror,
        reach=0.75 * math.hypot(w / mw, h / mh) + 1.0,
    )


def _sandwich(Q: npt.NDArray[np.float32], d: Array, geom: _Geometry, H: Array) -> Array:
    """Sandwich covariance ``H^-1 B H^-1`` of the shift from the residual phases.

    With residual phases ``r_f = arg P(f) + 2 pi f.d`` the estimate solves
    ``sum_f W(f) sin(r_f) 2 pi f = 0``; ``W sin r = Im Q exp(2 pi i f.d)`` on the
    half-plane ``fu >= 0``. ``B`` is the covariance of that sum, estimated from the
    residuals themselves: each Hermitian pair is one independent frequency (the full band
    counts it twice), and the window's spectral leakage correlates neighbours
    (``_window_inflation``).
    """
    from visiodometry.vision import _kernels

    c = geom.newton
    buu, buv, bvv = _kernels.sandwich_sums(Q, c.tfu, c.tfv, c.mirror, float(d[0]), float(d[1]))
    k = 2.0 * geom.inflation
    b00, b01, b11 = k * buu, k * buv, k * bvv
    det = H[0, 0] * H[1, 1] - H[0, 1] ** 2
    i00, i01, i11 = H[1, 1] / det, -H[0, 1] / det, H[0, 0] / det
    # Hinv B Hinv for symmetric 2x2 matrices.
    a00, a01 = i00 * b00 + i01 * b01, i00 * b01 + i01 * b11
    a10, a11 = i01 * b00 + i11 * b01, i01 * b01 + i11 * b11
    c00 = a00 * i00 + a01 * i01
    c01 = a00 * i01 + a01 * i11
    c11 = a10 * i01 + a11 * i11
    return np.array([[c00, c01], [c01, c11]])


def estimate_shift(frame_a: npt.ArrayLike, frame_b: npt.ArrayLike, **options: Any) -> ShiftEstimate:
    """Shift of the content from ``frame_a`` to ``frame_b`` (see :class:`ShiftTracker`).

    ``options`` are :class:`ShiftTracker`'s keyword options plus ``predicted_shift_px``.
    """
    pred = options.pop("predicted_shift_px", None)
    tracker = ShiftTracker(**options)
    tracker.push(frame_a)
    est = tracker.push(frame_b, predicted_shift_px=pred)
    if est is None:  # pragma: no cover - push returns an estimate for a second frame
        raise InputError("frame_b: no estimate")
    return est


def paper_integer_shift(frame_a: npt.ArrayLike, frame_b: npt.ArrayLike) -> Array:
    """The paper's method (§2.1): normalised phase correlation to the nearest pixel.

    No window, no weighting, the integer peak of the whole correlation surface (wrapped to
    ``[-n/2, n/2)``). Kept as the reference the sub-pixel tracker is measured against.
    Returns ``[du, dv]``, the content displacement from ``frame_a`` to ``frame_b``.
    """
    import cv2

    a = np.asarray(_check_frame(frame_a), dtype=np.float32)
    b = np.asarray(_check_frame(frame_b), dtype=np.float32)
    if a.shape != b.shape:
        raise InputError(f"frame_b: size {b.shape} differs from frame_a's {a.shape}")
    Fa = cv2.dft(a - np.float32(a.mean()), flags=cv2.DFT_COMPLEX_OUTPUT).view(np.complex64)
    Fb = cv2.dft(b - np.float32(b.mean()), flags=cv2.DFT_COMPLEX_OUTPUT).view(np.complex64)
    C = Fb[..., 0] * np.conj(Fa[..., 0])
    C /= np.maximum(np.abs(C), np.float32(1e-30))
    surf = cv2.idft(np.ascontiguousarray(C).view(np.float32).reshape(*C.shape, 2))[..., 0]
    iv, iu = np.unravel_index(int(np.argmax(surf)), surf.shape)
    h, w = surf.shape
    return np.array([iu - w if iu >= w // 2 else iu, iv - h if iv >= h // 2 else iv], float)
