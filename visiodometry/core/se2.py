"""Vectorised SE(2) algebra on ``(..., 3)`` arrays ``(x, y, theta)``.

The same conventions as ``gtsam.Pose2`` (whose ``Expmap``/``Logmap`` order is
``(x, y, theta)``), so results can be handed to GTSAM unchanged; these versions work on
whole arrays of poses at once, which per-object ``Pose2`` calls cannot do quickly. The tests
check them against ``gtsam.Pose2`` and by the group laws.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

Array = npt.NDArray[np.float64]

_SMALL = 1e-4


def wrap_angle(angle_rad: npt.ArrayLike) -> Array:
    """Wrap angles to ``[-pi, pi)``."""
    a = np.asarray(angle_rad, dtype=float)
    wrapped: Array = (a + np.pi) % (2.0 * np.pi) - np.pi
    return wrapped


def rot2(angle_rad: float) -> Array:
    """The 2x2 rotation matrix of ``angle_rad`` (counter-clockwise)."""
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[c, -s], [s, c]])


def _sinc_terms(w: Array) -> tuple[Array, Array]:
    """``sin(w)/w`` and ``(1-cos(w))/w`` with series near zero."""
    small = np.abs(w) < _SMALL
    ws = np.where(small, 1.0, w)
    s = np.where(small, 1.0 - w * w / 6.0, np.sin(ws) / ws)
    c = np.where(small, w / 2.0 - w**3 / 24.0, (1.0 - np.cos(ws)) / ws)
    return s, c


def expmap(xi: npt.ArrayLike) -> Array:
    """SE(2) exponential of twists ``(vx, vy, omega)``: the exact constant-velocity arc."""
    xi = np.asarray(xi, dtype=float)
    vx, vy, w = xi[..., 0], xi[..., 1], xi[..., 2]
    s, c = _sinc_terms(w)
    return np.stack([s * vx - c * vy, c * vx + s * vy, w], axis=-1)


def logmap(pose: npt.ArrayLike) -> Array:
    """SE(2) logarithm: the twist ``(vx, vy, omega)`` whose exponential is ``pose``."""
    pose = np.asarray(pose, dtype=float)
    x, y, th = pose[..., 0], pose[..., 1], wrap_angle(pose[..., 2])
    h = th / 2.0
    small = np.abs(h) < _SMALL
    hs = np.where(small, 1.0, h)
    a = np.where(small, 1.0 - h * h / 3.0, hs / np.tan(hs))
    return np.stack([a * x + h * y, -h * x + a * y, th], axis=-1)


def compose(a: npt.ArrayLike, b: npt.ArrayLike) -> Array:
    """``a * b`` (pose ``b`` expressed in frame ``a``, carried to the parent frame)."""
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    return np.stack(
        [
            a[..., 0] + c * b[..., 0] - s * b[..., 1],
            a[..., 1] + s * b[..., 0] + c * b[..., 1],
            wrap_angle(a[..., 2] + b[..., 2]),
        ],
        axis=-1,
    )


def inverse(a: npt.ArrayLike) -> Array:
    """Group inverse ``a^-1``."""
    a = np.asarray(a, dtype=float)
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    return np.stack(
        [
            -c * a[..., 0] - s * a[..., 1],
            s * a[..., 0] - c * a[..., 1],
            wrap_angle(-a[..., 2]),
        ],
        axis=-1,
    )


def between(a: npt.ArrayLike, b: npt.ArrayLike) -> Array:
    """``a^-1 * b``: pose ``b`` seen from pose ``a`` (``gtsam.Pose2.between``)."""
    return compose(inverse(a), b)


def conjugate(T: npt.ArrayLike, motion: npt.ArrayLike) -> Array:
    """``T * motion * T^-1``: a motion of frame F expressed in frame G, for ``T = T_G_F``.

    This is paper eq. 5's ``Tv2r V Tv2r^-1`` with ``T = T_robot_vis``.
    """
    return compose(compose(T, motion), inverse(T))


def adjoint(T: npt.ArrayLike) -> Array:
    """The 3x3 adjoint of poses ``(..., 3)`` as ``(..., 3, 3)``, as ``gtsam.Pose2.AdjointMap``.

    Tangent ordering ``(x, y, theta)``: ``T * Exp(xi) * T^-1 = Exp(adjoint(T) @ xi)``.
    """
    T = np.asarray(T, dtype=float)
    x, y, th = T[..., 0], T[..., 1], T[..., 2]
    c, s = np.cos(th), np.sin(th)
    out = np.zeros((*T.shape[:-1], 3, 3))
    out[..., 0, 0] = c
    out[..., 0, 1] = -s
    out[..., 0, 2] = y
    out[..., 1, 0] = s
    out[..., 1, 1] = c
    out[..., 1, 2] = -x
    out[..., 2, 2] = 1.0
    return out


def cumulative(steps: npt.ArrayLike) -> Array:
    """Running products ``s_1 * ... * s_k`` of ``(..., n, 3)`` steps along the second-last axis.

    Batched and loop-free like :func:`accumulate` (headings by cumulative sum, positions by
    summing the rotated steps); ``cumulative(steps)[..., -1, :]`` is the whole product.
    """
    s = np.asarray(steps, dtype=float)
    theta = np.cumsum(s[..., 2], axis=-1)
    before = theta - s[..., 2]
    c, si = np.cos(before), np.sin(before)
    x = np.cumsum(c * s[..., 0] - si * s[..., 1], axis=-1)
    y = np.cumsum(si * s[..., 0] + c * s[..., 1], axis=-1)
    return np.stack([x, y, wrap_angle(theta)], axis=-1)


def accumulate(start: npt.ArrayLike, steps: npt.ArrayLike) -> Array:
    """Integrate relative motions: pose ``k+1 = pose k * step k`` (paper eq. 5).

    Returns ``(n + 1, 3)`` poses starting with ``start``.
    """
    steps = np.asarray(steps, dtype=float).reshape(-1, 3)
    out = np.empty((len(steps) + 1, 3))
    out[0] = np.asarray(start, dtype=float)
    # Heading first (a cumulative sum), then positions by rotating each step: exact and
    # vectorised, unlike a Python loop of compose() calls.
    theta = out[0, 2] + np.concatenate([[0.0], np.cumsum(steps[:, 2])])
    c, s = np.cos(theta[:-1]), np.sin(theta[:-1])
    dx = c * steps[:, 0] - s * steps[:, 1]
    dy = s * steps[:, 0] + c * steps[:, 1]
    out[1:, 0] = out[0, 0] + np.cumsum(dx)
    out[1:, 1] = out[0, 1] + np.cumsum(dy)
    out[:, 2] = wrap_angle(theta)
    return out
