"""Compiled inner loops of the shift tracker (:mod:`visiodometry.vision.shifts`).

Each kernel fuses what would otherwise be a chain of whole-array numpy operations on the
frequency band (each a pass over memory with its own temporary): windowing, unpacking
OpenCV's packed real spectrum, whitening, the information image's moments, the cross-power
spectrum and Newton's sums. The transforms themselves stay in OpenCV. Compiled once per
machine with explicit signatures, so importing this module loads them and no call ever
compiles. The machine code is cached in the user's cache folder
(``$XDG_CACHE_HOME/visiodometry/numba``, by default ``~/.cache/visiodometry/numba``), not next
to this file, which in an editable install is inside the source checkout; ``NUMBA_CACHE_DIR``,
when set, takes precedence as numba documents, and where neither is writable numba falls back
to its own default.

Long sums accumulate in float64 (short ones, over a row or three taps, in float32); array
elements stay float32 / complex64 as in the transforms.
"""

from __future__ import annotations

import math
import os
from typing import Any

import numba as nb
import numpy as np


def _user_cache_dir() -> str:
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "visiodometry", "numba")


# numba picks a function's cache folder when it is decorated: set ours for this module's
# kernels only, and give numba's setting back at the end of the module.
# (numba's config attributes are set at run time: getattr/setattr keep the type checker quiet)
_CACHE_DIR_BEFORE = getattr(nb.config, "CACHE_DIR", "")
if not _CACHE_DIR_BEFORE:
    setattr(nb.config, "CACHE_DIR", _user_cache_dir())  # noqa: B010

# Reassociation lets LLVM vectorise the reductions; no "nnan"/"ninf": inputs are checked
# finite, but these flags must never turn a NaN test into a no-op.
_FAST = {"nsz", "arcp", "contract", "reassoc"}


def _jit(signatures: Any) -> Any:
    """Compiled ahead of the first call for exactly ``signatures``, cached on disk, and
    free of the interpreter lock while they run."""
    return nb.njit(
        signatures, cache=True, nogil=True, error_model="numpy", boundscheck=False, fastmath=_FAST
    )


_f32_2d = nb.float32[:, ::1]
_c64_2d = nb.complex64[:, ::1]
_f32_1d = nb.float32[::1]
_f64_1d = nb.float64[::1]
_i_1d = nb.intp[::1]


def _frame_types() -> list[Any]:
    """The frame types the tracker passes on (read-only arrays too: a frame may be a view
    of a read-only buffer)."""
    return [
        nb.void(nb.types.Array(t, 2, "C", readonly=True), nb.float64, _f32_2d)
        for t in (nb.uint8, nb.uint16, nb.int16, nb.float32, nb.float64)
    ]


@_jit(_frame_types())
def centred(img, mean, out):  # type: ignore[no-untyped-def]
    """``out = img - mean`` as float32, in one pass (the difference taken in float64, so a
    large offset costs no precision)."""
    for y in range(img.shape[0]):
        for x in range(img.shape[1]):
            out[y, x] = np.float32(np.float64(img[y, x]) - mean)


@_jit(nb.void(_f32_2d, _i_1d, nb.intp, _c64_2d, nb.float32[:, :, ::1]))
def info_gradient(Xh, mirror, mw, grad, XG):  # type: ignore[no-untyped-def]
    """The whitened gradient spectrum ``X grad`` on the central ``XG.shape[:2]``
    frequencies of the band (FFT order, real and imaginary parts last), from the
    half-plane ``Xh``: ``X(f) = conj X(-f)`` for ``fu < 0``. ``mirror[j]`` is the band row
    of ``-fv`` (-1 if it is not in the band); ``mw`` the band's width; ``grad`` the
    gradient operator on the same central frequencies."""
    mh = Xh.shape[0]
    th = Xh.shape[1] // 2
    ih, iw = XG.shape[0], XG.shape[1]
    ith, itw = ih - ih // 2, iw - iw // 2
    for y in range(ih):
        j = y if y < ith else y + (mh - ih)
        jm = mirror[j]
        for x in range(iw):
            if x < itw:
                re = Xh[j, 2 * x]
                im = Xh[j, 2 * x + 1]
            else:
                c = mw - (x + (mw - iw))  # column of +fu in the half-plane
                if jm >= 0 and c < th:
                    re = Xh[jm, 2 * c]
                    im = -Xh[jm, 2 * c + 1]
                else:
                    re = np.float32(0.0)
                    im = np.float32(0.0)
            g = grad[y, x]
            XG[y, x, 0] = re * g.real - im * g.imag
            XG[y, x, 1] = re * g.imag + im * g.real


@_jit(nb.float64[::1](nb.float32[:, :, ::1]))
def info_moments(G):  # type: ignore[no-untyped-def]
    """Sums over the information grid of ``I = (gu^2, gu gv, gv^2)``, of ``I`` times the
    column index and of ``I`` times the row index (9 numbers, in that order). ``G`` is the
    inverse transform of the whitened gradient, ``gu + i gv``."""
    out = np.zeros(9)
    for y in range(G.shape[0]):
        ruu = np.float32(0.0)
        ruv = np.float32(0.0)
        rvv = np.float32(0.0)
        cuu = np.float32(0.0)
        cuv = np.float32(0.0)
        cvv = np.float32(0.0)
        for x in range(G.shape[1]):
            gu = G[y, x, 0]
            gv = G[y, x, 1]
            a, b, c = gu * gu, gu * gv, gv * gv
            fx = np.float32(x)
            ruu += a
            ruv += b
            rvv += c
            cuu += a * fx
            cuv += b * fx
            cvv += c * fx
        out[0] += ruu
        out[1] += ruv
        out[2] += rvv
        out[3] += cuu
        out[4] += cuv
        out[5] += cvv
        out[6] += np.float64(ruu) * y
        out[7] += np.float64(ruv) * y
        out[8] += np.float64(rvv) * y
    return out


@_jit(nb.void(_f32_2d, _f32_2d, nb.float32[:, :, ::1]))
def cross_power(Xa, Xb, Q):  # type: ignore[no-untyped-def]
    """``Q = Xb conj(Xa)`` on the half-plane, real and imaginary parts last."""
    for j in range(Xa.shape[0]):
        for c in range(Xa.shape[1] // 2):
            ar, ai = Xa[j, 2 * c], Xa[j, 2 * c + 1]
            br, bi = Xb[j, 2 * c], Xb[j, 2 * c + 1]
            Q[j, c, 0] = br * ar + bi * ai
            Q[j, c, 1] = bi * ar - br * ai


@_jit(nb.void(nb.float32[:, :, ::1], _f32_2d))
def pack_ccs(Q, out):  # type: ignore[no-untyped-def]
    """The Hermitian band spectrum whose half-plane is ``Q`` in cv2's packed (CCS) layout,
    for even band sizes whose Nyquist row and column are zero (the weighting's)."""
    mh, mw = out.shape
    th = Q.shape[1]  # mw // 2 for even mw
    for j in range(mh):
        for c in range(1, min(mw // 2, th)):
            out[j, 2 * c - 1] = Q[j, c, 0]
            out[j, 2 * c] = Q[j, c, 1]
        out[j, mw - 1] = 0.0
    out[0, 0] = Q[0, 0, 0]
    for k in range(1, mh // 2):
        out[2 * k - 1, 0] = Q[k, 0, 0]
        out[2 * k, 0] = Q[k, 0, 1]
    out[mh - 1, 0] = Q[mh // 2, 0, 0]


@_jit(nb.void(nb.float32[:, :, ::1], _i_1d, nb.float32[:, :, ::1]))
def hermitian_band(Q, mirror, out):  # type: ignore[no-untyped-def]
    """The whole band (FFT order) of the Hermitian spectrum whose half-plane is ``Q``
    (``mirror`` as for :func:`info_gradient`); for band sizes :func:`pack_ccs` cannot
    take."""
    mh, mw = out.shape[0], out.shape[1]
    th = Q.shape[1]
    for j in range(mh):
        jm = mirror[j]
        for c in range(mw):
            if c < th:
                out[j, c, 0] = Q[j, c, 0]
                out[j, c, 1] = Q[j, c, 1]
            elif jm >= 0 and mw - c < th:
                out[j, c, 0] = Q[jm, mw - c, 0]
                out[j, c, 1] = -Q[jm, mw - c, 1]
            else:
                out[j, c, 0] = 0.0
                out[j, c, 1] = 0.0


@nb.njit(inline="always")
def _phases(d, f, weight):  # type: ignore[no-untyped-def]
    """``weight exp(i d f)`` as its real and imaginary parts."""
    re = np.empty(f.shape[0])
    im = np.empty(f.shape[0])
    for k in range(f.shape[0]):
        re[k] = math.cos(d * f[k]) * weight[k]
        im[k] = math.sin(d * f[k]) * weight[k]
    return re, im


@_jit(nb.float64[::1](nb.float32[:, :, ::1], _f64_1d, _f64_1d, _f64_1d, nb.float64, nb.float64))
def newton_sums(Q, tfu, tfv, mirror, du, dv):  # type: ignore[no-untyped-def]
    """Value, gradient and Hessian of ``S(d) = Re sum_f Q(f) exp(2 pi i f.d)`` over the
    half-plane ``fu >= 0`` (the first ``len(tfu)`` columns of ``Q``; each column but
    ``fu = 0`` stands for its Hermitian mirror too, ``mirror``): ``(S, S_u, S_v, S_uu,
    S_uv, S_vv)``.

    The phase is separable: per row, sums of ``Q exp(2 pi i fu du)`` against
    ``(1, 2 pi fu, (2 pi fu)^2)``, then those against ``(1, 2 pi fv, (2 pi fv)^2)`` times
    ``exp(2 pi i fv dv)``.
    """
    th = tfu.shape[0]
    er, ei = _phases(du, tfu, mirror)
    out = np.zeros(6)
    for j in range(Q.shape[0]):
        a0r = 0.0
        a0i = 0.0
        a1r = 0.0
        a1i = 0.0
        a2r = 0.0
        a2i = 0.0
        for k in range(th):
            qr = np.float64(Q[j, k, 0])
            qi = np.float64(Q[j, k, 1])
            tr = qr * er[k] - qi * ei[k]
            ti = qr * ei[k] + qi * er[k]
            f = tfu[k]
            a0r += tr
            a0i += ti
            a1r += tr * f
            a1i += ti * f
            a2r += tr * f * f
            a2i += ti * f * f
        fv = tfv[j]
        cr = math.cos(dv * fv)
        ci = math.sin(dv * fv)
        # (cr + i ci)(a_r + i a_i): real and imaginary parts
        r0, i0 = cr * a0r - ci * a0i, cr * a0i + ci * a0r
        r1, i1 = cr * a1r - ci * a1i, cr * a1i + ci * a1r
        r2 = cr * a2r - ci * a2i
        out[0] += r0
        out[1] -= i1
        out[2] -= i0 * fv
        out[3] -= r2
        out[4] -= r1 * fv
        out[5] -= r0 * fv * fv
    return out


@_jit(nb.float64[::1](nb.float32[:, :, ::1], _f64_1d, _f64_1d, _f64_1d, nb.float64, nb.float64))
def sandwich_sums(Q, tfu, tfv, mirror, du, dv):  # type: ignore[no-untyped-def]
    """``(B_uu, B_uv, B_vv)``: ``B_xy = sum mirror (2 pi fx)(2 pi fy) s^2`` over the
    half-plane, with the residual ``s = Im Q exp(2 pi i f.d)`` (see
    ``shifts._refine._sandwich``)."""
    th = tfu.shape[0]
    er, ei = _phases(du, tfu, np.ones(th))
    out = np.zeros(3)
    for j in range(Q.shape[0]):
        fv = tfv[j]
        cr = math.cos(dv * fv)
        ci = math.sin(dv * fv)
        b0 = 0.0
        b1 = 0.0
        b2 = 0.0
        for k in range(th):
            qr = np.float64(Q[j, k, 0])
            qi = np.float64(Q[j, k, 1])
            pr = er[k] * cr - ei[k] * ci
            pi = er[k] * ci + ei[k] * cr
            s = qr * pi + qi * pr
            s2 = mirror[k] * s * s
            f = tfu[k]
            b0 += s2 * f * f
            b1 += s2 * f
            b2 += s2
        out[0] += b0
        out[1] += b1 * fv
        out[2] += b2 * fv * fv
    return out


@nb.njit(inline="always")
def _ccs_at(ccs, kv, ku):  # type: ignore[no-untyped-def]
    """``F(kv, ku)`` (any integers, taken modulo the size) from cv2's packed (CCS) real
    spectrum of an image of even height and width, as ``(Re, Im)``."""
    h, w = ccs.shape
    kv %= h
    ku %= w
    sign = 1.0
    if ku > w // 2:  # F(v, u) = conj F(-v, -u)
        kv = (h - kv) % h
        ku = w - ku
        sign = -1.0
    if ku == 0 or ku == w // 2:
        col = 0 if ku == 0 else w - 1
        if kv == 0:
            return np.float64(ccs[0, col]), 0.0
        if kv == h // 2:
            return np.float64(ccs[h - 1, col]), 0.0
        if kv < h // 2:
            return np.float64(ccs[2 * kv - 1, col]), sign * ccs[2 * kv, col]
        a = h - kv
        return np.float64(ccs[2 * a - 1, col]), -sign * ccs[2 * a, col]
    return np.float64(ccs[kv, 2 * ku - 1]), sign * ccs[kv, 2 * ku]


@_jit(nb.void(_f32_2d, nb.intp, nb.intp, _f32_2d, _f32_2d))
def band_from_ccs(ccs, v0, u0, Ur, Ui):  # type: ignore[no-untyped-def]
    """``Ur + i Ui = F(v0 + r, u0 + c)``: the unwindowed spectrum around the band, in
    frequency order, from cv2's packed (CCS) real spectrum of an image of even size;
    ``F(0, 0)`` (the mean) set to zero."""
    h, w = ccs.shape
    rows, cols = Ur.shape
    for r in range(rows):
        kv = v0 + r
        hr = kv % h
        hm = (-kv) % h
        for c in range(cols):
            ku = u0 + c
            if 0 < ku < w // 2:
                Ur[r, c] = ccs[hr, 2 * ku - 1]
                Ui[r, c] = ccs[hr, 2 * ku]
            elif 0 < -ku < w // 2:  # F(v, u) = conj F(-v, -u)
                Ur[r, c] = ccs[hm, -2 * ku - 1]
                Ui[r, c] = -ccs[hm, -2 * ku]
            elif kv == 0 and ku == 0:
                Ur[r, c] = 0.0
                Ui[r, c] = 0.0
            else:
                re, im = _ccs_at(ccs, kv, ku)
                Ur[r, c] = re
                Ui[r, c] = im


@_jit(nb.void(_c64_2d, nb.intp, nb.intp, _f32_2d, _f32_2d))
def band_from_complex(F, v0, u0, Ur, Ui):  # type: ignore[no-untyped-def]
    """:func:`band_from_ccs` from a full complex spectrum (odd frame sizes)."""
    h, w = F.shape
    for r in range(Ur.shape[0]):
        for c in range(Ur.shape[1]):
            kv, ku = v0 + r, u0 + c
            z = F[kv % h, ku % w]
            zero = kv == 0 and ku == 0
            Ur[r, c] = 0.0 if zero else z.real
            Ui[r, c] = 0.0 if zero else z.imag


@_jit(nb.float64(_f32_2d, _f32_2d, _f32_2d, _f32_2d, _f32_2d, _f32_2d, _f32_2d, _f32_2d))
def window_whiten(Ur, Ui, taps_v, taps_u, sqrt_weight, tr, ti, Xh):  # type: ignore[no-untyped-def]
    """Window and whiten a frame in the frequency domain: ``Xh`` (the band's half-plane
    ``fu >= 0``, ``(Re, Im)`` pairs) is ``sqrt(W) S / |S|`` with ``S`` the spectrum of the
    frame times the window ``v(y) u(x)``; returns the band's spectral energy of ``S``, each
    Hermitian pair counted twice.

    The window is a cosine series per axis, ``u(x) = sum_m a_|m| exp(2 pi i m (x - c) / n)``
    (Hann: ``a_0 = 1/2``, ``a_1 = 1/4``), so ``S(k) = sum_m t[m] F(k - m)`` per axis with
    the taps ``t[m] = a_|m| exp(-2 pi i m c / n)`` (``taps_*``: real and imaginary rows,
    index ``m + M``). ``Ur + i Ui`` is :func:`band_from_ccs`'s unwindowed spectrum, rows
    from ``-(mh // 2) - M``, columns from ``-M``; ``tr``, ``ti`` scratch of its rows by
    ``th``.
    """
    mh = Xh.shape[0]
    th = Xh.shape[1] // 2
    M = taps_u.shape[1] // 2
    rows = Ur.shape[0]
    # along u
    if M == 1:  # Hann: three taps, written out so that the loop over c vectorises
        a0, b0 = taps_u[0, 0], taps_u[1, 0]  # m = -1: U column c + 2
        a1, b1 = taps_u[0, 1], taps_u[1, 1]
        a2, b2 = taps_u[0, 2], taps_u[1, 2]  # m = +1: U column c
        for r in range(rows):
            for c in range(th):
                x0, y0 = Ur[r, c + 2], Ui[r, c + 2]
                x1, y1 = Ur[r, c + 1], Ui[r, c + 1]
                x2, y2 = Ur[r, c], Ui[r, c]
                tr[r, c] = a0 * x0 - b0 * y0 + a1 * x1 - b1 * y1 + a2 * x2 - b2 * y2
                ti[r, c] = a0 * y0 + b0 * x0 + a1 * y1 + b1 * x1 + a2 * y2 + b2 * x2
    else:
        for r in range(rows):
            for c in range(th):
                xr = np.float32(0.0)
                xi = np.float32(0.0)
                for k in range(2 * M + 1):
                    a, b = taps_u[0, k], taps_u[1, k]
                    x, y = Ur[r, c + 2 * M - k], Ui[r, c + 2 * M - k]
                    xr += a * x - b * y
                    xi += a * y + b * x
                tr[r, c] = xr
                ti[r, c] = xi
    energy = 0.0
    half = mh // 2
    sr = np.empty(th, np.float32)
    si = np.empty(th, np.float32)
    for j in range(mh):
        kv = j if j < mh - half else j - mh
        r0 = kv + half + M
        if M == 1:
            a0, b0 = taps_v[0, 0], taps_v[1, 0]  # m = -1: row r0 + 1
            a1, b1 = taps_v[0, 1], taps_v[1, 1]
            a2, b2 = taps_v[0, 2], taps_v[1, 2]
            for c in range(th):
                x0, y0 = tr[r0 + 1, c], ti[r0 + 1, c]
                x1, y1 = tr[r0, c], ti[r0, c]
                x2, y2 = tr[r0 - 1, c], ti[r0 - 1, c]
                sr[c] = a0 * x0 - b0 * y0 + a1 * x1 - b1 * y1 + a2 * x2 - b2 * y2
                si[c] = a0 * y0 + b0 * x0 + a1 * y1 + b1 * x1 + a2 * y2 + b2 * x2
        else:
            for c in range(th):
                xr = np.float32(0.0)
                xi = np.float32(0.0)
                for k in range(2 * M + 1):
                    a, b = taps_v[0, k], taps_v[1, k]
                    x, y = tr[r0 - (k - M), c], ti[r0 - (k - M), c]
                    xr += a * x - b * y
                    xi += a * y + b * x
                sr[c] = xr
                si[c] = xi
        row = 0.0
        for c in range(th):
            re = np.float64(sr[c])
            im = np.float64(si[c])
            p = re * re + im * im
            row += p
            s = sqrt_weight[j, c] / max(math.sqrt(p), 1e-30)
            Xh[j, 2 * c] = re * s
            Xh[j, 2 * c + 1] = im * s
        re0 = np.float64(sr[0])
        im0 = np.float64(si[0])
        energy += 2.0 * row - (re0 * re0 + im0 * im0)
    return energy


setattr(nb.config, "CACHE_DIR", _CACHE_DIR_BEFORE)  # noqa: B010
