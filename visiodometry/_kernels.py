"""Compiled inner loops of the shift tracker (:mod:`visiodometry.shifts`).

Each kernel fuses what would otherwise be a chain of whole-array numpy operations on the
frequency band (each a pass over memory with its own temporary): windowing, unpacking
OpenCV's packed real spectrum, whitening, the information image's moments, the cross-power
spectrum and Newton's sums. The transforms themselves stay in OpenCV. Compiled once per
machine (numba caches the machine code next to this file) with explicit signatures, so
importing this module loads them and no call ever compiles.

Sums accumulate in float64; array elements stay float32 / complex64 as in the transforms.
"""

from __future__ import annotations

import math
from typing import Any

import numba as nb
import numpy as np

# Reassociation lets LLVM vectorise the reductions; no "nnan"/"ninf": inputs are checked
# finite, but these flags must never turn a NaN test into a no-op.
_FAST = {"nsz", "arcp", "contract", "reassoc"}


def _jit(signatures: Any) -> Any:
    """Compiled ahead of the first call for exactly ``signatures``, cached on disk, and
    free of the interpreter lock (two cameras' trackers may run in two threads)."""
    return nb.njit(
        signatures, cache=True, nogil=True, error_model="numpy", boundscheck=False, fastmath=_FAST
    )


_f32_2d = nb.float32[:, ::1]
_c64_2d = nb.complex64[:, ::1]
_f32_1d = nb.float32[::1]
_f64_1d = nb.float64[::1]
_i_1d = nb.intp[::1]


@_jit(
    [
        nb.void(nb.uint8[:, ::1], nb.float64, _f32_1d, _f32_1d, _f32_2d),
        nb.void(nb.uint16[:, ::1], nb.float64, _f32_1d, _f32_1d, _f32_2d),
        nb.void(nb.int16[:, ::1], nb.float64, _f32_1d, _f32_1d, _f32_2d),
        nb.void(nb.float32[:, ::1], nb.float64, _f32_1d, _f32_1d, _f32_2d),
        nb.void(nb.float64[:, ::1], nb.float64, _f32_1d, _f32_1d, _f32_2d),
    ]
)
def windowed(img, mean, v, u, out):  # type: ignore[no-untyped-def]
    """``out = (img - mean) * v[:, None] * u[None, :]`` in one pass."""
    m = np.float32(mean)
    for y in range(img.shape[0]):
        vy = v[y]
        if vy == 0.0:
            for x in range(img.shape[1]):
                out[y, x] = 0.0
            continue
        for x in range(img.shape[1]):
            out[y, x] = (np.float32(img[y, x]) - m) * (vy * u[x])


@_jit(nb.float64(_f32_2d, _i_1d, _i_1d, _i_1d, _f32_1d, _f32_2d, _f32_2d))
def whiten_ccs(ccs, rows, col0_re, col0_im, col0_sign, sqrt_weight, Xh):  # type: ignore[no-untyped-def]
    """The whitened spectrum ``sqrt(W) F / |F|`` on the band's half-plane ``fu >= 0``
    (``Xh``: rows of the band, ``(Re, Im)`` of its first ``th`` columns interleaved),
    unpacked from cv2's packed (CCS) real spectrum; returns the band's spectral energy,
    each Hermitian pair counted twice.

    Column ``u`` in ``1 .. th - 1`` of band row ``j`` is the CCS pair ``(2u - 1, 2u)`` of
    frame row ``rows[j]``; column 0 is packed down CCS column 0 (``col0_*``, see
    ``shifts._ccs_column0``).
    """
    mh = Xh.shape[0]
    th = Xh.shape[1] // 2
    energy = 0.0
    for j in range(mh):
        r = rows[j]
        re = np.float64(ccs[col0_re[j], 0])
        im = np.float64(col0_sign[j] * ccs[col0_im[j], 0])
        p = re * re + im * im
        row = 0.5 * p
        s = sqrt_weight[j, 0] / max(math.sqrt(p), 1e-30)
        Xh[j, 0] = re * s
        Xh[j, 1] = im * s
        for c in range(1, th):
            re = np.float64(ccs[r, 2 * c - 1])
            im = np.float64(ccs[r, 2 * c])
            p = re * re + im * im
            row += p
            s = sqrt_weight[j, c] / max(math.sqrt(p), 1e-30)
            Xh[j, 2 * c] = re * s
            Xh[j, 2 * c + 1] = im * s
        energy += 2.0 * row
    return energy


@_jit(nb.float64(_c64_2d, _f32_2d, _f32_2d))
def whiten_band(F, sqrt_weight, Xh):  # type: ignore[no-untyped-def]
    """:func:`whiten_ccs` for a band spectrum ``F`` already unpacked (FFT order)."""
    mh = Xh.shape[0]
    th = Xh.shape[1] // 2
    energy = 0.0
    for j in range(mh):
        row = 0.0
        for c in range(th):
            re = np.float64(F[j, c].real)
            im = np.float64(F[j, c].imag)
            p = re * re + im * im
            row += p if c else 0.5 * p
            s = sqrt_weight[j, c] / max(math.sqrt(p), 1e-30)
            Xh[j, 2 * c] = re * s
            Xh[j, 2 * c + 1] = im * s
        energy += 2.0 * row
    return energy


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
    er = np.empty(th)
    ei = np.empty(th)
    for k in range(th):
        er[k] = math.cos(du * tfu[k]) * mirror[k]
        ei[k] = math.sin(du * tfu[k]) * mirror[k]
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
    half-plane, with the residual ``s = Im Q exp(2 pi i f.d)`` (see ``shifts._sandwich``)."""
    th = tfu.shape[0]
    er = np.empty(th)
    ei = np.empty(th)
    for k in range(th):
        er[k] = math.cos(du * tfu[k])
        ei[k] = math.sin(du * tfu[k])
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
