"""Per-step slip quantities: what the wheels and the exteroceptive motion disagree on.

The definitions are those of :mod:`visiodometry.fusion.slip` (module docstring): per step the
contact distances the exteroceptive motion implies, each wheel's slip (encoder minus
ground distance, m), the sideways skid (m), the variances that add up over a window
(m^2) and the joint 3-dof Mahalanobis test. Vectorised over steps; the detector
(:class:`visiodometry.fusion.slip.SlipDetector`) walks the result.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from visiodometry.core import kinematics, se2
from visiodometry.core.errors import InputError
from visiodometry.fusion.stats import chi2_sf_array
from visiodometry.fusion.steps import MotionSteps, covariances_ok
from visiodometry.fusion.wheels import WheelSteps

Array = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]


@dataclass(frozen=True, eq=False)
class SlipMeasurements:
    """Per-step slip quantities (arrays with a leading step axis; NaN where not usable).

    ``slip_m`` ``(n, 2)``: encoder minus ground distance (left, right); ``ground_m`` and
    ``encoder_m`` ``(n, 2)``; ``skid_m`` ``(n,)`` sideways skid; ``path_m`` ``(n,)`` distance
    travelled by the robot origin; ``var_m2`` ``(n, 3)``: per-step variance of each channel
    that adds up over a window (rolling noise, skid allowance and the exteroceptive part);
    ``quant_start_m2``, ``quant_end_m2`` ``(n, 2)``: endpoint quantisation variances;
    ``d2`` and ``p_value`` ``(n,)``: the joint 3-dof test; ``usable`` ``(n,)``.
    """

    stamp_ns_start: IntArray
    stamp_ns_end: IntArray
    encoder_m: Array
    ground_m: Array
    slip_m: Array
    skid_m: Array
    path_m: Array
    var_m2: Array
    quant_start_m2: Array
    quant_end_m2: Array
    d2: Array
    p_value: Array
    usable: BoolArray

    def __len__(self) -> int:
        return int(self.usable.shape[0])


def contact_jacobian(motion: Array, wheelbase_m: float, *, h: float = 1e-6) -> Array:
    """``(n, 3, 3)`` Jacobian of ``(g_left, g_right, skid)`` in local coordinates of ``motion``.

    Central differences of :func:`visiodometry.core.kinematics.contact_distances` along
    ``motion * Exp(+-h e_i)``: the foundation's definition, differentiated, not re-derived
    (the six evaluations in one vectorised pass).
    """
    n = motion.shape[0]
    d = np.zeros((6, n, 3))
    for i in range(3):
        d[i, :, i] = h
        d[3 + i, :, i] = -h
    m = np.broadcast_to(motion[None], (6, n, 3)).reshape(-1, 3)
    dist = kinematics.contact_distances(se2.compose(m, se2.expmap(d.reshape(-1, 3))), wheelbase_m)
    J = np.empty((n, 3, 3))
    for r in range(3):
        v = np.asarray(dist[r]).reshape(6, n)
        for i in range(3):
            J[:, r, i] = (v[i] - v[3 + i]) / (2.0 * h)
    return J


def measure(
    ext: MotionSteps, wheel: WheelSteps, wheelbase_m: float, *, checked: bool = False
) -> SlipMeasurements:
    """Per-step slip, skid, their variances and the joint Mahalanobis test (vectorised).

    A step is usable when it is valid, its motion and covariance are finite and the
    covariance positive definite, and the wheels have data for it. ``checked=True`` says
    that every valid step of ``ext`` is known to pass those checks (screened input), so they
    are not repeated.
    """
    n = len(ext)
    if len(wheel) != n:
        raise InputError(f"slip: {n} exteroceptive steps but {len(wheel)} wheel steps")
    ok = ext.valid & wheel.has_data
    if not checked:
        ok &= np.all(np.isfinite(ext.motion), axis=1) & covariances_ok(ext.cov)
    nan2 = np.full((n, 2), np.nan)
    ground, slip, enc = nan2.copy(), nan2.copy(), nan2.copy()
    skid, path = np.full(n, np.nan), np.full(n, np.nan)
    var = np.full((n, 3), np.nan)
    qs, qe = nan2.copy(), nan2.copy()
    d2 = np.full(n, np.nan)
    idx = np.flatnonzero(ok)
    if idx.size:
        m = ext.motion[idx]
        gl, gr, lat = kinematics.contact_distances(m, wheelbase_m)
        J = contact_jacobian(m, wheelbase_m)
        C_ext = np.einsum("nij,njk,nlk->nil", J, ext.cov[idx], J)
        ground[idx] = np.stack([gl, gr], axis=1)
        enc[idx] = wheel.ds_m[idx]
        slip[idx] = enc[idx] - ground[idx]
        skid[idx] = lat
        path[idx] = np.abs(se2.logmap(m)[:, 0])
        qs[idx], qe[idx] = wheel.quant_var_start_m2[idx], wheel.quant_var_end_m2[idx]
        acc = np.empty((idx.size, 3))
        acc[:, :2] = wheel.dist_var_m2[idx] + np.stack([C_ext[:, 0, 0], C_ext[:, 1, 1]], axis=1)
        acc[:, 2] = wheel.lateral_var_m2[idx] + C_ext[:, 2, 2]
        var[idx] = acc
        C = C_ext.copy()
        wv = wheel.var_m2[idx]
        C[:, 0, 0] += wv[:, 0]
        C[:, 1, 1] += wv[:, 1]
        C[:, 2, 2] += wheel.lateral_var_m2[idx]
        e = np.stack([slip[idx, 0], slip[idx, 1], -lat], axis=1)
        d2[idx] = np.einsum("ni,ni->n", e, np.linalg.solve(C, e[:, :, None])[:, :, 0])
    p = chi2_sf_array(np.where(np.isfinite(d2), d2, np.nan), 3)
    return SlipMeasurements(
        ext.stamp_ns_start,
        ext.stamp_ns_end,
        enc,
        ground,
        slip,
        skid,
        path,
        var,
        qs,
        qe,
        d2,
        p,
        ok,
    )
