"""Outputs never leave a partial file, never destroy what is not their own, and survive
killed and concurrent runs (issue 12, sections 1 and 3)."""

from __future__ import annotations

import hashlib
import json
import os
import re
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import pytest

from visiodometry.core import atomic
from visiodometry.core.atomic import (
    MARKER,
    OutputKind,
    atomic_dir,
    atomic_file,
    claim_output,
    write_text_atomic,
)
from visiodometry.core.errors import OutputError

ROOT = Path(__file__).resolve().parents[1]
RUN = OutputKind("run", "a 'run' output folder", folder=True)
OTHER = OutputKind("other", "an 'other' output folder", folder=True)
NOTE = OutputKind("note", "a note file", folder=False, signature="# a note\n")


def snapshot(folder: Path) -> dict[str, str]:
    """Every entry under ``folder`` (hidden ones too): a file's SHA-256, ``dir`` for folders."""
    out = {}
    for p in sorted(folder.rglob("*")):
        key = str(p.relative_to(folder))
        out[key] = "dir" if p.is_dir() else hashlib.sha256(p.read_bytes()).hexdigest()
    return out


def write_run(path: Path, text: str, kind: OutputKind = RUN, **kw: object) -> None:
    with claim_output(path, kind, **kw) as out:  # type: ignore[arg-type]
        out.staging.mkdir()
        (out.staging / "result.txt").write_text(text)


def test_atomic_file_keeps_old_content_on_error(tmp_path: Path) -> None:
    target = tmp_path / "out.txt"
    write_text_atomic(target, "good")
    with pytest.raises(RuntimeError), atomic_file(target) as tmp:
        tmp.write_text("half")
        raise RuntimeError("crash mid-write")
    assert target.read_text() == "good"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.txt"]


def test_atomic_dir_replaces_only_when_complete(tmp_path: Path) -> None:
    target = tmp_path / "report"
    with atomic_dir(target) as tmp:
        (tmp / "a.txt").write_text("1")
    assert (target / "a.txt").read_text() == "1"
    with pytest.raises(ValueError), atomic_dir(target) as tmp:
        (tmp / "b.txt").write_text("2")
        raise ValueError("bad input")
    assert sorted(p.name for p in target.iterdir()) == ["a.txt"]
    with atomic_dir(target) as tmp:
        (tmp / "c.txt").write_text("3")
    assert sorted(p.name for p in target.iterdir()) == ["c.txt"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["report"]


def test_plain_writers_refuse_the_other_type_of_entry(tmp_path: Path) -> None:
    # `calibrate tape -o EXISTING_DIR` ended in IsADirectoryError after the calibration
    (tmp_path / "d").mkdir()
    (tmp_path / "d" / "keep.txt").write_text("mine")
    (tmp_path / "f.txt").write_text("mine")
    before = snapshot(tmp_path)
    with pytest.raises(OutputError, match=r"d: is a folder with 1 entry; expected a file path"):
        write_text_atomic(tmp_path / "d", "x")
    with (
        pytest.raises(OutputError, match=r"f\.txt: is a file; expected a folder path"),
        atomic_dir(tmp_path / "f.txt"),
    ):
        pass
    assert snapshot(tmp_path) == before


def test_an_output_replaces_only_an_earlier_output_of_its_kind(tmp_path: Path) -> None:
    out = tmp_path / "out"
    write_run(out, "first")
    marker = json.loads((out / MARKER).read_text())
    assert marker["format"] == "visiodometry-output/1" and marker["kind"] == "run"
    assert marker["command"] and marker["written"]
    write_run(out, "second")  # its own earlier output: replaced without asking
    assert (out / "result.txt").read_text() == "second"
    # another kind's output, an unrelated folder: refused, untouched; replaced on request
    unrelated = tmp_path / "photos"
    unrelated.mkdir()
    (unrelated / "holiday.jpg").write_bytes(b"\xff\xd8 not really")
    before = snapshot(tmp_path)
    with pytest.raises(OutputError, match=r"out: exists and is not an 'other' output folder "):
        write_run(out, "x", OTHER)
    with pytest.raises(OutputError, match=r"photos: .*a folder with 1 entry.*overwrite=True"):
        write_run(unrelated, "x")
    assert snapshot(tmp_path) == before
    write_run(unrelated, "replaced", overwrite=True)
    assert sorted(p.name for p in unrelated.iterdir()) == [MARKER, "result.txt"]
    # an empty folder holds nothing to lose
    (tmp_path / "empty").mkdir()
    write_run(tmp_path / "empty", "into empty")
    # never a file where a folder goes, nor a folder where a file goes, even on request
    (tmp_path / "rig.yaml").write_text("format: visiodometry-rig/1\n")
    before = snapshot(tmp_path)
    with pytest.raises(OutputError, match=r"rig\.yaml: is a file, and a 'run' output folder"):
        write_run(tmp_path / "rig.yaml", "x", overwrite=True)
    with pytest.raises(OutputError, match=r"out: is an earlier 'run' output, and a note file"):
        claim_output(out, NOTE, overwrite=True)
    assert snapshot(tmp_path) == before
    # a file kind knows its own files by their header
    note = tmp_path / "n.txt"
    for text in ("# a note\nfirst\n", "# a note\nsecond\n"):
        with claim_output(note, NOTE) as claim:
            claim.staging.write_text(text)
    assert note.read_text() == "# a note\nsecond\n"
    with pytest.raises(OutputError, match=r"rig\.yaml: exists and is not a note file \(a file\)"):
        claim_output(tmp_path / "rig.yaml", NOTE)
    assert not [p.name for p in tmp_path.iterdir() if p.name.startswith(".")]


def test_never_the_working_directory_home_roots_or_inputs(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    work = tmp_path / "lab" / "work"
    rec = tmp_path / "inputs" / "rec"
    for folder in (work, rec, tmp_path / "home"):
        folder.mkdir(parents=True)
        (folder / "data.bin").write_bytes(os.urandom(64))
    rig = tmp_path / "inputs" / "rig.yaml"
    rig.write_text("format: visiodometry-rig/1\n")
    monkeypatch.chdir(work)
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    inputs = [str(rec), str(rig)]
    before = snapshot(tmp_path)
    cases = {
        ".": "is the working directory",
        "..": "contains the working directory",
        str(tmp_path): "contains the working directory",
        str(tmp_path / "home"): "is the home folder",
        "/": "is a filesystem root",
        str(rec): "is an input of this run",
        str(rec / "inside"): f"lies inside {rec}, an input of this run",
        str(rig): "is an input of this run",
        "../../inputs/rec/../rig.yaml": "is an input of this run",
    }
    if os.path.ismount("/proc"):
        cases["/proc"] = "is a mount point"
    for path, reason in cases.items():
        with pytest.raises(OutputError) as info:
            claim_output(path, RUN, overwrite=True, inputs=inputs)
        assert str(info.value).startswith(f"{path}: {reason}; "), info.value
        assert "\n" not in str(info.value)
    # a folder holding an input (here a symbolic link resolves to it)
    (tmp_path / "lab" / "link").symlink_to(rec)
    with pytest.raises(OutputError, match="is an input of this run"):
        claim_output(tmp_path / "lab" / "link", RUN, overwrite=True, inputs=inputs)
    with pytest.raises(OutputError, match=f"contains {rig}, an input"):
        claim_output(tmp_path / "inputs", RUN, overwrite=True, inputs=[str(rig)])
    (tmp_path / "lab" / "link").unlink()
    assert snapshot(tmp_path) == before


def _python(code: str) -> subprocess.Popen[str]:
    """A Python process running ``code``; it prints ``ready`` when it got that far."""
    return subprocess.Popen(
        [sys.executable, "-c", code],
        cwd=ROOT,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
        stdout=subprocess.PIPE,
        text=True,
    )


HOLD = """
import time
from visiodometry.core.atomic import OutputKind, claim_output
out = claim_output({target!r}, OutputKind("run", "a 'run' output folder", folder=True))
out.staging.mkdir()
(out.staging / "result.txt").write_text("half")
print("ready", flush=True)
time.sleep(60)
"""


def _ready(proc: subprocess.Popen[str]) -> None:
    assert proc.stdout is not None and proc.stdout.readline().strip() == "ready"


def test_a_second_run_refuses_while_the_first_holds_the_output(tmp_path: Path) -> None:
    out = tmp_path / "out"
    write_run(out, "previous")
    before = snapshot(tmp_path)
    first = _python(HOLD.format(target=str(out)))
    try:
        _ready(first)
        with pytest.raises(OutputError) as info:
            write_run(out, "second", overwrite=True)
        message = str(info.value)
        assert message.startswith(f"{out}: another run is writing it (process {first.pid}, `")
        assert "-c" in message and "started 20" in message and "choose another path" in message
    finally:
        first.kill()
        first.wait()
    # the kernel released the dead run's lock; its temporary is stale and goes
    assert (out / "result.txt").read_text() == "previous"
    stale = [p.name for p in tmp_path.iterdir() if p.name.endswith(".tmp")]
    assert len(stale) == 1 and re.fullmatch(rf"\.out\.{first.pid}\.[0-9a-f]{{8}}\.tmp", stale[0])
    assert {k: v for k, v in snapshot(tmp_path).items() if not k.startswith(".")} == before
    write_run(out, "next")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]
    assert (out / "result.txt").read_text() == "next"


def test_stale_temporaries_go_and_those_in_use_stay(tmp_path: Path) -> None:
    out = tmp_path / "out"
    killed = _python(HOLD.format(target=str(out)))
    _ready(killed)
    killed.kill()
    killed.wait()
    # a temporary of a running process (this one's: in use) and one named after a process
    # id that a later process took (made an hour before that process started)
    with atomic_dir(tmp_path / "other"):
        live = next(p for p in tmp_path.iterdir() if p.name.startswith(".other."))
        sleeper = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
        try:
            reused = tmp_path / f".out.{sleeper.pid}.0123abcd.tmp"
            reused.mkdir()
            hour_ago = time.time() - 3600
            os.utime(reused, (hour_ago, hour_ago))
            unrelated = tmp_path / ".out.notes.tmp"  # not a temporary of this module
            unrelated.write_text("keep")
            stale = [reused.name, *(p.name for p in tmp_path.glob(f".out.{killed.pid}.*"))]
            assert len(stale) == 2
            removed = atomic.remove_stale_temporaries(out)
            assert sorted(p.name for p in removed) == sorted(stale)
            assert atomic.remove_stale_temporaries(tmp_path / "other") == []
            assert live.exists() and unrelated.exists()
        finally:
            sleeper.kill()
            sleeper.wait()


def test_a_replacement_killed_half_way_is_undone_by_the_next_run(tmp_path: Path) -> None:
    # killed between moving the old folder aside and moving the new one in: the old result
    # waits in the dead run's temporary, and the next run puts it back before anything else
    out = tmp_path / "out"
    write_run(out, "previous")
    gone = subprocess.run(
        [sys.executable, "-c", "import os; print(os.getpid())"],
        check=True,
        capture_output=True,
        text=True,
    )
    tmp = tmp_path / f".out.{int(gone.stdout)}.89abcdef.tmp"
    tmp.mkdir()
    os.replace(out, tmp / "out.old")
    (tmp / "out").mkdir()
    (tmp / "out" / "result.txt").write_text("new, never committed")
    with pytest.raises(OutputError, match="is not an 'other' output folder"):
        claim_output(out, OTHER)  # the restored folder is an earlier 'run' output
    assert (out / "result.txt").read_text() == "previous"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


def test_signals_wait_until_the_output_is_in_place(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # SIGTERM between the two renames of a folder's replacement would leave no result at
    # the path; it is held until the replacement is done, then handled as usual
    out = tmp_path / "out"
    write_run(out, "previous")
    real_replace = os.replace
    calls: list[str] = []

    def replace_then_signal(src: str, dst: str) -> None:
        real_replace(src, dst)
        calls.append(str(dst))
        if len(calls) == 1:
            signal.raise_signal(signal.SIGTERM)

    def on_term(signum: int, frame: object) -> None:
        raise KeyboardInterrupt("SIGTERM")

    previous: Callable[..., object] | int | None = signal.signal(signal.SIGTERM, on_term)
    monkeypatch.setattr(atomic.os, "replace", replace_then_signal)
    try:
        with pytest.raises(KeyboardInterrupt, match="SIGTERM"):
            write_run(out, "new")
    finally:
        signal.signal(signal.SIGTERM, previous)  # type: ignore[arg-type]
    assert len(calls) == 2  # both renames ran before the signal was handled
    assert (out / "result.txt").read_text() == "new"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]
