"""The summary of a recording: its streams, their topics and coverage."""

from __future__ import annotations

from collections.abc import Collection, Sequence
from dataclasses import dataclass

from visiodometry.datasets.model import StampProblems, WarningCounter
from visiodometry.datasets.trajectory import format_stamp


@dataclass(frozen=True)
class Stream:
    """A topic (or folder stream) of a recording: name, message type, message count."""

    topic: str
    msgtype: str
    count: int

    def describe(self) -> str:
        """``topic (type, N msgs)`` for error messages."""
        return f"{self.topic} ({self.msgtype}, {self.count} msgs)"


def _listing(streams: Sequence[Stream]) -> str:
    return "; ".join(s.describe() for s in streams) if streams else "no topics"


@dataclass(frozen=True)
class TopicSummary:
    """Per-topic line of :class:`RecordingSummary`.

    ``stamps`` are the statistics of the stamps the toolkit uses (``stamp_source``:
    ``header``, ``bag`` or ``file``); ``offset_ms`` is the median of bag time minus header
    stamp and ``max_offset_ms`` its largest magnitude (0 where not applicable).
    """

    topic: str
    msgtype: str
    count: int
    stamps: StampProblems
    stamp_source: str
    offset_ms: float = 0.0
    max_offset_ms: float = 0.0
    role: str = ""


#: A stream the toolkit uses that covers less than this share of the recording's span, or
#: starts or ends more than ``COVERAGE_EDGE_S`` apart from it, is a problem: data that
#: stops early (a cut file, a driver that died) would otherwise give a shorter or wrong
#: result without a word.
COVERAGE_SHARE = 0.9
COVERAGE_EDGE_S = 2.0


@dataclass(frozen=True)
class StreamCoverage:
    """The time span one stream the toolkit uses covers, against the recording's.

    The recording's span runs from the first to the last stamp of the streams used
    (cameras, wheels, ground truth). ``role`` is ``camera <name>``, ``wheels`` or ``ground
    truth``; ``start_ns``/``end_ns`` the stream's first and last stamp (0 when empty).
    """

    role: str
    topic: str
    messages: int
    start_ns: int
    end_ns: int
    span_start_ns: int
    span_end_ns: int

    @property
    def duration_s(self) -> float:
        """Time from the stream's first to its last stamp."""
        return max(self.end_ns - self.start_ns, 0) * 1e-9

    @property
    def share(self) -> float:
        """Share of the recording's span the stream covers (1 for a zero-length span)."""
        span = self.span_end_ns - self.span_start_ns
        if self.messages == 0:
            return 0.0
        return min(max(self.end_ns - self.start_ns, 0) / span, 1.0) if span > 0 else 1.0

    @property
    def late_s(self) -> float:
        """How long after the recording's start the stream starts."""
        return max(self.start_ns - self.span_start_ns, 0) * 1e-9 if self.messages else 0.0

    @property
    def early_s(self) -> float:
        """How long before the recording's end the stream ends."""
        return max(self.span_end_ns - self.end_ns, 0) * 1e-9 if self.messages else 0.0

    @property
    def problem(self) -> str:
        """Why the stream covers much less than the recording, or ``""``."""
        span_s = max(self.span_end_ns - self.span_start_ns, 0) * 1e-9
        if self.messages == 0:
            return f"{self.topic} ({self.role}): no messages in a recording of {span_s:.1f} s"
        late = self.late_s > COVERAGE_EDGE_S
        early = self.early_s > COVERAGE_EDGE_S
        if not (late or early or self.share < COVERAGE_SHARE):
            return ""
        where = [f"starts {self.late_s:.1f} s after"] if late else []
        where += [f"ends {self.early_s:.1f} s before"] if early else []
        return (
            f"{self.topic} ({self.role}): covers {self.duration_s:.1f} s of the recording's "
            f"{span_s:.1f} s ({self.share:.0%}"
            + (f"; {' and '.join(where)} the others" if where else "")
            + "): its data stops short (a cut file, a stopped driver?)"
        )

    def format_line(self, width: int) -> str:
        """One line for ``inspect``: role, topic, span relative to the recording's start."""
        a = (self.start_ns - self.span_start_ns) * 1e-9 if self.messages else 0.0
        b = (self.end_ns - self.span_start_ns) * 1e-9 if self.messages else 0.0
        line = f"  {self.role:<14} {self.topic:<{width}}  {a:8.3f} to {b:8.3f} s  {self.share:4.0%}"
        return line + ("  (too short)" if self.problem else "")


@dataclass(frozen=True)
class RecordingSummary:
    """What a recording holds and what the toolkit would use from it.

    Printed by ``visiodometry inspect`` (``str(summary)``): topics with types, counts,
    rates and stamp problems, the streams chosen for cameras, wheels and ground truth (or
    why none could be chosen) and the time each covers (``coverage``), frame sets, stored
    rigs, labels, and counted warnings. A stream that covers much less of the recording
    than the others is one of the ``problems``.
    """

    path: str
    format: str
    start_ns: int
    end_ns: int
    topics: tuple[TopicSummary, ...]
    cameras: dict[str, str]
    camera_problem: str
    wheel_topic: str | None
    wheel_problem: str
    ground_truth_topic: str | None
    ground_truth_problem: str
    frame_sets: int
    sync_tolerance_ns: int
    has_rig: bool
    has_truth_rig: bool
    labels: int
    tape_marks: int
    warnings: WarningCounter
    problems: tuple[str, ...]
    coverage: tuple[StreamCoverage, ...] = ()

    def coverage_problems(self, roles: Collection[str] | None = None) -> list[str]:
        """The coverage problems of the streams in ``roles`` (``camera <name>``,
        ``wheels``, ``ground truth``; default all)."""
        return [
            c.problem for c in self.coverage if c.problem and (roles is None or c.role in roles)
        ]

    @property
    def duration_s(self) -> float:
        """Time from the first to the last stamp."""
        return max(self.end_ns - self.start_ns, 0) * 1e-9

    def format_text(self) -> str:
        """The summary as text, like ``rosbag info`` plus what the toolkit would use."""
        out = [
            f"path:      {self.path}",
            f"format:    {self.format}",
            f"duration:  {self.duration_s:.3f} s (stamps {format_stamp(self.start_ns)} "
            f"to {format_stamp(self.end_ns)} s)",
            f"messages:  {sum(t.count for t in self.topics)}",
            "topics:",
        ]
        width = max((len(t.topic) for t in self.topics), default=10)
        twidth = max((len(t.msgtype) for t in self.topics), default=10)
        for t in self.topics:
            line = f"  {t.topic:<{width}}  {t.msgtype:<{twidth}}  {t.count:>7} msgs"
            if t.stamps.rate_hz:
                line += f"  {t.stamps.rate_hz:8.2f} Hz"
            if t.stamp_source == "header" and t.max_offset_ms:
                line += (
                    f"  header stamps (bag time {t.offset_ms:+.1f} ms, "
                    f"max {t.max_offset_ms:.1f} ms)"
                )
            elif t.stamp_source == "bag":
                line += "  bag time"
            if t.role:
                line += f"  [{t.role}]"
            out.append(line)
        out.append("uses:")
        if self.cameras:
            cams = ", ".join(f"{k}={v}" for k, v in self.cameras.items())
            out.append(
                f"  cameras:      {cams} ({self.frame_sets} frame sets, "
                f"sync tolerance {self.sync_tolerance_ns * 1e-6:.1f} ms)"
            )
        else:
            out.append(f"  cameras:      none ({self.camera_problem})")
        out.append(
            f"  wheels:       {self.wheel_topic or 'none'}"
            + (f" ({self.wheel_problem})" if self.wheel_problem else "")
        )
        out.append(
            f"  ground truth: {self.ground_truth_topic or 'none'}"
            + (f" ({self.ground_truth_problem})" if self.ground_truth_problem else "")
        )
        out.append(
            f"  rig: {'stored' if self.has_rig else 'none'}; true rig: "
            f"{'stored' if self.has_truth_rig else 'none'}; slip labels: {self.labels}; "
            f"tape marks: {self.tape_marks}"
        )
        if self.coverage:
            cov = self.coverage[0]
            span = max(cov.span_end_ns - cov.span_start_ns, 0) * 1e-9
            out.append(
                f"coverage:  {span:.3f} s from {format_stamp(cov.span_start_ns)} s "
                "(times below from there)"
            )
            tw = max(len(c.topic) for c in self.coverage)
            out += [c.format_line(tw) for c in self.coverage]
        out.append("problems:" if self.problems else "problems: none")
        out += [f"  {p}" for p in self.problems]
        out.append("warnings:" if len(self.warnings) else "warnings: none")
        out += [f"  {w}" for w in self.warnings.lines()]
        return "\n".join(out)

    def __str__(self) -> str:
        return self.format_text()
