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

This module is the detector (:class:`SlipDetector`: the walk, hysteresis, adaptations);
the per-step measurements are in :mod:`visiodometry.fusion.slip_measure`, the intervals in
:mod:`visiodometry.fusion.slip_intervals`, the per-step table in
:mod:`visiodometry.fusion.slip_table` and the detector's rows in
:mod:`visiodometry.fusion._slip_rows`; the public names are re-exported here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from visiodometry.core.columns import Columns
from visiodometry.core.errors import InputError
from visiodometry.core.spool import Spool, SpoolColumns
from visiodometry.fusion._slip_rows import RowLists, RowStore, window_starts
from visiodometry.fusion.slip_intervals import (
    CHANNELS,
    RawInterval,
    SlipInterval,
    assert_raw,
    describe,
    merge_wheels,
    refine,
)
from visiodometry.fusion.slip_measure import SlipMeasurements, contact_jacobian, measure
from visiodometry.fusion.slip_table import STEP_TABLE, step_table
from visiodometry.fusion.stats import chi2_isf
from visiodometry.fusion.steps import MotionSteps
from visiodometry.fusion.wheels import WheelSteps

Array = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]

__all__ = [
    "CHANNELS",
    "STEP_TABLE",
    "SlipConfig",
    "SlipDetector",
    "SlipInterval",
    "SlipMeasurements",
    "SlipResult",
    "Trigger",
    "contact_jacobian",
    "detect_slip",
    "measure",
]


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


@dataclass
class Trigger:
    """A channel switching on: steps ``first..last`` are slipping on ``channel``."""

    channel: int
    first: int
    last: int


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
        self._store = RowStore(spool.columns("slip_rows") if spool is not None else None)
        # Running sums over the current run of usable steps, one list entry per step.
        self._cum_s: list[tuple[float, float, float]] = []
        self._cum_v: list[tuple[float, float, float]] = []
        self._run_start: int = 0
        self._on = [False, False, False]
        self._open: list[RawInterval | None] = [None, None, None]
        self._raw: list[RawInterval] = []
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

    def add(self, meas: SlipMeasurements) -> list[tuple[int, list[Trigger], tuple[bool, ...]]]:
        """Process steps in order; per step its index, new triggers and channels on after it.

        Each step is walked in turn (hysteresis and the slow adaptations are sequential):
        its windowed statistics (:meth:`_window_stats`), the channels' hysteresis
        (:meth:`_switch`), then the slow adaptations (:meth:`_adapt_scale`).
        """
        base = self._store.n
        m = len(meas)
        self._append(meas)
        if m == 0:
            return []
        # The steps are walked on plain Python lists of the rows they read: the block's own
        # and the few before it that its windows and the adaptation still reach (every row
        # a window reads lies at or after the oldest running sum). Same arithmetic in the
        # same order as on the arrays, so the same numbers, at a fraction of the cost.
        lo = max(0, min(base - len(self._cum_s), self._adapt_next))
        st = self._store
        hi = base + m
        rows = RowLists(st, lo, hi)
        # Window starts of every step and scale: the first step of the run that starts
        # later than ``end - scale - 1`` (one vectorised search; clipped per step later).
        first = window_starts(st.rows("start", lo, hi), st.rows("end", base, hi), self._scale_ns)
        first_rows = None if first is None else (first + lo).tolist()
        z2_out: list[list[float]] = []
        out: list[tuple[int, list[Trigger], tuple[bool, ...]]] = []
        on = self._on
        z2_on = self.z2_on
        for k in range(base, hi):
            i = k - lo
            if not rows.usable[i]:
                self._cum_s.clear()
                self._cum_v.clear()
                self._run_start = k + 1
                stat, best_w = [math.nan, math.nan, math.nan], [1, 1, 1]
            else:
                row = first_rows[k - base] if first_rows is not None else None
                stat, best_w = self._window_stats(k, rows, row)
            z2_out.append(stat)
            if not (on[0] or on[1] or on[2]) and not (
                stat[0] > z2_on or stat[1] > z2_on or stat[2] > z2_on
            ):
                # all off and staying off (NaN compares False, as in _switch)
                self._adapt_scale(k, rows)
                out.append((k, [], (False, False, False)))
                continue
            triggers = self._switch(k, rows.starts[i], rows.ends[i], stat, best_w)
            self._adapt_scale(k, rows)
            out.append((k, triggers, (on[0], on[1], on[2])))
        rows.store_back(st, base, np.array(z2_out, dtype=float).reshape(m, 3))
        st.commit()
        st.keep_from(min(st.n - len(self._cum_s), self._adapt_next))
        return out

    def _append(self, meas: SlipMeasurements) -> None:
        """Store the block's measurements as new rows (statistics still NaN)."""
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

    def _window_stats(
        self, k: int, rows: RowLists, row: list[int] | None
    ) -> tuple[list[float], list[int]]:
        """Largest ``z^2`` over the scales of usable step ``k`` per channel, and the length
        (steps) of the window that gave it.

        Writes the step's scale-corrected slip and its longest window's ``z^2`` into
        ``rows`` and extends the running sums. ``row`` holds the first step of each scale's
        window (:func:`visiodometry.fusion._slip_rows.window_starts`), ``None`` to search.

        Some 85 lines, on purpose: the innermost loop of the detector, run for every step
        and scale, with the three channels written out on local floats (a loop over
        channels or arrays here costs several times as much per step).
        """
        i = k - rows.lo
        ends, starts = rows.ends, rows.starts
        qs0, qs1 = rows.qs0, rows.qs1
        zl = rows.z2long
        cum_s, cum_v = self._cum_s, self._cum_v
        enc_scale = self._scale  # updated in place by _adapt_scale
        longest = self._longest_ns
        s0, s1, s2 = cum_s[-1] if cum_s else (0.0, 0.0, 0.0)
        v0, v1, v2 = cum_v[-1] if cum_v else (0.0, 0.0, 0.0)
        # Encoder scale adapted to the recent slip-free driving (a small wheel radius error
        # would otherwise look like sustained slip over the long windows).
        a0 = enc_scale[0] * rows.enc0[i] - rows.gnd0[i]
        a1 = enc_scale[1] * rows.enc1[i] - rows.gnd1[i]
        rows.slip0[i], rows.slip1[i] = a0, a1
        cum_s.append((s0 + a0, s1 + a1, s2 + rows.skid[i]))
        cum_v.append((v0 + rows.var0[i], v1 + rows.var1[i], v2 + rows.var2[i]))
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
        qe_0, qe_1 = rows.qe0[i], rows.qe1[i]
        n0, n1, n2 = self._noise
        st0 = st1 = st2 = math.nan
        bw0 = bw1 = bw2 = 1
        # the three channels written out (same operations, in the same order, as the
        # definition in the module docstring)
        for si, scale in enumerate(self._scale_ns):
            if row is not None:
                a = min(max(row[si], floor), k)
            else:
                found = np.searchsorted(
                    self._store.rows("start", floor, k + 1), ends[i] - scale - 1
                )
                a = min(floor + int(found), k)
            w = k - a + 1
            if w > n_run:
                continue
            if a - 1 - offset >= 0 and a > run_start:
                ls0, ls1, ls2 = cum_s[a - 1 - offset]
                lv0, lv1, lv2 = cum_v[a - 1 - offset]
            else:
                ls0 = ls1 = ls2 = lv0 = lv1 = lv2 = 0.0
            ia = a - rows.lo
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
        return [st0, st1, st2], [bw0, bw1, bw2]

    def _switch(
        self, k: int, start_ns: int, end_ns: int, stat: list[float], best_w: list[int]
    ) -> list[Trigger]:
        """Hysteresis of each channel at step ``k`` (from ``start_ns`` to ``end_ns``) given its
        statistic ``stat``: switch on above the on-bound (an interval opens over the best
        window of ``best_w`` steps), stay on above the off-bound, close after ``hold_s``
        below it. Returns the channels that switched on."""
        triggers: list[Trigger] = []
        for c in range(3):
            sc = stat[c]
            if not self._on[c]:
                if sc == sc and sc > self.z2_on:
                    self._on[c] = True
                    self._below_since[c] = None
                    first_step = k - best_w[c] + 1
                    self._open[c] = RawInterval(c, first_step, k, k, sc)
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
                        self._below_since[c] = start_ns
                    elif end_ns - since >= self._hold_ns:
                        self._close(c)
        return triggers

    def _adapt_scale(self, k: int, rows: RowLists) -> None:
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
        return merge_wheels(found, self._describe)

    def _refine(self, raw: RawInterval, lo_limit: int) -> tuple[int, int]:
        return refine(self._store, raw, lo_limit, self._longest_ns)

    def _describe(
        self, channel: int, first: int, last: int, detected: int, peak: float
    ) -> SlipInterval:
        return describe(
            self._store,
            channel,
            first,
            last,
            detected,
            peak,
            peak_window_s=self.config.peak_window_s,
        )

    def step_table(
        self, intervals: list[SlipInterval] | None = None
    ) -> dict[str, npt.NDArray[Any]]:
        """Per-step columns for ``slip_steps.csv`` (flags from ``intervals``, default the
        final ones; :func:`visiodometry.fusion.slip_table.step_table`).

        Made a block of steps at a time; with a spool its columns are written to it and the
        arrays returned are mapped from it.
        """
        ivs = self.intervals() if intervals is None else intervals
        out: Columns | SpoolColumns = (
            Columns() if self._spool is None else self._spool.columns("slip_table")
        )
        return step_table(self._store, ivs, self.config.alpha_step, out)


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
