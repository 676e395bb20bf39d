"""Sub-pixel image shifts between consecutive frames of one camera (phase correlation).

The paper (§2.1) estimates the translation between consecutive ground images with
normalised phase correlation (Kuglin and Hines, 1975) to the nearest pixel. This module
keeps the method and makes it sub-pixel, honest about its uncertainty and robust:

1. Each frame: the window-weighted mean is removed, an apodisation window applied (so the
   image edges do not correlate), and its spectrum computed once; the next pair reuses it.
2. Each pair: the cross-power spectrum ``C = F_b conj(F_a)`` is normalised to unit magnitude
   (phase correlation) and weighted by a Gaussian in spatial frequency, which suppresses the
   high frequencies where noise, blur and rotation destroy the phase.
3. The integer peak of the weighted correlation surface within ``max_shift_px`` of zero (or
   of a predicted shift): periodic textures and wrap-around cannot give a large wrong shift.
4. Newton iterations maximise the weighted band-limited correlation
   ``S(d) = Re sum_f W(f) P(f) exp(+2 pi i f.d)`` at continuous ``d``, evaluated exactly in
   the frequency domain (no interpolation of the surface, no peak-shape assumption).
5. Covariance: a sandwich estimate from the per-frequency residual phases
   ``r_f = arg P(f) + 2 pi f.d``, ``H^-1 B H^-1`` with ``H`` the Hessian of ``S`` and ``B``
   the covariance of its gradient, including the correlation of neighbouring frequencies
   that the apodisation window causes.

Conventions: a shift ``[du, dv]`` (pixels, u right, v down) is the displacement of image
content from the previous frame to this one. Phase correlation is symmetric in its two
frames, so under rotation it measures the displacement of the ground point that is at the
image centre midway between the frames (the midpoint model of
``calibration.rig.Camera.shift_for_motion``).
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from calibration.errors import InputError

Array = npt.NDArray[np.float64]
CArray = npt.NDArray[np.complex64]

_MIN_SIZE = 16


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

    X: CArray  # whitened, weighted spectrum sqrt(W) F / |F|
    energy: float  # sum of squares of the windowed zero-mean frame
    shape: tuple[int, int]
    info: Array  # (7,) moments of the frame's shift information, see _spectrum


def _window(kind: str, h: int, w: int) -> npt.NDArray[np.float32]:
    def one(n: int) -> Array:
        x = (np.arange(n) + 0.5) / n
        if kind == "hann":
            return np.asarray(np.sin(np.pi * x) ** 2)
        if kind == "blackman":
            return np.asarray(0.42 - 0.5 * np.cos(2 * np.pi * x) + 0.08 * np.cos(4 * np.pi * x))
        if kind == "none":
            return np.ones(n)
        raise InputError(f"window: expected 'hann', 'blackman' or 'none', got {kind!r}")

    return np.outer(one(h), one(w)).astype(np.float32)


def _window_inflation(window: npt.NDArray[np.float32]) -> float:
    """Variance inflation of sums over frequencies caused by the window's spectral leakage.

    Windowing multiplies the image by ``w``, which convolves its spectrum with the window's
    transform, so neighbouring frequency bins are no longer independent. The factor used is
    the window's equivalent noise bandwidth in bins, ``N sum w^2 / (sum w)^2`` (1.5 for
    Hann), per axis: the standard variance inflation of spectral estimates from windowed
    data. The covariance calibration tests (normalised squared errors) check it.
    """
    w = np.asarray(window, dtype=np.float64)
    col = w[:, w.shape[1] // 2]
    row = w[w.shape[0] // 2, :]

    def enbw(x: Array) -> float:
        return float(len(x) * np.sum(x * x) / np.sum(x) ** 2)

    return enbw(col) * enbw(row)


def _band(n: int, sigma: float) -> npt.NDArray[np.intp]:
    """FFT-order indices of the frequencies kept: ``|f| <= 3.5 sigma`` (where the Gaussian
    weight has fallen to 2e-3 of its peak), rounded up to a fast transform size."""
    import cv2

    k = math.ceil(3.5 * sigma * n)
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
    window: npt.NDArray[np.float32]
    window_sum: float
    rows: npt.NDArray[np.intp]  # FFT-order row indices of the band
    cols: npt.NDArray[np.intp]
    sqrt_weight: npt.NDArray[np.float32]  # (mh, mw)
    grad: CArray  # 2 pi i (fu + i fv): spectrum operator of d/du + i d/dv
    tfu: Array  # (mw,) 2 pi fu, radians per pixel
    tfv: Array  # (mh,)
    tfu32: npt.NDArray[np.float32]
    au: CArray  # (mw,) 2 pi i fu
    av: CArray
    xu: Array  # (mw,) band-grid sample offsets from the image centre, pixels
    xv: Array  # (mh,)
    inflation: float
    mirror_rows: npt.NDArray[np.intp]  # row index of -v for each band row
    fast_dft: bool  # even sizes: unpack the band from cv2's real (CCS) transform
    candidates: dict[float, tuple[npt.NDArray[np.intp], ...]] = field(default_factory=dict)

    def grid_shift(self, iu: int, iv: int) -> Array:
        """Shift in pixels of band-grid sample ``(iu, iv)`` of the correlation surface."""
        mh, mw = len(self.rows), len(self.cols)
        su = iu - mw if iu >= (mw + 1) // 2 else iu
        sv = iv - mh if iv >= (mh + 1) // 2 else iv
        return np.array([su * self.w / mw, sv * self.h / mh])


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
    return _Geometry(
        h=h,
        w=w,
        window=win,
        window_sum=float(win.sum()),
        rows=rows,
        cols=cols,
        sqrt_weight=np.sqrt(weight).astype(np.float32),
        grad=(1j * tp * (fu[None, :] + 1j * fv[:, None])).astype(np.complex64),
        tfu=np.asarray(tp * fu, dtype=np.float64),
        tfv=np.asarray(tp * fv, dtype=np.float64),
        tfu32=(tp * fu).astype(np.float32),
        au=(1j * tp * fu).astype(np.complex64),
        av=(1j * tp * fv).astype(np.complex64),
        xu=np.asarray(np.arange(mw) * (w / mw) - (w - 1) / 2.0, dtype=np.float64),
        xv=np.asarray(np.arange(mh) * (h / mh) - (h - 1) / 2.0, dtype=np.float64),
        inflation=_window_inflation(win),
        mirror_rows=np.asarray((-rows) % h, dtype=np.intp),
        fast_dft=(h % 2 == 0 and w % 2 == 0 and len(cols) // 2 < w // 2),
    )


class ShiftTracker:
    """Streaming sub-pixel shift estimation between consecutive frames of one camera.

    Feed frames one at a time with :meth:`push`; each returns the shift from the previous
    frame (``None`` for the first frame and after :meth:`reset`). Each frame's spectrum is
    computed once and reused for the next pair. One instance is safe to use from several
    threads (a lock serialises its state); two cameras' trackers run in parallel in two
    threads, since the FFTs release the GIL.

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
        Apodisation window.
    weight_sigma : float
        Standard deviation, in cycles per pixel, of the Gaussian spectral weighting.
    min_quality : float
        Smallest peak-to-sidelobe ratio accepted as valid.
    max_std_px : float
        Largest accepted standard deviation (square root of the larger eigenvalue of the
        covariance) for a valid estimate.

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
        weight_sigma: float = 0.08,
        min_quality: float = 10.0,
        max_std_px: float = 0.5,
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
        self.max_shift_px = None if max_shift_px is None else float(max_shift_px)
        self.search_radius_px = float(search_radius_px)
        self.window = window
        self.weight_sigma = float(weight_sigma)
        self.min_quality = float(min_quality)
        self.max_std_px = float(max_std_px)

        self._lock = threading.Lock()
        self._geom: _Geometry | None = None
        self._prev: _Spectrum | None = None

    def reset(self) -> None:
        """Forget the previous frame; the next :meth:`push` returns ``None``."""
        with self._lock:
            self._prev = None

    def push(
        self, frame: npt.ArrayLike, *, predicted_shift_px: npt.ArrayLike | None = None
    ) -> ShiftEstimate | None:
        """Add the next frame; return the shift from the previous frame, or ``None``.

        Parameters
        ----------
        frame : array, 2-D
            uint8, uint16 or float grey levels, the same size as the previous frame.
        predicted_shift_px : array (2,), optional
            Expected shift (e.g. from wheel odometry or the previous step); the peak is then
            searched within ``search_radius_px`` of it. Useful on periodic ground whose
            period is shorter than ``max_shift_px``.

        Raises
        ------
        InputError
            If the frame is not a 2-D numeric array of at least 16x16 pixels, holds NaN or
            infinity, or differs in size from the previous frame (call :meth:`reset` first
            to change size), or if the prediction is not two finite numbers. The tracker's
            state is unchanged by a rejected frame.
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
            if self._prev is not None and self._prev.shape != img.shape:
                raise InputError(
                    f"frame: size {img.shape[1]}x{img.shape[0]} differs from the previous "
                    f"frame's {self._prev.shape[1]}x{self._prev.shape[0]}; call reset() "
                    "before changing the frame size"
                )
            geom = self._geom
            if geom is None or (geom.h, geom.w) != img.shape:
                geom = _geometry(img.shape[0], img.shape[1], self.window, self.weight_sigma)
                self._geom = geom
            spec = _spectrum(img, geom)
            prev, self._prev = self._prev, spec
        if prev is None:
            return None
        return _estimate(prev, spec, geom, self, pred)


def _check_frame(frame: npt.ArrayLike) -> npt.NDArray[np.float32]:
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
    img = np.asarray(frame, dtype=np.float32)
    if frame.dtype.kind == "f" and not np.isfinite(img).all():
        raise InputError("frame: NaN or infinite pixel values; expected finite grey levels")
    return img


def _crop(F: CArray, geom: _Geometry) -> CArray:
    """The band of ``F`` (FFT order): low rows and columns from both ends, by slicing."""
    mh, mw = len(geom.rows), len(geom.cols)
    if mh == geom.h and mw == geom.w:
        return F
    th, tw = mh - mh // 2, mw - mw // 2
    out = np.empty((mh, mw), dtype=np.complex64)
    out[:th, :tw] = F[:th, :tw]
    out[:th, tw:] = F[:th, geom.w - mw // 2 :]
    out[th:, :tw] = F[geom.h - mh // 2 :, :tw]
    out[th:, tw:] = F[geom.h - mh // 2 :, geom.w - mw // 2 :]
    return out


def _band_spectrum(g: npt.NDArray[np.float32], geom: _Geometry) -> CArray:
    """The band of the 2-D spectrum of the real image ``g`` (FFT order).

    cv2's real transform (packed CCS layout) is much faster than the complex one; the band
    is unpacked from it: columns ``u = 1 .. w/2 - 1`` hold ``(Re, Im)`` pairs for every row,
    column 0 holds the packed spectrum of the image's mean column, and negative ``u``
    follow from Hermitian symmetry ``F(v, -u) = conj(F(-v, u))``.
    """
    import cv2

    h = geom.h
    mh, mw = len(geom.rows), len(geom.cols)
    U = mw // 2
    ccs = cv2.dft(g)
    pos = np.empty((h, U + 1), dtype=np.complex64)
    pos[:, 1:] = np.ascontiguousarray(ccs[:, 1 : 2 * U + 1]).view(np.complex64)
    c0 = ccs[:, 0]
    col = np.empty(h, dtype=np.complex64)
    col[0] = c0[0]
    k = h // 2
    col[1:k] = c0[1 : 2 * k - 1 : 2] + 1j * c0[2 : 2 * k : 2]
    col[k] = c0[h - 1]
    col[k + 1 :] = np.conj(col[1:k][::-1])
    pos[:, 0] = col
    th = mw - U
    out = np.empty((mh, mw), dtype=np.complex64)
    out[:, :th] = pos[geom.rows, :th]
    out[:, th:] = np.conj(pos[geom.mirror_rows, U:0:-1])
    return out


def _spectrum(img: npt.NDArray[np.float32], geom: _Geometry) -> _Spectrum:
    """Window, transform and whiten one frame, and measure where its information lies."""
    import cv2

    # The plain mean is enough: what the window leaks of the remaining mean lands within
    # its own half-width of DC, where the weighting is zero.
    g = (img - np.float32(cv2.mean(img)[0])) * geom.window
    energy = float(cv2.norm(g, cv2.NORM_L2SQR))
    if geom.fast_dft:
        F = _band_spectrum(g, geom)
    else:
        F = _crop(cv2.dft(g, flags=cv2.DFT_COMPLEX_OUTPUT).view(np.complex64)[..., 0], geom)
    # Phase normalisation of the cross-power spectrum is separable: whiten each frame once.
    mag = np.abs(F)
    np.maximum(mag, np.float32(1e-30), out=mag)
    np.divide(geom.sqrt_weight, mag, out=mag)
    X = F * mag
    # Gradient of the whitened frame, d/du in the real part and d/dv in the imaginary part
    # (both spectra are Hermitian): its outer product is the local shift information.
    G = cv2.idft(np.ascontiguousarray(X * geom.grad).view(np.float32).reshape(*X.shape, 2))
    c = np.asarray(G, dtype=np.float32).view(np.complex64)[..., 0]  # gu + i gv
    p = np.empty((3, *c.shape), dtype=np.float32)
    np.square(c.real, out=p[0])
    np.square(c.imag, out=p[1])
    np.multiply(c.real, c.imag, out=p[2])
    cols = p.sum(axis=1)  # (3, mw): over v
    rows = p.sum(axis=2)  # (3, mh): over u
    suu, svv, suv = (float(x) for x in cols.sum(axis=1))
    info = np.array(
        [
            suu,
            suv,
            svv,
            float(rows[0] @ geom.xv),
            float(cols[2] @ geom.xu),
            float(rows[2] @ geom.xv),
            float(cols[1] @ geom.xu),
        ]
    )
    return _Spectrum(X=X, energy=energy, shape=(img.shape[0], img.shape[1]), info=info)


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
) -> ShiftEstimate:
    import cv2

    h, w = geom.h, geom.w
    # A constant frame has nothing to correlate; a grey level of noise is far above this.
    floor = 1e-6 * geom.window_sum
    if a.energy <= floor or b.energy <= floor:
        return _invalid("textureless frame: constant grey level, nothing to correlate")

    Q = b.X * np.conj(a.X)  # W(f) C(f) / |C(f)| on the band
    mh, mw = Q.shape
    surf = np.asarray(
        cv2.idft(
            np.ascontiguousarray(Q).view(np.float32).reshape(mh, mw, 2),
            flags=cv2.DFT_REAL_OUTPUT,
        ),
        dtype=np.float32,
    )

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
    vals = surf[cand[0], cand[1]]
    k = int(np.argmax(vals))
    iv, iu = int(cand[0][k]), int(cand[1][k])
    d0 = geom.grid_shift(iu, iv) + _parabolic(surf, iu, iv) * np.array([w / mw, h / mh])
    quality = _psr(surf, iu, iv, float(vals[k]), 5.0 * mw / w, 5.0 * mh / h)

    d, H, converged = _newton(Q, geom, d0)
    if not converged:
        est = _invalid("sub-pixel fit did not converge at the correlation peak", quality)
        return est
    cov = _sandwich(Q, geom, d, H)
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


def _parabolic(surf: npt.NDArray[np.float32], iu: int, iv: int) -> Array:
    """Sub-sample offset of the peak by a parabola through 3 samples per axis (the start
    for Newton's method only, so its known bias does not matter)."""
    mh, mw = surf.shape
    c = float(surf[iv, iu])
    out = np.zeros(2)
    for axis, (lo, hi) in enumerate(
        (
            (float(surf[iv, (iu - 1) % mw]), float(surf[iv, (iu + 1) % mw])),
            (float(surf[(iv - 1) % mh, iu]), float(surf[(iv + 1) % mh, iu])),
        )
    ):
        den = lo - 2.0 * c + hi
        if den < 0:
            out[axis] = float(np.clip(0.5 * (lo - hi) / den, -0.5, 0.5))
    return out


def _candidates(
    geom: _Geometry, centre: Array, radius: float, max_shift: float
) -> tuple[npt.NDArray[np.intp], npt.NDArray[np.intp]]:
    """Band-grid (row, column) indices of surface samples within ``radius`` of ``centre``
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
    return np.mod(nv[keep], mh).astype(np.intp), np.mod(nu[keep], mw).astype(np.intp)


def _psr(
    surf: npt.NDArray[np.float32], iu: int, iv: int, peak: float, ru: float, rv: float
) -> float:
    """Peak minus sidelobe mean over sidelobe std; the sidelobe is all but the samples
    within ``(ru, rv)`` of the peak (5 px)."""
    import cv2

    mh, mw = surf.shape
    rows = np.mod(np.arange(iv - math.ceil(rv), iv + math.ceil(rv) + 1), mh)
    cols = np.mod(np.arange(iu - math.ceil(ru), iu + math.ceil(ru) + 1), mw)
    block = surf[np.ix_(rows, cols)].astype(np.float64)
    mean_all, std_all = cv2.meanStdDev(surf)
    n_all = surf.size
    n = n_all - block.size
    m_all, s_all = float(mean_all[0, 0]), float(std_all[0, 0])
    s1 = m_all * n_all - float(block.sum())
    s2 = (s_all**2 + m_all**2) * n_all - float(np.square(block).sum())
    mean = s1 / n
    var = max(s2 / n - mean * mean, 1e-300)
    return float((peak - mean) / math.sqrt(var))


def _newton(Q: CArray, geom: _Geometry, d0: Array) -> tuple[Array, Array, bool]:
    """Maximise ``S(d) = Re sum_f Q(f) exp(2 pi i f.d)`` from the start ``d0``.

    ``S`` is the bilinear form ``Re ev^T Q eu`` of the separable phasors
    ``eu = exp(2 pi i fu du)``, ``ev = exp(2 pi i fv dv)``, so its value, gradient and
    Hessian come from one matrix product with three columns and one with three rows, over
    the half-plane ``fu >= 0`` (Hermitian symmetry gives the other half). The
    band-limited correlation is evaluated exactly at continuous ``d``: no interpolation of
    a sampled surface and no assumed peak shape.
    """
    d = d0.copy()
    H = np.full((2, 2), np.nan)
    mw = len(geom.cols)
    th = mw - mw // 2  # columns 0 .. th-1 hold the non-negative u frequencies
    # Each u > 0 column stands for itself and its Hermitian mirror.
    cw = np.full(th, 2.0)
    cw[0] = 1.0
    au = geom.au[:th]
    tfu = geom.tfu[:th]
    av = geom.av
    Qh = np.ascontiguousarray(Q[:, :th])
    # Row blocks small enough that BLAS runs them on the calling thread: its thread pool
    # would spin between calls and slow the FFTs around them.
    step_rows = max(1, 8192 // th)
    blocks = [Qh[i : i + step_rows] for i in range(0, Qh.shape[0], step_rows)]
    cu = np.empty((th, 3), dtype=np.complex64)
    rv = np.empty((3, len(av)), dtype=np.complex64)
    reach = 0.75 * math.hypot(geom.w / len(geom.cols), geom.h / len(geom.rows)) + 1.0
    n = math.inf
    for _ in range(12):
        eu = cw * np.exp((1j * d[0]) * tfu)
        ev = np.exp((1j * d[1]) * geom.tfv)
        cu[:, 0] = eu
        cu[:, 1] = au * eu
        cu[:, 2] = au * cu[:, 1]
        rv[0] = ev
        rv[1] = av * ev
        rv[2] = av * rv[1]
        Y = np.concatenate([blk @ cu for blk in blocks])
        Z = (rv @ Y).real.astype(np.float64)
        g = np.array([Z[0, 1], Z[1, 0]])
        H = np.array([[Z[0, 2], Z[1, 1]], [Z[1, 1], Z[2, 0]]])
        det = H[0, 0] * H[1, 1] - H[0, 1] ** 2
        if not (H[0, 0] < 0 and det > 0):
            return d, H, False
        step = -np.array([H[1, 1] * g[0] - H[0, 1] * g[1], H[0, 0] * g[1] - H[0, 1] * g[0]]) / det
        # Bound the step to stay on the peak's concave cap; the next iteration decides.
        n = float(np.max(np.abs(step)))
        if n > 0.5:
            step *= 0.5 / n
        d = d + step
        if math.hypot(d[0] - d0[0], d[1] - d0[1]) > reach:
            return d, H, False
        if n < 2e-4:
            return d, H, True
    return d, H, bool(n < 1e-3)


def _sandwich(Q: CArray, geom: _Geometry, d: Array, H: Array) -> Array:
    """Sandwich covariance ``H^-1 B H^-1`` of the shift from the residual phases.

    With residual phases ``r_f = arg P(f) + 2 pi f.d`` the estimate solves
    ``sum_f W(f) sin(r_f) 2 pi f = 0``; ``B`` is the covariance of that sum, estimated from
    the residuals themselves (each Hermitian pair is one independent frequency, and the
    window's spectral leakage correlates neighbours: ``_window_inflation``). Summed over
    the half-plane ``fu >= 0``, whose columns ``fu > 0`` stand for their mirrors too.
    """
    mw = len(geom.cols)
    th = mw - mw // 2
    tfu = geom.tfu[:th]
    eu = np.exp((1j * d[0]) * tfu).astype(np.complex64)
    ev = np.exp((1j * d[1]) * geom.tfv).astype(np.complex64)
    s = (Q[:, :th] * np.outer(ev, eu)).imag  # W sin r
    s2 = s * s
    s2[:, 1:] *= 2.0
    col = s2.sum(axis=0)
    buu = float(col @ tfu**2)
    bvv = float(s2.sum(axis=1) @ geom.tfv**2)
    buv = float((s2 * geom.tfu32[:th]).sum(axis=1) @ geom.tfv)
    # The full band counts each independent frequency twice (Hermitian pairs).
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

    a = _check_frame(frame_a)
    b = _check_frame(frame_b)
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
