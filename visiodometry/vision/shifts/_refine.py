"""Newton's method on the band-limited correlation, the sandwich covariance, the window's pull."""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from visiodometry.vision.shifts._geometry import _Geometry

Array = npt.NDArray[np.float64]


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
