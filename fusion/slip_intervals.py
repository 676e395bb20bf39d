"""Slip intervals: what the detector found, refined, measured and merged over the wheels.

A channel's raw interval (:class:`RawInterval`, from the detector's hysteresis) has its ends
refined to the sub-interval that maximises the likelihood ratio of a mean shift
(:func:`refine`), is measured from the detector's rows (:func:`describe`: slip ratios,
displacement lost in metres) and same-kind intervals of the two wheels that overlap are
merged (:func:`merge_wheels`). :class:`SlipInterval` is the result the applications see.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from visiodometry.core import kinematics
from visiodometry.fusion._slip_rows import RowStore

Array = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

CHANNELS = ("left", "right", "lateral")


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
class RawInterval:
    """A channel interval before refinement."""

    channel: int
    first: int
    last: int
    detected: int
    peak: float


def refine(st: RowStore, raw: RawInterval, lo_limit: int, longest_ns: int) -> tuple[int, int]:
    """Sub-interval maximising ``(sum s)^2 / sum var`` near the raw ends (steps
    ``lo_limit ..`` only; ``longest_ns`` the detector's longest window)."""
    c = raw.channel
    step_ns = int(st.row("end", raw.last) - st.row("start", raw.last))
    margin = max(8, int(longest_ns / max(1, step_ns)) + 4)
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


def describe(
    st: RowStore,
    channel: int,
    first: int,
    last: int,
    detected: int,
    peak: float,
    *,
    peak_window_s: float,
) -> SlipInterval:
    """The interval of ``channel`` over steps ``first .. last`` (inclusive) measured from the
    detector's rows: kind, slip ratios, displacement lost (m); ``detected`` is the step at
    which it switched on, ``peak`` its largest windowed statistic."""
    usable = st.rows("usable", first, last + 1)
    starts, ends = st.rows("start", first, last + 1), st.rows("end", first, last + 1)
    pw = round(peak_window_s * 1e9)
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


def assert_raw(raw: RawInterval | None) -> RawInterval:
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


def merge_wheels(
    found: list[SlipInterval], describe: Callable[[int, int, int, int, float], SlipInterval]
) -> list[SlipInterval]:
    """Merge overlapping same-kind intervals of the two wheels into one on both wheels
    (``describe(channel, first, last, detected, peak)`` measures the merged one per wheel)."""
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
        a = describe(0, first, last, min(li.first_step, ri.first_step), 0.0)
        b = describe(1, first, last, 0, 0.0)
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
