"""Slip detection: disagreement between the wheels and an exteroceptive odometry source.

Definitions (per step, DESIGN.md "Wheels, slip, fusion"):

* The exteroceptive motion ``M`` implies the arc length travelled by each wheel's contact
  point and a sideways skid, ``(g_left, g_right, skid) = contact_distances(M)``
  (:func:`visiodometry.core.kinematics.contact_distances`, the exact inverse of the arc model).
* Slip of wheel ``w`` is ``s_w = ds_w - g_w``: encoder distance minus ground distance,
  positive when the wheel spins, negative when it slides or is dragged. Wheels cannot
  measure sideways motion, so ``skid`` itself is the lateral slip (the contact points lie on
  the axle, so they skid alike: lateral skid belongs to both wheels).
* The step's disagreement is the Mahalanobis distance ``d2 = e^T C^-1 e`` of
  ``e = (s_left, s_right, -skid)`` under ``C = C_wheels + J C_ext J^T`` (``J`` the Jacobian of
  the contact distances in the step's local coordinates, by central differences of the
  foundation's own function), against a chi-square bound with 3 degrees of freedom
  (:func:`visiodometry.fusion.stats.chi2_sf`).

Encoder quantisation makes single steps noisy (one tick, about 1.2 mm, is 10% of a 40 ms
step at 0.3 m/s), but the error of a *sum* of steps is only that of the window's two
endpoint readings. So each channel (left, right, lateral) is tested over sliding windows of
several lengths (``SlipConfig.scales_s``): ``z^2 = (sum s)^2 / var`` with
``var = q(start) + q(end) + sum(rolling + exteroceptive variance)``. Small sustained slip
accumulates in the long windows, large slip shows in the short ones at once.

Hysteresis turns the test into intervals: a channel switches on when the largest ``z^2``
over the scales exceeds the chi-square bound at ``alpha_on`` (1 dof) and off after
``hold_s`` below the bound at ``alpha_off``. The interval's ends are then refined to the
sub-interval that maximises the likelihood ratio of a mean shift, ``(sum s)^2 / sum var``
(a scan statistic), so that the long windows do not smear the ends. Same-kind intervals of
the two wheels that overlap are merged into one interval on both wheels.

Two slow adaptations, both from steps outside any interval and old enough that every window
holding them has been tested: a per-wheel encoder scale over the last ``scale_memory_m`` of
travel (a 0.3 % radius error would otherwise look like sustained slip in the 1 s windows),
and a per-channel noise level, the mean ``z^2`` of the longest window, by which statistics
are divided where it exceeds 1 (a robot noisier than its noise model).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from visiodometry.core import kinematics, se2
from visiodometry.core.columns import Columns
from visiodometry.core.errors import InputError
from visiodometry.core.spool import Spool, SpoolColumns, row_blocks
from visiodometry.fusion.stats import chi2_isf, chi2_sf_array
from visiodometry.fusion.steps import MotionSteps, covariances_ok
from visiodometry.fusion.wheels import WheelSteps

Array = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]

CHANNELS = ("left", "right", "lateral")


@dataclass(frozen=True)
class SlipConfig:
    """Options of the slip detector (module docstring).

    Attributes
    ----------
    scales_s
        Window lengths in seconds (each window holds the steps that end within it).
    alpha_on, alpha_off
        Tail probabilities of the switch-on and switch-off bounds (chi-square, 1 dof).
    alpha_step
        Tail probability below which a single step is flagged as disagreeing (3 dof).
    hold_s
        Time below the switch-off bound before an interval closes.
    merge_gap_s
        Intervals of one channel closer than this are merged.
    peak_window_s
        Window over which the peak slip ratio is measured.
    scale_memory_m
        Travel over which the per-wheel encoder scale is re-estimated from slip-free steps
        (absorbs small wheel radius errors); ``0`` disables it.
    noise_memory_steps
        Steps over which each channel's noise level is re-estimated: the mean of the
        longest window's ``z^2`` over slip-free stretches, which is 1 when the noise model
        is right. Test statistics are divided by it where it exceeds 1, so a robot noisier
        than its :class:`visiodometry.fusion.wheels.WheelNoise` does not raise false alarms; ``0``
        disables it.
    """

    scales_s: tuple[float, ...] = (0.04, 0.12, 0.2, 0.4, 1.0)
    alpha_on: float = 1e-6
    alpha_off: float = 1e-2
    alpha_step: float = 1e-3
    hold_s: float = 0.12
    merge_gap_s: float = 0.2
    peak_window_s: float = 0.2
    scale_memory_m: float = 20.0
    noise_memory_steps: int = 5000

    def __post_init__(self) -> None:
        if not self.scales_s or any(not (s > 0 and math.isfinite(s)) for s in self.scales_s):
            raise InputError("slip config: scales_s must be positive durations in seconds")
        for name in ("alpha_on", "alpha_off", "alpha_step"):
            a = getattr(self, name)
            if not 0 < a < 1:
                raise InputError(f"slip config: {name} must lie in (0, 1), got {a!r}")
        if self.alpha_off < self.alpha_on:
            raise InputError("slip config: alpha_off must be >= alpha_on (hysteresis)")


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


@dataclass(frozen=True)
class SlipInterval:
    """One detected slip interval.

    Attributes
    ----------
    start_ns, end_ns
        Start of its first step and end of its last step.
    wheels
        ``("left",)``, ``("right",)`` or ``("left", "right")``.
    kind
        ``spin`` (wheel rolled more than the ground moved), ``slide`` (less) or ``lateral``.
    peak_ratio, mean_ratio
        Slip ratio (:func:`visiodometry.core.kinematics.slip_ratio`) at its largest over
        ``peak_window_s`` and over the whole interval (averaged over the wheels); for
        ``lateral``, skid per metre travelled.
    displacement_lost_m
        Distance the odometry lost: ``|sum(ds - g)|`` (mean over the wheels) or ``|sum skid|``.
    lost_by_wheel_m
        The same per wheel.
    detected_ns
        End stamp of the step at which the detector first switched on (causal latency).
    first_step, last_step
        Step indices of the interval (inclusive).
    peak_z2
        Largest windowed test statistic inside the interval.
    """

    start_ns: int
    end_ns: int
    wheels: tuple[str, ...]
    kind: str
    peak_ratio: float
    mean_ratio: float
    displacement_lost_m: float
    lost_by_wheel_m: tuple[float, ...]
    detected_ns: int
    first_step: int
    last_step: int
    peak_z2: float

    @property
    def duration_s(self) -> float:
        """Length in seconds."""
        return (self.end_ns - self.start_ns) * 1e-9

    def to_dict(self) -> dict[str, Any]:
        """Plain values for JSON."""
        return {
            "start_ns": self.start_ns,
            "end_ns": self.end_ns,
            "duration_s": self.duration_s,
            "wheels": list(self.wheels),
            "kind": self.kind,
            "peak_ratio": self.peak_ratio,
            "mean_ratio": self.mean_ratio,
            "displacement_lost_m": self.displacement_lost_m,
            "lost_by_wheel_m": dict(zip(self.wheels, self.lost_by_wheel_m)),
            "detected_ns": self.detected_ns,
            "first_step": self.first_step,
            "last_step": self.last_step,
            "peak_z2": self.peak_z2,
        }


@dataclass
class _Raw:
    """A channel interval before refinement."""

    channel: int
    first: int
    last: int
    detected: int
    peak: float


@dataclass
class Trigger:
    """A channel switching on: steps ``first..last`` are slipping on ``channel``."""

    channel: int
    first: int
    last: int


class _Store:
    """Per-step arrays of the detector (amortised O(1) append, contiguous for vector work).

    Without a spool every row stays in memory. With one (``sink``, a table of a
    :class:`visiodometry.core.spool.Spool`), each block's rows go to the spool once the block
    is walked (:meth:`commit`: nothing changes them after that), memory keeps only the
    rows that later walks still read (:meth:`keep_from`), and older rows are read back
    from the spool (:meth:`rows`).
    """

    def __init__(self, sink: SpoolColumns | None = None) -> None:
        self.n = 0  # rows so far
        self.first = 0  # the row held at index 0 of the arrays
        self.cap = 0
        self.arrays: dict[str, npt.NDArray[Any]] = {}
        self.sink = sink
        self._committed = 0

    def extend(self, **cols: npt.NDArray[Any]) -> None:
        m = next(iter(cols.values())).shape[0]
        held = self.n - self.first
        if held + m > self.cap:
            cap = max(1024, 2 * (held + m))
            for k, v in cols.items():
                old = self.arrays.get(k)
                new = np.empty((cap, *v.shape[1:]), dtype=v.dtype)
                if old is not None:
                    new[:held] = old[:held]
                self.arrays[k] = new
            self.cap = cap
        for k, v in cols.items():
            self.arrays[k][held : held + m] = v
        self.n += m

    def __getitem__(self, key: str) -> npt.NDArray[Any]:
        """Every row of column ``key`` (in memory, or mapped from the spool)."""
        if self.sink is None:
            return self.arrays[key][: self.n]
        self.commit()
        return self.sink.get(key, self.arrays[key].shape[1:], self.arrays[key].dtype)

    def rows(self, key: str, start: int, stop: int) -> npt.NDArray[Any]:
        """Rows ``start .. stop - 1`` of column ``key``: a view of the rows held, else read
        back from the spool."""
        if start >= self.first:
            return self.arrays[key][start - self.first : stop - self.first]
        if self.sink is None:  # pragma: no cover - rows leave memory only for a spool
            raise RuntimeError(f"slip detector: row {start} is no longer held")
        self.commit()
        older = self.sink.read(key, start, min(stop, self.first))
        if stop <= self.first:
            return older
        return np.concatenate([older, self.arrays[key][: stop - self.first]])

    def row(self, key: str, i: int) -> Any:
        """Row ``i`` of column ``key``."""
        return self.rows(key, i, i + 1)[0]

    def commit(self) -> None:
        """Write the rows not yet in the spool to it (nothing without one)."""
        if self.sink is None or self._committed == self.n:
            return
        a, b = self._committed - self.first, self.n - self.first
        self.sink.add(**{k: v[a:b] for k, v in self.arrays.items()})
        self._committed = self.n

    def keep_from(self, start: int) -> None:
        """Rows before ``start`` may leave memory (with a spool, once committed; dropped
        in bulk, so that the cost stays O(1) per row)."""
        if self.sink is None:
            return
        start = min(start, self._committed)
        drop = start - self.first
        if drop < max(512, (self.n - self.first) // 2):
            return
        held = self.n - start
        for v in self.arrays.values():
            v[:held] = v[drop : drop + held].copy()
        self.first = start


class _RowLists:
    """Columns of detector rows ``lo .. hi - 1`` as Python lists, for the sequential walk
    (indexing a list costs a fraction of indexing an array element)."""

    def __init__(self, st: _Store, lo: int, hi: int) -> None:
        self.lo = lo

        def col(key: str) -> npt.NDArray[Any]:
            return st.rows(key, lo, hi)

        self.starts: list[int] = col("start").tolist()
        self.ends: list[int] = col("end").tolist()
        self.usable: list[bool] = col("usable").tolist()
        enc, gnd, slip = col("enc"), col("ground"), col("slip")
        self.enc0, self.enc1 = enc[:, 0].tolist(), enc[:, 1].tolist()
        self.gnd0, self.gnd1 = gnd[:, 0].tolist(), gnd[:, 1].tolist()
        self.slip0, self.slip1 = slip[:, 0].tolist(), slip[:, 1].tolist()
        self.skid: list[float] = col("skid").tolist()
        var, qs, qe = col("var"), col("qs"), col("qe")
        self.var0, self.var1, self.var2 = (var[:, c].tolist() for c in range(3))
        self.qs0, self.qs1 = qs[:, 0].tolist(), qs[:, 1].tolist()
        self.qe0, self.qe1 = qe[:, 0].tolist(), qe[:, 1].tolist()
        zl = col("z2long")
        self.z2long: list[list[float]] = [zl[:, c].tolist() for c in range(3)]

    def store_back(self, st: _Store, base: int, z2: Array) -> None:
        """Write what the walk computed for rows ``base ..`` (slip, z2, z2long) back."""
        i = base - self.lo
        rows = slice(base - st.first, st.n - st.first)
        st.arrays["slip"][rows, 0] = self.slip0[i:]
        st.arrays["slip"][rows, 1] = self.slip1[i:]
        st.arrays["z2"][rows] = z2
        for c in range(3):
            st.arrays["z2long"][rows, c] = self.z2long[c][i:]


def _window_starts(starts: IntArray, ends: IntArray, scales_ns: list[int]) -> IntArray | None:
    """``(m, n_scales)`` index into ``starts`` of the first step of each window: the first
    step starting at or after ``end - scale - 1`` (``None`` if ``starts`` is not sorted, when
    the windows are searched one by one)."""
    if starts.size > 1 and bool(np.any(starts[1:] < starts[:-1])):
        return None
    bound = ends[:, None] - np.asarray(scales_ns, dtype=np.int64)[None, :] - 1
    out: IntArray = np.searchsorted(starts, bound, side="left").astype(np.int64)
    return out


class SlipDetector:
    """Streaming slip detector with windowed accumulation and hysteresis.

    Feed it per-step measurements in order (:meth:`add`, any block size); it returns the
    channels that switched on (:class:`Trigger`), so a smoother can down-weight the affected
    wheel factors at once, and keeps everything needed for the final intervals
    (:meth:`intervals`) and the per-step table (:meth:`step_table`).

    With a ``spool`` (:class:`visiodometry.core.spool.Spool`) the per-step rows go to disk as
    they are walked and memory holds only the few hundred that the windows and the slow
    adaptations still reach, however long the run; :meth:`step_table` then returns arrays
    mapped from the spool. Without one, everything stays in memory. Either way the same
    numbers.
    """

    def __init__(self, *, config: SlipConfig | None = None, spool: Spool | None = None) -> None:
        self.config = config if config is not None else SlipConfig()
        self.z2_on = chi2_isf(self.config.alpha_on, 1)
        self.z2_off = chi2_isf(self.config.alpha_off, 1)
        self._spool = spool
        self._store = _Store(spool.columns("slip_rows") if spool is not None else None)
        # Running sums over the current run of usable steps, one list entry per step.
        self._cum_s: list[tuple[float, float, float]] = []
        self._cum_v: list[tuple[float, float, float]] = []
        self._run_start: int = 0
        self._on = [False, False, False]
        self._below = [0, 0, 0]
        self._open: list[_Raw | None] = [None, None, None]
        self._raw: list[_Raw] = []
        self._scale_ns = [round(s * 1e9) for s in self.config.scales_s]
        self._hold_ns = round(self.config.hold_s * 1e9)
        self._longest_ns = max(self._scale_ns)
        self._below_since: list[int | None] = [None, None, None]
        # Encoder scale per wheel, with a prior worth one metre of travel at scale 1.
        self._scale = [1.0, 1.0]
        # Noise level per channel relative to the model, from slip-free long windows.
        self._noise = [1.0, 1.0, 1.0]
        self._noise_mean = [1.0, 1.0, 1.0]
        self._sg = [1.0, 1.0]
        self._se = [1.0, 1.0]
        self._adapt_next = 0

    @property
    def n_steps(self) -> int:
        """Steps seen so far."""
        return self._store.n

    def channels_on(self) -> tuple[bool, bool, bool]:
        """Whether each channel (left, right, lateral) is switched on now."""
        return (self._on[0], self._on[1], self._on[2])

    def add(self, meas: SlipMeasurements) -> list[tuple[int, list[Trigger], tuple[bool, ...]]]:
        """Process steps in order; per step its index, new triggers and channels on after it."""
        base = self._store.n
        m = len(meas)
        self._store.extend(
            start=meas.stamp_ns_start,
            end=meas.stamp_ns_end,
            enc=meas.encoder_m,
            ground=meas.ground_m,
            slip=meas.slip_m,
            skid=meas.skid_m,
            path=meas.path_m,
            var=meas.var_m2,
            qs=meas.quant_start_m2,
            qe=meas.quant_end_m2,
            d2=meas.d2,
            p=meas.p_value,
            usable=meas.usable,
            z2=np.full((m, 3), np.nan),
            z2long=np.full((m, 3), np.nan),
        )
        if m == 0:
            return []
        # The steps are walked one by one (hysteresis and the slow adaptations are
        # sequential) on plain Python lists of the rows they read: the block's own and the
        # few before it that its windows and the adaptation still reach (every row a window
        # reads lies at or after the oldest running sum). Same arithmetic in the same order
        # as on the arrays, so the same numbers, at a fraction of the cost.
        lo = max(0, min(base - len(self._cum_s), self._adapt_next))
        st = self._store
        hi = base + m
        rows = _RowLists(st, lo, hi)
        starts, ends, usable = rows.starts, rows.ends, rows.usable
        enc0, enc1, gnd0, gnd1 = rows.enc0, rows.enc1, rows.gnd0, rows.gnd1
        slip0, slip1, skid = rows.slip0, rows.slip1, rows.skid
        var0, var1, var2 = rows.var0, rows.var1, rows.var2
        qs0, qs1, qe0, qe1 = rows.qs0, rows.qs1, rows.qe0, rows.qe1
        zl = rows.z2long
        # Window starts of every step and scale: the first step of the run that starts
        # later than ``end - scale - 1`` (one vectorised search; clipped per step below).
        first = _window_starts(st.rows("start", lo, hi), st.rows("end", base, hi), self._scale_ns)
        first_rows = None if first is None else (first + lo).tolist()
        z2_out: list[list[float]] = []
        out: list[tuple[int, list[Trigger], tuple[bool, ...]]] = []
        scales = self._scale_ns
        longest = self._longest_ns
        cum_s, cum_v = self._cum_s, self._cum_v
        noise = self._noise
        enc_scale = self._scale  # updated in place by _adapt_scale
        for k in range(base, hi):
            i = k - lo
            triggers: list[Trigger] = []
            stat = [math.nan, math.nan, math.nan]
            best_w = [1, 1, 1]
            if not usable[i]:
                cum_s.clear()
                cum_v.clear()
                self._run_start = k + 1
            else:
                s0, s1, s2 = cum_s[-1] if cum_s else (0.0, 0.0, 0.0)
                v0, v1, v2 = cum_v[-1] if cum_v else (0.0, 0.0, 0.0)
                # Encoder scale adapted to the recent slip-free driving (a small wheel radius
                # error would otherwise look like sustained slip over the long windows).
                a0 = enc_scale[0] * enc0[i] - gnd0[i]
                a1 = enc_scale[1] * enc1[i] - gnd1[i]
                slip0[i], slip1[i] = a0, a1
                cum_s.append((s0 + a0, s1 + a1, s2 + skid[i]))
                cum_v.append((v0 + var0[i], v1 + var1[i], v2 + var2[i]))
                # Drop sums older than the longest window (one spare entry as the base).
                run_start = self._run_start
                n_run = k - run_start + 1
                dt = max(1, ends[i] - starts[i])
                max_keep = int(longest / dt) + 64
                if len(cum_s) > 2 * max_keep:
                    drop = len(cum_s) - max_keep
                    del cum_s[:drop]
                    del cum_v[:drop]
                offset = k - len(cum_s) + 1  # step index of cum_s[0]
                full_long = int(0.9 * longest / dt)
                floor = max(run_start, offset)
                hs0, hs1, hs2 = cum_s[k - offset]
                hv0, hv1, hv2 = cum_v[k - offset]
                qe_0, qe_1 = qe0[i], qe1[i]
                n0, n1, n2 = noise
                st0 = st1 = st2 = math.nan
                bw0 = bw1 = bw2 = 1
                row = first_rows[k - base] if first_rows is not None else None
                # the three channels written out (same operations, in the same order, as
                # the definition in the module docstring)
                for si, scale in enumerate(scales):
                    if row is not None:
                        a = min(max(row[si], floor), k)
                    else:
                        a = floor + int(
                            np.searchsorted(st.rows("start", floor, k + 1), ends[i] - scale - 1)
                        )
                        a = min(a, k)
                    w = k - a + 1
                    if w > n_run:
                        continue
                    if a - 1 - offset >= 0 and a > run_start:
                        ls0, ls1, ls2 = cum_s[a - 1 - offset]
                        lv0, lv1, lv2 = cum_v[a - 1 - offset]
                    else:
                        ls0 = ls1 = ls2 = lv0 = lv1 = lv2 = 0.0
                    ia = a - lo
                    num = hs0 - ls0
                    den = (hv0 - lv0) + (qs0[ia] + qe_0)
                    z0 = num * num / den if den > 0 else 0.0
                    num = hs1 - ls1
                    den = (hv1 - lv1) + (qs1[ia] + qe_1)
                    z1 = num * num / den if den > 0 else 0.0
                    num = hs2 - ls2
                    den = hv2 - lv2
                    z2 = num * num / den if den > 0 else 0.0
                    if scale == longest and w >= full_long:
                        zl[0][i], zl[1][i], zl[2][i] = z0, z1, z2
                    z0 /= n0
                    z1 /= n1
                    z2 /= n2
                    if not (z0 <= st0):  # also replaces NaN
                        st0, bw0 = z0, w
                    if not (z1 <= st1):
                        st1, bw1 = z1, w
                    if not (z2 <= st2):
                        st2, bw2 = z2, w
                stat = [st0, st1, st2]
                best_w = [bw0, bw1, bw2]
            z2_out.append(stat)
            on = self._on
            z2_on = self.z2_on
            if not (on[0] or on[1] or on[2]) and not (
                stat[0] > z2_on or stat[1] > z2_on or stat[2] > z2_on
            ):
                # all off and staying off (NaN compares False, as below)
                self._adapt_scale(k, rows)
                out.append((k, triggers, (False, False, False)))
                continue
            for c in range(3):
                sc = stat[c]
                if not self._on[c]:
                    if sc == sc and sc > self.z2_on:
                        self._on[c] = True
                        self._below_since[c] = None
                        first_step = k - best_w[c] + 1
                        self._open[c] = _Raw(c, first_step, k, k, sc)
                        triggers.append(Trigger(c, first_step, k))
                else:
                    raw = assert_raw(self._open[c])
                    if sc == sc and sc > self.z2_off:
                        raw.last = k
                        raw.peak = max(raw.peak, sc)
                        self._below_since[c] = None
                    else:
                        since = self._below_since[c]
                        if since is None:
                            self._below_since[c] = starts[i]
                        elif ends[i] - since >= self._hold_ns:
                            self._close(c)
            self._adapt_scale(k, rows)
            out.append((k, triggers, (self._on[0], self._on[1], self._on[2])))
        rows.store_back(st, base, np.array(z2_out, dtype=float).reshape(m, 3))
        st.commit()
        st.keep_from(min(st.n - len(self._cum_s), self._adapt_next))
        return out

    def _adapt_scale(self, k: int, rows: _RowLists) -> None:
        """Fold step ``k - delay`` into the encoder scales and noise levels if slip-free.

        Ratio ``c_w = sum |g| / sum(sign(g) e)`` with exponential forgetting over
        ``scale_memory_m`` of travel (the signs come from the precise ground distance, so
        encoder quantisation telescopes instead of biasing the ratio as least squares
        ``sum(g e) / sum(e^2)`` would), from steps old enough that every window containing
        them has been tested, outside any interval (open or closed) of that wheel.
        """
        cfg = self.config
        memory_m, memory_steps = cfg.scale_memory_m, cfg.noise_memory_steps
        if memory_m <= 0 and memory_steps <= 0:
            return
        lo = rows.lo
        ends = rows.ends
        delay_ns = self._longest_ns + self._hold_ns
        end_k = ends[k - lo]
        j = self._adapt_next
        if j > k or end_k - ends[j - lo] <= delay_ns:
            return
        in_interval = self._in_interval
        opened = self._open
        # no interval open or closed yet: every step is outside them
        quiet = not self._raw and opened[0] is None and opened[1] is None and opened[2] is None
        noise_mean, noise = self._noise_mean, self._noise
        sg, se, scale = self._sg, self._se, self._scale
        usable, starts, z2long = rows.usable, rows.starts, rows.z2long
        wheel_rows = ((0, rows.enc0, rows.gnd0), (1, rows.enc1, rows.gnd1))
        beta = 1.0 / memory_steps if memory_steps > 0 else 0.0
        while j <= k and end_k - ends[j - lo] > delay_ns:
            i = j - lo
            step = j
            j += 1
            self._adapt_next = j
            if not usable[i]:
                continue
            if memory_steps > 0:
                n_long = int(self._longest_ns / max(1, ends[i] - starts[i])) + 1
                for c in (0, 1, 2):
                    z = z2long[c][i]
                    if z == z and (
                        quiet or (not in_interval(c, step) and not in_interval(c, step - n_long))
                    ):
                        noise_mean[c] += beta * (z - noise_mean[c])
                        noise[c] = max(1.0, noise_mean[c])
            if memory_m <= 0:
                continue
            for w, enc, gnd in wheel_rows:
                if not quiet and in_interval(w, step):
                    continue
                e, g = enc[i], gnd[i]
                sign = 1.0 if g >= 0 else -1.0
                forget = math.exp(-abs(g) / memory_m)
                sg[w] = forget * sg[w] + abs(g)
                se[w] = forget * se[w] + sign * e
                if se[w] > 0:
                    scale[w] = sg[w] / se[w]

    def _in_interval(self, channel: int, step: int) -> bool:
        raw = self._open[channel]
        if raw is not None and step >= raw.first:
            return True
        if not self._raw:
            return False
        for r in reversed(self._raw):
            if r.channel == channel and r.first <= step <= r.last:
                return True
            if r.last < step - 10_000:
                break
        return False

    def _close(self, c: int) -> None:
        raw = self._open[c]
        if raw is not None:
            self._raw.append(raw)
        self._open[c] = None
        self._on[c] = False
        self._below_since[c] = None

    def finish(self) -> None:
        """Close intervals still open at the end of the run."""
        for c in range(3):
            if self._on[c]:
                self._close(c)

    # ------------------------------------------------------------------ intervals

    def _refine(self, raw: _Raw, lo_limit: int) -> tuple[int, int]:
        """Sub-interval maximising ``(sum s)^2 / sum var`` near the raw ends."""
        st = self._store
        c = raw.channel
        step_ns = int(st.row("end", raw.last) - st.row("start", raw.last))
        margin = max(8, int(max(self._scale_ns) / max(1, step_ns)) + 4)
        lo = max(lo_limit, raw.first - margin)
        hi = raw.last
        usable = st.rows("usable", lo, hi + 1)
        if c < 2:
            var = st.rows("var", lo, hi + 1)[:, c]
            quant = st.rows("qs", lo, hi + 1)[:, c] + st.rows("qe", lo, hi + 1)[:, c]
            s = np.where(usable, st.rows("slip", lo, hi + 1)[:, c], 0.0)
            v = np.where(usable, var + quant, 0.0)
        else:
            s = np.where(usable, st.rows("skid", lo, hi + 1), 0.0)
            v = np.where(usable, st.rows("var", lo, hi + 1)[:, 2], 0.0)
        S = np.concatenate([[0.0], np.cumsum(s)])
        V = np.concatenate([[0.0], np.cumsum(v)])
        L = usable.size
        span = margin + 8
        a_cand = np.arange(0, min(L, (raw.first - lo) + span))
        b_cand = np.arange(max(0, L - span - 1), L)
        num = S[b_cand[None, :] + 1] - S[a_cand[:, None]]
        den = V[b_cand[None, :] + 1] - V[a_cand[:, None]]
        valid = (b_cand[None, :] >= a_cand[:, None]) & (den > 0)
        stat = np.where(valid, num * num / np.where(den > 0, den, 1.0), -1.0)
        total = S[-1] - S[0]
        stat = np.where(np.sign(num) == np.sign(total), stat, -1.0)
        i, j = np.unravel_index(int(np.argmax(stat)), stat.shape)
        if stat[i, j] <= 0:
            return raw.first, raw.last
        return int(lo + a_cand[i]), int(lo + b_cand[j])

    def _describe(
        self, channel: int, first: int, last: int, detected: int, peak: float
    ) -> SlipInterval:
        st = self._store
        usable = st.rows("usable", first, last + 1)
        starts, ends = st.rows("start", first, last + 1), st.rows("end", first, last + 1)
        pw = round(self.config.peak_window_s * 1e9)
        if channel < 2:
            enc = np.where(usable, st.rows("enc", first, last + 1)[:, channel], 0.0)
            gnd = np.where(usable, st.rows("ground", first, last + 1)[:, channel], 0.0)
            total = float(np.sum(enc - gnd))
            mean = float(kinematics.slip_ratio(enc.sum(), gnd.sum()))
            kind = "spin" if mean > 0 else "slide"
            peak_ratio = _peak(enc, gnd, starts, ends, pw, lateral=False)
            wheels: tuple[str, ...] = (CHANNELS[channel],)
            lost: tuple[float, ...] = (abs(total),)
        else:
            sk = np.where(usable, st.rows("skid", first, last + 1), 0.0)
            pa = np.where(usable, st.rows("path", first, last + 1), 0.0)
            total = float(sk.sum())
            kind = "lateral"
            mean = total / float(pa.sum()) if pa.sum() > 0 else 0.0
            peak_ratio = _peak(sk, pa, starts, ends, pw, lateral=True)
            wheels = ("left", "right")
            lost = (abs(total), abs(total))
        return SlipInterval(
            start_ns=int(starts[0]),
            end_ns=int(ends[-1]),
            wheels=wheels,
            kind=kind,
            peak_ratio=peak_ratio,
            mean_ratio=mean,
            displacement_lost_m=float(np.mean(lost)),
            lost_by_wheel_m=lost,
            detected_ns=int(st.row("end", detected)),
            first_step=first,
            last_step=last,
            peak_z2=peak,
        )

    def intervals(self) -> list[SlipInterval]:
        """The slip intervals found so far (closed ones; call :meth:`finish` first at the end)."""
        per_channel: list[list[tuple[int, int, int, float]]] = [[], [], []]
        for raw in sorted(self._raw, key=lambda r: (r.channel, r.first)):
            prev = per_channel[raw.channel]
            lo_limit = prev[-1][1] + 1 if prev else 0
            a, b = self._refine(raw, lo_limit)
            a = max(a, lo_limit)
            gap = self.config.merge_gap_s * 1e9
            st = self._store
            if prev and st.row("start", a) - st.row("end", prev[-1][1]) <= gap:
                pa, _, pd, pp = prev[-1]
                prev[-1] = (pa, max(b, prev[-1][1]), pd, max(pp, raw.peak))
            else:
                prev.append((a, b, raw.detected, raw.peak))
        found = [self._describe(c, a, b, d, p) for c in range(3) for (a, b, d, p) in per_channel[c]]
        return _merge_wheels(found, self)

    # ------------------------------------------------------------------ per-step table

    def step_table(
        self, intervals: list[SlipInterval] | None = None
    ) -> dict[str, npt.NDArray[Any]]:
        """Per-step columns for ``slip_steps.csv`` (flags from ``intervals``, default the
        final ones).

        Made a block of steps at a time; with a spool its columns are written to it and the
        arrays returned are mapped from it.
        """
        st = self._store
        ivs = self.intervals() if intervals is None else intervals
        out: Columns | SpoolColumns = (
            Columns() if self._spool is None else self._spool.columns("slip_table")
        )
        for a, b in row_blocks(st.n):
            flags = {
                name: np.zeros(b - a, dtype=np.int8) for name in ("slip_left", "slip_right", "skid")
            }
            for iv in ivs:
                lo, hi = max(iv.first_step, a), min(iv.last_step + 1, b)
                if lo >= hi:
                    continue
                if iv.kind == "lateral":
                    flags["skid"][lo - a : hi - a] = 1
                else:
                    for wname in iv.wheels:
                        flags[f"slip_{wname}"][lo - a : hi - a] = 1
            enc, gnd = st.rows("enc", a, b), st.rows("ground", a, b)
            usable = st.rows("usable", a, b)
            ratio = kinematics.slip_ratio(np.nan_to_num(enc), np.nan_to_num(gnd))
            ratio = np.where(usable[:, None], ratio, np.nan)
            z2, slip, p = st.rows("z2", a, b), st.rows("slip", a, b), st.rows("p", a, b)
            cols = dict(
                stamp_ns_start=st.rows("start", a, b),
                stamp_ns_end=st.rows("end", a, b),
                d2=st.rows("d2", a, b),
                p_value=p,
                slip_left_m=slip[:, 0],
                slip_right_m=slip[:, 1],
                skid_m=st.rows("skid", a, b),
                encoder_left_m=enc[:, 0],
                encoder_right_m=enc[:, 1],
                ground_left_m=gnd[:, 0],
                ground_right_m=gnd[:, 1],
                path_m=st.rows("path", a, b),
                ratio_left=ratio[:, 0],
                ratio_right=ratio[:, 1],
                z2_left=z2[:, 0],
                z2_right=z2[:, 1],
                z2_lateral=z2[:, 2],
                disagree=(np.nan_to_num(p, nan=1.0) < self.config.alpha_step).astype(np.int8),
                **flags,
                usable=usable,
            )
            out.add(**{k: np.asarray(v, dtype=STEP_TABLE[k]) for k, v in cols.items()})
        table = {name: out.get(name, (), dtype) for name, dtype in STEP_TABLE.items()}
        if isinstance(out, SpoolColumns):
            out.close()
        return table


#: The columns of :meth:`SlipDetector.step_table`, with their types.
STEP_TABLE: dict[str, Any] = {
    "stamp_ns_start": np.int64,
    "stamp_ns_end": np.int64,
    **{
        name: np.float64
        for name in (
            "d2",
            "p_value",
            "slip_left_m",
            "slip_right_m",
            "skid_m",
            "encoder_left_m",
            "encoder_right_m",
            "ground_left_m",
            "ground_right_m",
            "path_m",
            "ratio_left",
            "ratio_right",
            "z2_left",
            "z2_right",
            "z2_lateral",
        )
    },
    **{name: np.int8 for name in ("disagree", "slip_left", "slip_right", "skid", "usable")},
}


def assert_raw(raw: _Raw | None) -> _Raw:
    """The open interval of a channel that is on (internal invariant)."""
    if raw is None:  # pragma: no cover - an internal invariant, not an input problem
        raise RuntimeError("slip detector: channel on without an open interval")
    return raw


def _peak(
    num: Array, den: Array, starts: IntArray, ends: IntArray, window_ns: int, *, lateral: bool
) -> float:
    """Largest-magnitude ratio over windows of ``window_ns`` inside an interval (signed)."""
    N = np.concatenate([[0.0], np.cumsum(num)])
    D = np.concatenate([[0.0], np.cumsum(den)])
    j = np.arange(starts.size)
    a = np.searchsorted(starts, ends - window_ns, side="left")
    a = np.minimum(a, j)
    full = ends - starts[a] >= 0.8 * window_ns
    if not full.any():
        full = j == j[-1]
        a = np.zeros_like(j)
    n_ = N[j + 1] - N[a]
    d_ = D[j + 1] - D[a]
    if lateral:
        r = np.where(d_ > 0, n_ / np.where(d_ > 0, d_, 1.0), 0.0)
    else:
        r = kinematics.slip_ratio(n_, d_)
    r = np.where(full, r, 0.0)
    return float(r[int(np.argmax(np.abs(r)))])


def _merge_wheels(found: list[SlipInterval], det: SlipDetector) -> list[SlipInterval]:
    """Merge overlapping same-kind intervals of the two wheels into one on both wheels."""
    left = [iv for iv in found if iv.wheels == ("left",)]
    right = [iv for iv in found if iv.wheels == ("right",)]
    rest = [iv for iv in found if len(iv.wheels) == 2]
    used_r: set[int] = set()
    merged: list[SlipInterval] = []
    for li in left:
        partner = None
        for k, ri in enumerate(right):
            if k in used_r or ri.kind != li.kind:
                continue
            overlap = min(li.last_step, ri.last_step) - max(li.first_step, ri.first_step) + 1
            shorter = min(li.last_step - li.first_step, ri.last_step - ri.first_step) + 1
            if overlap >= 0.5 * shorter:
                partner = k
                break
        if partner is None:
            merged.append(li)
            continue
        ri = right[partner]
        used_r.add(partner)
        first, last = min(li.first_step, ri.first_step), max(li.last_step, ri.last_step)
        a = det._describe(0, first, last, min(li.first_step, ri.first_step), 0.0)
        b = det._describe(1, first, last, 0, 0.0)
        merged.append(
            SlipInterval(
                start_ns=a.start_ns,
                end_ns=a.end_ns,
                wheels=("left", "right"),
                kind=li.kind,
                peak_ratio=a.peak_ratio if abs(a.peak_ratio) >= abs(b.peak_ratio) else b.peak_ratio,
                mean_ratio=0.5 * (a.mean_ratio + b.mean_ratio),
                displacement_lost_m=0.5 * (a.displacement_lost_m + b.displacement_lost_m),
                lost_by_wheel_m=(a.displacement_lost_m, b.displacement_lost_m),
                detected_ns=min(li.detected_ns, ri.detected_ns),
                first_step=first,
                last_step=last,
                peak_z2=max(li.peak_z2, ri.peak_z2),
            )
        )
    merged.extend(ri for k, ri in enumerate(right) if k not in used_r)
    merged.extend(rest)
    return sorted(merged, key=lambda iv: (iv.start_ns, iv.wheels))


@dataclass
class SlipResult:
    """Output of :func:`detect_slip`: intervals, the per-step table and the detector."""

    intervals: list[SlipInterval]
    table: dict[str, npt.NDArray[Any]]
    measurements: SlipMeasurements
    detector: SlipDetector = field(repr=False)


def detect_slip(
    ext: MotionSteps, wheel: WheelSteps, wheelbase_m: float, *, config: SlipConfig | None = None
) -> SlipResult:
    """Batch slip detection over a whole run (same results as streaming :class:`SlipDetector`)."""
    meas = measure(ext, wheel, wheelbase_m)
    det = SlipDetector(config=config)
    det.add(meas)
    det.finish()
    ivs = det.intervals()
    return SlipResult(ivs, det.step_table(ivs), meas, det)
