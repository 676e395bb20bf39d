"""The slip detector's per-step rows: stored, spooled, and read as lists for its walk.

:class:`RowStore` keeps the per-step columns (amortised append, optionally spooled to disk),
:class:`RowLists` hands a range of them to the sequential walk as Python lists,
:func:`window_starts` finds each window's first step. Private to
:mod:`visiodometry.fusion.slip`.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt

from visiodometry.core.spool import SpoolColumns

Array = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]


class RowStore:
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


class RowLists:
    """Columns of detector rows ``lo .. hi - 1`` as Python lists, for the sequential walk
    (indexing a list costs a fraction of indexing an array element)."""

    def __init__(self, st: RowStore, lo: int, hi: int) -> None:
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

    def store_back(self, st: RowStore, base: int, z2: Array) -> None:
        """Write what the walk computed for rows ``base ..`` (slip, z2, z2long) back."""
        i = base - self.lo
        rows = slice(base - st.first, st.n - st.first)
        st.arrays["slip"][rows, 0] = self.slip0[i:]
        st.arrays["slip"][rows, 1] = self.slip1[i:]
        st.arrays["z2"][rows] = z2
        for c in range(3):
            st.arrays["z2long"][rows, c] = self.z2long[c][i:]


def window_starts(starts: IntArray, ends: IntArray, scales_ns: list[int]) -> IntArray | None:
    """``(m, n_scales)`` index into ``starts`` of the first step of each window: the first
    step starting at or after ``end - scale - 1`` (``None`` if ``starts`` is not sorted, when
    the windows are searched one by one)."""
    if starts.size > 1 and bool(np.any(starts[1:] < starts[:-1])):
        return None
    bound = ends[:, None] - np.asarray(scales_ns, dtype=np.int64)[None, :] - 1
    out: IntArray = np.searchsorted(starts, bound, side="left").astype(np.int64)
    return out
