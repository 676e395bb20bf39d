"""The model of the tape calibration (paper §3.1): the layout of the unknowns, the cameras'
affine maps from them, the residuals and Jacobian of the marks (:class:`_Problem`) and the
damped Gauss-Newton solve; :func:`visiodometry.calibration.tape.calibrate_tape` sets it up,
starts it and judges the result (the model itself is described there)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from visiodometry.core import se2

Array = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

_J = np.array([[0.0, -1.0], [1.0, 0.0]])  # d R(phi) / d phi = R(phi) @ _J


@dataclass(frozen=True)
class _Layout:
    """Where each unknown lives in the parameter vector."""

    n_cameras: int
    n_placements: int
    aspect: tuple[bool, ...]
    scale_idx: tuple[int, ...]
    aspect_idx: tuple[int, ...]  # -1 where fixed
    yaw_idx: tuple[int, ...]  # -1 for camera 0
    origin_idx: tuple[int, ...]  # -1 for camera 0; else index of x (y follows)
    line_idx: int  # first placement parameter; (qx, qy, alpha) per placement
    size: int

    @staticmethod
    def build(n_cameras: int, n_placements: int, aspect: Sequence[bool]) -> _Layout:
        k = 0
        scale, asp, yaw, origin = [], [], [], []
        for i in range(n_cameras):
            scale.append(k)
            k += 1
            if aspect[i]:
                asp.append(k)
                k += 1
            else:
                asp.append(-1)
            if i == 0:
                yaw.append(-1)
                origin.append(-1)
            else:
                yaw.append(k)
                origin.append(k + 1)
                k += 3
        return _Layout(
            n_cameras,
            n_placements,
            tuple(aspect),
            tuple(scale),
            tuple(asp),
            tuple(yaw),
            tuple(origin),
            k,
            k + 3 * n_placements,
        )

    def names(self) -> list[str]:
        out = [""] * self.line_idx
        for i in range(self.n_cameras):
            out[self.scale_idx[i]] = f"cameras[{i}].scale_m_per_px"
            if self.aspect_idx[i] >= 0:
                out[self.aspect_idx[i]] = f"cameras[{i}].aspect"
            if self.yaw_idx[i] >= 0:
                out[self.yaw_idx[i]] = f"cameras[{i}].yaw_rad"
                out[self.origin_idx[i]] = f"cameras[{i}].origin_m[0]"
                out[self.origin_idx[i] + 1] = f"cameras[{i}].origin_m[1]"
        return out


@dataclass(frozen=True)
class _Fixed:
    """What the fit holds fixed per camera: mirror, shear, nominal aspect, image centre."""

    mirror: Array  # (c, 2, 2) diag(1, +-1)
    shear: Array  # (c,)
    aspect: Array  # (c,) nominal aspect (used where not estimated)
    centre: Array  # (c, 2)


def _camera_values(x: Array, lay: _Layout, fixed: _Fixed) -> tuple[Array, Array, Array, Array]:
    """Per camera: scale, aspect, yaw, origin (with the gauge of camera 0)."""
    c = lay.n_cameras
    s = np.array([x[lay.scale_idx[i]] for i in range(c)])
    a = np.array(
        [x[lay.aspect_idx[i]] if lay.aspect_idx[i] >= 0 else fixed.aspect[i] for i in range(c)]
    )
    yaw = np.array([x[lay.yaw_idx[i]] if lay.yaw_idx[i] >= 0 else 0.0 for i in range(c)])
    origin = np.array(
        [
            x[lay.origin_idx[i] : lay.origin_idx[i] + 2] if lay.origin_idx[i] >= 0 else (0.0, 0.0)
            for i in range(c)
        ],
        dtype=float,
    )
    return s, a, yaw, origin


def _upper(a: Array, shear: Array) -> Array:
    """``[[1, shear], [0, aspect]]`` per camera."""
    U = np.zeros((len(a), 2, 2))
    U[:, 0, 0] = 1.0
    U[:, 0, 1] = shear
    U[:, 1, 1] = a
    return U


def _matrices(s: Array, a: Array, yaw: Array, fixed: _Fixed) -> tuple[Array, Array]:
    """``A_i`` and ``A_i^-1`` per camera."""
    R = np.stack([se2.rot2(float(t)) for t in yaw])
    A = s[:, None, None] * (R @ fixed.mirror @ _upper(a, fixed.shear))
    return A, np.asarray(np.linalg.inv(A), dtype=float)


@dataclass(frozen=True)
class _Problem:
    """The marks in index form, ready for the residual and its Jacobian."""

    cam: IntArray  # camera index per mark
    plc: IntArray  # placement index per mark
    w: Array  # (n, 2) pixel offset from the image centre
    rho: Array  # (n,) reading minus the placement's mean reading
    lay: _Layout
    fixed: _Fixed

    def residual(self, x: Array) -> tuple[Array, Array, Array]:
        """``(e_px, e_m, g)``: pixel residual, metric residual, tape point minus origin."""
        lay = self.lay
        s, a, yaw, origin = _camera_values(x, lay, self.fixed)
        A, Ainv = _matrices(s, a, yaw, self.fixed)
        lines = x[lay.line_idx :].reshape(-1, 3)
        d = np.stack([np.cos(lines[:, 2]), np.sin(lines[:, 2])], axis=-1)
        point = lines[self.plc, :2] + self.rho[:, None] * d[self.plc]
        g = point - origin[self.cam]
        e_px = self.w - np.einsum("nij,nj->ni", Ainv[self.cam], g)
        e_m = np.einsum("nij,nj->ni", A[self.cam], e_px)
        return e_px, e_m, g

    def jacobian(self, x: Array) -> Array:
        """``(2n, size)`` Jacobian of the stacked pixel residuals (analytic)."""
        lay, fixed = self.lay, self.fixed
        s, a, yaw, _ = _camera_values(x, lay, fixed)
        _, Ainv = _matrices(s, a, yaw, fixed)
        lines = x[lay.line_idx :].reshape(-1, 3)
        _, _, g = self.residual(x)
        n = len(self.cam)
        Jm = np.zeros((n, 2, lay.size))
        Ai = Ainv[self.cam]  # (n, 2, 2)
        rows = np.arange(n)
        # camera parameters
        for i in range(lay.n_cameras):
            sel = self.cam == i
            if not sel.any():
                continue
            Ag = np.einsum("ij,nj->ni", Ainv[i], g[sel])
            Jm[sel, :, lay.scale_idx[i]] = Ag / s[i]
            if lay.aspect_idx[i] >= 0:
                # d(U^-1)/da for U = [[1, sh], [0, a]]
                D = np.array([[0.0, fixed.shear[i] / a[i] ** 2], [0.0, -1.0 / a[i] ** 2]])
                K = D @ fixed.mirror[i] @ se2.rot2(-float(yaw[i])) / s[i]
                Jm[sel, :, lay.aspect_idx[i]] = -np.einsum("ij,nj->ni", K, g[sel])
            if lay.yaw_idx[i] >= 0:
                Jm[sel, :, lay.yaw_idx[i]] = np.einsum("ij,nj->ni", Ainv[i] @ _J, g[sel])
                o = lay.origin_idx[i]
                Jm[sel, :, o : o + 2] = Ainv[i]
        # placement lines
        base = lay.line_idx + 3 * self.plc
        for k in range(2):
            Jm[rows, :, base + k] = -Ai[:, :, k]
        dd = np.stack([-np.sin(lines[self.plc, 2]), np.cos(lines[self.plc, 2])], axis=-1)
        Jm[rows, :, base + 2] = -np.einsum("nij,nj->ni", Ai, self.rho[:, None] * dd)
        return Jm.reshape(2 * n, lay.size)


def _levenberg_marquardt(
    problem: _Problem, x0: Array, *, max_iterations: int = 50
) -> tuple[Array, Array]:
    """Minimise the squared pixel residuals; returns ``(x, J)`` at the optimum."""
    x = x0.copy()
    e = problem.residual(x)[0].ravel()
    cost = float(e @ e)
    lam = 1e-6
    J = problem.jacobian(x)
    for _ in range(max_iterations):
        H = J.T @ J
        gvec = J.T @ e
        scale = np.sqrt(np.maximum(np.diag(H), 1e-300))
        Hs = H / np.outer(scale, scale)
        gs = gvec / scale
        improved = False
        for _ in range(20):
            try:
                step = -np.linalg.solve(Hs + lam * np.eye(len(x)), gs) / scale
            except np.linalg.LinAlgError:
                lam *= 10.0
                continue
            x_new = x + step
            e_new = problem.residual(x_new)[0].ravel()
            cost_new = float(e_new @ e_new)
            if cost_new <= cost:
                improved = True
                break
            lam *= 10.0
        if not improved:
            break
        rel = (cost - cost_new) / max(cost, 1e-300)
        x, e, cost = x_new, e_new, cost_new
        lam = max(lam / 10.0, 1e-12)
        J = problem.jacobian(x)
        if rel < 1e-12 or float(np.max(np.abs(step) / np.maximum(np.abs(x), 1e-9))) < 1e-12:
            break
    return x, J
