"""The residual covariance of the joint calibration: wheel quantisation and V noise
propagated to the residuals, the model error shared by one kind of manoeuvre, and the
whitening of the correlated residuals with it."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from visiodometry.calibration.joint.model import _Groups, _residuals
from visiodometry.core import se2

Array = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]


def _wheel_noise(groups: _Groups, x: Array, sigma_rad: float) -> tuple[Array, Array]:
    """Residual covariance from the quantisation of the wheel angle readings.

    Interval ``k`` of a group spans readings ``c_k`` and ``c_{k+1}``; an error in reading
    ``c_j`` enters interval ``j - 1`` with ``+`` and interval ``j`` with ``-``. Every reading
    of the group (its two ends and those inside, which bend the composed path) contributes
    ``sigma_rad**2 * D_j D_j^T`` with ``D_j = dr/dphi_{j-1} - dr/dphi_j``, per wheel,
    independently. Consecutive groups share the reading between them, which correlates
    their residuals: ``cross[g] = Cov(r_{g+1}, r_g)`` (zero where they are not contiguous).
    """
    G, w = groups.phi_l.shape
    cov = np.zeros((G, 3, 3))
    cross = np.zeros((G, 3, 3))
    if sigma_rad <= 0:
        return cov, cross
    h = 1e-6
    rows = np.arange(G)
    contiguous = np.zeros(G, dtype=bool)
    contiguous[:-1] = groups.spans[1:, 0] == groups.spans[:-1, 1]
    for side in ("l", "r"):
        dphi = np.zeros((G, w + 2, 3))  # dr/dphi_k at position k + 1, zero padding around
        for k in range(w):
            col = np.full(G, k, dtype=np.int64)
            plus = _shifted(groups, side, rows, col, h)
            minus = _shifted(groups, side, rows, col, -h)
            d = (_residuals(plus, x) - _residuals(minus, x)) / (2 * h)
            d[k > groups.last] = 0.0  # padding is not an interval
            dphi[:, k + 1] = d
        D = dphi[:, :-1] - dphi[:, 1:]  # (G, w + 1, 3): readings c_0 .. c_w
        cov += sigma_rad**2 * np.einsum("gji,gjk->gik", D, D)
        first = D[:, 0]
        last = D[rows, groups.last + 1]
        cross[:-1] += sigma_rad**2 * np.einsum("gi,gj->gij", first[1:], last[:-1])
    cross[~contiguous] = 0.0
    return cov, cross


def _shifted(groups: _Groups, side: str, rows: IntArray, col: IntArray, h: float) -> _Groups:
    pl, pr = groups.phi_l.copy(), groups.phi_r.copy()
    (pl if side == "l" else pr)[rows, col] += h
    return _Groups(pl, pr, groups.vis, groups.vis_cov, groups.spans, groups.last)


@dataclass(frozen=True)
class _Noise:
    """Residual covariance: per-group blocks, cross blocks between neighbours and the model
    error shared by the groups of one manoeuvre kind.

    ``Cov(r_g, r_h) = blocks[g]`` (``g == h``), ``cross[h]`` (``g == h + 1``), plus
    ``scale[g] * scale[h] * diag(model_var)`` when ``kinds[g] == kinds[h]``.
    """

    blocks: Array  # (G, 3, 3)
    cross: Array | None  # (G, 3, 3): cross[g] = Cov(r_{g+1}, r_g); None: independent
    kinds: IntArray | None = None  # (G,) manoeuvre kind of each group (see _kinds)
    scale: Array | None = None  # (G,) size of each group's wheel motion, median 1
    model_var: Array | None = None  # (3,) variance of the model error per kind at scale 1

    def with_model(self, kinds: IntArray, scale: Array, model_var: Array) -> _Noise:
        return _Noise(self.blocks, self.cross, kinds, scale, np.asarray(model_var, dtype=float))

    def marginal(self) -> Array:
        """Per-group ``(G, 3, 3)`` covariance including the model error."""
        if self.model_var is None or self.scale is None:
            return self.blocks
        return self.blocks + (self.scale**2)[:, None, None] * np.diag(self.model_var)

    def mahalanobis2(self, r: Array) -> Array:
        """Per-group ``r^T C^-1 r`` with the marginal blocks."""
        return np.asarray(np.einsum("gi,gij,gj->g", r, np.linalg.inv(self.marginal()), r))


def _residual_covariance(
    groups: _Groups, x: Array, wheel_sigma_rad: float, fallback: Array | None
) -> _Noise:
    """Propagated residual covariance (V noise through ``Ad_T``, wheel quantisation), or
    ``fallback`` (one ``(3, 3)`` or per group ``(G, 3, 3)``) when the noise is estimated."""
    if groups.vis_cov is None and fallback is not None:
        return _Noise(np.broadcast_to(fallback, (len(groups.vis), 3, 3)).copy(), None)
    cov, cross = _wheel_noise(groups, x, wheel_sigma_rad)
    if groups.vis_cov is not None:
        Ad = se2.adjoint(x[3:])
        cov = cov + Ad @ groups.vis_cov @ Ad.T
    # a tiny floor keeps a perfectly noiseless component invertible
    cov = cov + np.eye(3) * 1e-14
    return _Noise(cov, cross if np.any(cross) else None)


@dataclass(frozen=True)
class _Whitener:
    """Whitening of the active residuals: ``e = C^-1/2 v`` for ``C`` of :class:`_Noise`.

    First the block Cholesky of the block-tridiagonal part, ``C0 = L L^T`` with diagonal
    blocks ``L_a`` and sub-diagonal blocks ``M_a``: the forward substitution ``e_a = L_a^-1
    (v_a - M_a e_{a-1})``. The model error adds ``F F^T`` (``F`` one column per kind and
    component, whitened by ``L``). With ``F^T F = V diag(lam) V^T``, ``(I + F F^T)^-1/2 = I
    + F K F^T`` with ``K = V diag(f(lam)) V^T``, ``f(lam) = ((1 + lam)^-1/2 - 1) / lam =
    -1 / (sqrt(1 + lam) (1 + sqrt(1 + lam)))`` (finite at ``lam = 0``).
    """

    index: IntArray
    Linv: Array  # (A, 3, 3)
    M: Array | None  # (A, 3, 3), M[0] = 0
    F: Array | None = None  # (3A, c) model-error columns, whitened by L
    K: Array | None = None  # (c, c)

    @staticmethod
    def build(noise: _Noise, active: npt.NDArray[np.bool_]) -> _Whitener:
        idx = np.flatnonzero(active).astype(np.int64)
        blocks = noise.blocks[idx]
        if noise.cross is None:
            L = np.linalg.cholesky(blocks)
            white = _Whitener(idx, np.linalg.inv(L), None)
        else:
            A = len(idx)
            Linv = np.zeros((A, 3, 3))
            M = np.zeros((A, 3, 3))
            prev_Linv: Array | None = None
            for a, g in enumerate(idx):
                D = blocks[a]
                if a > 0 and idx[a - 1] == g - 1 and prev_Linv is not None:
                    # M L_prev^T = Cov(r_g, r_{g-1})
                    M[a] = noise.cross[g - 1] @ prev_Linv.T
                    D = D - M[a] @ M[a].T
                L = np.linalg.cholesky(D)
                Linv[a] = np.linalg.inv(L)
                prev_Linv = Linv[a]
            white = _Whitener(idx, Linv, M)
        if noise.model_var is None or noise.kinds is None or noise.scale is None:
            return white
        F = _model_columns(noise.kinds, noise.scale, noise.model_var)
        if F.shape[2] == 0:
            return white
        Fw = white._block_apply(F[idx]).reshape(3 * len(idx), -1)
        lam, V = np.linalg.eigh(Fw.T @ Fw)
        root = np.sqrt(1.0 + np.maximum(lam, 0.0))
        K = (V * (-1.0 / (root * (1.0 + root)))) @ V.T
        return _Whitener(idx, white.Linv, white.M, Fw, K)

    def _block_apply(self, va: Array) -> Array:
        if self.M is None:
            return np.asarray(self.Linv @ va)
        out = np.zeros_like(va)
        for a in range(len(va)):
            rhs = va[a] - self.M[a] @ out[a - 1] if a > 0 else va[a]
            out[a] = self.Linv[a] @ rhs
        return out

    def apply(self, v: Array) -> Array:
        """Whiten ``(G, 3, k)`` per-group vectors (all groups; the active ones are used)."""
        out = self._block_apply(v[self.index])
        if self.F is None or self.K is None:
            return out
        flat = out.reshape(3 * len(self.index), -1)
        flat = flat + self.F @ (self.K @ (self.F.T @ flat))
        return np.asarray(flat.reshape(out.shape))


def _model_columns(kinds: IntArray, scale: Array, model_var: Array) -> Array:
    """``(G, 3, c)``: one column per kind and component with a positive model variance."""
    G = len(kinds)
    cols = []
    for kind in np.unique(kinds):
        member = (kinds == kind) * scale
        if not np.any(member):
            continue
        for i in range(3):
            if model_var[i] > 0:
                col = np.zeros((G, 3))
                col[:, i] = member * math.sqrt(float(model_var[i]))
                cols.append(col)
    return np.stack(cols, axis=-1) if cols else np.zeros((G, 3, 0))
