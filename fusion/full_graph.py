"""The ``full`` mode's graph: plain iSAM2 over every pose, with the graph kept for batch work.

:class:`visiodometry.fusion.smoother.Smoother` in ``mode="full"`` adds its factors here.
Beside iSAM2 this keeps a copy of every factor (removed ones as empty slots) and every
initial value, so that the same graph can be solved in one batch (Levenberg-Marquardt,
:meth:`FullGraph.solve_batch`: GTSAM's oracle for iSAM2) and its marginals computed from the
whole graph at the end (:meth:`FullGraph.poses_and_marginals`). Poses are
``(x_m, y_m, theta_rad)``; covariances in GTSAM's local coordinates ``(x, y, theta)``.
GTSAM's ``RuntimeError`` is passed on: the smoother turns it into its own error.
"""

from __future__ import annotations

from typing import Any

import gtsam
import numpy as np
import numpy.typing as npt
from gtsam.symbol_shorthand import X

Array = npt.NDArray[np.float64]


class FullGraph:
    """iSAM2 over the whole graph, with a copy of its factors and initial values.

    Parameters
    ----------
    params
        iSAM2's parameters (``gtsam.ISAM2Params``).
    factorization
        ``"QR"`` or ``"CHOLESKY"``, as in ``params``: also used for the marginals and the
        batch solve.
    """

    def __init__(self, params: Any, factorization: str) -> None:
        self.isam: Any = gtsam.ISAM2(params)
        self.graph: Any = gtsam.NonlinearFactorGraph()
        self.initial: Any = gtsam.Values()
        self.factorization = factorization

    def update(self, g: Any, v: Any, remove: list[int]) -> Any:
        """One iSAM2 update with new factors ``g``, new values ``v`` and the factor slots
        ``remove`` taken out; returns iSAM2's result (the new factors' slots)."""
        result = self.isam.update(g, v, remove)
        for i in range(g.size()):
            self.graph.add(g.at(i))
        for idx in remove:
            self.graph.remove(idx)
        if v.size():
            self.initial.insert(v)
        return result

    def relinearize(self) -> None:
        """One iSAM2 update without new factors that relinearises every variable past the
        threshold now, whatever ``relinearizeSkip``."""
        up = gtsam.ISAM2UpdateParams()
        up.force_relinearize = True
        self.isam.update(gtsam.NonlinearFactorGraph(), gtsam.Values(), up)

    def estimate(self, i: int) -> Array:
        """iSAM2's estimate of pose ``i`` as ``(x_m, y_m, theta_rad)``."""
        p = self.isam.calculateEstimatePose2(X(i))
        return np.array([p.x(), p.y(), p.theta()])

    def marginal_covariance(self, i: int) -> Array:
        """iSAM2's marginal covariance of pose ``i`` (local coordinates)."""
        return np.asarray(self.isam.marginalCovariance(X(i)))

    def active_graph(self) -> Any:
        """The factors in the graph now (the slots of removed ones left out)."""
        graph = gtsam.NonlinearFactorGraph()
        for i in range(self.graph.size()):
            f = self.graph.at(i)
            if f is not None:
                graph.add(f)
        return graph

    def marginals(self, graph: Any, values: Any) -> Any:
        """Marginals of ``graph`` at ``values``: ``gtsam.Marginals`` or, where its Cholesky
        fails (long chains), one batch QR elimination by iSAM2 at the same point."""
        if self.factorization == "CHOLESKY":
            return gtsam.Marginals(graph, values)
        params = gtsam.ISAM2Params()
        params.setFactorization("QR")
        isam = gtsam.ISAM2(params)
        isam.update(graph, values)
        return isam

    def poses_and_marginals(
        self, n: int, values: Any = None, graph: Any = None
    ) -> tuple[Array, Array]:
        """Poses ``(n, 3)`` of ``values`` (default iSAM2's best estimate) and their
        marginal covariances ``(n, 3, 3)`` from the whole graph at those values."""
        est = self.isam.calculateBestEstimate() if values is None else values
        marg = self.marginals(self.active_graph() if graph is None else graph, est)
        poses = np.array([[p.x(), p.y(), p.theta()] for p in (est.atPose2(X(i)) for i in range(n))])
        covs = np.array([marg.marginalCovariance(X(i)) for i in range(n)])
        return poses, covs

    def solve_batch(
        self, n: int, *, max_iterations: int, relative_tolerance: float
    ) -> tuple[Array, Array, int, float]:
        """Levenberg-Marquardt on the same graph from the same initial values.

        Uses the same factorisation as iSAM2 (``MULTIFRONTAL_QR`` or
        ``MULTIFRONTAL_CHOLESKY``). Returns the poses ``(n, 3)``, their marginal covariances
        ``(n, 3, 3)``, the iterations taken and the final error of the graph.
        """
        graph = self.active_graph()
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(int(max_iterations))
        params.setRelativeErrorTol(relative_tolerance)
        params.setAbsoluteErrorTol(0.0)
        params.setLinearSolverType(
            "MULTIFRONTAL_QR" if self.factorization == "QR" else "MULTIFRONTAL_CHOLESKY"
        )
        opt = gtsam.LevenbergMarquardtOptimizer(graph, self.initial, params)
        est = opt.optimize()
        poses, covs = self.poses_and_marginals(n, est, graph)
        return poses, covs, int(opt.iterations()), float(graph.error(est))
