"""Wheel samples from JointState or WheelTicks messages of a bag."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from visiodometry.core.errors import option_name
from visiodometry.datasets import messages as msgs
from visiodometry.datasets.model import WheelSamples
from visiodometry.datasets.plan import _Index
from visiodometry.datasets.stored import _names, _Stream
from visiodometry.datasets.topics import _secs

if TYPE_CHECKING:
    from visiodometry.datasets.bag import BagRecording


class _WheelDecoder:
    """Collects wheel samples from JointState or WheelTicks messages, picking the joints."""

    def __init__(
        self,
        rec: BagRecording,
        topic: str | None,
        msgtype: str | None,
        joints: tuple[str, str] | None,
        index: _Index,
    ) -> None:
        self.rec = rec
        self.topic = topic or ""
        self.ticks = msgtype == msgs.WHEEL_TICKS
        self.joints = joints
        self.index = index
        self.names: tuple[str, str] | None = None
        self.stamps: list[int] = []
        self.left: list[float] = []
        self.right: list[float] = []
        self.error = ""
        # decoded a block at a time (add_stream): the samples of each block, and the first
        # message and the count of those skipped (1: joint missing, 2: NaN)
        self._parts: list[tuple[npt.NDArray[Any], ...]] = []
        self._skipped: dict[int, tuple[int, int]] = {}

    def _pick(self, names: list[str], values: int) -> tuple[str, str] | None:
        if self.joints is not None:
            missing = [j for j in self.joints if j not in names]
            if missing:
                self.error = (
                    f"{self.rec.path}: {self.topic}: no wheel joint(s) {missing} (from "
                    f"{option_name('wheel_joints')}); joints are {names}"
                )
                return None
            return self.joints
        if not names and values == 2:
            return ("0", "1")
        lefts = [n for n in names if "left" in n.lower()]
        rights = [n for n in names if "right" in n.lower()]
        for side in (lefts, rights):
            if len(side) > 1:
                wheel = [n for n in side if "wheel" in n.lower()]
                side[:] = wheel if len(wheel) == 1 else side
        if len(lefts) == 1 and len(rights) == 1:
            return lefts[0], rights[0]
        self.error = (
            f"{self.rec.path}: {self.topic}: cannot tell the left and right wheel joints "
            f"apart among {names}; choose them with "
            f"{option_name('wheel_joints', 'wheel_joints=(left, right)')}"
        )
        return None

    def add(self, i: int, log_ns: int, msg: Any) -> None:
        if self.error:
            return
        names = [str(n) for n in msg.name]
        values = np.asarray(msg.ticks if self.ticks else msg.position)
        if self.names is None:
            self.names = self._pick(names, values.size)
            if self.names is None:
                return
        where = f"{self.topic} message {i} (t={_secs(log_ns)})"
        try:
            if self.names == ("0", "1"):
                li, ri = 0, 1
            else:
                li, ri = names.index(self.names[0]), names.index(self.names[1])
            lv, rv = values[li], values[ri]
        except (ValueError, IndexError):
            self.index.warnings.add(
                "missing wheel joint", f"{where}: joint {list(self.names)} missing; sample skipped"
            )
            return
        if not self.ticks and not (math.isfinite(float(lv)) and math.isfinite(float(rv))):
            self.index.warnings.add(
                "NaN wheel angle", f"{where}: NaN joint position; sample skipped"
            )
            return
        self.stamps.append(msgs.stamp_of(msg) or log_ns)
        self.left.append(lv)
        self.right.append(rv)

    def fields(self) -> list[str]:
        """The fields :meth:`add_stream` reads."""
        return ["header.stamp.sec", "header.stamp.nanosec", "ticks" if self.ticks else "position"]

    def add_stream(self, dec: _Stream, logs: npt.NDArray[np.int64], first: int = 0) -> None:
        """A block of the topic's messages (messages ``first``, ... of it, their bag times
        ``logs``), decoded a layout at a time: the samples, warnings and joint choice that
        :meth:`add` of each message in turn gives (blocks in order; then :meth:`finish`)."""
        n = logs.size
        field = self.fields()
        if self.error:
            return
        if first == 0:
            head: tuple[list[str], int] | None = None  # message 0's joint names and values
            for j, msg in dec.single:
                if j == 0:
                    head = (
                        [str(x) for x in msg.name],
                        np.asarray(msg.ticks if self.ticks else msg.position).size,
                    )
            for idx, strings, cols in dec.groups:
                if idx.size and idx[0] == 0:
                    head = _names(strings), int(cols[field[2]].shape[1])
            if head is None:
                return  # no messages, or message 0 could not be decoded (an error is raised)
            if self.names is None:
                self.names = self._pick(*head)
        if self.names is None:
            return
        status = np.full(n, -1, dtype=np.int8)  # 0 sample, 1 joint missing, 2 NaN
        stamps = np.zeros(n, dtype=np.int64)
        dtype = np.int64 if self.ticks else np.float64
        left, right = np.zeros(n, dtype=dtype), np.zeros(n, dtype=dtype)
        parts = [(idx, _names(strings), cols) for idx, strings, cols in dec.groups]
        for j, msg in dec.single:
            vals = np.asarray(msg.ticks if self.ticks else msg.position, dtype=dtype)
            st = msg.header.stamp
            cols = {field[0]: np.array([st.sec]), field[1]: np.array([st.nanosec])}
            cols[field[2]] = vals.reshape(1, -1)
            parts.append((np.array([j]), [str(x) for x in msg.name], cols))
        for idx, names, cols in parts:
            vals = cols[field[2]]
            st = cols[field[0]].astype(np.int64) * 1_000_000_000 + cols[field[1]].astype(np.int64)
            stamps[idx] = np.where(st == 0, logs[idx], st)  # as stamp_of(msg) or log time
            if self.names == ("0", "1"):
                li, ri = 0, 1
            elif self.names[0] in names and self.names[1] in names:
                li, ri = names.index(self.names[0]), names.index(self.names[1])
            else:
                li = ri = vals.shape[1]
            if max(li, ri) >= vals.shape[1]:
                status[idx] = 1
                continue
            lv, rv = vals[:, li], vals[:, ri]
            left[idx], right[idx] = lv, rv
            bad = np.zeros(idx.size, dtype=bool)
            if not self.ticks:
                bad = ~(np.isfinite(lv) & np.isfinite(rv))
            status[idx] = np.where(bad, 2, 0)
        for code in (1, 2):
            hit = np.flatnonzero(status == code)
            if hit.size:
                at, count = self._skipped.get(code, (first + int(hit[0]), 0))
                self._skipped[code] = (at, count + int(hit.size))
        ok = status == 0
        self._parts.append((stamps[ok], left[ok], right[ok]))

    def finish(self, logs: npt.NDArray[np.int64]) -> None:
        """The warnings of the samples :meth:`add_stream` skipped (``logs``: the bag times
        of all the topic's messages)."""
        if self.names is None:
            return
        for code, kind, what in (
            (1, "missing wheel joint", f"joint {list(self.names)} missing; sample skipped"),
            (2, "NaN wheel angle", "NaN joint position; sample skipped"),
        ):
            if code in self._skipped:
                i, count = self._skipped[code]
                where = f"{self.topic} message {i} (t={_secs(int(logs[i]))})"
                self.index.warnings.add(kind, f"{where}: {what}", count)

    def samples(self) -> WheelSamples | None:
        self.index.wheel_error = self.error
        if not self.topic or self.error:
            return None
        names = self.names if self.names and self.names != ("0", "1") else ("left", "right")
        if self._parts:  # decoded a block at a time: the arrays, joined once
            stamps = np.concatenate([b[0] for b in self._parts])
            left = np.concatenate([b[1] for b in self._parts])
            right = np.concatenate([b[2] for b in self._parts])
            self._parts = []
        else:
            stamps = np.array(self.stamps, dtype=np.int64)
            left, right = np.array(self.left), np.array(self.right)
        if not stamps.size:
            self.index.wheel_error = f"{self.rec.path}: {self.topic}: no usable wheel samples"
            return None
        return WheelSamples(
            stamps.astype(np.int64, copy=False),
            left,
            right,
            "ticks" if self.ticks else "rad",
            self.topic,
            names,
        )
