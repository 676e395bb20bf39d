"""Differential-drive kinematics, defined once for every layer.

Wheel angle increments become per-wheel ground distances ``ds_w = r_w * dphi_w``; with
``ds = (ds_R + ds_L) / 2`` and ``dtheta = (ds_R - ds_L) / b`` the robot moves along the exact
constant-curvature arc, which is the SE(2) exponential of the twist ``(ds, 0, dtheta)``.
The inverse takes any planar motion to the arc lengths each wheel's contact point travelled
and the lateral (skid) component that no wheel motion can produce: it is the SE(2)
logarithm, so the two are exact inverses of each other.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from visiodometry.core import se2
from visiodometry.core.errors import InputError

Array = npt.NDArray[np.float64]


def wheel_distances(
    dphi_left_rad: npt.ArrayLike,
    dphi_right_rad: npt.ArrayLike,
    radius_left_m: float,
    radius_right_m: float,
) -> tuple[Array, Array]:
    """Ground distance rolled by each wheel, ``ds_w = r_w * dphi_w``."""
    return (
        np.asarray(dphi_left_rad, dtype=float) * radius_left_m,
        np.asarray(dphi_right_rad, dtype=float) * radius_right_m,
    )


def arc_motion(ds_left_m: npt.ArrayLike, ds_right_m: npt.ArrayLike, wheelbase_m: float) -> Array:
    """Robot motion ``(dx, dy, dtheta)`` in the robot frame for wheel distances (exact arc)."""
    dl = np.asarray(ds_left_m, dtype=float)
    dr = np.asarray(ds_right_m, dtype=float)
    twist = np.stack([(dr + dl) / 2.0, np.zeros_like(dl + dr), (dr - dl) / wheelbase_m], axis=-1)
    return se2.expmap(twist)


def arc_motion_jacobian(
    ds_left_m: npt.ArrayLike, ds_right_m: npt.ArrayLike, wheelbase_m: float
) -> Array:
    """``(..., 3, 2)`` Jacobian of :func:`arc_motion` with respect to ``(ds_left, ds_right)``.

    Used to carry per-wheel distance variances to the robot-motion covariance.
    """
    dl = np.asarray(ds_left_m, dtype=float)
    dr = np.asarray(ds_right_m, dtype=float)
    v = (dr + dl) / 2.0
    w = (dr - dl) / wheelbase_m
    small = np.abs(w) < 1e-3
    ws = np.where(small, 1.0, w)
    s = np.where(small, 1.0 - w * w / 6.0, np.sin(ws) / ws)
    c = np.where(small, w / 2.0 - w**3 / 24.0, (1.0 - np.cos(ws)) / ws)
    ds_dw = np.where(small, -w / 3.0 + w**3 / 30.0, (ws * np.cos(ws) - np.sin(ws)) / ws**2)
    dc_dw = np.where(small, 0.5 - w * w / 8.0, (ws * np.sin(ws) - 1.0 + np.cos(ws)) / ws**2)
    d_dv = np.stack([s, c, np.zeros_like(v)], axis=-1)
    d_dw = np.stack([v * ds_dw, v * dc_dw, np.ones_like(v)], axis=-1)
    jl = 0.5 * d_dv - d_dw / wheelbase_m
    jr = 0.5 * d_dv + d_dw / wheelbase_m
    return np.stack([jl, jr], axis=-1)


def contact_distances(motion: npt.ArrayLike, wheelbase_m: float) -> tuple[Array, Array, Array]:
    """Arc lengths travelled by the left and right wheel contact points, and lateral skid.

    Inverse of :func:`arc_motion`: ``(ds_left, ds_right, lateral)`` where ``lateral`` is the
    sideways component of the twist (zero for any motion wheels alone can produce).
    """
    xi = se2.logmap(motion)
    half = 0.5 * wheelbase_m * xi[..., 2]
    return xi[..., 0] - half, xi[..., 0] + half, xi[..., 1]


def unwrap_counter(ticks: npt.ArrayLike, counter_bits: int) -> npt.NDArray[np.int64]:
    """Cumulative tick counts from a counter that wraps every ``2**counter_bits`` ticks.

    Works for signed and unsigned counters alike: each difference between consecutive
    samples is taken modulo the counter range into ``[-2**(bits-1), 2**(bits-1))``, so the
    counter must be sampled at least once per half range of travel.
    """
    t = np.asarray(ticks, dtype=np.int64)
    if t.ndim != 1:
        raise InputError(f"encoder ticks: expected a 1-D array, got shape {t.shape}")
    if t.size == 0 or counter_bits <= 0 or counter_bits >= 63:
        return np.array(t, dtype=np.int64)
    span = np.int64(1) << np.int64(counter_bits)
    half = span >> np.int64(1)
    d = np.diff(t)
    d = (d + half) % span - half
    return np.concatenate([t[:1], t[0] + np.cumsum(d)]).astype(np.int64)


def ticks_to_angle(ticks: npt.ArrayLike, ticks_per_rev: float, counter_bits: int) -> Array:
    """Wheel angle in radians from raw (possibly wrapping) encoder counts, starting at 0."""
    cum = unwrap_counter(ticks, counter_bits)
    if cum.size == 0:
        return np.zeros(0)
    return np.asarray((cum - cum[0]) * (2.0 * np.pi / ticks_per_rev), dtype=float)


def slip_ratio(ds_encoder_m: npt.ArrayLike, ds_ground_m: npt.ArrayLike) -> Array:
    """Longitudinal slip ratio of a wheel, the one definition every layer uses.

    ``(ds_encoder - ds_ground) / max(|ds_encoder|, |ds_ground|)``: the usual tyre slip
    (traction: ``(omega r - v) / (omega r)``; braking: ``(omega r - v) / v``) made symmetric.
    Positive when the wheel spins (rolls more than the ground moved under it), negative when
    it slides or is dragged (rolls less), in either direction of travel: the denominator is
    the larger of the two *signed* distances, so ``slip_ratio(-e, -g) == slip_ratio(e, g)``.
    Within ``[-1, 1]`` unless the two have opposite signs. Zero where neither moved.
    """
    enc = np.asarray(ds_encoder_m, dtype=float)
    gnd = np.asarray(ds_ground_m, dtype=float)
    ref = np.where(np.abs(enc) >= np.abs(gnd), enc, gnd)
    safe = np.where(ref != 0, ref, 1.0)
    return np.asarray(np.where(ref != 0, (enc - gnd) / safe, 0.0), dtype=float)
