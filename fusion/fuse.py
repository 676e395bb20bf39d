"""Streaming fusion: wheel odometry, slip detection and the smoother, wired together.

Per block of exteroceptive steps (vectorised): the wheel odometry between their stamps
(:mod:`visiodometry.fusion.wheels`), the slip measurements and detector
(:mod:`visiodometry.fusion.slip`), then the
smoother (:mod:`visiodometry.fusion.smoother`) gets each step's exteroceptive factor (when valid)
and
wheel factor, in one update per stretch of poses. A wheel factor whose wheel the detector
finds slipping is down-weighted: the slipping wheel's distance variance (or the skid
allowance, for lateral skid) is multiplied by ``slip_variance_scale``, so the factor keeps
the other wheel's information and stops pulling the estimate with the slipping one. When a
channel switches on, it covers the steps of its window retroactively: those of the same
block enter the graph already down-weighted, as do the steps after it while the channel is
on; the wheel factors of covered steps of earlier blocks are replaced at once.

Bad input (skipped and counted in ``problems``, or with ``strict=True`` an
:class:`visiodometry.core.errors.InputError` naming the step):

* a step that does not end after it starts, or that starts before the previous one ended
  (non-monotonic stamps): skipped;
* a valid step whose motion or covariance has NaN/inf entries, or whose covariance is not
  symmetric positive definite: used as an invalid step (wheels only);
* a step without wheel data (no encoder readings around its stamps): exteroceptive factor
  only, no slip test; not a problem at the start or end of the run when its stamps lie just
  outside the readings (the sensors started or stopped a moment apart: the first frame
  before the first encoder reading), counted in ``edge_steps`` instead;
* a gap between steps (the next starts after the previous ended): bridged by a wheel-only
  step;
* steps at the start of the run with neither a usable exteroceptive motion nor wheel data
  (a black first frame before the first encoder reading): the run starts at the first step
  that has one; those before are counted in ``start_skipped`` and noted in ``problems``;
* a later step with neither breaks the chain: always an error naming the step.

Steps the source marks with an input problem (``MotionSteps.problem``: a frozen camera,
missing frames) are reported as stretches (``input_stretches``), apart from slip: an
invalid step has no exteroceptive factor and no slip test, so no slip is inferred from it.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from visiodometry.core.columns import Columns
from visiodometry.core.errors import InputError
from visiodometry.core.rig import Wheels
from visiodometry.core.spool import Spool, SpoolColumns
from visiodometry.core.trajectory import Trajectory
from visiodometry.fusion.slip import SlipConfig, SlipDetector, SlipInterval, measure
from visiodometry.fusion.smoother import Smoother
from visiodometry.fusion.steps import (
    InputProblems,
    InputStretch,
    MotionSteps,
    covariances_ok,
    motion_problem,
)
from visiodometry.fusion.wheels import (
    WheelNoise,
    WheelOdometry,
    WheelSteps,
    scaled_wheel_covariance,
)

Array = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]


@dataclass
class FusionResult:
    """What a fused run produced.

    ``trajectory``: fused poses with covariances (pose ``k`` at ``stamps_ns[k]``);
    ``intervals``: slip intervals; ``steps``: the per-step slip table (columns of
    :meth:`visiodometry.fusion.slip.SlipDetector.step_table` plus ``input_index``, the index of the
    input
    step, -1 for bridging steps); ``wheel_motion`` and ``ext_motion`` ``(n, 3)`` per-step
    motions (NaN where missing) for wheel-only and exteroceptive-only comparisons;
    ``problems``: skipped or degraded input; ``replaced_factors``: wheel factors replaced in
    the graph to down-weight them after the fact (those of steps of an earlier block than
    the switch-on; within a block they enter down-weighted); ``downweighted_steps``: steps
    whose wheel factor is down-weighted; ``edge_steps``: steps at the start or end of the
    run just outside the wheel readings (the sensors started or stopped a moment apart),
    with the exteroceptive factor only: expected, so not in ``problems``;
    ``input_stretches``: stretches of steps the source marked with an input problem
    (:class:`visiodometry.fusion.steps.InputStretch`); ``start_skipped``: input steps before the
    first
    usable one, left out (the trajectory starts at the start of input step
    ``start_skipped``).

    With a spool (:class:`Fuser`'s ``spool``) the per-step arrays (the trajectory's, the
    table's, the motions) are mapped from it: they cost no memory until read.
    """

    trajectory: Trajectory
    intervals: list[SlipInterval]
    steps: dict[str, npt.NDArray[Any]]
    wheel_motion: Array
    ext_motion: Array
    problems: InputProblems
    replaced_factors: int = 0
    downweighted_steps: int = 0
    edge_steps: int = 0
    config: dict[str, Any] = field(default_factory=dict)
    input_stretches: list[InputStretch] = field(default_factory=list)
    start_skipped: int = 0


class _RecentSteps:
    """Per-step columns of the most recent steps, by step index (older ones dropped)."""

    def __init__(self) -> None:
        self.first = 0
        self.n = 0
        self.cols: dict[str, npt.NDArray[Any]] = {}

    def extend(self, start: int, **cols: npt.NDArray[Any]) -> None:
        if not self.n:
            self.first = start
        elif start != self.first + self.n:
            raise RuntimeError(
                f"fuser: step {start} does not follow step {self.first + self.n - 1}"
            )
        m = len(next(iter(cols.values())))
        for k, v in cols.items():
            buf = self.cols.get(k)
            if buf is None or buf.shape[0] < self.n + m:
                new = np.zeros((max(1024, 2 * (self.n + m)), *v.shape[1:]), dtype=v.dtype)
                if buf is not None:
                    new[: self.n] = buf[: self.n]
                self.cols[k] = buf = new
            buf[self.n : self.n + m] = v
        self.n += m

    def holds(self, step: int) -> bool:
        return self.first <= step < self.first + self.n

    def get(self, key: str, step: int) -> Any:
        return self.cols[key][step - self.first]

    def take(self, key: str, steps: IntArray) -> npt.NDArray[Any]:
        return self.cols[key][steps - self.first]

    def keep_last(self, keep: int, *, longer_than: int) -> None:
        if self.n > longer_than:
            self.keep_from(self.first + self.n - keep)

    def keep_from(self, step: int, *, at_least: int = 0) -> None:
        """Drop the steps before ``step`` once there are ``at_least`` of them (in bulk)."""
        drop = step - self.first
        if drop <= 0 or drop < at_least:
            return
        drop = min(drop, self.n)
        keep = self.n - drop
        for buf in self.cols.values():
            buf[:keep] = buf[drop : self.n].copy()
        self.first += drop
        self.n = keep


class Fuser:
    """Wheel odometry + exteroceptive steps -> fused trajectory and slip intervals.

    Parameters
    ----------
    wheels
        Wheel radii, wheelbase, encoder resolution.
    noise
        Wheel noise model (:class:`visiodometry.fusion.wheels.WheelNoise`).
    slip
        Slip detector options (:class:`visiodometry.fusion.slip.SlipConfig`).
    mode, lag_s, factorization, wheel_kernel
        Smoother options (:class:`visiodometry.fusion.smoother.Smoother`).
    reweight
        Down-weight wheel factors of slipping wheels (default True).
    slip_variance_scale
        Variance multiplier for a slipping wheel (or the skid allowance).
    strict
        Raise on bad input instead of skipping and counting.
    start_pose, start_cov
        Prior on the first pose (default: the origin, almost exactly).
    progress
        Called as ``progress(done, total)`` while a large block of steps (over 2,000) goes
        into the smoother, in pieces of 1,000: ``done`` of the block's ``total`` steps are
        in. The library itself never prints; an application draws a bar from the calls.
        ``None`` (default): the block goes in at once.
    block_steps
        :meth:`add_step` collects this many steps before processing them together (the
        vectorised wheel and slip computations and a smoother update cost about the same
        for 1 or 32 steps); every query (:meth:`estimate`, :meth:`marginal_covariance`,
        :meth:`result`) first processes what is pending, so answers are always current.
        :meth:`add_steps` processes its block at once.
    spool
        Where the per-step results go as they are made (:class:`visiodometry.core.spool.Spool`):
        the slip detector's rows, the smoother's recorded poses, the per-step motions. Memory
        then holds only the windows the detector and the smoother work on, however long the
        run, and the arrays of :meth:`result` are mapped from the spool. Without one they are
        kept in memory (the same numbers).
    """

    def __init__(
        self,
        wheels: Wheels,
        *,
        noise: WheelNoise | None = None,
        slip: SlipConfig | None = None,
        mode: str = "fixed_lag",
        lag_s: float = 3.0,
        factorization: str = "QR",
        wheel_kernel: tuple[str, float] | None = None,
        reweight: bool = True,
        slip_variance_scale: float = 1e4,
        strict: bool = False,
        start_pose: npt.ArrayLike = (0.0, 0.0, 0.0),
        start_cov: npt.ArrayLike | None = None,
        progress: Callable[[int, int], None] | None = None,
        block_steps: int = 32,
        spool: Spool | None = None,
    ) -> None:
        if not block_steps >= 1:
            raise InputError(f"fuser: block_steps must be >= 1, got {block_steps!r}")
        self.wheels = wheels
        self.block_steps = int(block_steps)
        self._pending: list[tuple[int, int, Array, Array, bool]] = []
        self.odometry = WheelOdometry(wheels, noise=noise)
        self.detector = SlipDetector(config=slip, spool=spool)
        longest = max(self.detector.config.scales_s)
        if mode == "fixed_lag" and lag_s <= 2.0 * longest:
            raise InputError(
                f"fuser: lag_s ({lag_s} s) must exceed twice the longest slip window "
                f"({longest} s) so that slipping wheel factors can be replaced"
            )
        self.smoother = Smoother(
            mode=mode,
            lag_s=lag_s,
            factorization=factorization,
            wheel_kernel=wheel_kernel,
            spool=spool,
        )
        self.reweight = reweight
        self.slip_variance_scale = float(slip_variance_scale)
        self.strict = strict
        self.progress = progress
        self._start_pose = np.asarray(start_pose, dtype=float)
        self._start_cov = None if start_cov is None else np.asarray(start_cov, dtype=float)
        self.problems = InputProblems()
        self._rows: Columns | SpoolColumns = (
            Columns() if spool is None else spool.columns("fusion_steps")
        )
        self._n_input = 0
        self._last_end: int | None = None
        # Recent wheel steps (for re-building down-weighted factors), by step index.
        self._recent = _RecentSteps()
        self.downweighted_steps = 0
        # Steps without wheel data since the last step with it (message, just outside the
        # readings), and whether any step had wheel data yet: see _note_wheel_coverage.
        self._uncovered: list[tuple[str, bool]] = []
        self._wheels_reached = False
        self.edge_steps = 0
        self.start_skipped = 0
        self.stretches: list[InputStretch] = []
        self._stretch: InputStretch | None = None  # the open one
        self._config = {
            "mode": mode,
            "lag_s": lag_s,
            "factorization": factorization,
            "reweight": reweight,
            "slip_variance_scale": slip_variance_scale,
            "wheel_kernel": wheel_kernel,
        }

    # ------------------------------------------------------------------ input

    def add_wheel_samples(
        self, stamps_ns: npt.ArrayLike, left_rad: npt.ArrayLike, right_rad: npt.ArrayLike
    ) -> None:
        """Encoder readings as unwrapped wheel angles (add them before the steps they cover)."""
        self.odometry.add_samples(stamps_ns, left_rad, right_rad)

    def add_wheel_ticks(
        self, stamps_ns: npt.ArrayLike, left_ticks: npt.ArrayLike, right_ticks: npt.ArrayLike
    ) -> None:
        """Encoder readings as raw (wrapping) counter values."""
        self.odometry.add_ticks(stamps_ns, left_ticks, right_ticks)

    def add_step(
        self,
        stamp_ns_start: int,
        stamp_ns_end: int,
        motion: npt.ArrayLike,
        cov: npt.ArrayLike,
        valid: bool = True,
    ) -> None:
        """One exteroceptive step (conventions in :mod:`visiodometry.fusion.steps`)."""
        m = np.asarray(motion, dtype=float)
        c = np.asarray(cov, dtype=float)
        if m.shape != (3,) or c.shape != (3, 3):
            raise InputError(
                f"step {self._n_input + len(self._pending)}: motion must have 3 entries and "
                f"cov be 3x3, got {np.shape(motion)} and {np.shape(cov)}"
            )
        self._pending.append((int(stamp_ns_start), int(stamp_ns_end), m, c, bool(valid)))
        if len(self._pending) >= self.block_steps:
            self.flush()

    def flush(self) -> None:
        """Process the steps collected by :meth:`add_step`."""
        if not self._pending:
            return
        p, self._pending = self._pending, []
        self._process(
            MotionSteps(
                np.array([x[0] for x in p], dtype=np.int64),
                np.array([x[1] for x in p], dtype=np.int64),
                np.array([x[2] for x in p]),
                np.array([x[3] for x in p]),
                np.array([x[4] for x in p], dtype=bool),
            )
        )

    def estimate(self) -> Array:
        """The newest pose's current estimate ``(x, y, theta)``."""
        self.flush()
        return self.smoother.estimate()

    def marginal_covariance(self) -> Array:
        """The newest pose's current marginal covariance (local coordinates)."""
        self.flush()
        return self.smoother.marginal_covariance()

    def _bad(self, reason: str, message: str) -> None:
        if self.strict:
            raise InputError(message)
        self.problems.note(reason, message)

    def _screen(self, steps: MotionSteps) -> MotionSteps:
        """Accepted steps (bridging gaps, skipping disordered ones); records input indices."""
        s_out: list[int] = []
        e_out: list[int] = []
        m_out: list[Array] = []
        c_out: list[Array] = []
        v_out: list[bool] = []
        idx_out: list[int] = []
        p_out: list[str] = []
        nan3 = np.full(3, np.nan)
        eye = np.eye(3)
        last = self._last_end
        problems = steps.problems
        fine = np.isfinite(steps.motion).all(axis=1) & covariances_ok(steps.cov)
        t0, t1 = steps.stamp_ns_start, steps.stamp_ns_end
        if (
            len(steps)
            and (last is None or int(t0[0]) == last)
            and bool(np.all(t1 > t0))
            and bool(np.all(t0[1:] == t1[:-1]))
            and bool(np.all(fine | ~steps.valid))
        ):
            # the usual block: contiguous, ordered, every valid step usable
            self._block_index = np.arange(self._n_input, self._n_input + len(steps))
            self._n_input += len(steps)
            self._last_end = int(t1[-1])
            return steps
        for i in range(len(steps)):
            k = self._n_input + i
            a, b = int(steps.stamp_ns_start[i]), int(steps.stamp_ns_end[i])
            if b <= a:
                self._bad(
                    "step stamps not increasing",
                    f"step {k}: ends at {b} ns, not after its start at {a} ns; step skipped",
                )
                continue
            if last is not None and a < last:
                self._bad(
                    "step stamps not monotonic",
                    f"step {k}: starts at {a} ns, before the previous step ended at {last} ns; "
                    "step skipped",
                )
                continue
            if last is not None and a > last:
                self.problems.note(
                    "gap bridged by wheels",
                    f"step {k}: starts {(a - last) * 1e-9:.3f} s after the previous step ended; "
                    "gap bridged by wheel odometry",
                )
                s_out.append(last)
                e_out.append(a)
                m_out.append(nan3)
                c_out.append(eye)
                v_out.append(False)
                p_out.append("")
                idx_out.append(-1)
            valid = bool(steps.valid[i])
            if valid and not fine[i]:
                problem = motion_problem(steps.motion[i], steps.cov[i])
                if problem is not None:
                    self._bad(
                        "invalid motion or covariance",
                        f"step {k}: {problem}; used as an invalid step (wheels only)",
                    )
                    valid = False
            s_out.append(a)
            e_out.append(b)
            m_out.append(steps.motion[i])
            c_out.append(steps.cov[i])
            v_out.append(valid)
            p_out.append(problems[i])
            idx_out.append(k)
            last = b
        self._n_input += len(steps)
        self._last_end = last
        self._block_index = np.array(idx_out, dtype=np.int64)
        return MotionSteps(
            np.array(s_out, dtype=np.int64),
            np.array(e_out, dtype=np.int64),
            np.array(m_out, dtype=float).reshape(-1, 3),
            np.array(c_out, dtype=float).reshape(-1, 3, 3),
            np.array(v_out, dtype=bool),
            tuple(p_out),
        )

    def add_steps(self, steps: MotionSteps) -> None:
        """A block of exteroceptive steps, in time order (vectorised where possible)."""
        self.flush()
        self._process(steps)

    def _process(self, steps: MotionSteps) -> None:
        block = self._screen(steps)
        if len(block) == 0:
            return
        wheel = self.odometry.steps(block.stamp_ns_start, block.stamp_ns_end)
        if self.smoother.n_poses == 0:
            block, wheel = self._start_where_usable(block, wheel)
        n = len(block)
        if n == 0:
            return
        base = self.detector.n_steps
        self._note_wheel_coverage(block, wheel, base)
        if block.problem is not None or self._stretch is not None:
            self._note_stretches(block, base)
        meas = measure(block, wheel, self.wheels.wheelbase_m, checked=True)
        decisions = self.detector.add(meas)
        if self.smoother.n_poses == 0:
            self.smoother.start(int(block.stamp_ns_start[0]), self._start_pose, self._start_cov)
        has = wheel.has_data
        # Channels slipping in each step of the block: on when the step was tested, or
        # switched on by a later step of the block whose windows reach back over it. Earlier
        # steps reached by a switch-on have their factors replaced (they are in the graph).
        chans = np.zeros((n, 3), dtype=bool)
        earlier: dict[int, set[int]] = {}
        if self.reweight:
            chans[:] = np.array([d[2] for d in decisions], dtype=bool).reshape(n, 3)
            for _, triggers, _ in decisions:
                for trig in triggers:
                    lo = max(trig.first, base)
                    if trig.last > lo:
                        chans[lo - base : trig.last - base, trig.channel] = True
                    for s in range(trig.first, min(trig.last, base)):
                        earlier.setdefault(s, set()).add(trig.channel)
            chans &= has[:, None]
        wm, wc = wheel.motion, wheel.cov
        hit = np.flatnonzero(chans.any(axis=1))
        if hit.size:
            wc = wc.copy()
            wc[hit] = self._wheel_cov(
                wheel.cov_by_wheel[hit], wheel.lateral_var_m2[hit], chans[hit]
            )
            self.downweighted_steps += int(hit.size)
        if earlier:
            self._inflate_earlier(earlier)
        self._recent.extend(
            base,
            motion=wm,
            parts=wheel.cov_by_wheel,
            lat=wheel.lateral_var_m2,
            chans=chans,
            has=has,
        )
        # one call for the block (the smoother splits it into updates); in pieces, each
        # reported, for large batch runs with a progress callback
        piece = 1000 if self.progress is not None and n > 2000 else n
        for i0 in range(0, n, piece):
            sl = slice(i0, min(n, i0 + piece))
            self.smoother.add_steps(
                block.stamp_ns_end[sl],
                ext_motion=block.motion[sl],
                ext_cov=block.cov[sl],
                ext_valid=block.valid[sl],
                wheel_motion=wm[sl],
                wheel_cov=wc[sl],
                wheel_valid=has[sl],
                validated=True,
            )
            if piece < n and self.progress is not None:
                self.progress(sl.stop, n)
        self._rows.add(
            input_index=self._block_index,
            wheel_motion=wheel.motion,
            ext_motion=np.where(block.valid[:, None], block.motion, np.nan),
        )
        if self.smoother.mode == "fixed_lag":
            # the wheel factors of steps that have left the window cannot be replaced
            self._recent.keep_from(self.smoother.oldest_kept, at_least=512)
        else:
            self._recent.keep_last(4096, longer_than=8192)
        if self._last_end is not None:
            # readings before the newest stamp are no longer needed: memory stays bounded
            self.odometry.forget_before(self._last_end)

    def _start_where_usable(
        self, block: MotionSteps, wheel: WheelSteps
    ) -> tuple[MotionSteps, WheelSteps]:
        """Before the first pose: drop the steps with neither a valid exteroceptive motion
        nor wheel data (counted, noted); the run starts at the first that has one."""
        usable = np.flatnonzero(block.valid | wheel.has_data)
        skip = int(usable[0]) if usable.size else len(block)
        if skip == 0:
            return block, wheel
        index = self._block_index
        first, last = int(index[0]), int(index[skip - 1])
        self.start_skipped += skip
        self.problems.note(
            "no usable motion at the start",
            f"steps {first}-{last} ({int(block.stamp_ns_start[0])}-"
            f"{int(block.stamp_ns_end[skip - 1])} ns): neither a valid exteroceptive motion "
            "nor wheel data; the run starts after them",
        )
        self._block_index = index[skip:]
        block = block.slice(skip, len(block))
        return block, self.odometry.steps(block.stamp_ns_start, block.stamp_ns_end)

    def _note_stretches(self, block: MotionSteps, base: int) -> None:
        """Extend or close the open stretch of steps with one input problem, open new ones."""
        problems = block.problems
        for j, problem in enumerate(problems):
            k = base + j
            open_ = self._stretch
            if open_ is not None and (problem != open_.problem or k != open_.last_step + 1):
                self.stretches.append(open_)
                open_ = self._stretch = None
            if not problem:
                continue
            valid = int(block.valid[j])
            end = int(block.stamp_ns_end[j])
            if open_ is None:
                start = int(block.stamp_ns_start[j])
                self._stretch = InputStretch(problem, start, end, k, k, valid)
            else:
                self._stretch = InputStretch(
                    problem, open_.start_ns, end, open_.first_step, k, open_.valid_steps + valid
                )

    def _note_wheel_coverage(self, block: MotionSteps, wheel: WheelSteps, base: int) -> None:
        """Record the steps of ``block`` without wheel data.

        A run of such steps is held until its end is known: at the start or the end of the
        run, with stamps just outside the readings (:meth:`WheelOdometry.just_outside`),
        it is the sensors starting or stopping a moment apart and is counted in
        ``edge_steps``; anywhere else (or further outside) each step is a problem, "no wheel
        data".
        """
        has = wheel.has_data
        if has.all() and not self._uncovered:
            self._wheels_reached = True
            return
        for j in range(len(block)):
            if has[j]:
                if self._uncovered:
                    self._end_uncovered(at_edge=not self._wheels_reached)
                self._wheels_reached = True
                continue
            k = int(self._block_index[j])
            a, b = int(block.stamp_ns_start[j]), int(block.stamp_ns_end[j])
            if not block.valid[j]:
                raise InputError(
                    f"step {k if k >= 0 else 'bridging ' + str(base + j)}: neither a valid "
                    f"exteroceptive motion nor wheel data ({a}-{b} ns); the pose chain "
                    "cannot continue"
                )
            self._uncovered.append(
                (
                    f"step {k}: no wheel readings around {a}-{b} ns; exteroceptive factor only",
                    bool(wheel.just_outside[j]),
                )
            )

    def _end_uncovered(self, *, at_edge: bool) -> None:
        """Close the run of steps without wheel data (see :meth:`_note_wheel_coverage`)."""
        run, self._uncovered = self._uncovered, []
        if at_edge and all(outside for _, outside in run):
            self.edge_steps += len(run)
            return
        for message, _ in run:
            self._bad("no wheel data", message)

    def _wheel_cov(self, parts: Array, lat: Array, chans: npt.NDArray[np.bool_]) -> Array:
        """Wheel motion covariances of steps with the slipping ``chans`` down-weighted: a
        slipping wheel's distance variance (channels 0, 1) or the skid allowance (2)
        multiplied by ``slip_variance_scale`` (``parts``: :attr:`WheelSteps.cov_by_wheel`)."""
        scale = self.slip_variance_scale
        return scaled_wheel_covariance(
            parts, lat, np.where(chans[:, :2], scale, 1.0), np.where(chans[:, 2], scale, 1.0)
        )

    def _inflate_earlier(self, earlier: dict[int, set[int]]) -> None:
        """Down-weight the wheel factors of steps before the block on newly slipping channels."""
        rec = self._recent
        steps = [s for s in sorted(earlier) if rec.holds(s) and bool(rec.get("has", s))]
        rows = []
        for s in steps:
            chans = rec.get("chans", s)
            new = [c for c in earlier[s] if not chans[c]]
            if not new:
                continue
            if not chans.any():
                self.downweighted_steps += 1
            chans[new] = True
            rows.append(s)
        if not rows:
            return
        idx = np.array(rows, dtype=np.int64)
        c = self._wheel_cov(rec.take("parts", idx), rec.take("lat", idx), rec.take("chans", idx))
        self.smoother.replace_wheel_factors(idx, rec.take("motion", idx), c)

    # ------------------------------------------------------------------ absolute factors

    def add_surveyed_end_pose(self, motion: npt.ArrayLike, cov: npt.ArrayLike) -> None:
        """The surveyed start-to-end pose (paper §4.1); needs ``mode="full"``."""
        self.flush()
        self.smoother.add_surveyed_end_pose(motion, cov)
        self.smoother.refine()

    def add_return_to_start(self, cov: npt.ArrayLike) -> None:
        """The run ended where it started; needs ``mode="full"``."""
        self.flush()
        self.smoother.add_return_to_start(cov)
        self.smoother.refine()

    # ------------------------------------------------------------------ output

    def result(self) -> FusionResult:
        """Close open slip intervals and collect the results."""
        self.flush()
        if self.smoother.n_poses == 0 and self.start_skipped:
            raise InputError(
                f"steps 0-{self.start_skipped - 1}: none has a valid exteroceptive motion or "
                "wheel data; nothing to fuse"
            )
        if self._uncovered:
            # the run ends here: a trailing run is at the edge if wheels came before it
            self._end_uncovered(at_edge=self._wheels_reached)
        if self._stretch is not None:
            self.stretches.append(self._stretch)
            self._stretch = None
        self.detector.finish()
        intervals = self.detector.intervals()
        table = self.detector.step_table(intervals)
        table["input_index"] = self._rows.get("input_index", (), np.int64)
        problems = self.odometry.problems.merged(self.problems)
        return FusionResult(
            trajectory=self.smoother.trajectory(),
            intervals=intervals,
            steps=table,
            wheel_motion=self._rows.get("wheel_motion", (3,)),
            ext_motion=self._rows.get("ext_motion", (3,)),
            problems=problems,
            replaced_factors=self.smoother.replaced,
            downweighted_steps=self.downweighted_steps,
            edge_steps=self.edge_steps,
            config=dict(self._config),
            input_stretches=list(self.stretches),
            start_skipped=self.start_skipped,
        )


def fuse_run(
    wheels: Wheels,
    steps: MotionSteps,
    *,
    stamps_ns: npt.ArrayLike,
    left_rad: npt.ArrayLike,
    right_rad: npt.ArrayLike,
    **options: Any,
) -> FusionResult:
    """Batch convenience: all wheel readings and steps at once (options as :class:`Fuser`)."""
    fuser = Fuser(wheels, **options)
    fuser.add_wheel_samples(stamps_ns, left_rad, right_rad)
    fuser.add_steps(steps)
    return fuser.result()
