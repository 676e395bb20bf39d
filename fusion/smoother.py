"""The factor graph: wheel and exteroceptive ``BetweenFactorPose2`` chains in iSAM2.

One pose per step stamp (``X(0)`` at the first step's start, ``X(k + 1)`` at step ``k``'s
end), a prior on the first; per step a wheel factor and, when the step is valid, an
exteroceptive factor between consecutive poses; optional absolute factors (a prior on a
pose, a relative pose between any two such as the paper's surveyed start-to-end pose, a
return-to-start constraint). Noise models are the steps' covariances in GTSAM's local
coordinates (``gtsam.noiseModel.Gaussian.Covariance``).

Two modes:

``fixed_lag`` (default)
    ``gtsam.IncrementalFixedLagSmoother`` keeps the poses of the last ``lag_s`` seconds and
    marginalises older ones into a prior, so memory and per-step cost stay flat however long
    the run. Each pose's estimate and marginal covariance are recorded when it is added (and
    re-read if a factor touching it is later replaced): on a chain of relative factors,
    later relative measurements each bring a new unknown and carry no information about
    earlier poses, so this filtering marginal *is* the smoothed one. Absolute factors that
    reach outside the window are not possible here.
``full``
    Plain iSAM2 over the whole graph: absolute factors anywhere, the batch
    Levenberg-Marquardt solve of the same graph (:meth:`Smoother.solve_batch`). Per-step
    cost grows with the length of the run (measured: ~8,000 poses/s at 5,000 poses falling
    to ~900 poses/s at 20,000), so it is meant for runs of up to some 10^4 poses.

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

from calibration.errors import InputError, VisiodometryError
from datasets.trajectory import Trajectory
from fusion.steps import covariance_problem

Array = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

MODES = ("fixed_lag", "full")
FACTORIZATIONS = ("QR", "CHOLESKY")


class SmootherError(VisiodometryError):
    """The smoother could not solve the graph (for example Cholesky on an ill-posed chain)."""


class _Growable:
    """Amortised append/overwrite of per-pose rows."""

    def __init__(self, shape: tuple[int, ...], dtype: Any = float) -> None:
        self.data = np.empty((1024, *shape), dtype=dtype)
        self.n = 0

    def set(self, i: int, value: Any) -> None:
        if i >= self.data.shape[0]:
            new = np.empty((2 * (i + 1), *self.data.shape[1:]), dtype=self.data.dtype)
            new[: self.n] = self.data[: self.n]
            self.data = new
        self.data[i] = value
        self.n = max(self.n, i + 1)

    def view(self) -> npt.NDArray[Any]:
        return self.data[: self.n]


def _gaussian(cov: Array, what: str, *, check: bool = True) -> Any:
    c = np.asarray(cov, dtype=float)
    if check:
        problem = covariance_problem(c)
        if problem is not None:
            raise InputError(f"{what}: {problem}")
    return gtsam.noiseModel.Gaussian.Covariance(c)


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
    """

    def __init__(
        self,
        *,
        mode: str = "fixed_lag",
        lag_s: float = 3.0,
        factorization: str = "QR",
        wheel_kernel: tuple[str, float] | None = None,
        relinearize_threshold: float = 1e-4,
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
        self._t0_ns: int | None = None
        self._n_poses = 0
        self._last_pose = gtsam.Pose2()
        self._wheel_factor: dict[int, int] = {}  # step -> factor index
        self._oldest_kept = 0
        self.replaced = 0

    # ------------------------------------------------------------------ building

    @property
    def n_poses(self) -> int:
        """Number of poses in the chain so far."""
        return self._n_poses

    @property
    def last_stamp_ns(self) -> int | None:
        """Stamp of the newest pose."""
        return int(self._stamps.data[self._n_poses - 1]) if self._n_poses else None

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
        self._last_pose = gtsam.Pose2(*p)
        self._record(0, int(stamp_ns))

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
        if not self._n_poses:
            raise InputError("smoother: call start() before add_step()")
        last = self.last_stamp_ns
        if last is not None and stamp_ns_end <= last:
            raise InputError(
                f"smoother: step {self._n_poses - 1} ends at {stamp_ns_end} ns, not after the "
                f"previous pose at {last} ns"
            )
        k = self._n_poses - 1  # step index, from pose k to pose k + 1
        g = gtsam.NonlinearFactorGraph()
        guess = None
        has_wheel = wheel_motion is not None
        if ext_motion is not None:
            m = np.asarray(ext_motion, dtype=float)
            model = _gaussian(
                np.asarray(ext_cov, dtype=float), f"step {k} covariance", check=not validated
            )
            g.add(gtsam.BetweenFactorPose2(X(k), X(k + 1), gtsam.Pose2(*m), model))
            guess = gtsam.Pose2(*m)
        if has_wheel:
            wm = np.asarray(wheel_motion, dtype=float)
            model = self._kernel(
                _gaussian(
                    np.asarray(wheel_cov, dtype=float),
                    f"step {k} wheel covariance",
                    check=not validated,
                )
            )
            g.add(gtsam.BetweenFactorPose2(X(k), X(k + 1), gtsam.Pose2(*wm), model))
            if guess is None:
                guess = gtsam.Pose2(*wm)
        if guess is None:
            raise InputError(f"step {k}: neither an exteroceptive motion nor wheel data")
        v = gtsam.Values()
        init = self._last_pose.compose(guess)
        v.insert(X(k + 1), init)
        t = (int(stamp_ns_end) - int(self._t0_ns or 0)) * 1e-9
        result = self._update(g, v, {X(k + 1): t}, [])
        if has_wheel:
            self._wheel_factor[k] = int(result.getNewFactorsIndices()[g.size() - 1])
        self._n_poses += 1
        self._record(k + 1, int(stamp_ns_end))
        self._prune()
        return k

    def replace_wheel_factor(self, step: int, motion: npt.ArrayLike, cov: npt.ArrayLike) -> bool:
        """Swap step ``step``'s wheel factor for one with ``(motion, cov)``.

        Used to down-weight a slipping wheel after the detector has seen the slip. Returns
        False when the step has no wheel factor or has left the fixed-lag window.
        """
        old = self._wheel_factor.get(step)
        if old is None or (self.mode == "fixed_lag" and step < self._oldest_kept):
            return False
        g = gtsam.NonlinearFactorGraph()
        model = self._kernel(
            _gaussian(np.asarray(cov, dtype=float), f"step {step} wheel covariance")
        )
        g.add(
            gtsam.BetweenFactorPose2(
                X(step), X(step + 1), gtsam.Pose2(*np.asarray(motion, dtype=float)), model
            )
        )
        result = self._update(g, gtsam.Values(), {}, [old])
        self._wheel_factor[step] = int(result.getNewFactorsIndices()[0])
        self.replaced += 1
        # Every pose after the step moves with it: re-read them.
        for i in range(step + 1, self._n_poses):
            self._record(i, int(self._stamps.data[i]))
        return True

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
        t_new = (int(self._stamps.data[newest]) - int(self._t0_ns or 0)) * 1e-9
        while self._oldest_kept < newest:
            t_old = (int(self._stamps.data[self._oldest_kept]) - int(self._t0_ns or 0)) * 1e-9
            if t_new - t_old < self.lag_s * 0.9:
                break
            self._wheel_factor.pop(self._oldest_kept, None)
            self._oldest_kept += 1

    def _record(self, i: int, stamp_ns: int) -> None:
        pose = self.estimate(i)
        self._stamps.set(i, stamp_ns)
        self._poses.set(i, pose)
        self._covs.set(i, self.marginal_covariance(i))
        if i == self._n_poses - 1 or i == self._n_poses:
            self._last_pose = gtsam.Pose2(*pose)

    # ------------------------------------------------------------------ queries

    def estimate(self, index: int | None = None) -> Array:
        """Current estimate of pose ``index`` (default the newest) as ``(x, y, theta)``."""
        i = self._n_poses - 1 if index is None else int(index)
        if self._lag is not None:
            if i < self._oldest_kept and i < self._poses.n:
                return np.array(self._poses.data[i])
            p = self._lag.calculateEstimatePose2(X(i))
        else:
            p = self._isam.calculateEstimatePose2(X(i))
        return np.array([p.x(), p.y(), p.theta()])

    def marginal_covariance(self, index: int | None = None) -> Array:
        """Current marginal covariance of pose ``index`` (default the newest), local coordinates."""
        i = self._n_poses - 1 if index is None else int(index)
        if self._lag is not None:
            if i < self._oldest_kept and i < self._covs.n:
                return np.array(self._covs.data[i])
            return np.asarray(self._lag.marginalCovariance(X(i)))
        return np.asarray(self._isam.marginalCovariance(X(i)))

    def trajectory(self) -> Trajectory:
        """All poses so far with their covariances.

        ``fixed_lag``: as recorded (module docstring). ``full``: every estimate re-read from
        iSAM2 and every marginal from the whole graph (``gtsam.Marginals`` on iSAM2's
        estimate, the same linear system), so absolute factors added late reach all poses.
        """
        n = self._n_poses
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
            self._last_pose = gtsam.Pose2(*self._poses.data[self._n_poses - 1])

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
