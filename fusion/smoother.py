"""The factor graph: wheel and exteroceptive ``BetweenFactorPose2`` chains in iSAM2.

One pose per step stamp (``X(0)`` at the first step's start, ``X(k + 1)`` at step ``k``'s
end), a prior on the first; per step a wheel factor and, when the step is valid, an
exteroceptive factor between consecutive poses; optional absolute factors (a prior on a
pose, a relative pose between any two such as the paper's surveyed start-to-end pose, a
return-to-start constraint). Noise models are the steps' covariances in GTSAM's local
coordinates, given to GTSAM as their information (:func:`covariance_model`).

Poses come one at a time (:meth:`Smoother.add_step`, one iSAM2 update each) or in blocks
(:meth:`Smoother.add_steps`, one update per stretch: what the applications use; the same
chain to iSAM2's relinearisation noise, measured 4e-10 m and 1e-9 relative in the
covariances).

Two modes:

``fixed_lag`` (default)
    ``gtsam.IncrementalFixedLagSmoother`` keeps the poses of the last ``lag_s`` seconds and
    marginalises older ones into a prior, so its memory and per-step cost stay flat however
    long the run. Each pose's estimate and marginal covariance are recorded when it is added
    (and re-read if a factor touching it is later replaced; with a spool, those of poses
    that have left the window go to disk, so the record does not grow in memory either):
    on a chain of relative factors,
    later relative measurements each bring a new unknown and carry no information about
    earlier poses, so this filtering marginal *is* the smoothed one. The covariances of a
    stretch are propagated from the marginal of the pose before it through the steps'
    factors in closed form (:func:`chain_covariances`: the linear system iSAM2 holds, equal
    to its ``marginalCovariance`` to 1e-10, at a fraction of the cost). Absolute factors
    that reach outside the window are not possible here.
``full``
    Plain iSAM2 over the whole graph: absolute factors anywhere, the batch
    Levenberg-Marquardt solve of the same graph (:meth:`Smoother.solve_batch`); marginals
    are computed from the whole graph at the end (:meth:`Smoother.trajectory`). Per-step
    cost grows with the length of the run (measured on a chain with both factors per
    step: one pose per update ~1,300 poses/s at 5,000 poses, ~370 at 20,000; in blocks of
    128 ~37,000 and ~29,000), so it is meant for runs of up to some 10^4 to 10^5 poses.

Factorisation: QR by default. GTSAM's default Cholesky forms the information matrix, which
squares the condition number of the whitened Jacobian; on a straight chain the lateral
position uncertainty grows with the cube of the distance while each step's information stays
fixed, and with visiodometry-grade steps (a few um and 1e-5 rad) Cholesky reports an
indeterminant system after about 5,000 poses (60 m of straight driving at 12 mm per step;
earlier with a weaker prior or longer steps, never on circles, where position uncertainty
grows only linearly). The fixed-lag smoother fails at the very same pose, because the
marginal prior it carries holds the same ill-conditioned information. QR factors the
Jacobian itself and does not fail; its per-step cost is the same within the measurement.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import gtsam
import numpy as np
import numpy.typing as npt
from gtsam.symbol_shorthand import X

from visiodometry.core import se2
from visiodometry.core.errors import InputError, VisiodometryError
from visiodometry.core.spool import Spool, SpoolColumns, release, row_blocks
from visiodometry.core.trajectory import Trajectory
from visiodometry.fusion.steps import covariance_problem, covariances_ok

Array = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

MODES = ("fixed_lag", "full")
FACTORIZATIONS = ("QR", "CHOLESKY")


class SmootherError(VisiodometryError):
    """The smoother could not solve the graph (for example Cholesky on an ill-posed chain)."""


class _Growable:
    """Amortised append/overwrite of per-pose rows ``first .. n - 1`` (the rows before
    ``first`` were taken away with :meth:`take_before`)."""

    def __init__(self, shape: tuple[int, ...], dtype: Any = float) -> None:
        self.data = np.empty((1024, *shape), dtype=dtype)
        self.first = 0
        self.n = 0

    def _fit(self, end: int) -> None:
        if end - self.first > self.data.shape[0]:
            new = np.empty((2 * (end - self.first), *self.data.shape[1:]), dtype=self.data.dtype)
            held = self.n - self.first
            new[:held] = self.data[:held]
            self.data = new

    def set(self, i: int, value: Any) -> None:
        self._fit(i + 1)
        self.data[i - self.first] = value
        self.n = max(self.n, i + 1)

    def set_rows(self, i: int, rows: npt.NDArray[Any]) -> None:
        end = i + rows.shape[0]
        self._fit(end)
        self.data[i - self.first : end - self.first] = rows
        self.n = max(self.n, end)

    def row(self, i: int) -> Any:
        return self.data[i - self.first]

    def rows(self, i0: int, i1: int) -> npt.NDArray[Any]:
        return self.data[i0 - self.first : i1 - self.first]

    def view(self) -> npt.NDArray[Any]:
        """The rows held (all of them unless some were taken)."""
        return self.data[: self.n - self.first]

    def take_before(self, i: int) -> npt.NDArray[Any]:
        """Remove rows ``first .. i - 1`` and return them."""
        taken: npt.NDArray[Any] = self.data[: i - self.first].copy()
        held = self.n - i
        self.data[:held] = self.data[i - self.first : self.n - self.first].copy()
        self.first = i
        return taken


class _Recent:
    """Rows of consecutive indices ``first .. end - 1``; old rows are dropped in bulk."""

    def __init__(self, shape: tuple[int, ...]) -> None:
        self.first = 0
        self.end = 0
        self.buf = np.zeros((256, *shape))

    def put(self, i: int, rows: Array) -> None:
        """Rows from index ``i`` on (anything held from ``i`` on is replaced)."""
        lo = max(0, i - self.first)
        hi = lo + rows.shape[0]
        if hi > self.buf.shape[0]:
            new = np.zeros((2 * hi, *self.buf.shape[1:]))
            new[:lo] = self.buf[:lo]
            self.buf = new
        self.buf[lo:hi] = rows
        self.end = self.first + hi

    def get(self, i0: int, i1: int) -> Array:
        return self.buf[i0 - self.first : i1 - self.first]

    def set(self, i: int, row: Array) -> None:
        self.buf[i - self.first] = row

    def drop_before(self, i: int) -> None:
        n = self.end - i
        if i - self.first >= 512 and n >= 0:
            self.buf[:n] = self.buf[i - self.first : self.end - self.first].copy()
            self.first = i


def _gaussian(cov: Array, what: str, *, check: bool = True) -> Any:
    c = np.asarray(cov, dtype=float)
    if check:
        problem = covariance_problem(c)
        if problem is not None:
            raise InputError(f"{what}: {problem}")
    return covariance_model(c)


def covariance_model(cov: Array) -> Any:
    """The Gaussian noise model of ``cov`` exactly as given.

    Not GTSAM's "smart" default, which takes a covariance whose off-diagonal entries are
    all below 1e-9 in magnitude for a diagonal one: visiodometry-grade covariances (entries
    of 1e-13 to 1e-11) would lose their correlations there. And made from the information
    (NumPy's inverse, symmetrised), not with ``Gaussian.Covariance``: for a covariance of
    condition number 1e12 (a one-camera step, whose rotation variance is a million times
    its translation variances, :func:`visiodometry.vision.motion.solve_one_camera_batch`) GTSAM's
    own inversion gives 4,000 times the information along its loose direction (measured),
    NumPy's within 1e-6 of it.
    """
    info = np.linalg.inv(np.asarray(cov, dtype=float))
    return gtsam.noiseModel.Gaussian.Information(0.5 * (info + info.T), False)


def _window_poses(values: Any, i0: int, i1: int) -> Array:
    """Poses ``X(i0) .. X(i1 - 1)`` of ``values`` as ``(n, 3)``.

    One bulk read when ``values`` holds exactly the poses ``X(first) .. X(last)`` for some
    range (the fixed-lag window: iSAM2 keeps them in key order), else one read per pose.
    """
    n = int(values.size())
    if n:
        first = gtsam.Symbol(values.keys()[0]).index()
        last = first + n - 1
        if first <= i0 and i1 - 1 <= last and values.exists(X(last)):
            rows: Array = gtsam.utilities.extractPose2(values)
            return np.array(rows[i0 - first : i1 - first])
    return np.array(
        [[p.x(), p.y(), p.theta()] for p in (values.atPose2(X(i)) for i in range(i0, i1))]
    )


def _fused_steps(
    em: Array,
    info_e: Array,
    ev: npt.NDArray[np.bool_],
    wm: Array,
    info_w: Array,
    wv: npt.NDArray[np.bool_],
) -> Array:
    """``(n, 3)`` relative motions that best fit both factors of each step (one Gauss-Newton
    step from the exteroceptive motion ``e``: ``e * Exp(-(W_e + W_w)^-1 W_w Log(w^-1 e))``);
    a step's only motion where it has one."""
    out = np.where(ev[:, None], em, wm)
    both = np.flatnonzero(ev & wv)
    if both.size:
        e, w = em[both], wm[both]
        r = se2.logmap(se2.between(w, e))
        xi = -np.linalg.solve(info_e[both] + info_w[both], (info_w[both] @ r[:, :, None]))
        out[both] = se2.compose(e, se2.expmap(xi[:, :, 0]))
    fused: Array = out
    return fused


_H = 1e-6
# Exp(+h e_i) then Exp(-h e_i), i = x, y, theta: the steps of local_jacobian's differences
_PROBES = se2.expmap(np.concatenate([_H * np.eye(3), -_H * np.eye(3)]))


def local_jacobian(error_pose: Array) -> Array:
    """``(n, 3, 3)`` derivative of ``Log(E Exp(d))`` in ``d`` at ``d = 0``, for ``E =
    Exp(e)`` given as poses ``(n, 3)``.

    The Jacobian of ``BetweenFactorPose2``'s error ``e = Log(z^-1 x_i^-1 x_j)`` in the local
    coordinates of ``x_j`` (GTSAM includes it; it is the identity only at zero error).
    Central differences of :mod:`visiodometry.core.se2`'s exact maps (accurate to about 1e-10),
    all six evaluations in one vectorised pass.
    """
    n = error_pose.shape[0]
    E = np.broadcast_to(error_pose[None], (6, n, 3)).reshape(-1, 3)
    D = np.broadcast_to(_PROBES[:, None], (6, n, 3)).reshape(-1, 3)
    log = se2.logmap(se2.compose(E, D)).reshape(6, n, 3)
    out: Array = np.transpose((log[:3] - log[3:]) / (2.0 * _H), (1, 2, 0))
    return out


def chain_covariances(
    base_cov: Array, lin_poses: Array, factors: list[tuple[Array, Array]]
) -> Array:
    """Marginal covariances along a chain of relative factors, from the first pose's.

    ``lin_poses`` ``(m + 1, 3)`` are the linearisation points of poses ``0 .. m`` and
    ``base_cov`` the marginal covariance of pose 0, in GTSAM's local coordinates;
    ``factors`` holds, per kind of ``BetweenFactorPose2`` between consecutive poses, the
    measurements ``(m, 3)`` (NaN where a step has none) and their information ``(m, 3, 3)``
    (zero where none) as the factors' noise models hold it (``model.information()``).

    Linearised at ``x``, a factor with error ``e = Log(z^-1 h)``, ``h = between(x_k, x_k+1)``,
    constrains ``J (d_k+1 - A_k d_k)`` with ``A_k = Ad(h^-1)`` and ``J`` =
    :func:`local_jacobian` at ``e``. Later factors carry no information about earlier poses,
    so ``S_k+1 = A_k S_k A_k^T + Q_k`` with ``Q_k^-1 = sum_f J_f^T W_f J_f``: iSAM2's
    ``marginalCovariance`` of the same linear system, in closed form. Vectorised in the frame
    of pose 0: with ``G_k = Ad(between(x_0, x_k))`` (so ``A_k = G_k+1^-1 G_k``),
    ``S_k = G_k^-1 (S_0 + sum_{j < k} G_j+1 Q_j G_j+1^T) G_k^-T``. Returns ``(m, 3, 3)`` for
    poses ``1 .. m``.
    """
    step = se2.between(lin_poses[:-1], lin_poses[1:])
    m = step.shape[0]
    z = np.concatenate([f[0] for f in factors])
    w = np.concatenate([f[1] for f in factors])
    used = np.asarray(np.isfinite(z).all(axis=1))
    hx = np.tile(step, (len(factors), 1))
    J = local_jacobian(se2.between(np.where(used[:, None], z, hx), hx))
    info = (np.transpose(J, (0, 2, 1)) @ w @ J).reshape(len(factors), m, 3, 3).sum(axis=0)
    Q = np.linalg.inv(info)
    rel = se2.between(lin_poses[:1], lin_poses[1:])
    G = se2.adjoint(rel)
    acc = base_cov[None] + np.cumsum(G @ Q @ np.transpose(G, (0, 2, 1)), axis=0)
    Gi = se2.adjoint(se2.inverse(rel))
    cov = Gi @ acc @ np.transpose(Gi, (0, 2, 1))
    out: Array = 0.5 * (cov + np.transpose(cov, (0, 2, 1)))
    return out


@dataclass(frozen=True)
class BatchSolution:
    """Levenberg-Marquardt solution of the whole graph with its marginals."""

    trajectory: Trajectory
    iterations: int
    error: float


class Smoother:
    """Incremental smoother over a chain of wheel and exteroceptive steps (module docstring).

    Parameters
    ----------
    mode
        ``"fixed_lag"`` (bounded memory, flat cost) or ``"full"`` (absolute factors, batch).
    lag_s
        Window of the fixed-lag smoother in seconds (must exceed the slip detector's longest
        window so that slipping wheel factors can still be replaced).
    factorization
        ``"QR"`` (default, robust) or ``"CHOLESKY"`` (GTSAM's default; fails on long chains).
    wheel_kernel
        ``None`` or ``("huber", k)`` / ``("cauchy", k)``: robust kernel on wheel factors, ``k``
        in whitened units.
    relinearize_threshold
        iSAM2's relinearisation threshold (tangent-space units).
    spool
        ``fixed_lag``: where the recorded poses go once they have left the window
        (:class:`visiodometry.core.spool.Spool`), so that memory stays flat however long the run;
        :meth:`trajectory` then returns arrays mapped from it. Without one, every pose is
        kept in memory.
    """

    def __init__(
        self,
        *,
        mode: str = "fixed_lag",
        lag_s: float = 3.0,
        factorization: str = "QR",
        wheel_kernel: tuple[str, float] | None = None,
        relinearize_threshold: float = 1e-4,
        spool: Spool | None = None,
    ) -> None:
        if mode not in MODES:
            raise InputError(f"smoother: mode must be one of {MODES}, got {mode!r}")
        if factorization not in FACTORIZATIONS:
            raise InputError(
                f"smoother: factorization must be one of {FACTORIZATIONS}, got {factorization!r}"
            )
        if not (lag_s > 0 and math.isfinite(lag_s)):
            raise InputError(f"smoother: lag_s must be a positive number of seconds, got {lag_s!r}")
        if wheel_kernel is not None and wheel_kernel[0] not in ("huber", "cauchy"):
            raise InputError(
                f"smoother: wheel_kernel must be huber or cauchy, got {wheel_kernel!r}"
            )
        self.mode = mode
        self.lag_s = float(lag_s)
        self.factorization = factorization
        self.wheel_kernel = wheel_kernel
        params = gtsam.ISAM2Params()
        params.setFactorization(factorization)
        params.setRelinearizeThreshold(relinearize_threshold)
        if mode == "fixed_lag":
            # reuse the slots of marginalised factors: without it iSAM2's factor list grows
            # by two entries per step for ever, and so does the cost of some of its scans
            params.findUnusedFactorSlots = True
        self._params = params
        if mode == "full":
            self._isam: Any = gtsam.ISAM2(params)
            self._lag: Any = None
            self._graph = gtsam.NonlinearFactorGraph()
            self._initial = gtsam.Values()
        else:
            self._isam = None
            self._lag = gtsam.IncrementalFixedLagSmoother(self.lag_s, params)
        self._stamps = _Growable((), np.int64)
        self._poses = _Growable((3,))
        self._covs = _Growable((3, 3))
        self._spool = spool if mode == "fixed_lag" else None
        # fixed_lag with a spool: the recorded poses that have left the window
        self._done: SpoolColumns | None = (
            self._spool.columns("smoother_poses") if self._spool is not None else None
        )
        self._t0_ns: int | None = None
        self._n_poses = 0
        self._last_pose = gtsam.Pose2()
        self._wheel_factor: dict[int, int] = {}  # step -> factor index
        # fixed_lag: information of each step's factors, for the covariances of new poses
        self._ext_z = _Recent((3,))
        self._ext_info = _Recent((3, 3))
        self._wheel_z = _Recent((3,))
        self._wheel_info = _Recent((3, 3))
        self._oldest_kept = 0
        self.replaced = 0

    # ------------------------------------------------------------------ building

    @property
    def n_poses(self) -> int:
        """Number of poses in the chain so far."""
        return self._n_poses

    @property
    def oldest_kept(self) -> int:
        """``fixed_lag``: the oldest pose whose factors can still be replaced (0 in ``full``)."""
        return self._oldest_kept

    @property
    def last_stamp_ns(self) -> int | None:
        """Stamp of the newest pose."""
        return int(self._stamps.row(self._n_poses - 1)) if self._n_poses else None

    def start(
        self,
        stamp_ns: int,
        pose: npt.ArrayLike = (0.0, 0.0, 0.0),
        cov: npt.ArrayLike | None = None,
    ) -> None:
        """Create the first pose with a prior (default a near-exact one at the origin)."""
        if self._n_poses:
            raise InputError("smoother: start() called twice")
        p = np.asarray(pose, dtype=float).reshape(3)
        c = np.diag([1e-6, 1e-6, 1e-6]) ** 2 if cov is None else np.asarray(cov, dtype=float)
        g = gtsam.NonlinearFactorGraph()
        g.add(gtsam.PriorFactorPose2(X(0), gtsam.Pose2(*p), _gaussian(c, "start pose prior")))
        v = gtsam.Values()
        v.insert(X(0), gtsam.Pose2(*p))
        self._t0_ns = int(stamp_ns)
        self._update(g, v, {X(0): 0.0}, [])
        self._n_poses = 1
        self._stamps.set(0, int(stamp_ns))
        self._poses.set(0, self.estimate(0))
        self._covs.set(0, self.marginal_covariance(0) if self._lag is not None else np.nan)
        self._last_pose = gtsam.Pose2(*self._poses.row(0))

    def _kernel(self, model: Any) -> Any:
        if self.wheel_kernel is None:
            return model
        name, k = self.wheel_kernel
        est = (
            gtsam.noiseModel.mEstimator.Huber.Create(k)
            if name == "huber"
            else gtsam.noiseModel.mEstimator.Cauchy.Create(k)
        )
        return gtsam.noiseModel.Robust.Create(est, model)

    def add_step(
        self,
        stamp_ns_end: int,
        *,
        ext_motion: npt.ArrayLike | None = None,
        ext_cov: npt.ArrayLike | None = None,
        wheel_motion: npt.ArrayLike | None = None,
        wheel_cov: npt.ArrayLike | None = None,
        validated: bool = False,
    ) -> int:
        """Add a pose at ``stamp_ns_end`` linked to the newest one; returns the step index.

        At least one of the exteroceptive and wheel factors must be given. The new pose is
        initialised by composing the newest estimate with the exteroceptive motion (or the
        wheel motion without one). ``validated=True`` skips the covariance checks (for
        callers that screened their input already).
        """
        # One pose: :meth:`add_steps`'s work without its array handling (a single step is
        # latency-bound).
        if not self._n_poses:
            raise InputError("smoother: call start() before add_step()")
        k = self._n_poses - 1  # step index, from pose k to pose k + 1
        last = int(self._stamps.row(k))
        if stamp_ns_end <= last:
            raise InputError(
                f"smoother: step {k} ends at {stamp_ns_end} ns, not after the previous pose "
                f"at {last} ns"
            )
        if ext_motion is None and wheel_motion is None:
            raise InputError(f"step {k}: neither an exteroceptive motion nor wheel data")
        g = gtsam.NonlinearFactorGraph()
        nan3, zero = np.full((1, 3), np.nan), np.zeros((1, 3, 3))
        ez, ei, wz, wi = nan3, zero, nan3, zero
        ext = wheel = None
        check = not validated
        if ext_motion is not None:
            ez = np.asarray(ext_motion, dtype=float).reshape(1, 3)
            model = _gaussian(np.asarray(ext_cov, dtype=float), f"step {k} covariance", check=check)
            ext = gtsam.Pose2(*ez[0])
            g.add(gtsam.BetweenFactorPose2(X(k), X(k + 1), ext, model))
            ei = np.asarray(model.information())[None]
        if wheel_motion is not None:
            wz = np.asarray(wheel_motion, dtype=float).reshape(1, 3)
            what = f"step {k} wheel covariance"
            model = _gaussian(np.asarray(wheel_cov, dtype=float), what, check=check)
            wheel = gtsam.Pose2(*wz[0])
            g.add(gtsam.BetweenFactorPose2(X(k), X(k + 1), wheel, self._kernel(model)))
            wi = np.asarray(model.information())[None]
        guess = ext if ext is not None else wheel
        if guess is None:  # pragma: no cover - checked above
            raise InputError(f"step {k}: neither an exteroceptive motion nor wheel data")
        v = gtsam.Values()
        v.insert(X(k + 1), pose2=self._last_pose.compose(guess))
        if self._lag is not None:
            self._ext_z.put(k, ez)
            self._ext_info.put(k, ei)
            self._wheel_z.put(k, wz)
            self._wheel_info.put(k, wi)
        t = (int(stamp_ns_end) - int(self._t0_ns or 0)) * 1e-9
        result = self._update(g, v, {X(k + 1): t}, [])
        if wheel is not None:
            self._wheel_factor[k] = int(result.getNewFactorsIndices()[g.size() - 1])
        self._stamps.set(k + 1, int(stamp_ns_end))
        self._n_poses += 1
        self._record_from(k)
        self._prune()
        return k

    def add_steps(
        self,
        stamps_ns_end: npt.ArrayLike,
        *,
        ext_motion: npt.ArrayLike,
        ext_cov: npt.ArrayLike,
        ext_valid: npt.ArrayLike,
        wheel_motion: npt.ArrayLike,
        wheel_cov: npt.ArrayLike,
        wheel_valid: npt.ArrayLike,
        validated: bool = False,
    ) -> int:
        """Add ``n`` poses in a row, as ``n`` calls of :meth:`add_step` would, but with one
        smoother update per stretch of poses; returns the index of the first new step.

        Step ``k`` of the block ends at ``stamps_ns_end[k]``; its exteroceptive factor is
        ``(ext_motion[k], ext_cov[k])`` where ``ext_valid[k]``, its wheel factor
        ``(wheel_motion[k], wheel_cov[k])`` where ``wheel_valid[k]`` (rows that are not used
        may hold anything). New poses are initialised by composing the newest estimate with
        each step's exteroceptive motion (or wheel motion without one). ``fixed_lag``: one
        update per stretch of at most ``0.95 lag_s`` (so that none of its poses is
        marginalised before it is recorded); ``full``: one update.

        The result differs from single steps only by iSAM2's relinearisation noise (each
        update takes one Gauss-Newton step from different linearisation points): measured
        about 1e-10 m and a relative 1e-6 in the covariances.
        """
        t = np.asarray(stamps_ns_end)
        if t.ndim != 1 or not (t.dtype.kind in "iu" or t.size == 0):
            raise InputError("smoother: stamps_ns_end must be a 1-D integer array (nanoseconds)")
        t = t.astype(np.int64)
        n = t.size
        em = np.asarray(ext_motion, dtype=float)
        ec = np.asarray(ext_cov, dtype=float)
        ev = np.asarray(ext_valid, dtype=bool)
        wm = np.asarray(wheel_motion, dtype=float)
        wc = np.asarray(wheel_cov, dtype=float)
        wv = np.asarray(wheel_valid, dtype=bool)
        if not (
            em.shape == wm.shape == (n, 3)
            and ec.shape == wc.shape == (n, 3, 3)
            and ev.shape == wv.shape == (n,)
        ):
            raise InputError(
                f"smoother: {n} steps need motions (n, 3), covariances (n, 3, 3) and flags "
                f"(n,); got {em.shape}, {ec.shape}, {ev.shape}, {wm.shape}, {wc.shape}, "
                f"{wv.shape}"
            )
        if not self._n_poses:
            raise InputError("smoother: call start() before add_step()")
        k0 = self._n_poses - 1  # step index of the first new step, from pose k0 to k0 + 1
        if n == 0:
            return k0
        prev = np.concatenate([self._stamps.rows(k0, k0 + 1), t[:-1]])
        if not bool(np.all(t > prev)):
            j = int(np.flatnonzero(t <= prev)[0])
            raise InputError(
                f"smoother: step {k0 + j} ends at {int(t[j])} ns, not after the previous pose "
                f"at {int(prev[j])} ns"
            )
        if not bool(np.all(ev | wv)):
            j = int(np.flatnonzero(~ev & ~wv)[0])
            raise InputError(f"step {k0 + j}: neither an exteroceptive motion nor wheel data")
        if not validated:
            for flags, cov, what in ((ev, ec, "covariance"), (wv, wc, "wheel covariance")):
                rows = np.flatnonzero(flags)
                if rows.size > 4:  # vectorised, then the first bad one named
                    rows = rows[~covariances_ok(cov[rows])]
                for j in rows.tolist():
                    problem = covariance_problem(cov[j])
                    if problem is not None:
                        raise InputError(f"step {k0 + j} {what}: {problem}")
        t0 = int(self._t0_ns or 0)
        t_s = (t - t0) * 1e-9
        if n == 1:
            self._add_stretch(t, t_s, em, ec, ev, wm, wc, wv)
            return k0
        i = 0
        while i < n:
            j = n
            if self._lag is not None:
                # a stretch shorter than the lag: its first pose is not marginalised by its
                # own update (that pose and the one before it are needed to record it)
                newest = (int(self._stamps.row(self._n_poses - 1)) - t0) * 1e-9
                j = int(np.searchsorted(t_s, newest + 0.95 * self.lag_s, side="right"))
                j = min(n, max(j, i + 1))
            self._add_stretch(
                t[i:j], t_s[i:j], em[i:j], ec[i:j], ev[i:j], wm[i:j], wc[i:j], wv[i:j]
            )
            i = j
        return k0

    def _add_stretch(
        self,
        t: IntArray,
        t_s: Array,
        em: Array,
        ec: Array,
        ev: npt.NDArray[np.bool_],
        wm: Array,
        wc: Array,
        wv: npt.NDArray[np.bool_],
    ) -> None:
        """One update adding the poses at ``t`` (``add_steps`` checked everything).

        Pose ``k + 1`` is initialised as :meth:`add_step` would, at the estimate of pose ``k``
        composed with the step's exteroceptive motion (else its wheel motion), where the
        estimate of pose ``k`` is predicted by composing the steps' fused motions (the
        information-weighted mean of the two: what iSAM2 finds for a pose that nothing
        follows yet). So the linearisation points are those of single steps but for
        second-order terms.
        """
        base = self._n_poses - 1
        n = t.size
        ev_l, wv_l = ev.tolist(), wv.tolist()
        ext_models = [covariance_model(ec[r]) if ev_l[r] else None for r in range(n)]
        wheel_models = [covariance_model(wc[r]) if wv_l[r] else None for r in range(n)]
        # each factor's information as GTSAM holds it, for chain_covariances
        info_e = np.zeros((n, 3, 3))
        info_w = np.zeros((n, 3, 3))
        for r in range(n):
            me, mw = ext_models[r], wheel_models[r]
            if me is not None:
                info_e[r] = me.information()
            if mw is not None:
                info_w[r] = mw.information()
        # (the last step's fused motion would only serve a pose after the stretch)
        last = slice(0, n - 1)
        fused = (
            _fused_steps(em[last], info_e[last], ev[last], wm[last], info_w[last], wv[last])
            if n > 1
            else em[:0]
        )
        g = gtsam.NonlinearFactorGraph()
        v = gtsam.Values()
        stamps: dict[int, float] = {}
        wheel_slots: list[tuple[int, int]] = []
        pose = self._last_pose
        Between, Pose2 = gtsam.BetweenFactorPose2, gtsam.Pose2
        em_l, wm_l, f_l, t_l = em.tolist(), wm.tolist(), fused.tolist(), t_s.tolist()
        for r in range(n):
            k = base + r
            me, mw = ext_models[r], wheel_models[r]
            ext = wheel = None
            if me is not None:
                ext = Pose2(*em_l[r])
                g.add(Between(X(k), X(k + 1), ext, me))
            if mw is not None:
                wheel = Pose2(*wm_l[r])
                wheel_slots.append((k, g.size()))
                g.add(Between(X(k), X(k + 1), wheel, self._kernel(mw)))
            guess = ext if ext is not None else wheel
            if guess is None:  # pragma: no cover - add_steps rejects such steps
                raise RuntimeError(f"step {k}: no factor")
            v.insert(X(k + 1), pose2=pose.compose(guess))
            if r < n - 1:
                pose = pose.compose(Pose2(*f_l[r]))
            stamps[X(k + 1)] = t_l[r]
        if self._lag is not None:
            self._ext_z.put(base, np.where(ev[:, None], em, np.nan))
            self._ext_info.put(base, info_e)
            self._wheel_z.put(base, np.where(wv[:, None], wm, np.nan))
            self._wheel_info.put(base, info_w)
        result = self._update(g, v, stamps, [])
        if wheel_slots:
            new = result.getNewFactorsIndices()
            for k, slot in wheel_slots:
                self._wheel_factor[k] = int(new[slot])
        self._stamps.set_rows(base + 1, t)
        self._n_poses += t.size
        self._record_from(base)
        self._prune()

    def replace_wheel_factor(self, step: int, motion: npt.ArrayLike, cov: npt.ArrayLike) -> bool:
        """Swap step ``step``'s wheel factor for one with ``(motion, cov)``.

        Used to down-weight a slipping wheel after the detector has seen the slip. Returns
        False when the step has no wheel factor or has left the fixed-lag window.
        """
        return bool(
            self.replace_wheel_factors(
                [step],
                np.asarray(motion, dtype=float).reshape(1, 3),
                np.asarray(cov, dtype=float).reshape(1, 3, 3),
            )[0]
        )

    def replace_wheel_factors(
        self, steps: npt.ArrayLike, motions: npt.ArrayLike, covs: npt.ArrayLike
    ) -> npt.NDArray[np.bool_]:
        """:meth:`replace_wheel_factor` for several steps in one update; per step whether
        its factor was replaced."""
        s = np.asarray(steps, dtype=np.int64).reshape(-1)
        m = np.asarray(motions, dtype=float).reshape(-1, 3)
        c = np.asarray(covs, dtype=float).reshape(-1, 3, 3)
        if not (m.shape[0] == c.shape[0] == s.size):
            raise InputError("smoother: replacements need one motion and covariance per step")
        done = np.zeros(s.size, dtype=bool)
        g = gtsam.NonlinearFactorGraph()
        remove: list[int] = []
        infos: list[Array] = []
        for r, step in enumerate(s.tolist()):
            old = self._wheel_factor.get(step)
            if old is None or (self.mode == "fixed_lag" and step < self._oldest_kept):
                continue
            model = _gaussian(c[r], f"step {step} wheel covariance")
            infos.append(np.asarray(model.information()))
            g.add(
                gtsam.BetweenFactorPose2(
                    X(step), X(step + 1), gtsam.Pose2(*m[r]), self._kernel(model)
                )
            )
            remove.append(old)
            done[r] = True
        if not remove:
            return done
        result = self._update(g, gtsam.Values(), {}, remove)
        new = result.getNewFactorsIndices()
        for slot, step in enumerate(s[done].tolist()):
            self._wheel_factor[step] = int(new[slot])
            if self._lag is not None:
                self._wheel_z.set(step, m[done][slot])
                self._wheel_info.set(step, infos[slot])
        self.replaced += len(remove)
        # Every pose after the first replaced step moves with it: re-read them.
        self._record_from(int(s[done].min()))
        return done

    def _update(self, g: Any, v: Any, stamps: dict[int, float], remove: list[int]) -> Any:
        try:
            if self._lag is not None:
                self._lag.update(g, v, stamps, remove)
                return self._lag.getISAM2Result()
            result = self._isam.update(g, v, remove)
            for i in range(g.size()):
                self._graph.add(g.at(i))
            for idx in remove:
                self._graph.remove(idx)
            if v.size():
                self._initial.insert(v)
            return result
        except RuntimeError as err:
            msg = str(err).split("\n\n")[0].strip().replace("\n", " ")
            raise SmootherError(
                f"iSAM2 ({self.factorization}) failed at pose {self._n_poses}: {msg}"
                + ("; use factorization='QR'" if self.factorization == "CHOLESKY" else "")
            ) from err

    def _prune(self) -> None:
        if self._lag is None:
            return
        # Steps whose poses have left the window cannot have their factors replaced.
        newest = self._n_poses - 1
        t0 = int(self._t0_ns or 0)
        stamps = self._stamps
        t_new = (int(stamps.row(newest)) - t0) * 1e-9
        oldest = self._oldest_kept
        # one by one for the few of a single step, at once for the many of a stretch
        while oldest < newest and oldest < self._oldest_kept + 4:
            if t_new - (int(stamps.row(oldest)) - t0) * 1e-9 < self.lag_s * 0.9:
                break
            oldest += 1
        else:
            if oldest < newest:
                t_old = (stamps.rows(oldest, newest) - t0) * 1e-9
                kept = np.flatnonzero(t_new - t_old < self.lag_s * 0.9)
                oldest += int(kept[0]) if kept.size else t_old.size
        for step in range(self._oldest_kept, oldest):
            self._wheel_factor.pop(step, None)
        self._oldest_kept = oldest
        for store in (self._ext_z, self._ext_info, self._wheel_z, self._wheel_info):
            store.drop_before(self._oldest_kept)
        if self._done is not None and self._oldest_kept - self._stamps.first >= 512:
            # poses before the window are final (only those in it are ever recorded
            # again): to the spool, in bulk
            keep = self._oldest_kept
            self._done.add(
                stamps=self._stamps.take_before(keep),
                poses=self._poses.take_before(keep),
                covs=self._covs.take_before(keep),
            )

    def _record_from(self, anchor: int) -> None:
        """Record the estimates and marginal covariances of poses ``anchor + 1 ..`` (newest).

        ``fixed_lag``: the estimates in one read of the window; the covariances (more than
        one pose) by propagating the anchor's marginal through the steps' factors
        (:func:`chain_covariances`, the very linear system iSAM2 holds), else as iSAM2's
        ``marginalCovariance`` of each pose (one pose, or robust wheel factors, whose
        weights depend on the residuals). ``full``: estimates only (:meth:`trajectory`
        computes every marginal from the whole graph at the end).
        """
        last = self._n_poses - 1
        m = last - anchor
        if m <= 0:
            return
        if self._lag is None:
            poses = np.array([self.estimate(i) for i in range(anchor + 1, last + 1)])
            covs = np.full((m, 3, 3), np.nan)
        else:
            if m == 1:
                p = self._lag.calculateEstimatePose2(X(last))
                poses = np.array([[p.x(), p.y(), p.theta()]])
            else:
                poses = _window_poses(self._lag.calculateEstimate(), anchor + 1, last + 1)
            if m == 1 or self.wheel_kernel is not None:
                covs = np.array(
                    [self._lag.marginalCovariance(X(i)) for i in range(anchor + 1, last + 1)]
                )
            else:
                covs = chain_covariances(
                    self._covs.row(anchor),
                    _window_poses(self._lag.getLinearizationPoint(), anchor, last + 1),
                    [
                        (self._ext_z.get(anchor, last), self._ext_info.get(anchor, last)),
                        (self._wheel_z.get(anchor, last), self._wheel_info.get(anchor, last)),
                    ],
                )
        self._poses.set_rows(anchor + 1, poses)
        self._covs.set_rows(anchor + 1, covs)
        self._last_pose = gtsam.Pose2(*poses[-1])

    # ------------------------------------------------------------------ queries

    def estimate(self, index: int | None = None) -> Array:
        """Current estimate of pose ``index`` (default the newest) as ``(x, y, theta)``."""
        i = self._n_poses - 1 if index is None else int(index)
        if self._lag is not None:
            if i < self._oldest_kept and i < self._poses.n:
                return self._recorded("poses", self._poses, i)
            p = self._lag.calculateEstimatePose2(X(i))
        else:
            p = self._isam.calculateEstimatePose2(X(i))
        return np.array([p.x(), p.y(), p.theta()])

    def marginal_covariance(self, index: int | None = None) -> Array:
        """Current marginal covariance of pose ``index`` (default the newest), local coordinates."""
        i = self._n_poses - 1 if index is None else int(index)
        if self._lag is not None:
            if i < self._oldest_kept and i < self._covs.n:
                return self._recorded("covs", self._covs, i)
            return np.asarray(self._lag.marginalCovariance(X(i)))
        return np.asarray(self._isam.marginalCovariance(X(i)))

    def trajectory(self) -> Trajectory:
        """All poses so far with their covariances.

        ``fixed_lag``: as recorded (module docstring). ``full``: every estimate re-read from
        iSAM2 and every marginal from the whole graph (``gtsam.Marginals`` on iSAM2's
        estimate, the same linear system), so absolute factors added late reach all poses.
        """
        n = self._n_poses
        if self._spool is not None and self._done is not None:
            return self._spooled_trajectory(self._spool, self._done)
        if self._lag is not None or n == 0:
            return Trajectory(
                self._stamps.view().copy(), self._poses.view().copy(), self._covs.view().copy()
            )
        est = self._isam.calculateBestEstimate()
        graph = self._active_graph()
        marg = self._marginals(graph, est)
        poses = np.array([[p.x(), p.y(), p.theta()] for p in (est.atPose2(X(i)) for i in range(n))])
        covs = np.array([marg.marginalCovariance(X(i)) for i in range(n)])
        return Trajectory(self._stamps.view().copy(), poses, covs)

    def _recorded(self, key: str, rows: _Growable, i: int) -> Array:
        """The recorded row ``i`` of ``rows`` (from the spool once it has gone there)."""
        if i < rows.first and self._done is not None:
            return np.array(self._done.read(key, i, i + 1)[0])
        return np.array(rows.row(i))

    def _spooled_trajectory(self, spool: Spool, done: SpoolColumns) -> Trajectory:
        """All recorded poses (``done``'s, then the window's) as one trajectory mapped from
        a new table of ``spool``."""
        out = spool.columns("trajectory")
        for a, b in row_blocks(done.rows("stamps")):
            out.add(**{k: done.read(k, a, b) for k in ("stamps", "poses", "covs")})
        out.add(stamps=self._stamps.view(), poses=self._poses.view(), covs=self._covs.view())
        traj = Trajectory(
            out.get("stamps", (), np.int64), out.get("poses", (3,)), out.get("covs", (3, 3))
        )
        out.close()
        # the trajectory's checks read its stamps and poses through the maps: let go of
        # those pages again
        release(traj.stamps_ns)
        release(traj.poses)
        return traj

    # ------------------------------------------------------------------ absolute factors

    def _require_full(self, what: str) -> None:
        if self.mode != "full":
            raise InputError(
                f"smoother: {what} needs mode='full' (the fixed-lag window has dropped old poses)"
            )

    def add_pose_prior(self, index: int, pose: npt.ArrayLike, cov: npt.ArrayLike) -> None:
        """An absolute prior on pose ``index`` (e.g. a surveyed position)."""
        self._require_full("an absolute pose prior")
        g = gtsam.NonlinearFactorGraph()
        g.add(
            gtsam.PriorFactorPose2(
                X(int(index)),
                gtsam.Pose2(*np.asarray(pose, dtype=float)),
                _gaussian(np.asarray(cov, dtype=float), "pose prior"),
            )
        )
        self._update(g, gtsam.Values(), {}, [])

    def add_relative_pose(self, i: int, j: int, motion: npt.ArrayLike, cov: npt.ArrayLike) -> None:
        """A measured pose of ``j`` in the frame of ``i`` (``BetweenFactorPose2``)."""
        self._require_full("a relative pose constraint")
        if not (0 <= i < self._n_poses and 0 <= j < self._n_poses and i != j):
            raise InputError(
                f"relative pose constraint: poses {i} and {j} are not both in the graph"
            )
        g = gtsam.NonlinearFactorGraph()
        g.add(
            gtsam.BetweenFactorPose2(
                X(int(i)),
                X(int(j)),
                gtsam.Pose2(*np.asarray(motion, dtype=float)),
                _gaussian(np.asarray(cov, dtype=float), "relative pose constraint"),
            )
        )
        self._update(g, gtsam.Values(), {}, [])

    def add_surveyed_end_pose(self, motion: npt.ArrayLike, cov: npt.ArrayLike) -> None:
        """The surveyed start-to-end pose of the paper's ground truth (§4.1, fig. 5)."""
        self.add_relative_pose(0, self._n_poses - 1, motion, cov)

    def add_return_to_start(self, cov: npt.ArrayLike) -> None:
        """The run ended where it started: identity between the first and the newest pose."""
        self.add_relative_pose(0, self._n_poses - 1, np.zeros(3), cov)

    def refine(self, iterations: int = 3) -> None:
        """Extra iSAM2 updates without new factors (relinearise after absolute factors)."""
        for _ in range(int(iterations)):
            if self._isam is not None:
                # relinearise every variable past the threshold now, whatever relinearizeSkip
                up = gtsam.ISAM2UpdateParams()
                up.force_relinearize = True
                try:
                    self._isam.update(gtsam.NonlinearFactorGraph(), gtsam.Values(), up)
                except RuntimeError as err:
                    raise SmootherError(f"iSAM2 refinement failed: {err}") from err
            else:
                self._update(gtsam.NonlinearFactorGraph(), gtsam.Values(), {}, [])
        if self.mode == "full":
            for i in range(self._n_poses):
                self._poses.set(i, self.estimate(i))
            self._last_pose = gtsam.Pose2(*self._poses.row(self._n_poses - 1))

    # ------------------------------------------------------------------ batch

    def _active_graph(self) -> Any:
        graph = gtsam.NonlinearFactorGraph()
        for i in range(self._graph.size()):
            f = self._graph.at(i)
            if f is not None:
                graph.add(f)
        return graph

    def _marginals(self, graph: Any, values: Any) -> Any:
        """Marginals of ``graph`` at ``values``: ``gtsam.Marginals`` or, where its Cholesky
        fails (long chains), one batch QR elimination by iSAM2 at the same point."""
        if self.factorization == "CHOLESKY":
            return gtsam.Marginals(graph, values)
        params = gtsam.ISAM2Params()
        params.setFactorization("QR")
        isam = gtsam.ISAM2(params)
        isam.update(graph, values)
        return isam

    def solve_batch(
        self, *, max_iterations: int = 100, relative_tolerance: float = 1e-14
    ) -> BatchSolution:
        """Levenberg-Marquardt on the same graph, from the same initial values, with marginals.

        Uses the same factorisation as iSAM2 (``MULTIFRONTAL_QR`` or ``MULTIFRONTAL_CHOLESKY``).
        """
        self._require_full("the batch solve")
        graph = self._active_graph()
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(int(max_iterations))
        params.setRelativeErrorTol(relative_tolerance)
        params.setAbsoluteErrorTol(0.0)
        params.setLinearSolverType(
            "MULTIFRONTAL_QR" if self.factorization == "QR" else "MULTIFRONTAL_CHOLESKY"
        )
        try:
            opt = gtsam.LevenbergMarquardtOptimizer(graph, self._initial, params)
            est = opt.optimize()
            marg = self._marginals(graph, est)
        except RuntimeError as err:
            msg = str(err).split("\n\n")[0].strip().replace("\n", " ")
            raise SmootherError(f"batch Levenberg-Marquardt failed: {msg}") from err
        n = self._n_poses
        poses = np.array([[p.x(), p.y(), p.theta()] for p in (est.atPose2(X(i)) for i in range(n))])
        covs = np.array([marg.marginalCovariance(X(i)) for i in range(n)])
        return BatchSolution(
            Trajectory(self._stamps.view().copy(), poses, covs),
            int(opt.iterations()),
            float(graph.error(est)),
        )
