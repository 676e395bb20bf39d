"""The factor graph: wheel and exteroceptive ``BetweenFactorPose2`` chains in iSAM2.

One pose per step stamp (``X(0)`` at the first step's start, ``X(k + 1)`` at step ``k``'s
end), a prior on the first; per step a wheel factor and, when the step is valid, an
exteroceptive factor between consecutive poses; optional absolute factors (a prior on a
pose, a relative pose between any two such as the paper's surveyed start-to-end pose, a
return-to-start constraint). Noise models are the steps' covariances in GTSAM's local
coordinates, given to GTSAM as their information (:func:`covariance_model`).

Poses come in blocks (:meth:`Smoother.add_steps`, one iSAM2 update per stretch of poses; a
block of one step is one update of one pose: the same chain to iSAM2's relinearisation
noise, measured 4e-10 m and 1e-9 relative in the covariances).

The module is the smoother itself (over 500 lines: this docstring and :class:`Smoother`'s
two modes, which share the chain's bookkeeping and recording); the algebra of the chain
beside iSAM2 is in
:mod:`visiodometry.fusion.chain` (re-exported here: :func:`covariance_model`,
:func:`chain_covariances`, :func:`local_jacobian`), the ``full`` mode's graph and batch solve
in :mod:`visiodometry.fusion.full_graph`, the per-pose rows in :mod:`visiodometry.fusion._rows`.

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

from visiodometry.core.errors import InputError, VisiodometryError
from visiodometry.core.spool import Spool, SpoolColumns, release, row_blocks
from visiodometry.core.trajectory import Trajectory
from visiodometry.fusion._rows import Growable, Recent
from visiodometry.fusion.chain import (
    chain_covariances,
    covariance_model,
    fused_steps,
    gaussian_model,
    local_jacobian,
    window_poses,
)
from visiodometry.fusion.full_graph import FullGraph
from visiodometry.fusion.steps import covariance_problem, covariances_ok

Array = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

MODES = ("fixed_lag", "full")
FACTORIZATIONS = ("QR", "CHOLESKY")


__all__ = [
    "FACTORIZATIONS",
    "MODES",
    "BatchSolution",
    "Smoother",
    "SmootherError",
    "chain_covariances",
    "covariance_model",
    "local_jacobian",
]


class SmootherError(VisiodometryError):
    """The smoother could not solve the graph (for example Cholesky on an ill-posed chain)."""


def _check_block(
    k0: int,
    previous_ns: int,
    t: IntArray,
    ec: Array,
    ev: npt.NDArray[np.bool_],
    wc: Array,
    wv: npt.NDArray[np.bool_],
    *,
    validated: bool,
) -> None:
    """Check a block of steps ``k0 ..`` ending at ``t`` (ns) after the newest pose's stamp
    ``previous_ns``: stamps increasing, a factor per step and, unless ``validated``, every
    used covariance symmetric positive definite. The first problem raises
    :class:`visiodometry.core.errors.InputError` naming the step."""
    prev = np.concatenate([[previous_ns], t[:-1]])
    if not bool(np.all(t > prev)):
        j = int(np.flatnonzero(t <= prev)[0])
        raise InputError(
            f"smoother: step {k0 + j} ends at {int(t[j])} ns, not after the previous pose "
            f"at {int(prev[j])} ns"
        )
    if not bool(np.all(ev | wv)):
        j = int(np.flatnonzero(~ev & ~wv)[0])
        raise InputError(f"step {k0 + j}: neither an exteroceptive motion nor wheel data")
    if validated:
        return
    for flags, cov, what in ((ev, ec, "covariance"), (wv, wc, "wheel covariance")):
        rows = np.flatnonzero(flags)
        if rows.size > 4:  # vectorised, then the first bad one named
            rows = rows[~covariances_ok(cov[rows])]
        for j in rows.tolist():
            problem = covariance_problem(cov[j])
            if problem is not None:
                raise InputError(f"step {k0 + j} {what}: {problem}")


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
        self._full: FullGraph | None = None
        self._lag: Any = None
        if mode == "full":
            self._full = FullGraph(params, factorization)
        else:
            self._lag = gtsam.IncrementalFixedLagSmoother(self.lag_s, params)
        self._stamps = Growable((), np.int64)
        self._poses = Growable((3,))
        self._covs = Growable((3, 3))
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
        self._ext_z = Recent((3,))
        self._ext_info = Recent((3, 3))
        self._wheel_z = Recent((3,))
        self._wheel_info = Recent((3, 3))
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
        g.add(gtsam.PriorFactorPose2(X(0), gtsam.Pose2(*p), gaussian_model(c, "start pose prior")))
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
        """Add ``n`` poses in a row, with one smoother update per stretch of poses; returns
        the index of the first new step (the step from the newest pose to the first new one).

        Step ``k`` of the block ends at ``stamps_ns_end[k]``; its exteroceptive factor is
        ``(ext_motion[k], ext_cov[k])`` where ``ext_valid[k]``, its wheel factor
        ``(wheel_motion[k], wheel_cov[k])`` where ``wheel_valid[k]`` (rows that are not used
        may hold anything). New poses are initialised by composing the newest estimate with
        each step's exteroceptive motion (or wheel motion without one). ``fixed_lag``: one
        update per stretch of at most ``0.95 lag_s`` (so that none of its poses is
        marginalised before it is recorded); ``full``: one update.

        The result differs from blocks of one step (one update per pose) only by iSAM2's
        relinearisation noise (each update takes one Gauss-Newton step from different
        linearisation points): measured about 1e-10 m and a relative 1e-6 in the
        covariances.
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
            raise InputError("smoother: call start() before add_steps()")
        k0 = self._n_poses - 1  # step index of the first new step, from pose k0 to k0 + 1
        if n == 0:
            return k0
        _check_block(k0, int(self._stamps.row(k0)), t, ec, ev, wc, wv, validated=validated)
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

        Pose ``k + 1`` is initialised at the estimate of pose ``k`` composed with the step's
        exteroceptive motion (else its wheel motion), where the estimate of pose ``k`` is
        predicted by composing the steps' fused motions (the information-weighted mean of
        the two: what iSAM2 finds for a pose that nothing follows yet). So the linearisation
        points are those of stretches of one pose but for second-order terms.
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
            fused_steps(em[last], info_e[last], ev[last], wm[last], info_w[last], wv[last])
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
            model = gaussian_model(c[r], f"step {step} wheel covariance")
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
            assert self._full is not None
            return self._full.update(g, v, remove)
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
                poses = window_poses(self._lag.calculateEstimate(), anchor + 1, last + 1)
            if m == 1 or self.wheel_kernel is not None:
                covs = np.array(
                    [self._lag.marginalCovariance(X(i)) for i in range(anchor + 1, last + 1)]
                )
            else:
                covs = chain_covariances(
                    self._covs.row(anchor),
                    window_poses(self._lag.getLinearizationPoint(), anchor, last + 1),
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
        if self._full is not None:
            return self._full.estimate(i)
        if i < self._oldest_kept and i < self._poses.n:
            return self._recorded("poses", self._poses, i)
        p = self._lag.calculateEstimatePose2(X(i))
        return np.array([p.x(), p.y(), p.theta()])

    def marginal_covariance(self, index: int | None = None) -> Array:
        """Current marginal covariance of pose ``index`` (default the newest), local coordinates."""
        i = self._n_poses - 1 if index is None else int(index)
        if self._full is not None:
            return self._full.marginal_covariance(i)
        if i < self._oldest_kept and i < self._covs.n:
            return self._recorded("covs", self._covs, i)
        return np.asarray(self._lag.marginalCovariance(X(i)))

    def trajectory(self) -> Trajectory:
        """All poses so far with their covariances.

        ``fixed_lag``: as recorded (module docstring). ``full``: every estimate re-read from
        iSAM2 and every marginal from the whole graph (``gtsam.Marginals`` on iSAM2's
        estimate, the same linear system), so absolute factors added late reach all poses.
        """
        n = self._n_poses
        if self._spool is not None and self._done is not None:
            return self._spooled_trajectory(self._spool, self._done)
        if self._full is None or n == 0:
            return Trajectory(
                self._stamps.view().copy(), self._poses.view().copy(), self._covs.view().copy()
            )
        poses, covs = self._full.poses_and_marginals(n)
        return Trajectory(self._stamps.view().copy(), poses, covs)

    def _recorded(self, key: str, rows: Growable, i: int) -> Array:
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
                gaussian_model(np.asarray(cov, dtype=float), "pose prior"),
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
                gaussian_model(np.asarray(cov, dtype=float), "relative pose constraint"),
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
            if self._full is not None:
                try:
                    self._full.relinearize()
                except RuntimeError as err:
                    raise SmootherError(f"iSAM2 refinement failed: {err}") from err
            else:
                self._update(gtsam.NonlinearFactorGraph(), gtsam.Values(), {}, [])
        if self.mode == "full":
            for i in range(self._n_poses):
                self._poses.set(i, self.estimate(i))
            self._last_pose = gtsam.Pose2(*self._poses.row(self._n_poses - 1))

    # ------------------------------------------------------------------ batch

    def solve_batch(
        self, *, max_iterations: int = 100, relative_tolerance: float = 1e-14
    ) -> BatchSolution:
        """Levenberg-Marquardt on the same graph, from the same initial values, with marginals.

        Uses the same factorisation as iSAM2 (``MULTIFRONTAL_QR`` or ``MULTIFRONTAL_CHOLESKY``;
        :meth:`visiodometry.fusion.full_graph.FullGraph.solve_batch`).
        """
        self._require_full("the batch solve")
        assert self._full is not None
        try:
            poses, covs, iterations, error = self._full.solve_batch(
                self._n_poses,
                max_iterations=max_iterations,
                relative_tolerance=relative_tolerance,
            )
        except RuntimeError as err:
            msg = str(err).split("\n\n")[0].strip().replace("\n", " ")
            raise SmootherError(f"batch Levenberg-Marquardt failed: {msg}") from err
        return BatchSolution(Trajectory(self._stamps.view().copy(), poses, covs), iterations, error)
