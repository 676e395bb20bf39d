"""Wheel odometry with its noise model, on the exteroceptive source's stamps.

Encoders and the exteroceptive source sample at different instants and rates, so the
(already unwrapped) wheel angles are interpolated linearly to each step's start and end
stamp. Per wheel ``w`` and step, the rolled distance is ``ds_w = r_w * dphi_w``. The wheels
are integrated at their own rate: each encoder interval inside a step is its own exact arc
(:func:`visiodometry.core.kinematics.arc_motion`), and the step's motion is their composition. A
step usually holds one or two encoder intervals and the composition differs from one arc
over the step by far less than a tick; but across a gap in the exteroceptive source (a
camera drop-out of seconds), one arc over the whole gap would replace the path driven by a
circle through its ends.

Noise model (per wheel, per step from stamp ``a`` to stamp ``b``)::

    var_w = q_w(a) + q_w(b) + k_dist * |ds_w|

* ``q_w(t)``: quantisation of the interpolated angle. Each encoder reading is off by a
  uniform rounding error of one tick ``d_w`` (metres per tick, variance ``d_w^2 / 12``);
  the value at ``t``, interpolated with weight ``lam`` between two readings, has variance
  ``((1 - lam)^2 + lam^2) * d_w^2 / 12``.
* ``k_dist * |ds_w|``: random rolling error that grows with distance (Borenstein and Feng
  1996; Siegwart and Nourbakhsh §5.2.4), ``k_dist`` in m^2 per m.

Wheels measure no sideways motion, so the factor also carries a skid allowance on the
sideways component: ``var_lat = k_lat * (|ds_left| + |ds_right|) / 2 + var_lat_floor``.
The motion covariance of one arc is ``J diag(var_left, var_right) J^T``
(:func:`visiodometry.core.kinematics.arc_motion_jacobian`), expressed in GTSAM's local coordinates
of the measured motion (rotate the translation rows by ``R(dtheta)^T``), plus ``var_lat`` on
the local sideways axis. For a step of several encoder intervals, each interval ``p`` has
its own distance variance ``k_dist * |ds_w,p|`` (the step's first and last also carry the
quantisation of the step's end stamps), carried to the step's end through the adjoint of
the rest of the step, ``Ad(R_p^-1) L_p`` with ``R_p`` the motion from the interval's end
to the step's end (a perturbation ``Exp(xi)`` of one interval is ``Exp(Ad(R_p^-1) xi)`` of
the step). The rounding of the readings inside a step moves a tick from one interval to
the next: it cancels in each wheel's distance and in the heading, and is left out.

Adjacent steps share an endpoint, so their quantisation errors are anti-correlated: summed
over many steps the true error stays within a tick, while independent factors let it grow.
The factor graph therefore over-states the long-run quantisation drift of the wheels (a
conservative choice); slip detection over a window (:mod:`visiodometry.fusion.slip`) uses the exact
variance of the window's endpoints instead.

Defaults are for a Pioneer-like robot (195 mm wheels, 500 ticks per revolution: about
1.2 mm per tick; :func:`visiodometry.core.rig.default_rig`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from visiodometry.core import kinematics, se2
from visiodometry.core.errors import InputError
from visiodometry.core.rig import Wheels
from visiodometry.fusion.steps import InputProblems

Array = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]

WHEEL_NAMES = ("left", "right")


@dataclass(frozen=True)
class WheelNoise:
    """Parameters of the wheel noise model (module docstring).

    Attributes
    ----------
    distance_var_m2_per_m
        ``k_dist``: variance per metre rolled, per wheel. Default ``2.5e-7`` (0.5 mm after
        1 m, 0.12 mm over a 6 cm window).
    lateral_var_m2_per_m
        ``k_lat``: sideways skid allowance per metre travelled. Default ``2.5e-7``.
    lateral_var_floor_m2
        Sideways variance per step even at rest. Default ``(20 um)^2``.
    tick_m
        Metres per encoder tick ``(left, right)``; ``None`` takes
        :attr:`visiodometry.core.rig.Wheels.metres_per_tick`; ``(0, 0)`` for angle sources
        without quantisation.
    max_gap_s
        A step whose stamps fall between two encoder readings further apart than this (or
        outside the readings) has no wheel data.
    """

    distance_var_m2_per_m: float = 2.5e-7
    lateral_var_m2_per_m: float = 2.5e-7
    lateral_var_floor_m2: float = (2.0e-5) ** 2
    tick_m: tuple[float, float] | None = None
    max_gap_s: float = 0.25

    def __post_init__(self) -> None:
        for name in ("distance_var_m2_per_m", "lateral_var_m2_per_m", "lateral_var_floor_m2"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise InputError(f"wheel noise: {name} must be a finite number >= 0, got {v!r}")
        if self.lateral_var_floor_m2 <= 0:
            raise InputError("wheel noise: lateral_var_floor_m2 must be > 0 (wheels see no skid)")
        if not (math.isfinite(self.max_gap_s) and self.max_gap_s > 0):
            raise InputError(f"wheel noise: max_gap_s must be > 0, got {self.max_gap_s!r}")

    def ticks(self, wheels: Wheels) -> tuple[float, float]:
        """Metres per tick, left and right."""
        return self.tick_m if self.tick_m is not None else wheels.metres_per_tick


@dataclass(frozen=True, eq=False)
class WheelAngles:
    """Cleaned encoder readings: int64 stamps and unwrapped wheel angles (rad).

    What wheel odometry works on: the stamps strictly increasing, the angles finite and
    unwrapped (a counter's wrap-around undone), in radians of each wheel's rotation.

    Not to be confused with :class:`visiodometry.datasets.model.WheelSamples`, the readings
    as a recording holds them: raw counters that wrap (``units="ticks"``) or angles
    (``units="rad"``), with the topic and the joint names, neither checked for order nor
    cleaned. :meth:`visiodometry.datasets.model.WheelSamples.angles` turns a recording's
    readings into angles, :func:`clean_samples` checks them into this type. The two were
    both called ``WheelSamples``; they are two stages of the data (as recorded, as used),
    so the names say which.

    Attributes
    ----------
    stamps_ns
        ``(n,)`` int64 stamps (ns).
    left_rad, right_rad
        ``(n,)`` unwrapped angles (rad) of the left and right wheel.
    """

    stamps_ns: IntArray
    left_rad: Array
    right_rad: Array

    @classmethod
    def from_ticks(
        cls,
        stamps_ns: npt.ArrayLike,
        left_ticks: npt.ArrayLike,
        right_ticks: npt.ArrayLike,
        *,
        wheels: Wheels,
    ) -> WheelAngles:
        """Wheel angles from raw (possibly wrapping) counter readings.

        Uses :func:`visiodometry.core.kinematics.ticks_to_angle` with the rig's ticks per
        revolution and counter width; angles start at 0.
        """
        return cls(
            np.asarray(stamps_ns, dtype=np.int64),
            kinematics.ticks_to_angle(left_ticks, wheels.ticks_per_rev, wheels.counter_bits),
            kinematics.ticks_to_angle(right_ticks, wheels.ticks_per_rev, wheels.counter_bits),
        )

    def __len__(self) -> int:
        return int(self.stamps_ns.shape[0])


def clean_samples(
    stamps_ns: npt.ArrayLike,
    left_rad: npt.ArrayLike,
    right_rad: npt.ArrayLike,
    *,
    after_ns: int | None = None,
    problems: InputProblems | None = None,
    first_index: int = 0,
) -> WheelAngles:
    """Validate encoder readings; drop (and count) NaN and out-of-order ones.

    Shapes must agree (else :class:`InputError`). A reading with a NaN or infinite angle, or
    whose stamp is not later than the previous kept one (or than ``after_ns``), is dropped
    and counted in ``problems`` with its index.
    """
    t = np.asarray(stamps_ns)
    if t.ndim != 1 or not (t.dtype.kind in "iu" or t.size == 0):
        raise InputError("wheel samples: stamps_ns must be a 1-D integer array (nanoseconds)")
    t = t.astype(np.int64)
    left = np.asarray(left_rad, dtype=float)
    right = np.asarray(right_rad, dtype=float)
    if left.shape != t.shape or right.shape != t.shape:
        raise InputError(
            f"wheel samples: stamps_ns {t.shape}, left_rad {left.shape} and right_rad "
            f"{right.shape} must have the same length"
        )
    finite = np.isfinite(left) & np.isfinite(right)
    # A finite reading is kept if it is later than every finite reading before it (the
    # running maximum of finite stamps is the latest kept stamp) and than ``after_ns``.
    lowest = np.iinfo(np.int64).min
    running = np.maximum.accumulate(np.where(finite, t, lowest)) if t.size else t
    before = np.concatenate([[lowest], running[:-1]]) if t.size else t
    if after_ns is not None:
        before = np.maximum(before, after_ns)
    ordered = t > before
    keep = finite & ordered
    if problems is not None and not keep.all():
        for i in np.flatnonzero(~finite):
            problems.note(
                "wheel sample not finite",
                f"wheel sample {first_index + int(i)} (stamp {int(t[i])} ns): NaN or infinite "
                "wheel angle, sample skipped",
            )
        for i in np.flatnonzero(finite & ~ordered):
            problems.note(
                "wheel sample out of order",
                f"wheel sample {first_index + int(i)} (stamp {int(t[i])} ns): stamp not after "
                "the previous sample's, sample skipped",
            )
    return WheelAngles(t[keep], left[keep], right[keep])


@dataclass(frozen=True, eq=False)
class WheelSteps:
    """Wheel odometry over ``n`` steps (arrays with a leading step axis).

    ``ds_m`` is ``(n, 2)`` rolled distance (left, right); ``quant_var_start_m2`` and
    ``quant_var_end_m2`` the quantisation variances of the two endpoint readings,
    ``dist_var_m2`` the distance-proportional variance (all ``(n, 2)``); ``lateral_var_m2``
    ``(n,)`` the skid allowance; ``motion`` ``(n, 3)`` and ``cov`` ``(n, 3, 3)`` the motion
    (the encoder intervals' exact arcs, composed) and its covariance in local coordinates;
    ``cov_by_wheel`` ``(n, 2, 3, 3)`` the parts of ``cov`` due to each wheel's distance
    variance (``cov`` is their sum plus ``lateral_var_m2`` on the local sideways axis), so
    that a wheel's variance can be scaled (:func:`scaled_wheel_covariance`);
    ``has_data`` ``(n,)`` whether encoder
    readings cover the step (elsewhere the other fields are NaN); ``just_outside`` ``(n,)``
    whether a step without data lacks it only because its stamps lie just outside the
    readings (:meth:`WheelOdometry.just_outside`): the two sensors started or stopped at
    slightly different instants.
    """

    ds_m: Array
    quant_var_start_m2: Array
    quant_var_end_m2: Array
    dist_var_m2: Array
    lateral_var_m2: Array
    motion: Array
    cov: Array
    cov_by_wheel: Array
    has_data: BoolArray
    just_outside: BoolArray

    @property
    def var_m2(self) -> Array:
        """``(n, 2)`` total per-wheel distance variance of each step."""
        return self.quant_var_start_m2 + self.quant_var_end_m2 + self.dist_var_m2

    def __len__(self) -> int:
        return int(self.has_data.shape[0])


def wheel_motion_covariance(
    ds_m: Array, var_m2: Array, lateral_var_m2: Array, wheelbase_m: float
) -> tuple[Array, Array]:
    """Exact-arc motion ``(n, 3)`` and its covariance ``(n, 3, 3)`` in local coordinates.

    ``ds_m`` and ``var_m2`` are ``(n, 2)`` (left, right), ``lateral_var_m2`` ``(n,)``
    (module docstring gives the model). Used for the wheel factors and, with inflated
    variances, for down-weighted ones.
    """
    dl, dr = ds_m[:, 0], ds_m[:, 1]
    motion = kinematics.arc_motion(dl, dr, wheelbase_m)
    J = kinematics.arc_motion_jacobian(dl, dr, wheelbase_m)  # (n, 3, 2)
    cov_xyt = np.einsum("nij,nj,nkj->nik", J, var_m2, J)
    c, s = np.cos(motion[:, 2]), np.sin(motion[:, 2])
    M = np.zeros((len(dl), 3, 3))
    # local coordinates: delta_xy = R(dtheta)^T d(x, y), delta_theta = d(theta)
    M[:, 0, 0], M[:, 0, 1], M[:, 1, 0], M[:, 1, 1], M[:, 2, 2] = c, s, -s, c, 1.0
    cov = np.einsum("nij,njk,nlk->nil", M, cov_xyt, M)
    cov[:, 1, 1] += lateral_var_m2
    return motion, 0.5 * (cov + np.transpose(cov, (0, 2, 1)))


def _local_arc_jacobian(ds_m: Array, wheelbase_m: float) -> tuple[Array, Array]:
    """Exact arcs ``(n, 3)`` of ``ds_m`` ``(n, 2)`` and their ``(n, 3, 2)`` Jacobians with
    respect to ``(ds_left, ds_right)`` in the arcs' local coordinates."""
    dl, dr = ds_m[:, 0], ds_m[:, 1]
    motion = kinematics.arc_motion(dl, dr, wheelbase_m)
    J = kinematics.arc_motion_jacobian(dl, dr, wheelbase_m)
    c, s = np.cos(motion[:, 2]), np.sin(motion[:, 2])
    L = J.copy()
    L[:, 0] = c[:, None] * J[:, 0] + s[:, None] * J[:, 1]
    L[:, 1] = -s[:, None] * J[:, 0] + c[:, None] * J[:, 1]
    return motion, L


def scaled_wheel_covariance(
    cov_by_wheel: Array, lateral_var_m2: Array, scale: Array, lateral_scale: Array
) -> Array:
    """The wheel motion covariance ``(n, 3, 3)`` with each wheel's distance variance
    multiplied by ``scale`` ``(n, 2)`` and the skid allowance by ``lateral_scale`` ``(n,)``
    (down-weighting a slipping wheel; :class:`WheelSteps` gives the parts)."""
    cov: Array = np.einsum("nw,nwij->nij", scale, cov_by_wheel)
    cov[:, 1, 1] += lateral_scale * lateral_var_m2
    return 0.5 * (cov + np.transpose(cov, (0, 2, 1)))


class WheelOdometry:
    """Wheel angles interpolated to exteroceptive stamps, with the noise model.

    Readings may be added in chunks as a recording streams (:meth:`add_samples`,
    :meth:`add_ticks`); :meth:`forget_before` drops readings no longer needed, so memory
    stays bounded on long runs.

    Parameters
    ----------
    wheels
        Radii, wheelbase and encoder resolution (:class:`visiodometry.core.rig.Wheels`).
    noise
        The noise model's parameters.
    """

    def __init__(self, wheels: Wheels, *, noise: WheelNoise | None = None) -> None:
        self.wheels = wheels
        self.noise = noise if noise is not None else WheelNoise()
        self.problems = InputProblems()
        self._t = np.zeros(0, dtype=np.int64)
        self._left = np.zeros(0)
        self._right = np.zeros(0)
        self._n_seen = 0
        self._last_ticks: tuple[int, int] | None = None
        self._tick_angle = (0.0, 0.0)

    @property
    def samples(self) -> WheelAngles:
        """The readings currently held."""
        return WheelAngles(self._t, self._left, self._right)

    def add_samples(
        self, stamps_ns: npt.ArrayLike, left_rad: npt.ArrayLike, right_rad: npt.ArrayLike
    ) -> None:
        """Append unwrapped wheel angles (rad); bad readings are skipped and counted."""
        after = int(self._t[-1]) if self._t.size else None
        s = clean_samples(
            stamps_ns,
            left_rad,
            right_rad,
            after_ns=after,
            problems=self.problems,
            first_index=self._n_seen,
        )
        self._n_seen += int(np.asarray(stamps_ns).shape[0])
        self._t = np.concatenate([self._t, s.stamps_ns])
        self._left = np.concatenate([self._left, s.left_rad])
        self._right = np.concatenate([self._right, s.right_rad])

    def add_ticks(
        self, stamps_ns: npt.ArrayLike, left_ticks: npt.ArrayLike, right_ticks: npt.ArrayLike
    ) -> None:
        """Append raw counter readings; wrap-around is undone across chunks.

        Angles continue from the previous chunk (:func:`visiodometry.core.kinematics.unwrap_counter`
        on the previous reading followed by the new ones).
        """
        lt = np.asarray(left_ticks, dtype=np.int64).reshape(-1)
        rt = np.asarray(right_ticks, dtype=np.int64).reshape(-1)
        if lt.shape != rt.shape:
            raise InputError("wheel ticks: left and right must have the same length")
        if lt.size == 0:
            return
        k = 2.0 * math.pi / self.wheels.ticks_per_rev
        bits = self.wheels.counter_bits
        if self._last_ticks is None:
            lc = kinematics.unwrap_counter(lt, bits)
            rc = kinematics.unwrap_counter(rt, bits)
            left = (lc - lc[0]) * k
            right = (rc - rc[0]) * k
        else:
            pl, pr = self._last_ticks
            lc = kinematics.unwrap_counter(np.concatenate([[pl], lt]), bits)
            rc = kinematics.unwrap_counter(np.concatenate([[pr], rt]), bits)
            left = self._tick_angle[0] + (lc[1:] - lc[0]) * k
            right = self._tick_angle[1] + (rc[1:] - rc[0]) * k
        self._last_ticks = (int(lt[-1]), int(rt[-1]))
        self._tick_angle = (float(left[-1]), float(right[-1]))
        self.add_samples(stamps_ns, left, right)

    def forget_before(self, stamp_ns: int) -> None:
        """Drop readings no longer needed for stamps at or after ``stamp_ns``."""
        i = int(np.searchsorted(self._t, stamp_ns, side="right")) - 1
        if i > 0:
            # a copy once most of the arrays is dropped (a view would keep them whole): the
            # readings of a long run given at once shrink as the run goes on
            keep = np.array if 2 * i > self._t.size else np.asarray
            self._t = keep(self._t[i:])
            self._left = keep(self._left[i:])
            self._right = keep(self._right[i:])

    def angles_at(self, stamps_ns: npt.ArrayLike) -> tuple[Array, Array, BoolArray]:
        """Interpolated angles ``(n, 2)``, quantisation variances ``(n, 2)`` (m^2), coverage.

        ``covered[i]`` is False where ``stamps_ns[i]`` lies outside the readings or in a gap
        longer than ``noise.max_gap_s``.
        """
        s = np.asarray(stamps_ns, dtype=np.int64).reshape(-1)
        n = s.shape[0]
        ang = np.full((n, 2), np.nan)
        qv = np.full((n, 2), np.nan)
        t = self._t
        if t.size == 0:
            return ang, qv, np.zeros(n, dtype=bool)
        i = np.clip(np.searchsorted(t, s, side="right") - 1, 0, max(t.size - 2, 0))
        j = np.minimum(i + 1, t.size - 1)
        span = (t[j] - t[i]).astype(float)
        exact = s == t[i]
        exact_end = s == t[j]
        inside = (s >= t[0]) & (s <= t[-1])
        gap_ok = span <= self.noise.max_gap_s * 1e9
        covered = inside & (gap_ok | exact | exact_end)
        lam = np.where(span > 0, (s - t[i]).astype(float) / np.where(span > 0, span, 1.0), 0.0)
        lam = np.clip(lam, 0.0, 1.0)
        for w, a in enumerate((self._left, self._right)):
            ang[:, w] = a[i] + lam * (a[j] - a[i])
        tick_l, tick_r = self.noise.ticks(self.wheels)
        weight = (1.0 - lam) ** 2 + lam**2
        qv[:, 0] = weight * tick_l**2 / 12.0
        qv[:, 1] = weight * tick_r**2 / 12.0
        ang[~covered] = np.nan
        qv[~covered] = np.nan
        return ang, qv, covered

    def just_outside(self, stamps_ns: npt.ArrayLike) -> BoolArray:
        """Stamps before the first reading or after the last by at most ``noise.max_gap_s``.

        Such a stamp has no wheel data (angles cannot be extrapolated), but it is what two
        sensors that start or stop recording a fraction of a sampling period apart give,
        not a gap in the readings: the first camera frame before the first encoder reading.
        """
        s = np.asarray(stamps_ns, dtype=np.int64).reshape(-1)
        t = self._t
        if t.size == 0:
            return np.zeros(s.shape[0], dtype=bool)
        gap_ns = self.noise.max_gap_s * 1e9
        before = (s < t[0]) & ((t[0] - s) <= gap_ns)
        after = (s > t[-1]) & ((s - t[-1]) <= gap_ns)
        return np.asarray(before | after)

    def steps(self, stamp_ns_start: npt.ArrayLike, stamp_ns_end: npt.ArrayLike) -> WheelSteps:
        """Wheel odometry between each pair of stamps (vectorised over steps)."""
        a = np.asarray(stamp_ns_start, dtype=np.int64).reshape(-1)
        b = np.asarray(stamp_ns_end, dtype=np.int64).reshape(-1)
        if a.shape != b.shape:
            raise InputError("wheel steps: start and end stamps must have the same length")
        ang_a, qa, ca = self.angles_at(a)
        ang_b, qb, cb = self.angles_at(b)
        has = ca & cb
        outside = ~has & (ca | self.just_outside(a)) & (cb | self.just_outside(b))
        r = np.array([self.wheels.radius_left_m, self.wheels.radius_right_m])
        ds = (ang_b - ang_a) * r
        dist_var = self.noise.distance_var_m2_per_m * np.abs(ds)
        lat_var = (
            self.noise.lateral_var_m2_per_m * 0.5 * (np.abs(ds[:, 0]) + np.abs(ds[:, 1]))
            + self.noise.lateral_var_floor_m2
        )
        n = a.shape[0]
        motion = np.full((n, 3), np.nan)
        cov = np.full((n, 3, 3), np.nan)
        by_wheel = np.full((n, 2, 3, 3), np.nan)
        if has.any():
            m, bw = self._composed(a[has], b[has], ang_a[has], ang_b[has], qa[has], qb[has])
            motion[has], by_wheel[has] = m, bw
            cov[has] = scaled_wheel_covariance(
                bw, lat_var[has], np.ones((int(has.sum()), 2)), np.ones(int(has.sum()))
            )
        return WheelSteps(ds, qa, qb, dist_var, lat_var, motion, cov, by_wheel, has, outside)

    def _composed(
        self, a: IntArray, b: IntArray, ang_a: Array, ang_b: Array, qa: Array, qb: Array
    ) -> tuple[Array, Array]:
        """Motions ``(n, 3)`` of steps ``a -> b`` as the composition of the exact arcs of
        the encoder intervals inside each, and the per-wheel parts ``(n, 2, 3, 3)`` of their
        covariance (module docstring), vectorised over all intervals of all steps."""
        t = self._t
        wb = self.wheels.wheelbase_m
        r = np.array([self.wheels.radius_left_m, self.wheels.radius_right_m])
        n = a.shape[0]
        lo = np.searchsorted(t, a, side="right")  # first reading after the start
        inner = np.maximum(np.searchsorted(t, b, side="left") - lo, 0)  # readings inside
        npts = inner + 2
        first = np.concatenate([[0], np.cumsum(npts)[:-1]])  # each step's first point
        last = first + npts - 1
        ang = np.empty((int(npts.sum()), 2))
        ang[first], ang[last] = ang_a, ang_b
        if inner.any():
            of = np.repeat(np.arange(n), inner)
            within = np.arange(of.size) - np.repeat(np.cumsum(inner) - inner, inner)
            pos = first[of] + 1 + within
            ang[pos, 0] = self._left[lo[of] + within]
            ang[pos, 1] = self._right[lo[of] + within]
        # interval p runs from point p to point p + 1 of its step
        starts = np.ones(ang.shape[0], dtype=bool)
        starts[last] = False
        p0 = np.flatnonzero(starts)
        step = np.repeat(np.arange(n), inner + 1)
        ds = (ang[p0 + 1] - ang[p0]) * r
        arc, L = _local_arc_jacobian(ds, wb)
        # heading at each interval's start, relative to the step's start (exact arcs: linear
        # in the wheel distances)
        rel = (ang[p0] - ang[first][step]) * r
        phi = (rel[:, 1] - rel[:, 0]) / wb
        c, s = np.cos(phi), np.sin(phi)
        wx = c * arc[:, 0] - s * arc[:, 1]
        wy = s * arc[:, 0] + c * arc[:, 1]
        head = first - np.arange(n)  # each step's first interval
        total_d = (ang_b - ang_a) * r
        theta = (total_d[:, 1] - total_d[:, 0]) / wb
        motion = np.stack([np.add.reduceat(wx, head), np.add.reduceat(wy, head), theta], axis=1)
        # each interval's end pose in the step's frame, and the rest of the step from there
        cx, cy = np.cumsum(wx), np.cumsum(wy)
        before = np.concatenate([[0.0], cx])[head][step], np.concatenate([[0.0], cy])[head][step]
        ends = np.stack([cx - before[0], cy - before[1], phi + arc[:, 2]], axis=1)
        G = se2.adjoint(se2.between(motion[step], ends)) @ L  # (P, 3, 2)
        var = self.noise.distance_var_m2_per_m * np.abs(ds)
        var[head] += qa
        var[last - np.arange(1, n + 1)] += qb  # each step's last interval
        parts = np.einsum("piw,pw,pjw->pwij", G, var, G)
        return motion, np.add.reduceat(parts, head, axis=0)


def wheel_steps(
    samples: WheelAngles,
    stamp_ns_start: npt.ArrayLike,
    stamp_ns_end: npt.ArrayLike,
    wheels: Wheels,
    *,
    noise: WheelNoise | None = None,
) -> WheelSteps:
    """Batch form of :class:`WheelOdometry`: wheel steps from all readings at once."""
    odo = WheelOdometry(wheels, noise=noise)
    odo.add_samples(samples.stamps_ns, samples.left_rad, samples.right_rad)
    return odo.steps(stamp_ns_start, stamp_ns_end)


__all__ = [
    "WHEEL_NAMES",
    "WheelAngles",
    "WheelNoise",
    "WheelOdometry",
    "WheelSteps",
    "clean_samples",
    "scaled_wheel_covariance",
    "wheel_motion_covariance",
    "wheel_steps",
]
