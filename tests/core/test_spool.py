"""Per-step columns on disk (issue 12, section 5): written in blocks, read back whole."""

from __future__ import annotations

import gc
from pathlib import Path

import numpy as np
import pytest

from visiodometry.core.columns import Columns
from visiodometry.core.spool import (
    Spool,
    Strings,
    count_nonzero,
    is_mapped,
    read_rows,
    read_strings,
    release,
    row_blocks,
)


def test_columns_written_in_blocks_read_back_as_maps_equal_the_in_memory_ones(
    tmp_path: Path,
) -> None:
    rng = np.random.default_rng(0)
    blocks = [rng.normal(size=(m, 2, 3)) for m in (5, 1, 0, 17)]
    flags = [rng.random(m) < 0.5 for m in (5, 1, 0, 17)]
    spool = Spool(tmp_path)
    assert spool.folder.parent == tmp_path
    disk, memory = spool.columns("t"), Columns()
    for b, f in zip(blocks, flags):
        disk.add(x=b, ok=f)
        memory.add(x=b, ok=f)
    x, ok = disk.get("x", (2, 3)), disk.get("ok", (), bool)
    assert isinstance(x, np.memmap) and is_mapped(x) and is_mapped(ok[3:])
    np.testing.assert_array_equal(x, memory.get("x", (2, 3)))
    np.testing.assert_array_equal(ok, memory.get("ok", (), bool))
    assert count_nonzero(ok) == int(np.count_nonzero(np.concatenate(flags)))
    # rows read from the file, not through the map: ordinary arrays, the same values
    part = read_rows(x[2:], 1, 9)
    assert not is_mapped(part) and part.shape == (8, 2, 3)
    np.testing.assert_array_equal(part, np.concatenate(blocks)[3:11])
    np.testing.assert_array_equal(disk.read("x", 20, 99), np.concatenate(blocks)[20:])
    assert read_rows(x, 7, 7).shape == (0, 2, 3)
    # the column's own type and row shape, or an error (a map cannot convert)
    with pytest.raises(TypeError, match=r"t\.x holds float64 rows of shape \(2, 3\)"):
        disk.get("x", (3,))
    with pytest.raises(ValueError, match=r"rows of shape \(2, 3\), got \(3,\)"):
        disk.add(x=np.zeros((1, 3)))
    assert disk.get("never", (3,)).shape == (0, 3)
    # an array not mapped from a file is its own rows
    plain = np.arange(10.0)
    assert not is_mapped(plain) and read_rows(plain, 2, 4).base is plain


def test_a_table_name_is_taken_once_so_earlier_maps_keep_their_data() -> None:
    # a file is never rewritten: a map of a truncated file would fault on its lost pages
    spool = Spool()
    first = spool.columns("steps")
    first.add(v=np.arange(1000.0))
    old = first.get("v")
    again = spool.columns("steps")
    again.add(v=np.zeros(3))
    assert again.path("v") != first.path("v")
    np.testing.assert_array_equal(old, np.arange(1000.0))
    np.testing.assert_array_equal(again.get("v"), np.zeros(3))
    with pytest.raises(ValueError, match="not a plain file name"):
        spool.columns("../elsewhere")


def test_the_folder_goes_with_the_spool_and_its_maps_stay_readable() -> None:
    spool = Spool()
    folder = spool.folder
    cols = spool.columns("t")
    cols.add(v=np.arange(5000.0))
    v = cols.get("v")
    cols.close()
    del spool, cols
    gc.collect()
    assert not folder.exists()
    # the removed file lives on in its map; rows are then read through it
    np.testing.assert_array_equal(read_rows(v, 4990, 5000), np.arange(4990.0, 5000.0))
    assert float(v[-1]) == 4999.0


def _resident_kib(path: Path) -> int | None:
    """Resident KiB of this process's maps of ``path`` (Linux ``/proc/self/smaps``)."""
    try:
        lines = Path("/proc/self/smaps").read_text().splitlines()
    except OSError:
        return None
    total, inside = 0, False
    for line in lines:
        head = line.split()
        if head and "-" in head[0] and len(head) >= 5:  # a map's first line
            inside = line.rstrip().endswith(str(path))
        elif inside and line.startswith("Rss:"):
            total += int(head[1])
    return total


def test_reading_rows_leaves_a_map_unread_and_release_lets_go_of_read_pages() -> None:
    # 800 kB of values: through the map they become resident, read_rows reads the file
    spool = Spool()
    cols = spool.columns("t")
    cols.add(v=np.arange(100_000.0))
    v = cols.get("v")
    before = _resident_kib(cols.path("v"))
    if before is None:
        pytest.skip("needs Linux /proc/self/smaps")
    total = sum(float(read_rows(v, a, b).sum()) for a, b in row_blocks(len(v), 10_000))
    assert total == 100_000 * 99_999 / 2
    assert _resident_kib(cols.path("v")) == before == 0
    assert float(v.sum()) == total  # every page read through the map
    assert _resident_kib(cols.path("v")) >= 780
    release(v[10:])  # (a view: its map's pages)
    release(np.arange(3.0))  # nothing to do for an ordinary array
    assert _resident_kib(cols.path("v")) == 0
    np.testing.assert_array_equal(v[:5], np.arange(5.0))  # the values stay
    assert float(v.sum()) == total


def test_strings_as_text_and_end_offsets() -> None:
    words = ["", "rigidity: 3 um", "", "gefror: ä", "", "x" * 300, "ok"]
    spool = Spool()
    col = spool.strings("reason")
    col.add(words[:3])
    col.add([])
    col.add(words[3:])
    s = col.get()
    assert isinstance(s, Strings) and len(s) == len(words)
    assert list(s) == words and s[3] == "gefror: ä" and s[-1] == "ok"
    tail = s[2:6]
    assert isinstance(tail, Strings) and list(tail) == words[2:6] and tail[1] == "gefror: ä"
    assert s.read(1, 5) == words[1:5] and read_strings(tail, 1, 3) == words[3:5]
    assert read_strings(words, 1, 3) == words[1:3]
    with pytest.raises(IndexError):
        s[len(words)]
    empty = spool.strings("none")
    empty.add(["", ""])
    assert list(empty.get()) == ["", ""]


def test_row_blocks_cover_the_rows_once() -> None:
    assert list(row_blocks(0)) == []
    assert list(row_blocks(7, 3)) == [(0, 3), (3, 6), (6, 7)]
    covered = [i for a, b in row_blocks(10_000) for i in range(a, b)]
    assert covered == list(range(10_000))
