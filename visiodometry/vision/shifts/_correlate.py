"""Phase correlation of two frames' spectra: the peak, its quality, the refined shift."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from visiodometry.vision.shifts import _spectra
from visiodometry.vision.shifts._geometry import _aligned_pair, _candidates, _Geometry
from visiodometry.vision.shifts._refine import _newton, _sandwich, _unshrink
from visiodometry.vision.shifts._result import ShiftEstimate, _invalid
from visiodometry.vision.shifts._spectra import _Frame, _info_point, _Spectrum

Array = npt.NDArray[np.float64]


@dataclass(frozen=True)
class _PairOptions:
    """What :func:`_estimate` needs of a tracker's options (see :class:`ShiftTracker`).

    Attributes
    ----------
    max_shift_px : float or None
        Bound on the shift magnitude, px; ``None``: a quarter of the smaller frame side.
    search_radius_px : float
        Search radius around a predicted shift, px.
    min_quality : float
        Smallest accepted peak-to-sidelobe ratio.
    max_std_px : float
        Largest accepted standard deviation of a valid shift, px.
    realign_px : float
        Largest accepted difference between the aligned windows' offset and the shift, px.
    """

    max_shift_px: float | None
    search_radius_px: float
    min_quality: float
    max_std_px: float
    realign_px: float


def _estimate(
    a: _Spectrum,
    b: _Spectrum,
    geom: _Geometry,
    opts: _PairOptions,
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


def _estimate_aligned(
    a: _Frame,
    b: _Frame,
    geom: _Geometry,
    opts: _PairOptions,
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
        sa = _spectra._spectrum(a, geom, wa)
        sb = _spectra._spectrum(b, geom, wb)
        est = _estimate(sa, sb, geom, opts, pred, aligned=True)
        d = est.shift_px
        if not np.all(np.isfinite(d)):
            return est
        if max(abs(d[0] - p[0]), abs(d[1] - p[1])) <= opts.realign_px:
            return est
        p = (round(float(d[0])), round(float(d[1])))
    return est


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
