"""The fuzzing harness of issue 12, section 6: mutated inputs, the real entry points, verdicts.

Every storage format and text input the toolkit reads is a *target*: a small valid seed
input made once (a very short simulated recording in each format, the files a user gives
beside it), a Hypothesis strategy of mutations of it (truncations, byte flips, inserted and
deleted bytes, wrong types and values in YAML and CSV fields, lines deleted or repeated) and
an oracle that runs the entry point on the mutated input and gives one verdict:

``ok``
    a clean one-line error of the project's own types (``visiodometry VERB: error: ...``,
    exit 1, after the warnings the run may have printed on its way, each a line of ours; a
    usage error, exit 2, for command-line values), or exit 0 with a correct result: as the
    truth within tolerance beyond the unmutated input's own error, or flagged (a warning
    on the terminal or in the summary, steps without an estimate, input problems).
``traceback``
    any other exception, or an error that is not exactly one line of ours (a library's own
    line on the terminal counts: output is captured at the file-descriptor level).
``hang``
    the run took longer than :data:`HANG_S`.
``silent_wrong``
    exit 0 with a result beyond tolerance of the truth (the simulator's) and of the
    unmutated run's result, without a warning or flag; or values read that differ from
    what the file says.
``data_loss``
    a pre-existing output (a decoy earlier output at ``-o``), an input, or the working
    directory changed when it should not have.

Commands run in this process (:func:`run_cli`, as a user runs them: about a tenth of a
second for a recording, milliseconds for a text file); the time bound interrupts Python
code, so a loop inside compiled code would hold the run until it returns (none was seen).

The harness imports the toolkit as installed and Hypothesis (the test extra). How many
inputs each target gets is its ``examples`` times the environment variable
``VISIODOMETRY_FUZZ_SCALE`` (default 1: the test suite's short run, about 25 s of CPU
for 305 inputs; ``tests/bench/bench_fuzz.py`` runs them long). Each target's seed is fixed
(its name), so every run of one scale tries the same inputs.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import math
import os
import re
import shutil
import signal
import sys
import tempfile
import time
import traceback
import zlib
from collections import Counter
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from hypothesis import HealthCheck, Phase, given, seed, settings
from hypothesis import strategies as st
from hypothesis.configuration import set_hypothesis_home_dir

#: A run taking longer than this is a hang (a normal one takes well under a second).
HANG_S = 20.0
#: Hypothesis' deadline per example: past the hang bound, so the bound decides.
DEADLINE_S = 2 * HANG_S
VERDICTS = ("ok", "traceback", "hang", "silent_wrong", "data_loss")

# The seed recording: 0.02 m straight at 0.1 m/s and a 0.1 rad spot turn at 0.4 rad/s,
# 13 frames per camera at 25 fps, 256x256 px at 0.1 mm/px; the left wheel spins for 0.12 s.
SEED_PLAN = (("still", 0.04), ("straight", 0.02, 0.1), ("turn", 0.1, 0.4), ("still", 0.04))
FORMATS = ("folder", "mcap", "sqlite3", "bag1")
#: How each seed stores its frames: every encoding a recording may hold is in one of them.
IMAGE_FORMATS = {"folder": "png", "mcap": "png", "sqlite3": "raw", "bag1": "jpeg"}

# Tolerances of a result against the truth, beyond the unmutated run's own error: a
# millimetre is 10 px of ground at 0.1 mm/px (a valid frame's shift is good to 0.1 px),
# 0.1 degree is a differential of 0.8 mm (8 px) between cameras 0.48 m apart.
POS_TOL_M = 1e-3
HEADING_TOL_RAD = math.radians(0.1)


def scale() -> float:
    """``VISIODOMETRY_FUZZ_SCALE``: how many times its base number of inputs each target
    gets (default 1)."""
    text = os.environ.get("VISIODOMETRY_FUZZ_SCALE", "1")
    try:
        value = float(text)
    except ValueError:
        raise SystemExit(f"VISIODOMETRY_FUZZ_SCALE: expected a number, got {text!r}") from None
    return max(value, 0.0)


# =========================================================================== verdicts


@dataclass(frozen=True)
class Verdict:
    """What one input gave: ``kind`` (one of :data:`VERDICTS`), ``note`` (``ok``: how,
    otherwise what went wrong) and the input it was."""

    kind: str
    note: str
    input: str = ""

    def __str__(self) -> str:
        return f"{self.kind}: {self.input}: {self.note}"


@dataclass
class Tally:
    """Verdicts by target."""

    counts: dict[str, Counter[str]] = field(default_factory=dict)
    notes: dict[str, Counter[str]] = field(default_factory=dict)
    bad: dict[str, list[Verdict]] = field(default_factory=dict)
    seconds: dict[str, float] = field(default_factory=dict)

    def add(self, target: str, verdict: Verdict) -> None:
        self.counts.setdefault(target, Counter())[verdict.kind] += 1
        if verdict.kind == "ok":
            self.notes.setdefault(target, Counter())[
                re.sub(r": .*?(, then |$)", r"\1", verdict.note)
            ] += 1
        else:
            self.bad.setdefault(target, []).append(verdict)

    def total(self, kind: str | None = None) -> int:
        return sum(sum(c.values()) if kind is None else c[kind] for c in self.counts.values())

    def problems(self, target: str | None = None) -> list[Verdict]:
        if target is not None:
            return list(self.bad.get(target, []))
        return [v for vs in self.bad.values() for v in vs]

    def line(self) -> str:
        """The benchmark's last line."""
        return (
            f"fuzz: inputs={self.total()} tracebacks={self.total('traceback')} "
            f"hangs={self.total('hang')} silent_wrong={self.total('silent_wrong')} "
            f"data_loss={self.total('data_loss')}"
        )


# =========================================================================== running


class _Hang(BaseException):
    """The time bound of a run passed (not an ``Exception``: nothing on the way catches it)."""


@contextlib.contextmanager
def time_bound(seconds: float) -> Iterator[None]:
    """Raise :class:`_Hang` in the main thread once ``seconds`` have passed (a loop in
    Python code; a loop inside compiled code ends the run only when it returns)."""

    def alarm(signum: int, frame: Any) -> None:
        raise _Hang()

    old = signal.signal(signal.SIGALRM, alarm)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


@dataclass(frozen=True)
class Run:
    """One command line run in-process: exit status (``None`` if it raised), what it
    printed (Python's and, separately, what compiled code wrote straight to the file
    descriptors), the traceback of an exception it raised, and how long it took."""

    rc: int | None
    out: str
    err: str
    raw_err: str
    raised: str
    seconds: float
    hung: bool = False


@contextlib.contextmanager
def _captured() -> Iterator[tuple[io.StringIO, io.StringIO, list[str]]]:
    """Python's stdout and stderr into strings, file descriptors 1 and 2 into a file."""
    sys.stdout.flush()
    sys.stderr.flush()
    out, err, raw = io.StringIO(), io.StringIO(), [""]
    saved = os.dup(1), os.dup(2)
    with tempfile.TemporaryFile() as f:
        os.dup2(f.fileno(), 1)
        os.dup2(f.fileno(), 2)
        try:
            with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
                yield out, err, raw
        finally:
            os.dup2(saved[0], 1)
            os.dup2(saved[1], 2)
            os.close(saved[0])
            os.close(saved[1])
            f.seek(0)
            raw[0] = f.read().decode("utf-8", "replace")


def run_cli(argv: Sequence[str], cwd: Path, bound_s: float = HANG_S) -> Run:
    """``visiodometry ARGV`` in this process, in ``cwd``, within ``bound_s`` seconds."""
    from visiodometry.app import cli

    here = os.getcwd()
    rc: int | None = None
    raised = ""
    hung = False
    started = time.perf_counter()
    with _captured() as (out, err, raw):
        os.chdir(cwd)
        try:
            with time_bound(bound_s):
                try:
                    rc = cli.main(list(argv))
                except SystemExit as stop:
                    rc = stop.code if isinstance(stop.code, int) else 1
        except _Hang:
            hung = True
        except BaseException:
            raised = traceback.format_exc()
        finally:
            os.chdir(here)
    return Run(
        rc, out.getvalue(), err.getvalue(), raw[0], raised, time.perf_counter() - started, hung
    )


def cli_verdict(run: Run, verb: str, *, usage_ok: bool = False) -> Verdict | None:
    """The verdict of a run that did not succeed (``None``: it exited 0, the caller judges
    the result). A clean error is exactly one line, ours, and nothing else on the terminal."""
    if run.hung:
        return Verdict("hang", f"still running after {HANG_S:g} s")
    if run.raised:
        last = run.raised.strip().splitlines()[-1]
        return Verdict("traceback", f"{last} ({_where_raised(run.raised)})")
    if run.raw_err.strip():
        return Verdict("traceback", f"printed by a library: {run.raw_err.strip()[:200]!r}")
    lines = run.err.splitlines()
    if run.rc == 0:
        return None
    if run.rc == 2 and usage_ok and lines and lines[0].startswith("usage: "):
        last = lines[-1]
        if ": error: " in last:
            return Verdict("ok", "usage error")
    # warnings the run printed on its way (true of the input) may stand before the error
    warned = 0
    while warned < len(lines) - 1 and lines[warned].startswith("visiodometry: warning: "):
        warned += 1
    error = lines[warned:]
    if run.rc == 1 and len(error) == 1 and error[0].startswith(f"visiodometry {verb}: error: "):
        return Verdict("ok", "clean error" + (f" after {warned} warning(s)" if warned else ""))
    return Verdict("traceback", f"exit {run.rc} with {len(lines)} line(s): {run.err[-300:]!r}")


def _where_raised(tb: str) -> str:
    frames = re.findall(r'File "([^"]+)", line (\d+), in (\S+)', tb)
    ours = [f for f in frames if "site-packages" not in f[0] and "/fuzz/" not in f[0]]
    file, line, func = (ours or frames or [("?", "?", "?")])[-1]
    return f"{Path(file).name}:{line} in {func}"


def library_verdict(call: Callable[[], Any]) -> tuple[Verdict | None, Any]:
    """Run a library function a command calls: ``(None, result)``, or a clean error's or a
    traceback's verdict. A clean error is a :class:`VisiodometryError` of one line."""
    from visiodometry.core.errors import VisiodometryError

    try:
        with time_bound(HANG_S):
            return None, call()
    except _Hang:
        return Verdict("hang", f"still running after {HANG_S:g} s"), None
    except VisiodometryError as err:
        text = str(err)
        if "\n" in text or not text.strip():
            return Verdict("traceback", f"error not one line: {text!r}"), None
        return Verdict("ok", "clean error"), None
    except Exception as err:
        tb = traceback.format_exc()
        return Verdict("traceback", f"{type(err).__name__}: {err} ({_where_raised(tb)})"), None


# =========================================================================== snapshots


def snapshot(*paths: Path) -> dict[str, str]:
    """Every entry under ``paths`` (hidden ones too): a file's SHA-256, ``dir`` for a
    folder, ``absent`` for a path that does not exist."""
    out: dict[str, str] = {}
    for path in paths:
        if not path.exists():
            out[str(path)] = "absent"
            continue
        entries = [path] if path.is_file() else [path, *sorted(path.rglob("*"))]
        for p in entries:
            if p.is_dir():
                out[str(p)] = "dir"
            else:
                out[str(p)] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


def changed(before: dict[str, str], after: dict[str, str]) -> list[str]:
    return sorted(k for k in before.keys() | after.keys() if before.get(k) != after.get(k))


# =========================================================================== mutations


#: Wrong types and values for YAML and CSV fields.
NASTY = (
    "",
    " ",
    "0",
    "-1",
    "1.5",
    "-0.0",
    "1e400",
    "-1e400",
    "1e-400",
    "nan",
    ".nan",
    "inf",
    ".inf",
    "-.inf",
    "0x10",
    "1_000",
    "99999999999999999999",
    "-9223372036854775809",
    "9223372036854775807",
    "4294967296",
    "1" * 30,
    "true",
    "no",
    "null",
    "~",
    "'0.3'",
    '"1"',
    "[1, 2]",
    "[]",
    "{}",
    "{a: 1}",
    "abc",
    "é",
    "\t",
    "0.1.2",
    "1,5",
    "- 1",
    "*ref",
    "&a 1",
    "!!binary AAAA",
    "!!python/object:os.system ls",
    "2023-11-14",
    "12:30:00",
)


@dataclass(frozen=True)
class Mutation:
    """One change to one file of a seed input (``file`` relative to the input's root;
    ``""`` for an input that is a single file)."""

    file: str
    op: str
    pos: int = 0
    length: int = 0
    data: bytes = b""

    def apply(self, blob: bytes) -> bytes:
        p = min(self.pos, len(blob))
        if self.op == "truncate":
            return blob[:p]
        if self.op == "flip":
            if not blob:
                return blob
            p = min(p, len(blob) - 1)
            return blob[:p] + bytes([blob[p] ^ (self.data[0] or 0x01)]) + blob[p + 1 :]
        if self.op == "insert":
            return blob[:p] + self.data + blob[p:]
        if self.op == "delete":
            return blob[:p] + blob[p + self.length :]
        if self.op == "overwrite":
            return blob[:p] + self.data + blob[p + len(self.data) :]
        if self.op == "replace":  # bytes [pos, pos + length) by data: a field's value
            return blob[:p] + self.data + blob[p + self.length :]
        raise ValueError(self.op)

    def __str__(self) -> str:
        xor = (self.data or b"\x01")[0]
        what = {
            "truncate": f"cut at byte {self.pos}",
            "flip": f"byte {self.pos} xor 0x{xor:02x}",
            "insert": f"{self.data!r} inserted at byte {self.pos}",
            "delete": f"{self.length} byte(s) deleted at byte {self.pos}",
            "overwrite": f"{self.data!r} written over byte {self.pos}",
            "replace": f"bytes {self.pos}..{self.pos + self.length} replaced by {self.data!r}",
        }[self.op]
        return f"{self.file or 'the file'}: {what}"


@dataclass(frozen=True)
class Mutations:
    """Several mutations of one input, applied in order."""

    items: tuple[Mutation, ...]

    def __str__(self) -> str:
        return "; ".join(str(m) for m in self.items)

    def apply_to(self, root: Path) -> None:
        """Apply to the copy of the input at ``root`` (its files written anew, never in
        place: a copy shares the seed's files through hard links)."""
        for m in self.items:
            path = root / m.file if m.file else root
            blob = m.apply(path.read_bytes())
            path.unlink()
            path.write_bytes(blob)


def _hot_positions(blob: bytes, landmarks: Sequence[bytes]) -> list[int]:
    """Byte offsets worth hitting in a binary file: where its structure is (record and
    header starts, type names and topics), not in the middle of pixel data."""
    hot: set[int] = {0, len(blob)}
    for mark in landmarks:
        start = 0
        while len(hot) < 4000:
            i = blob.find(mark, start)
            if i < 0:
                break
            hot.update((i, max(i - 4, 0), max(i - 8, 0), max(i - 16, 0)))
            start = i + 1
    return sorted(hot)


@st.composite
def byte_mutation(draw: st.DrawFn, file: str, blob: bytes, hot: Sequence[int] = ()) -> Mutation:
    """A truncation, byte flip, insertion, deletion or overwrite of ``blob``, at a uniform
    position, in the first or last 8 KiB, or at a ``hot`` offset (plus up to 64 bytes)."""
    n = len(blob)
    where = draw(
        st.sampled_from(("any", "head", "tail", "hot") if hot else ("any", "head", "tail"))
    )
    if where == "any":
        pos = draw(st.integers(0, max(n - 1, 0)))
    elif where == "head":
        pos = draw(st.integers(0, min(n, 8192)))
    elif where == "tail":
        pos = draw(st.integers(max(n - 8192, 0), n))
    else:
        pos = min(draw(st.sampled_from(list(hot))) + draw(st.integers(0, 64)), n)
    op = draw(st.sampled_from(("truncate", "flip", "flip", "insert", "delete", "overwrite")))
    if op == "flip":
        return Mutation(file, op, pos, data=bytes([draw(st.integers(1, 255))]))
    if op in ("insert", "overwrite"):
        data = draw(
            st.one_of(
                st.binary(min_size=1, max_size=16),
                st.sampled_from([b"\x00" * 8, b"\xff" * 8, b"\n", b",", b"\r\n", b"\x00"]),
            )
        )
        return Mutation(file, op, pos, data=data)
    if op == "delete":
        return Mutation(file, op, pos, length=draw(st.integers(1, 256)))
    return Mutation(file, op, pos)


_YAML_SCALAR = re.compile(
    rb"(?<=: )[^\s\[\]{},#][^\n,\]}#]*|(?<=[\[, ])-?[0-9][0-9.eE+-]*(?=[,\]])"
)
_CSV_CELL = re.compile(rb"[^,\n\r]+")
_TUM_FIELD = re.compile(rb"[^\s,]+")


@st.composite
def text_mutation(draw: st.DrawFn, file: str, blob: bytes, kind: str) -> Mutation:
    """A field given a wrong type or value (YAML scalar or CSV cell), a line deleted,
    repeated or emptied, or a byte-level mutation."""
    choice = draw(st.sampled_from(("field", "field", "line", "bytes")))
    if choice == "bytes":
        return draw(byte_mutation(file, blob))
    if choice == "field":
        pattern = {"yaml": _YAML_SCALAR, "csv": _CSV_CELL, "tum": _TUM_FIELD}[kind]
        spans = [(m.start(), m.end()) for m in pattern.finditer(blob)]
        if spans:
            start, end = draw(st.sampled_from(spans))
            value = draw(
                st.one_of(
                    st.sampled_from(NASTY),
                    st.text(max_size=8),
                    st.floats(allow_nan=True, allow_infinity=True).map(repr),
                    st.integers(-(2**70), 2**70).map(str),
                )
            )
            return Mutation(file, "replace", start, end - start, value.encode("utf-8"))
    starts = [0] + [i + 1 for i, b in enumerate(blob) if b == 0x0A]
    ends = [*starts[1:], len(blob)]
    i = draw(st.integers(0, len(starts) - 1))
    line = blob[starts[i] : ends[i]]
    how = draw(st.sampled_from(("delete", "repeat", "empty", "swap")))
    if how == "delete":
        return Mutation(file, "delete", starts[i], length=len(line))
    if how == "repeat":
        return Mutation(file, "insert", starts[i], data=line)
    if how == "empty":
        return Mutation(file, "replace", starts[i], len(line.rstrip(b"\n")), b"")
    j = min(i + 1, len(starts) - 1)
    both = blob[starts[i] : ends[j]]
    swapped = blob[starts[j] : ends[j]] + line if j != i else both
    return Mutation(file, "replace", starts[i], len(both), swapped)


def mutations(items: st.SearchStrategy[Mutation]) -> st.SearchStrategy[Mutations]:
    """One mutation, sometimes two or three."""
    return st.lists(items, min_size=1, max_size=3).map(lambda xs: Mutations(tuple(xs)))


# =========================================================================== seeds


@dataclass
class Seeds:
    """The seed inputs, made once, and what the unmutated ones give."""

    root: Path
    recordings: dict[str, Path]
    rig: Path  # the true rig, outside every recording
    truth: Any  # PoseSeries of the simulator's ground truth at the frame stamps
    reference: dict[str, dict[str, Any]]  # format -> smooth's result on the seed
    decoys: dict[str, Path]  # format -> an earlier smooth output (copied per input)
    texts: dict[str, Path]  # text inputs: trajectories, marks, survey, config, rig
    cache: dict[str, Any] = field(default_factory=dict)


def _plan() -> tuple[Any, ...]:
    from visiodometry.datasets.simulator.robot import still, straight, turn

    make = {"still": still, "straight": straight, "turn": turn}
    return tuple(make[kind](*values) for kind, *values in SEED_PLAN)


def _suite_module(name: str) -> Any:
    """A module of the test suite (``tests/<name>.py``), loaded by path."""
    import importlib.util

    known = f"visiodometry_{name.replace('/', '_')}"
    if known in sys.modules:
        return sys.modules[known]
    path = Path(__file__).resolve().parents[1] / f"{name}.py"
    spec = importlib.util.spec_from_file_location(known, path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[known] = module  # (its dataclasses look their module up there)
    spec.loader.exec_module(module)
    return module


def make_seeds(root: Path) -> Seeds:
    """Simulate the seed recording in every format and make the text inputs beside it;
    run the unmutated recordings once for the reference results."""
    # the test suite's hand-clicked tape marks, by path: the harness is also loaded by path
    clicked = _suite_module("calibration/synthetic_tape")
    synthetic_tape, tape_lines = clicked.synthetic_tape, clicked.tape_lines
    from visiodometry.core.rig import save_rig
    from visiodometry.datasets import open_recording, write_marks, write_survey, write_tum
    from visiodometry.datasets.simulator.presets import SimConfig
    from visiodometry.datasets.simulator.robot import SlipEvent
    from visiodometry.datasets.simulator.run import simulate, survey_lengths
    from visiodometry.datasets.trajectory import Trajectory, write_trajectory_csv

    root.mkdir(parents=True, exist_ok=True)
    slip = (SlipEvent(0.12, 0.24, "left", "spin", 0.3),)  # (its labels are stored too)
    cfg = SimConfig("fuzz", _plan(), ground="gravel", seed=11, survey=True, slip=slip)
    recordings = {}
    for fmt in FORMATS:
        out = root / "seeds" / (f"{fmt}.bag" if fmt == "bag1" else fmt)
        simulate(out, cfg, format=fmt, image_format=IMAGE_FORMATS[fmt], quiet=True)
        recordings[fmt] = out
    with open_recording(recordings["folder"]) as rec:
        truth_rig = rec.truth_rig
        truth = rec.ground_truth
        survey = rec.survey
    assert truth_rig is not None and truth is not None
    texts = root / "texts"
    texts.mkdir()
    rig = texts / "rig.yaml"
    save_rig(truth_rig, rig)
    # trajectories: the truth, and an estimate a few millimetres off it, with covariances
    est_poses = truth.poses + np.array([1e-3, -2e-3, 1e-3]) * np.linspace(0, 1, len(truth))[:, None]
    cov = np.tile(np.diag([1e-6, 1e-6, 1e-5]), (len(truth), 1, 1))
    write_tum(texts / "gt.tum", Trajectory(truth.stamps_ns, truth.poses))
    write_trajectory_csv(texts / "est.csv", Trajectory(truth.stamps_ns, est_poses, cov))
    write_tum(texts / "est.tum", Trajectory(truth.stamps_ns, est_poses))
    rng = np.random.default_rng(5)
    marks = synthetic_tape(truth_rig.cameras, tape_lines(truth_rig.cameras, rng), rng).marks
    marks = replace(marks, placement=np.char.lstrip(marks.placement, "p"))
    write_marks(texts / "marks.csv", marks)
    # a folder recording may also hold tape marks and notes: the seed's are read with it
    write_marks(recordings["folder"] / "tape_marks.csv", marks)
    t0 = int(truth.stamps_ns[0])
    notes = [f"{i},left,{t0 + 40_000_000 * i},{0.1 + 0.05 * i:.3f}" for i in range(3)]
    (recordings["folder"] / "tape_notes.csv").write_text(
        "placement,camera,stamp_ns,reading_m\n" + "\n".join(notes) + "\n", encoding="utf-8"
    )
    if survey is None:
        survey = survey_lengths(truth_rig, truth.poses[-1], rng)
    write_survey(texts / "survey.csv", survey)
    (texts / "config.yaml").write_text(
        "max_speed: 0.5\nthreads: 1\nsmooth:\n  windows: aligned\n  return-to-start: false\n"
        "track:\n  max-speed: 6e-1\n",
        encoding="utf-8",
    )
    seeds = Seeds(
        root,
        recordings,
        rig,
        truth,
        {},
        {},
        {p.stem + p.suffix: p for p in sorted(texts.iterdir())},
    )
    for fmt in FORMATS:
        work = root / "reference" / fmt
        work.mkdir(parents=True)
        run = run_cli(smooth_argv(seeds.recordings[fmt], seeds.rig, work / "out"), work)
        assert run.rc == 0 and not run.raw_err, (fmt, run)
        seeds.reference[fmt] = read_run_folder(work / "out")
        seeds.reference[fmt]["stdout"] = run.out
        seeds.decoys[fmt] = work / "out"
    # earlier outputs of track, evaluate and calibrate tape: the decoys of their targets
    work = root / "reference" / "others"
    work.mkdir()
    rec = seeds.recordings["bag1"]
    track = ["track", str(rec), "--rig", str(rig), "-o", str(work / "track"), "-q"]
    for argv in (
        [*track, "--threads", "1"],
        ["evaluate", str(texts / "est.csv"), "--gt", str(texts / "gt.tum")],
        ["calibrate", "tape", str(texts / "marks.csv"), "-o", str(work / "camera.yaml")],
    ):
        if argv[0] == "evaluate":
            argv += ["-o", str(work / "metrics.json")]
        run = run_cli(argv, work)
        assert run.rc == 0 and not run.raw_err, (argv, run)
    seeds.cache.update(
        track_decoy=work / "track",
        metrics_decoy=work / "metrics.json",
        rig_decoy=work / "camera.yaml",
    )
    return seeds


def smooth_argv(rec: Path, rig: Path, out: Path, *extra: str) -> list[str]:
    return ["smooth", str(rec), "--rig", str(rig), "-o", str(out), "-q", "--threads", "1", *extra]


def read_run_folder(out: Path) -> dict[str, Any]:
    """The trajectories (``stamps``, ``poses`` by method) and summary of a run folder."""
    from visiodometry.datasets import read_tum

    result: dict[str, Any] = {"summary": json.loads((out / "summary.json").read_text())}
    for method in ("vis", "fused", "wheels"):
        path = out / f"trajectory_{method}.tum"
        if path.exists():
            traj = read_tum(path)
            result[method] = (np.asarray(traj.stamps_ns), np.asarray(traj.poses))
    return result


# =========================================================================== oracles


def _wrap(a: np.ndarray) -> np.ndarray:
    return np.asarray((a + np.pi) % (2 * np.pi) - np.pi)


def pose_errors(seeds: Seeds, stamps: np.ndarray, poses: np.ndarray) -> tuple[float, float]:
    """Largest position (m) and heading (rad) error of ``poses`` against the simulator's
    truth. A frame's true stamp is on the 25 fps grid: a stamp a mutation moved is compared
    at the grid stamp nearest to it (where the robot was when the frame was taken)."""
    t = seeds.truth.stamps_ns
    grid = t[np.clip(np.searchsorted(t, stamps), 0, len(t) - 1)]
    before = t[np.clip(np.searchsorted(t, stamps) - 1, 0, len(t) - 1)]
    at = np.where(np.abs(before - stamps) < np.abs(grid - stamps), before, grid)
    idx = np.searchsorted(t, at)
    truth = seeds.truth.poses[idx]
    # both start at the first pose: compare relative to it
    rel = _relative(poses)
    rel_truth = _relative(truth)
    pos = float(np.max(np.hypot(*(rel[:, :2] - rel_truth[:, :2]).T))) if len(rel) else 0.0
    head = float(np.max(np.abs(_wrap(rel[:, 2] - rel_truth[:, 2])))) if len(rel) else 0.0
    return pos, head


def _relative(poses: np.ndarray) -> np.ndarray:
    from visiodometry.core import se2

    if len(poses) == 0:
        return poses
    return np.asarray(se2.between(poses[0], poses))


_FLAG_LINES = ("without an estimate:", "input problem:", "the run starts after")


def flags(run: Run, result: dict[str, Any], ref: dict[str, Any]) -> list[str]:
    """What tells the user this run's input was not all good: warnings on the terminal or in
    the summary, steps without an estimate, input problems, more slip than the seed's."""
    found = [x for x in run.err.splitlines() if "warning" in x]
    found += [x.strip() for x in run.out.splitlines() if any(f in x for f in _FLAG_LINES)]
    s, r = result["summary"], ref["summary"]
    found += list(s.get("warnings", []))
    if s.get("valid_steps", 0) < s.get("steps", 0):
        found.append(f"{s['steps'] - s['valid_steps']} step(s) without an estimate")
    slips = s.get("fusion", {}).get("slip_intervals", 0)
    if slips > r.get("fusion", {}).get("slip_intervals", 0):
        found.append(f"{slips} slip interval(s)")
    return found


def judge_result(
    seeds: Seeds, fmt: str, run: Run, out: Path, methods: Sequence[str] = ("vis", "fused")
) -> Verdict:
    """A successful run's trajectories (``methods``) against the truth, beyond the seed's
    own error; a result beyond tolerance must be flagged (:func:`flags`)."""
    ref = seeds.reference[fmt]
    try:
        result = read_run_folder(out)
    except Exception as err:
        return Verdict("silent_wrong", f"exit 0 but its output is unreadable: {err}")
    raised = flags(run, result, ref)
    wrong = []
    for method in methods:
        if method not in result:
            wrong.append(f"no {method} trajectory")
            continue
        stamps, poses = result[method]
        ref_stamps, ref_poses = ref[method]
        pos, head = pose_errors(seeds, stamps, poses)
        ref_pos, ref_head = pose_errors(seeds, ref_stamps, ref_poses)
        if pos > ref_pos + POS_TOL_M or head > ref_head + HEADING_TOL_RAD:
            wrong.append(
                f"{method}: {pos * 1e3:.2f} mm, {math.degrees(head):.3f} deg off the truth "
                f"(the seed's {ref_pos * 1e3:.2f} mm, {math.degrees(ref_head):.3f} deg)"
            )
        span, ref_span = _span(stamps), _span(ref_stamps)
        if span < 0.9 * ref_span:
            wrong.append(
                f"{method}: covers {span * 1e-9:.2f} s of the seed's {ref_span * 1e-9:.2f} s"
            )
    if not wrong:
        return Verdict("ok", "correct result" + ("; flagged" if raised else ""))
    if raised:
        return Verdict("ok", f"flagged: {raised[0]}")
    return Verdict("silent_wrong", "; ".join(wrong))


def _span(stamps: np.ndarray) -> float:
    return float(stamps[-1] - stamps[0]) if len(stamps) else 0.0


# =========================================================================== targets


@dataclass(frozen=True)
class Target:
    """A fuzzing target: its mutations of the seeds, how to judge one, and how many inputs
    it gets at scale 1."""

    name: str
    strategy: Callable[[Seeds], st.SearchStrategy[Any]]
    check: Callable[[Seeds, Any, Path], Verdict]
    examples: int


class Sandbox:
    """A fresh folder for one input: ``in`` (the mutated input), ``work`` (the working
    directory, holding a file of the user's), ``out`` (a decoy earlier output, when the
    command writes one), each snapshotted before the run and checked after it."""

    def __init__(self, scratch: Path) -> None:
        self.root = Path(tempfile.mkdtemp(prefix="case-", dir=scratch))
        self.inp = self.root / "in"
        self.inp.mkdir()
        self.work = self.root / "work"
        self.work.mkdir()
        (self.work / "notes.txt").write_text("field notes\n", encoding="utf-8")
        self.out = self.root / "out"
        self._before: dict[str, dict[str, str]] = {}

    def decoy(self, earlier: Path) -> None:
        """An earlier output of the command at ``out`` (the command may replace it)."""
        if earlier.is_dir():
            shutil.copytree(earlier, self.out)
        else:
            shutil.copy2(earlier, self.out)

    def keep(self, *inputs: Path) -> None:
        """Snapshot the inputs, the working directory and the decoy."""
        self._before = {
            "inputs": snapshot(self.inp, *inputs),
            "work": snapshot(self.work),
            "out": snapshot(self.out),
        }

    def losses(self, run: Run, *inputs: Path, replaced_by: str | None = None) -> Verdict | None:
        """``data_loss`` when an input or the working directory changed, something was left
        beside the output, or the decoy changed though the run failed (or was replaced by
        something else than the command's own output, ``replaced_by``: its kind)."""
        lost = changed(self._before["inputs"], snapshot(self.inp, *inputs))
        lost += changed(self._before["work"], snapshot(self.work))
        left = sorted(p.name for p in self.root.iterdir() if p.name not in ("in", "work", "out"))
        if left:
            lost.append(f"left beside the output: {left}")
        out_changed = changed(self._before["out"], snapshot(self.out))
        if out_changed and run.rc != 0:
            lost.append(f"{self.out} changed by a run that failed")
        if out_changed and run.rc == 0 and replaced_by is not None:
            kind = _output_kind(self.out)
            if kind != replaced_by:
                lost.append(f"{self.out} replaced by {kind!r}, not a {replaced_by!r} output")
        if lost:
            return Verdict("data_loss", "; ".join(lost[:5]))
        return None

    def close(self) -> None:
        shutil.rmtree(self.root, ignore_errors=True)


def _output_kind(path: Path) -> str | None:
    marker = path / ".visiodometry-output.json"
    if path.is_dir() and marker.exists():
        try:
            return str(json.loads(marker.read_text())["kind"])
        except (ValueError, KeyError, OSError):
            return None
    return "file" if path.is_file() else None


_ORDER = {"data_loss": 0, "hang": 1, "traceback": 2, "silent_wrong": 3, "ok": 4}


def worst(*verdicts: Verdict | None) -> Verdict:
    """The worst of the verdicts of one input's runs (all ``ok``: their notes together)."""
    found = [v for v in verdicts if v is not None]
    bad = min(found, key=lambda v: _ORDER[v.kind])
    if bad.kind != "ok":
        return bad
    return Verdict("ok", ", then ".join(v.note for v in found))


# --------------------------------------------------------------------------- recordings


def recording_files(seeds: Seeds, fmt: str) -> list[tuple[str, str]]:
    """``(file, kind)`` of a seed recording that mutations hit: ``binary``, ``yaml``,
    ``csv`` (``""`` for a single-file recording)."""
    path = seeds.recordings[fmt]
    if fmt == "bag1":
        return [("", "binary")]
    if fmt != "folder":
        store = next(p.name for p in path.iterdir() if p.suffix in (".mcap", ".db3"))
        return [(store, "binary"), (store, "binary"), (store, "binary"), ("metadata.yaml", "yaml")]
    files = [
        ("recording.yaml", "yaml"),
        ("rig.yaml", "yaml"),
        ("truth_rig.yaml", "yaml"),
        (".visiodometry-output.json", "yaml"),
        ("wheels.csv", "csv"),
        ("wheels.csv", "csv"),
        ("ground_truth.csv", "csv"),
        ("labels.csv", "csv"),
        ("survey.csv", "csv"),
        ("tape_marks.csv", "csv"),
        ("tape_notes.csv", "csv"),
    ]
    for cam in ("left", "right"):
        files += [(f"cameras/{cam}/frames.csv", "csv")] * 2
        files += [(f"cameras/{cam}/{i:06d}.png", "binary") for i in (0, 6)]
    return files


_LANDMARKS = (
    b"\x89PNG",
    b"IDAT",
    b"IEND",
    b"/camera/",
    b"/wheels",
    b"/ground_truth",
    b"/visiodometry/metadata",
    b"sensor_msgs",
    b"geometry_msgs",
    b"op=",
    b"conn=",
    b"topic=",
    b"#ROSBAG",
    b"MCAP",
    b"SQLite format",
    b"CREATE TABLE",
    b"visiodometry-rig",
)


def _file_blob(seeds: Seeds, fmt: str, file: str) -> tuple[bytes, list[int]]:
    key = f"blob:{fmt}:{file}"
    if key not in seeds.cache:
        path = seeds.recordings[fmt] / file if file else seeds.recordings[fmt]
        blob = path.read_bytes()
        seeds.cache[key] = (blob, _hot_positions(blob, _LANDMARKS))
    return seeds.cache[key]  # type: ignore[no-any-return]


def recording_strategy(fmt: str) -> Callable[[Seeds], st.SearchStrategy[Mutations]]:
    def strategy(seeds: Seeds) -> st.SearchStrategy[Mutations]:
        def of_file(pick: tuple[str, str]) -> st.SearchStrategy[Mutation]:
            file, kind = pick
            blob, hot = _file_blob(seeds, fmt, file)
            if kind == "binary":
                return byte_mutation(file, blob, hot)
            return text_mutation(file, blob, kind)

        one = st.sampled_from(recording_files(seeds, fmt)).flatmap(of_file)
        return mutations(one)

    return strategy


def _copy_recording(src: Path, dst: Path) -> None:
    # bag and database files are copied (a reader that wrote to one must not change the
    # seed); a folder's files are shared and written anew where mutated
    if src.is_dir() and not any(p.suffix in (".mcap", ".db3") for p in src.iterdir()):
        shutil.copytree(src, dst, copy_function=os.link)
    elif src.is_dir():
        shutil.copytree(src, dst)
    else:
        shutil.copy2(src, dst)


def recording_check(fmt: str) -> Callable[[Seeds, Mutations, Path], Verdict]:
    def check(seeds: Seeds, muts: Mutations, scratch: Path) -> Verdict:
        case = Sandbox(scratch)
        try:
            rec = case.inp / seeds.recordings[fmt].name
            _copy_recording(seeds.recordings[fmt], rec)
            muts.apply_to(rec)
            case.decoy(seeds.decoys[fmt])
            case.keep(seeds.rig)
            inspect = run_cli(["inspect", str(rec)], case.work)
            v1 = cli_verdict(inspect, "inspect") or Verdict("ok", "inspected")
            v1 = worst(case.losses(inspect, seeds.rig), v1)
            if v1.kind in ("hang", "data_loss"):
                return v1
            smooth = run_cli(smooth_argv(rec, seeds.rig, case.out), case.work)
            v2 = cli_verdict(smooth, "smooth")
            if v2 is None:
                v2 = judge_result(seeds, fmt, smooth, case.out)
            return worst(v1, v2, case.losses(smooth, seeds.rig, replaced_by="smooth"))
        finally:
            case.close()

    return check


# --------------------------------------------------------------------------- text inputs


def text_strategy(name: str, kind: str) -> Callable[[Seeds], st.SearchStrategy[Mutations]]:
    def strategy(seeds: Seeds) -> st.SearchStrategy[Mutations]:
        blob = seeds.texts[name].read_bytes()
        return mutations(text_mutation("", blob, kind))

    return strategy


def _mutated_text(seeds: Seeds, name: str, muts: Mutations, case: Sandbox) -> Path:
    path = case.inp / name
    shutil.copy2(seeds.texts[name], path)
    muts.apply_to(path)
    return path


def _same(a: Any, b: Any) -> bool:
    """Equal as the file's values: numbers to the last bit (or both NaN), lists and
    mappings entry by entry, on the keys both have."""
    if isinstance(a, bool) or isinstance(b, bool):
        return a == b
    if isinstance(a, (int, float)) and isinstance(b, (int, float)):
        return float(a) == float(b) or (math.isnan(float(a)) and math.isnan(float(b)))
    if isinstance(a, dict) and isinstance(b, dict):
        return all(_same(a[k], b[k]) for k in a.keys() & b.keys())
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    return bool(a == b)


def rig_check(seeds: Seeds, muts: Mutations, scratch: Path) -> Verdict:
    """``--rig FILE``: read as :func:`visiodometry.core.rig.load_rig` (what every command calls);
    accepted, the rig must hold what the file says; a rig that differs from the seed's is
    then run through ``track``."""
    from visiodometry.core.fileio import load_yaml
    from visiodometry.core.rig import load_rig, rig_from_dict, rig_to_dict

    case = Sandbox(scratch)
    try:
        path = _mutated_text(seeds, "rig.yaml", muts, case)
        verdict, rig = library_verdict(lambda: load_rig(path))
        if verdict is not None:
            return verdict
        data = load_yaml(path, "rig")
        written = rig_to_dict(rig)
        if not _same(written, {k: v for k, v in data.items() if k in written}):
            return Verdict("silent_wrong", "the rig read is not what the file says")
        if rig_to_dict(rig_from_dict(written)) != written:
            return Verdict("silent_wrong", "the rig read does not survive writing it again")
        if written == rig_to_dict(load_rig(seeds.rig)):
            return Verdict("ok", "read as the seed")
        rec = seeds.recordings["bag1"]
        case.decoy(seeds.cache["track_decoy"])
        case.keep(rec)
        argv = ["track", str(rec), "--rig", str(path), "-o", str(case.out), "-q", "--threads", "1"]
        run = run_cli(argv, case.work)
        return worst(
            cli_verdict(run, "track") or Verdict("ok", "changed rig tracked"),
            case.losses(run, rec, replaced_by="track"),
        )
    finally:
        case.close()


def config_check(seeds: Seeds, muts: Mutations, scratch: Path) -> Verdict:
    """``--config FILE`` of ``track`` (and ``smooth``'s section): read and run."""
    case = Sandbox(scratch)
    try:
        path = _mutated_text(seeds, "config.yaml", muts, case)
        rec = seeds.recordings["bag1"]
        case.decoy(seeds.cache["track_decoy"])
        case.keep(rec, seeds.rig)
        argv = ["track", str(rec), "--rig", str(seeds.rig), "-o", str(case.out), "-q"]
        run = run_cli([*argv, "--config", str(path)], case.work)
        verdict = cli_verdict(run, "track")
        if verdict is None:
            verdict = judge_result(seeds, "bag1", run, case.out, methods=("vis",))
        return worst(verdict, case.losses(run, rec, seeds.rig, replaced_by="track"))
    finally:
        case.close()


def _data_lines(text: str, *, header: bool) -> list[str]:
    lines = [x.strip() for x in text.splitlines()]
    if header:
        lines = lines[1:]
    return [x for x in lines if x and not x.startswith("#") and x.replace(",", "").strip()]


def trajectory_check(name: str) -> Callable[[Seeds, Mutations, Path], Verdict]:
    """``evaluate EST --gt GT -o metrics.json``; accepted, the trajectory read must hold
    one pose per data line of the file, stamped as its first field says."""

    def check(seeds: Seeds, muts: Mutations, scratch: Path) -> Verdict:
        from decimal import Decimal

        from visiodometry.datasets import read_trajectory

        case = Sandbox(scratch)
        try:
            path = _mutated_text(seeds, name, muts, case)
            gt = seeds.texts["gt.tum"]
            verdict, traj = library_verdict(lambda: read_trajectory(path))
            wrong = None
            if verdict is None:
                text = path.read_text(encoding="utf-8")
                is_csv = name.endswith(".csv")
                lines = _data_lines(text, header=is_csv)
                if len(lines) != len(traj):
                    wrong = f"{len(traj)} poses read from {len(lines)} data lines"
                else:
                    first = [x.replace(",", " ").split()[0] for x in lines]
                    want = [int(f) if is_csv else int(Decimal(f) * 1_000_000_000) for f in first]
                    if want != [int(t) for t in traj.stamps_ns]:
                        wrong = "stamps read are not the file's"
            case.decoy(seeds.cache["metrics_decoy"])
            case.keep(gt)
            run = run_cli(["evaluate", str(path), "--gt", str(gt), "-o", str(case.out)], case.work)
            v = cli_verdict(run, "evaluate") or Verdict("ok", "evaluated")
            if wrong and run.rc == 0:
                v = worst(v, Verdict("silent_wrong", wrong))
            return worst(v, case.losses(run, gt, replaced_by="file"))
        finally:
            case.close()

    return check


def marks_check(seeds: Seeds, muts: Mutations, scratch: Path) -> Verdict:
    """``calibrate tape MARKS -o camera.yaml``; accepted, one mark per data row."""
    from visiodometry.datasets import read_marks

    case = Sandbox(scratch)
    try:
        path = _mutated_text(seeds, "marks.csv", muts, case)
        verdict, marks = library_verdict(lambda: read_marks(path))
        wrong = None
        if verdict is None:
            rows = _data_lines(path.read_text(encoding="utf-8"), header=True)
            if len(rows) != len(marks.reading_m):
                wrong = f"{len(marks.reading_m)} marks read from {len(rows)} data rows"
        case.decoy(seeds.cache["rig_decoy"])
        case.keep()
        run = run_cli(["calibrate", "tape", str(path), "-o", str(case.out)], case.work)
        v = cli_verdict(run, "calibrate") or Verdict("ok", "calibrated")
        if wrong and run.rc == 0:
            v = worst(v, Verdict("silent_wrong", wrong))
        return worst(v, case.losses(run, replaced_by="file"))
    finally:
        case.close()


def survey_check(seeds: Seeds, muts: Mutations, scratch: Path) -> Verdict:
    """``--survey CSV``: read and solved as ``smooth`` does (the library functions it
    calls); accepted, the six lengths read must be the file's."""
    from visiodometry.datasets import read_survey, survey_end_pose

    case = Sandbox(scratch)
    try:
        path = _mutated_text(seeds, "survey.csv", muts, case)
        verdict, lengths = library_verdict(lambda: read_survey(path))
        if verdict is not None:
            return verdict
        rows = _data_lines(path.read_text(encoding="utf-8"), header=True)
        if len(rows) != len(lengths.lengths_m):
            return Verdict(
                "silent_wrong", f"{len(lengths.lengths_m)} lengths from {len(rows)} rows"
            )
        verdict, _ = library_verdict(lambda: survey_end_pose(lengths))
        return verdict or Verdict("ok", "solved")
    finally:
        case.close()


# --------------------------------------------------------------------------- command line

#: ``-o`` values, relative to the working directory ``work`` of a case (``../out`` holds an
#: earlier output of the command, ``../in`` the inputs): every rule of claim_output.
OUTPUTS = (
    "new",
    "new/inner",
    "../out",
    "../out/inner",
    ".",
    "..",
    "../work",
    "../in",
    "notes.txt",
    "/",
    "",
    "-",
    "~",
    " ",
    "../new",
)


def _value() -> st.SearchStrategy[str]:
    return st.one_of(
        st.sampled_from(NASTY),
        st.text(max_size=12),
        st.floats(allow_nan=True, allow_infinity=True).map(repr),
        st.integers(-(2**66), 2**66).map(str),
        st.sampled_from(
            (
                "0.6",
                "2",
                "1",
                "aligned",
                "fixed",
                "m",
                "/camera/left/image_raw",
                "/wheels/ticks",
                "left=/camera/left/image_raw",
                "left_wheel_joint,right_wheel_joint",
            )
        ),
    )


@dataclass(frozen=True)
class Argv:
    """A command line with one or two options given fuzzed values; ``{in}`` in an entry
    stands for the case's input folder."""

    verb: str
    args: tuple[str, ...]

    def __str__(self) -> str:
        return " ".join(["visiodometry", *(repr(a) if not a or " " in a else a for a in self.args)])


_OPTIONS: dict[str, tuple[str, ...]] = {
    "inspect": ("--camera-topics", "--wheel-topic", "--wheel-joints", "--ground-truth-topic"),
    "track": (
        "--max-speed",
        "--threads",
        "--windows",
        "--camera-topics",
        "--rig",
        "-o",
        "--ground-truth-topic",
        "--config",
    ),
    "smooth": (
        "--max-speed",
        "--wheel-topic",
        "--wheel-joints",
        "--survey",
        "-o",
        "--rig",
        "--ground-truth-topic",
    ),
    "evaluate": ("--max-dt", "--delta", "--delta-tol", "--delta-unit", "-o", "--gt"),
    "calibrate": ("--rig", "-o"),
}
_PATH_OPTIONS = {"--rig", "--survey", "--config", "--gt"}


def cli_strategy(seeds: Seeds) -> st.SearchStrategy[Argv]:
    paths = st.sampled_from(
        (
            "{in}/rig.yaml",
            "{in}/survey.csv",
            "{in}/config.yaml",
            "{in}/gt.tum",
            "{in}/est.csv",
            "{in}/rec.bag",
            "{in}",
            "",
            ".",
            "missing.yaml",
            "notes.txt",
            "/dev/null",
            "/",
        )
    )

    @st.composite
    def argv(draw: st.DrawFn) -> Argv:
        verb = draw(st.sampled_from(tuple(_OPTIONS)))
        base = {
            "inspect": ["inspect", "{in}/rec.bag"],
            "track": [
                "track",
                "{in}/rec.bag",
                "--rig",
                "{in}/rig.yaml",
                "-o",
                "new",
                "-q",
                "--threads",
                "1",
            ],
            "smooth": [
                "smooth",
                "{in}/rec.bag",
                "--rig",
                "{in}/rig.yaml",
                "-o",
                "new",
                "-q",
                "--threads",
                "1",
            ],
            "evaluate": ["evaluate", "{in}/est.csv", "--gt", "{in}/gt.tum", "-o", "new"],
            "calibrate": ["calibrate", "tape", "{in}/marks.csv", "-o", "new"],
        }[verb]
        for _ in range(draw(st.integers(1, 2))):
            opt = draw(st.sampled_from(_OPTIONS[verb]))
            if opt == "-o":
                value = draw(st.sampled_from(OUTPUTS))
            elif opt in _PATH_OPTIONS:
                value = draw(paths)
            else:
                value = draw(_value())
            if opt in base:
                i = base.index(opt)
                base[i + 1] = value
            else:
                base += [opt, value]
        if draw(st.booleans()) and verb != "inspect":
            base.append("--overwrite")
        return Argv(verb, tuple(base))

    return argv()


def _inside(path: Path, folder: Path) -> bool:
    return path == folder or folder in path.parents


def cli_check(seeds: Seeds, argv: Argv, scratch: Path) -> Verdict:
    """The command line as typed; nothing changes but its output, and that only where it
    may go: never an input, the working directory or a folder holding it; an existing
    entry only when it is an earlier output of the command's, or with --overwrite."""
    case = Sandbox(scratch)
    try:
        for name in ("rig.yaml", "survey.csv", "config.yaml", "gt.tum", "est.csv", "marks.csv"):
            shutil.copy2(seeds.texts[name], case.inp / name)
        shutil.copy2(seeds.recordings["bag1"], case.inp / "rec.bag")
        decoy = {
            "track": seeds.cache["track_decoy"],
            "smooth": seeds.decoys["bag1"],
            "evaluate": seeds.cache["metrics_decoy"],
            "calibrate": seeds.cache["rig_decoy"],
        }.get(argv.verb)
        if decoy is not None:
            case.decoy(decoy)
        args = [a.replace("{in}", str(case.inp)) for a in argv.args]
        before = snapshot(case.root)
        run = run_cli(args, case.work)
        verdict = cli_verdict(run, argv.verb, usage_ok=True) or Verdict("ok", "ran")
        moved = [Path(p) for p in changed(before, snapshot(case.root))]
        out = _output_of(args)
        if not out and argv.verb in ("track", "smooth"):
            out = f"rec.{argv.verb}"  # -o "": the default, <REC name>.<verb>
        target = (case.work / out).resolve() if out else None
        bad = []
        for p in moved:
            made = target is not None and p.resolve() in target.parents and str(p) not in before
            if run.rc != 0 or target is None or not (_inside(p.resolve(), target) or made):
                bad.append(str(p))
        if target is not None and run.rc == 0 and moved:
            protected = [case.inp, case.work, *case.work.parents]
            if any(target == q for q in protected) or _inside(target, case.inp):
                bad.append(f"{target} written though protected")
            existed = str(target) in before
            earlier = decoy is not None and target == case.out.resolve()  # its own kind's
            if existed and "--overwrite" not in args and not earlier:
                bad.append(f"{target} replaced without --overwrite")
        if bad:
            verdict = worst(verdict, Verdict("data_loss", f"changed: {bad[:4]}"))
        return verdict
    finally:
        case.close()


def _output_of(args: Sequence[str]) -> str | None:
    value = None
    for i, a in enumerate(args[:-1]):
        if a in ("-o", "--output"):
            value = args[i + 1]
    return value


TARGETS = (
    Target("bag1", recording_strategy("bag1"), recording_check("bag1"), 20),
    Target("rosbag2-mcap", recording_strategy("mcap"), recording_check("mcap"), 20),
    Target("rosbag2-sqlite3", recording_strategy("sqlite3"), recording_check("sqlite3"), 20),
    Target("folder", recording_strategy("folder"), recording_check("folder"), 30),
    Target("rig-yaml", text_strategy("rig.yaml", "yaml"), rig_check, 40),
    Target("config-yaml", text_strategy("config.yaml", "yaml"), config_check, 20),
    Target("tum", text_strategy("est.tum", "tum"), trajectory_check("est.tum"), 30),
    Target("trajectory-csv", text_strategy("est.csv", "csv"), trajectory_check("est.csv"), 30),
    Target("marks-csv", text_strategy("marks.csv", "csv"), marks_check, 15),
    Target("survey-csv", text_strategy("survey.csv", "csv"), survey_check, 40),
    Target("command-line", cli_strategy, cli_check, 40),
)
TARGET_NAMES = tuple(t.name for t in TARGETS)


def target(name: str) -> Target:
    return next(t for t in TARGETS if t.name == name)


def run_target(
    t: Target, seeds: Seeds, scratch: Path, tally: Tally, examples: int | None = None
) -> None:
    """Try ``examples`` inputs of target ``t`` (default: its own number times
    :func:`scale`), recording each verdict in ``tally``. Seeded by the target's name."""
    n = examples if examples is not None else max(1, round(t.examples * scale()))
    started = time.perf_counter()
    # Hypothesis keeps caches (the constants of the code, Unicode tables) in .hypothesis/
    # of the working directory, examples database or not: kept with the scratch files
    set_hypothesis_home_dir(scratch / ".hypothesis")

    @settings(
        max_examples=n,
        deadline=DEADLINE_S * 1e3,
        database=None,
        phases=(Phase.generate,),
        suppress_health_check=list(HealthCheck),
        print_blob=False,
    )
    @seed(zlib.crc32(t.name.encode()))
    @given(t.strategy(seeds))
    def one(item: Any) -> None:
        v = t.check(seeds, item, scratch)
        tally.add(t.name, Verdict(v.kind, v.note, str(item)))

    one()
    tally.seconds[t.name] = tally.seconds.get(t.name, 0.0) + time.perf_counter() - started
