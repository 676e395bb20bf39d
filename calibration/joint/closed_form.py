"""The closed-form start of the joint calibration (Censi et al. 2013, with trimming)."""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from visiodometry.calibration.joint.model import _Groups
from visiodometry.core import se2
from visiodometry.core.errors import CalibrationError

Array = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]


def _robust_sigma(values: Array) -> float:
    """1.4826 * median absolute deviation (scale of a Gaussian, blind to outliers)."""
    med = np.median(values)
    return float(1.4826 * np.median(np.abs(values - med)))


def _unit_arcs(groups: _Groups, J21: float, J22: float) -> Array:
    """Composed robot motions with the wheelbase set to 1 (translations are ``1/b`` of the
    true ones): per interval the twist ``((J22 phi_R - J21 phi_L) / 2, 0, J21 phi_L + J22
    phi_R)``."""
    pl, pr = groups.phi_l, groups.phi_r
    twist = np.stack([(J22 * pr - J21 * pl) / 2.0, np.zeros_like(pl), J21 * pl + J22 * pr], axis=-1)
    return se2.cumulative(se2.expmap(twist))[:, -1]


def _closed_form(
    groups: _Groups, use: npt.NDArray[np.bool_]
) -> tuple[Array, npt.NDArray[np.bool_]]:
    """Censi et al. 2013 closed form with trimming; returns ``(x0, used)``.

    The wheelbase is positive (of the two mirror solutions); the radii come out with the
    signs the data give them (see :func:`_diagnose`).
    """
    PL = groups.phi_l.sum(axis=1)
    PR = groups.phi_r.sum(axis=1)
    th = groups.vis[:, 2]
    keep = use.copy()
    for _ in range(4):
        L = np.stack([PL[keep], PR[keep]], axis=-1)
        J21, J22 = np.linalg.lstsq(L, th[keep], rcond=None)[0]
        e = th - (J21 * PL + J22 * PR)
        s = max(_robust_sigma(e[use]), 1e-12)
        new = use & (np.abs(e) <= 4.0 * s)
        if np.array_equal(new, keep):
            break
        keep = new
    keep2 = keep.copy()
    for _ in range(4):
        unit = _unit_arcs(groups, float(J21), float(J22))
        C = unit[:, :2]
        c, s_ = np.cos(th), np.sin(th)
        vx, vy = groups.vis[:, 0], groups.vis[:, 1]
        # b C + (R(th) - I) l = R(yaw) v  ->  rows . (b, lx, ly, cos yaw, sin yaw) = 0
        A = np.zeros((len(th), 2, 5))
        A[:, 0] = np.stack([C[:, 0], c - 1.0, -s_, -vx, vy], axis=-1)
        A[:, 1] = np.stack([C[:, 1], s_, c - 1.0, -vy, -vx], axis=-1)
        M = np.einsum("gia,gib->ab", A[keep2], A[keep2])
        M11, M12, M22 = M[:3, :3], M[:3, 3:], M[3:, 3:]
        try:
            S = M22 - M12.T @ np.linalg.solve(M11, M12)
        except np.linalg.LinAlgError as err:
            raise CalibrationError(
                "joint calibration: the closed-form start is singular; the data do not excite "
                "wheelbase and sensor position (drive spot rotations and straight runs)"
            ) from err
        _, evecs = np.linalg.eigh(S)
        cs = evecs[:, 0]
        x3 = -np.linalg.solve(M11, M12 @ cs)
        if x3[0] < 0:  # the mirror solution: choose the positive wheelbase
            x3, cs = -x3, -cs
        e2 = np.linalg.norm(np.einsum("gia,a->gi", A, np.concatenate([x3, cs])), axis=1)
        s2 = max(_robust_sigma(e2[keep2]), 1e-15)
        new = keep & (e2 <= np.median(e2[keep2]) + 4.0 * s2)
        if np.array_equal(new, keep2):
            break
        keep2 = new
    b = float(x3[0])
    rl, rr = -float(J21) * b, float(J22) * b
    x0 = np.array([rl, rr, b, x3[1], x3[2], math.atan2(cs[1], cs[0])])
    return x0, keep2
