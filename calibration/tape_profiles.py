"""Graduation profiles of the tape detection: the model of a dark line across the tape seen
through the optics' blur, the profiles sampled along the edge, and their joint fit (a batch of
small damped Gauss-Newton problems) that places each graduation to a fraction of a pixel; the
detection itself is :mod:`visiodometry.calibration.tape_detect`."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

Array = npt.NDArray[np.float64]


@dataclass(frozen=True)
class _Edge:
    """A straight edge: point ``p0``, unit direction ``e``, unit normal ``n`` into the tape,
    and the extent ``s_range`` of the edge inside the image along ``e``."""

    p0: Array
    e: Array
    n: Array
    s_range: tuple[float, float]


def _erf(x: Array) -> Array:
    """Error function (Abramowitz and Stegun 7.1.26, absolute error below 1.5e-7)."""
    a = np.abs(x)
    t = 1.0 / (1.0 + 0.3275911 * a)
    poly = t * (
        0.254829592 + t * (-0.284496736 + t * (1.421413741 + t * (-1.453152027 + t * 1.061405429)))
    )
    return np.asarray(np.sign(x) * (1.0 - poly * np.exp(-a * a)), dtype=float)


def _psi(z: Array, sigma: Array | float) -> Array:
    """Antiderivative of the Gaussian CDF ``Phi(z / sigma)``."""
    u = z / sigma
    cdf = 0.5 * (1.0 + _erf(u / math.sqrt(2.0)))
    pdf = np.exp(-0.5 * u * u) / math.sqrt(2.0 * math.pi)
    return np.asarray(sigma * (u * cdf + pdf), dtype=float)


def _line_profile(x: Array, x0: Array, width: Array | float, sigma: Array | float) -> Array:
    """A line of ``width`` blurred by ``sigma``, integrated over the unit pixel at ``x``."""
    d = x - x0
    h = 0.5 * width
    return np.asarray(
        _psi(d + 0.5 + h, sigma)
        - _psi(d - 0.5 + h, sigma)
        - _psi(d + 0.5 - h, sigma)
        + _psi(d - 0.5 - h, sigma),
        dtype=float,
    )


@dataclass(frozen=True)
class _Profiles:
    """The raw pixels across each of ``m`` graduations, padded to a common number of rows.

    Line ``i`` crosses the image rows along its row axis ``ay[i]`` (``0``: u, ``1``: v),
    centred on ``y_mid[i]`` (px); per row, 9 pixels along the sampled axis ``ax[i]``.
    ``X`` (the sampled coordinate, px), ``Yc`` (the centred row coordinate, px), ``vals``
    (the pixel values) and ``weight`` (1 on real pixels, 0 on the padding, where ``vals`` is
    0) are ``(m, N)``, ``N`` = 9 per row of the line with the most rows; ``y_mid``,
    ``span`` (px from the first row to the last), ``ax`` and ``ay`` are ``(m,)``.
    """

    X: Array
    Yc: Array
    vals: Array
    weight: Array
    y_mid: Array
    span: Array
    ax: npt.NDArray[np.intp]
    ay: npt.NDArray[np.intp]


def _profiles(
    g: Array, edge: _Edge, s_mark: Array, slope: Array, t: Array
) -> tuple[_Profiles, npt.NDArray[np.bool_]]:
    """Pixels of the image rows (or columns, whichever cross it more squarely) that cross
    each graduation ``p0 + (s_mark + slope t) e + t n`` over the depths ``t``, and which
    graduations have them (at least 3 rows, all inside the image)."""
    D = slope[:, None] * edge.e[None] + edge.n[None]  # (m, 2) along each line
    rows_cross = np.abs(D[:, 1]) >= np.abs(D[:, 0])  # the line runs along v: rows cross it
    ax = np.where(rows_cross, 0, 1)
    ay = 1 - ax
    lines = np.arange(len(s_mark))
    P0 = edge.p0[None] + s_mark[:, None] * edge.e[None]
    ends = np.stack([(P0 + t[0] * D)[lines, ay], (P0 + t[-1] * D)[lines, ay]])
    first = np.ceil(ends.min(axis=0))
    count = np.floor(ends.max(axis=0)) - first + 1
    p0_y, d_x, d_y = P0[lines, ay], D[lines, ax], D[lines, ay]
    n_rows = int(max(count.max(initial=1), 1))
    # padding repeats the last row: it stays inside the image wherever the real rows are
    rows = first[:, None] + np.minimum(np.arange(n_rows)[None], np.maximum(count, 1)[:, None] - 1)
    xc = P0[lines, ax][:, None] + (rows - p0_y[:, None]) / d_y[:, None] * d_x[:, None]
    X = np.rint(xc)[:, :, None] + np.arange(-4, 5)[None, None, :]  # (m, rows, 9)
    extent = np.array([g.shape[1], g.shape[0]])  # image size along u and along v
    size_x, size_y = extent[ax], extent[ay]
    ok = (
        (count >= 3)
        & (X.min(axis=(1, 2)) >= 0)
        & (X.max(axis=(1, 2)) <= size_x - 1)
        & (rows.min(axis=1) >= 0)
        & (rows.max(axis=1) <= size_y - 1)
    )
    # the lines that have their rows: drop the rest before indexing the image
    X, rows, count, first = X[ok], rows[ok], count[ok], first[ok]
    ax, ay, rc = ax[ok], ay[ok], rows_cross[ok]
    real = np.arange(rows.shape[1])[None] < count[:, None]  # (m, rows)
    # the line as x = alpha + beta (y - y_mid): well conditioned; the mean of the rows
    # (whole numbers, summed exactly) as numpy takes it
    y_mid = (count * first + 0.5 * count * (count - 1)) / count
    Y = np.broadcast_to(rows[:, :, None], X.shape)
    Xi, Yi = X.astype(int), Y.astype(int)
    rc3 = rc[:, None, None]
    vals = g[np.where(rc3, Yi, Xi), np.where(rc3, Xi, Yi)]
    weight = np.broadcast_to(real[:, :, None], X.shape).astype(float)
    m = len(count)
    return (
        _Profiles(
            X.reshape(m, -1),
            (Y - y_mid[:, None, None]).reshape(m, -1),
            (vals * weight).reshape(m, -1),
            weight.reshape(m, -1),
            y_mid,
            count - 1,
            ax,
            ay,
        ),
        ok,
    )


def _solve_small(M: Array, b: Array) -> tuple[Array, npt.NDArray[np.bool_]]:
    """Solutions of the small systems ``M[i] x = b[i]``, and which systems are singular
    (their solution is left at zero)."""
    try:
        x = np.asarray(np.linalg.solve(M, b[..., None])[..., 0], dtype=float)
        return x, np.zeros(len(M), dtype=bool)
    except np.linalg.LinAlgError:
        x, singular = np.zeros_like(b), np.zeros(len(M), dtype=bool)
        for i in range(len(M)):  # only when one of them is singular: find which
            try:
                x[i] = np.linalg.solve(M[i], b[i])
            except np.linalg.LinAlgError:
                singular[i] = True
        return x, singular


def _levenberg_marquardt_batch(
    residual: Callable[[npt.NDArray[np.intp], Array], Array],
    theta: Array,
    steps: Array,
    *,
    tol: Callable[[npt.NDArray[np.intp], Array], npt.NDArray[np.bool_]],
) -> Array:
    """Independent small least-squares problems, one per row of ``theta`` ``(m, p)``, solved
    side by side (Levenberg-Marquardt with a forward-difference Jacobian).

    Each problem has its own damping, accepts or rejects its own steps and stops on its
    own: when a step of its found no lower cost, or when ``tol(idx, delta)`` says its last
    step ``delta`` was small. ``residual(idx, params)`` takes the problems ``idx`` ``(b,)``
    and parameter vectors ``params`` ``(b, k, p)`` (``k`` per problem, the Jacobian's steps
    evaluated at once) and returns the residuals ``(b, k, N)``.
    """
    theta = np.array(theta, dtype=float)
    m, p = theta.shape
    r = residual(np.arange(m), theta[:, None])[:, 0]
    cost = np.einsum("in,in->i", r, r)
    lam = np.full(m, 1e-3)
    D = np.diag(steps)
    diag = np.arange(p)
    live = np.arange(m)
    for _ in range(25):
        if not len(live):
            break
        J = (residual(live, theta[live, None] + D[None]) - r[live, None]) / steps[None, :, None]
        H = J @ J.transpose(0, 2, 1)  # (b, p, p): J^T J of each problem
        grad = -(J @ r[live, :, None])[..., 0]
        delta = np.zeros((len(live), p))
        improved = np.zeros(len(live), dtype=bool)
        stuck = np.zeros(len(live), dtype=bool)
        trying = np.arange(len(live))  # positions in live that still look for a step
        for _ in range(10):
            if not len(trying):
                break
            M = H[trying].copy()
            M[:, diag, diag] += lam[live[trying], None] * (H[trying][:, diag, diag] + 1e-12)
            step, singular = _solve_small(M, grad[trying])
            stuck[trying[singular]] = True  # no step: keep where it is
            step, trying = step[~singular], trying[~singular]
            if not len(trying):
                break
            idx = live[trying]
            r_new = residual(idx, (theta[idx] + step)[:, None])[:, 0]
            c_new = np.einsum("in,in->i", r_new, r_new)
            better = c_new < cost[idx]
            good = idx[better]
            theta[good] += step[better]
            r[good], cost[good] = r_new[better], c_new[better]
            lam[good] *= 0.3
            delta[trying[better]] = step[better]
            improved[trying[better]] = True
            lam[idx[~better]] *= 10.0
            trying = trying[~better]
        done = stuck | ~improved
        done[improved] |= tol(live[improved], delta[improved])
        live = live[~done]
    return theta


def _linear_rest(vals: Array, weight: Array, prof: Array) -> tuple[Array, Array, Array]:
    """Best ``base`` and ``depth`` of ``vals ~ base - depth * prof`` (linear least squares
    over the pixels of ``weight`` 1) per line ``i`` and row ``j`` of ``prof`` ``(m, k, N)``,
    for ``vals`` and ``weight`` ``(m, N)``, and the residuals ``(m, k, N)`` (0 on padding)."""
    w = weight[:, None]
    prof = prof * w
    n = weight.sum(axis=1)[:, None]
    sp, spp = prof.sum(axis=2), (prof * prof).sum(axis=2)
    sv, svp = vals.sum(axis=1)[:, None], (prof * vals[:, None]).sum(axis=2)
    det = n * spp - sp * sp
    det = np.where(np.abs(det) > 1e-12, det, 1e-12)
    base = (spp * sv - sp * svp) / det
    depth = (sp * sv - n * svp) / det
    return (
        base,
        depth,
        np.asarray((vals[:, None] - (base[..., None] - depth[..., None] * prof)) * w, dtype=float),
    )


def _fit_profiles(pr: _Profiles) -> tuple[Array, float, float]:
    """Fit every graduation's line ``base - depth * line_profile(x - (alpha + beta y))``.

    One line a pixel or two wide covers two or three pixels across: too few to tell its
    position from its width and blur. Width and blur are the same for every graduation of a
    tape in one image, while the lines fall at different sub-pixel phases, so they are
    fitted once for all, alternating with each line's ``alpha, beta`` (all lines' fits side
    by side); ``base`` and ``depth`` enter linearly and are solved for inside (variable
    projection). Returns the ``(alpha, beta, base, depth)`` per line, the width and the blur.
    """
    width, blur = 1.5, 0.5
    m = len(pr.y_mid)
    rows = pr.weight.reshape(m, -1, 9)[:, :, 0]  # 1 on real rows
    vals = pr.vals.reshape(m, -1, 9)
    outer = np.where(rows[:, :, None] > 0, vals[:, :, [0, 1, -2, -1]], np.nan)
    base = np.nanmedian(outer.reshape(m, -1), axis=1)
    # start at the darkness centroid of every row: close, whatever the width
    dark = np.clip(base[:, None, None] - vals, 0.0, None)
    cen = (dark * pr.X.reshape(vals.shape)).sum(axis=2) / np.maximum(dark.sum(axis=2), 1e-12)
    y = pr.Yc.reshape(vals.shape)[:, :, 0]
    n_rows = rows.sum(axis=1)
    y_bar, c_bar = (rows * y).sum(axis=1) / n_rows, (rows * cen).sum(axis=1) / n_rows
    dy = rows * (y - y_bar[:, None])
    beta = (dy * (cen - c_bar[:, None])).sum(axis=1) / (dy * dy).sum(axis=1)
    lines = np.stack([c_bar - beta * y_bar, beta], axis=-1)  # (m, 2)

    def profile_rows(idx: npt.NDArray[np.intp], ab: Array, w: Array, b: Array) -> Array:
        # (b, k, N) profiles of lines idx for parameter rows ab (b, k, 2); w, b (b, k)
        x0 = ab[..., 0, None] + ab[..., 1, None] * pr.Yc[idx][:, None]
        return _line_profile(pr.X[idx][:, None], x0, w[..., None], b[..., None])

    def position_residual(idx: npt.NDArray[np.intp], ab: Array) -> Array:
        shape = np.ones(ab.shape[:2])
        prof = profile_rows(idx, ab, width * shape, blur * shape)
        return _linear_rest(pr.vals[idx], pr.weight[idx], prof)[2]

    everyone = np.arange(m)

    def shape_residual(_: npt.NDArray[np.intp], ws: Array) -> Array:
        # one problem (width, blur) whose residuals are those of every line
        k = ws.shape[1]
        prof = profile_rows(
            everyone,
            np.broadcast_to(lines[:, None], (m, k, 2)),
            np.exp(ws[:, :, 0]),
            np.exp(ws[:, :, 1]),
        )
        res = _linear_rest(pr.vals, pr.weight, prof)[2]  # (m, k, N)
        return np.asarray(res.transpose(1, 0, 2).reshape(1, k, -1), dtype=float)

    def moved_little(idx: npt.NDArray[np.intp], d: Array) -> npt.NDArray[np.bool_]:
        # the line moved by less than 1e-4 px anywhere along its rows
        return np.asarray(np.abs(d[:, 0]) + np.abs(d[:, 1]) * pr.span[idx] < 1e-4)

    def shape_settled(_: npt.NDArray[np.intp], d: Array) -> npt.NDArray[np.bool_]:
        return np.asarray(np.max(np.abs(d), axis=1) < 1e-4)

    for _ in range(5):
        lines = _levenberg_marquardt_batch(
            position_residual, lines, np.array([1e-5, 1e-7]), tol=moved_little
        )
        old = (width, blur)
        ws = _levenberg_marquardt_batch(
            shape_residual, np.log([[width, blur]]), np.array([1e-5, 1e-5]), tol=shape_settled
        )[0]
        width, blur = float(np.exp(max(ws[0], math.log(0.1)))), float(np.exp(ws[1]))
        if abs(width - old[0]) < 1e-3 and abs(blur - old[1]) < 1e-3:
            break
    prof = profile_rows(everyone, lines[:, None], np.full((m, 1), width), np.full((m, 1), blur))
    level, depth, _ = _linear_rest(pr.vals, pr.weight, prof)
    return np.column_stack([lines, level[:, 0], depth[:, 0]]), width, blur
