"""Per frame-size constants: the kept frequency band, weighting, windows and search set."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from visiodometry.vision.shifts._windows import (
    _series,
    _Window,
    _window,
    _window_curvature,
    _window_inflation,
)

Array = npt.NDArray[np.float64]
CArray = npt.NDArray[np.complex64]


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
