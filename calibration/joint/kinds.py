"""Kinds of manoeuvre and the model error they share: which kind each residual is, its
offset and noise per kind, and the moment estimate of the model error's variance (see the
model error in :mod:`visiodometry.calibration.joint`)."""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from visiodometry.calibration.joint.model import _Groups
from visiodometry.calibration.joint.noise import _Noise

Array = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

#: Manoeuvre kinds for the model error: sectors of the direction of ``(dphi_L, dphi_R)``,
#: centred on straight runs, spot rotations and turns about one standing wheel, each way.
KIND_SECTORS = 8

#: Fewer residuals than this in a kind: its noise is the pooled estimate, not its own.
MIN_KIND_RESIDUALS = 30

#: Fewer residuals than this in a kind: outlier tests do not remove its offset.
MIN_KIND_OFFSET = 5


def _kinds(groups: _Groups) -> tuple[IntArray, Array]:
    """Manoeuvre kind and motion size of every group.

    The kind is the direction of the wheel increments ``(dphi_L, dphi_R)`` in one of
    :data:`KIND_SECTORS` equal sectors centred on straight runs, spot rotations and turns
    about one standing wheel, each way (0: left wheel forward alone, counter-clockwise in
    steps of 45 degrees); groups that do not move are a kind of their own,
    ``KIND_SECTORS``. The size is ``|dphi_L| + |dphi_R|`` over its median over the moving
    groups (standing still: 0, no motion and no model error).
    """
    PL = groups.phi_l.sum(axis=1)
    PR = groups.phi_r.sum(axis=1)
    width = 2.0 * math.pi / KIND_SECTORS
    kinds = np.round(np.arctan2(PR, PL) / width).astype(np.int64) % KIND_SECTORS
    size = np.abs(PL) + np.abs(PR)
    moving = size > 0
    kinds[~moving] = KIND_SECTORS
    scale = size / np.median(size[moving]) if moving.any() else size
    return kinds, scale


def _about_kinds(r: Array, kinds: IntArray, scale: Array, sel: npt.NDArray[np.bool_]) -> Array:
    """Residuals less their kind's robust offset (``scale`` times the median over the kind's
    selected residuals of ``r / scale``): what outlier tests judge, so that a kind whose
    model error stands out of the noise is not taken for outliers as a whole."""
    out = r.copy()
    for kind in np.unique(kinds[sel]):
        members = (kinds == kind) & (scale > 0)
        chosen = members & sel
        if np.count_nonzero(chosen) < MIN_KIND_OFFSET:
            continue
        offset = np.median(r[chosen] / scale[chosen, None], axis=0)
        out[members] -= scale[members, None] * offset
    return np.asarray(out)


def _kind_noise(r: Array, kinds: IntArray, scale: Array, sel: npt.NDArray[np.bool_]) -> Array:
    """``(G, 3, 3)`` diagonal noise per kind, from the scatter about each kind's model error.

    Within a kind the residuals scatter about ``scale * u`` (the kind's own offset); their
    variance about that offset is the noise. Kinds with fewer than
    :data:`MIN_KIND_RESIDUALS` selected residuals take the pooled value.
    """
    var = np.zeros((len(r), 3))
    pooled_ss = np.zeros(3)
    pooled_dof = 0
    own = np.zeros(len(r), dtype=bool)
    for kind in np.unique(kinds[sel]):
        m = sel & (kinds == kind)
        a = scale[m]
        na = float(np.linalg.norm(a))
        dev = r[m] - (np.outer(a / na, (a / na) @ r[m]) if na > 0 else 0.0)
        ss = np.sum(dev**2, axis=0)
        pooled_ss += ss
        pooled_dof += int(np.count_nonzero(m)) - 1
        if np.count_nonzero(m) >= MIN_KIND_RESIDUALS:
            var[kinds == kind] = ss / (np.count_nonzero(m) - 1)
            own[kinds == kind] = True
    var[~own] = pooled_ss / max(pooled_dof, 1)
    var = np.maximum(var, 1e-24)
    return np.asarray(np.einsum("gi,ij->gij", var, np.eye(3)))


def _chi2_quantile(dof: int, z: float) -> float:
    """Quantile of chi-square(``dof``) at the standard normal quantile ``z`` (Wilson and
    Hilferty 1931: within 1 % of the exact value from 3 degrees of freedom on)."""
    k = max(dof, 1)
    return float(k * (1.0 - 2.0 / (9.0 * k) + z * math.sqrt(2.0 / (9.0 * k))) ** 3)


def _model_variance(
    noise: _Noise,
    kinds: IntArray,
    scale: Array,
    r: Array,
    J: Array,
    active: npt.NDArray[np.bool_],
    cov_local: Array,
) -> tuple[Array, float, int]:
    """Moment estimate of the per-kind model error variance (one value per component),
    with the kinds' heterogeneity statistic ``(Q, dof)``.

    Per kind ``c`` the residuals projected on its unit scale vector ``a_c / |a_c|`` give
    ``rho_c``; at the weighted least-squares solution ``E[rho_c rho_c^T] = P_c C_e P_c^T +
    |a_c|^2 Sigma_u - (P_c J) Cov (P_c J)^T``. Summed over the kinds this is solved for
    the diagonal ``Sigma_u`` (negative values mean none: 0; DerSimonian and Laird's
    estimator of a between-study variance, 1986). ``Q`` sums ``rho_ci^2`` over its
    expectation without model error, over the ``dof`` kind-components the fit does not
    absorb (at least a tenth of their variance left): about chi-square(dof) when the kinds
    agree within their noise (Cochran's Q).
    """
    num = np.zeros(3)
    den = 0.0
    q, dof = 0.0, 0
    idx = np.flatnonzero(active)
    for kind in np.unique(kinds[idx]):
        m = idx[kinds[idx] == kind]
        a = scale[m]
        na2 = float(a @ a)
        if na2 == 0:
            continue
        ah = a / math.sqrt(na2)
        rho = ah @ r[m]
        PJ = np.einsum("g,gia->ia", ah, J[m])
        Ce = np.einsum("g,gij->ij", ah**2, noise.blocks[m])
        if noise.cross is not None:
            nxt = np.flatnonzero(np.diff(m) == 1)  # m[k + 1] == m[k] + 1: neighbours
            X = np.einsum("k,kij->ij", ah[nxt] * ah[nxt + 1], noise.cross[m[nxt]])
            Ce = Ce + X + X.T
        h = np.einsum("ia,ab,ib->i", PJ, cov_local, PJ)
        num += rho**2 - np.diag(Ce) + h
        den += na2
        left = np.diag(Ce) - h
        free = left > 0.1 * np.diag(Ce)
        q += float(np.sum(rho[free] ** 2 / left[free]))
        dof += int(np.count_nonzero(free))
    var = np.maximum(num / den, 0.0) if den > 0 else np.zeros(3)
    return var, q, dof
