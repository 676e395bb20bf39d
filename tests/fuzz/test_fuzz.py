"""Issue 12, section 6: every storage format and text input, mutated, gives a clean one-line
error of ours or a correct result; never a traceback, a hang, a silent wrong result or a
changed output (``tests/fuzz/fuzzing.py`` says how each input is judged).

Each target tries a fixed, seeded set of inputs: about 25 s of CPU for all of them here;
``VISIODOMETRY_FUZZ_SCALE=N`` gives each N times as many, and ``tests/bench/bench_fuzz.py``
runs them long. The regression tests below name what each fix of the fuzzers' findings guards.
"""

from __future__ import annotations

import contextlib
import shutil
import sqlite3
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from tests.fuzz.fuzzing import (
    TARGET_NAMES,
    Mutation,
    Mutations,
    Run,
    Sandbox,
    Seeds,
    Tally,
    Verdict,
    cli_verdict,
    judge_result,
    make_seeds,
    run_target,
    target,
)
from visiodometry.datasets import Trajectory, read_tum, write_tum


@pytest.fixture(scope="module")
def seeds(tmp_path_factory: pytest.TempPathFactory) -> Seeds:
    return make_seeds(tmp_path_factory.mktemp("fuzz-seeds"))


@pytest.mark.parametrize("name", TARGET_NAMES)
def test_fuzz(name: str, seeds: Seeds, tmp_path: Path) -> None:
    tally = Tally()
    run_target(target(name), seeds, tmp_path, tally)
    assert tally.total() > 0
    problems = tally.problems(name)
    assert not problems, f"{len(problems)} of {tally.total()} inputs:\n" + "\n".join(
        str(v) for v in problems[:10]
    )


def check(seeds: Seeds, name: str, tmp_path: Path, *items: Mutation) -> str:
    """The verdict of one given mutation of target ``name``: ``kind: note``."""
    v = target(name).check(seeds, Mutations(items), tmp_path)
    return f"{v.kind}: {v.note}"


def _replace(seeds: Seeds, key: str, file: str, old: bytes, new: bytes, nth: int = 0) -> Mutation:
    base = seeds.texts[key] if key in seeds.texts else seeds.recordings[key] / file
    blob = base.read_bytes()
    pos = -1
    for _ in range(nth + 1):
        pos = blob.index(old, pos + 1)
    return Mutation(file, "replace", pos, len(old), new)


# ------------------------------------------------------------- what the fuzzers found


def test_regression_rosbag2_topic_count_of_the_wrong_type(seeds: Seeds, tmp_path: Path) -> None:
    # metadata.yaml with a topic's message_count: [1, 2] was "TypeError: int() argument
    # must be ... not 'list'" from the recording's topic table
    m = _replace(seeds, "mcap", "metadata.yaml", b"message_count: 27", b"message_count: [1, 2]")
    verdict = check(seeds, "rosbag2-mcap", tmp_path, m)
    assert verdict.startswith("ok: clean error"), verdict


def test_regression_config_key_without_a_value(seeds: Seeds, tmp_path: Path) -> None:
    # `max_speed:` with no value reached the pipeline as None: "TypeError: '<' not
    # supported between instances of 'NoneType' and 'int'"
    m = _replace(seeds, "config.yaml", "", b"max_speed: 0.5", b"max_speed:")
    verdict = check(seeds, "config-yaml", tmp_path, m)
    assert verdict.startswith("ok: clean error"), verdict


def test_regression_singular_covariance_in_a_trajectory_csv(seeds: Seeds, tmp_path: Path) -> None:
    # a covariance row of zeros made evaluate's NEES "numpy.linalg.LinAlgError: Singular
    # matrix"
    text = seeds.texts["est.csv"].read_bytes()
    line = text.splitlines(keepends=True)[3]
    start = text.index(line)
    cells = line.rstrip(b"\n").split(b",")
    zeroed = b",".join([*cells[:4], *[b"0"] * 6]) + b"\n"
    m = Mutation("", "replace", start, len(line), zeroed)
    verdict = check(seeds, "trajectory-csv", tmp_path, m)
    assert verdict.startswith("ok: clean error"), verdict


def test_regression_a_failed_claim_leaves_no_folder_it_made(seeds: Seeds, tmp_path: Path) -> None:
    # `calibrate tape MARKS -o new/inner` that failed left the folder new/ it had made
    from tests.fuzz.fuzzing import Argv

    argv = Argv(
        "calibrate",
        ("calibrate", "tape", "{in}/marks.csv", "-o", "new/inner", "--rig", "{in}/est.csv"),
    )
    v = target("command-line").check(seeds, argv, tmp_path)
    assert (v.kind, v.note) == ("ok", "clean error")


def test_regression_a_backward_stamp_is_one_line(seeds: Seeds, tmp_path: Path) -> None:
    # a frame stamped 110 ns (digits lost) made the coverage of every other stream 0 % of
    # a recording of 1.7e9 s: three warnings before the error of the backward stamp
    m = _replace(seeds, "folder", "cameras/right/frames.csv", b"1700000000480000000", b"110")
    verdict = check(seeds, "folder", tmp_path, m)
    assert verdict == "ok: inspected, then clean error", verdict  # (no warning before it)


class Edit:
    """A hand-made change to a copy of a seed input, judged as the fuzzers judge theirs."""

    def __init__(self, edit: Callable[[Path], None]) -> None:
        self.edit = edit

    def apply_to(self, root: Path) -> None:
        self.edit(root)


def judged(seeds: Seeds, name: str, tmp_path: Path, edit: Callable[[Path], None]) -> str:
    v = target(name).check(seeds, Edit(edit), tmp_path)  # type: ignore[arg-type]
    return f"{v.kind}: {v.note}"


def _sql(statement: str) -> Callable[[Path], None]:
    def edit(rec: Path) -> None:
        with contextlib.closing(sqlite3.connect(next(rec.glob("*.db3")))) as db:
            db.execute(statement)
            db.commit()

    return edit


@pytest.mark.parametrize(
    "statement",
    [
        "UPDATE messages SET timestamp = 'soon' WHERE id = 5",
        "UPDATE messages SET data = CAST(data AS TEXT) WHERE id = 7",
    ],
)
def test_regression_sqlite3_rows_that_are_not_integers_and_blobs(
    statement: str, seeds: Seeds, tmp_path: Path
) -> None:
    # a damaged row's NULL timestamp was "TypeError: int() argument must be ... not
    # 'NoneType'" from the message table; a text timestamp or payload fails alike
    verdict = judged(seeds, "rosbag2-sqlite3", tmp_path, _sql(statement))
    assert verdict == "ok: clean error, then clean error", verdict


def test_regression_a_camera_without_messages(seeds: Seeds, tmp_path: Path) -> None:
    # the right camera's rows gone from the database: "IndexError: index 0 is out of bounds
    # for axis 0 with size 0" while pairing its frames with the left camera's
    edit = _sql(
        "DELETE FROM messages WHERE topic_id = "
        "(SELECT id FROM topics WHERE name LIKE '/camera/right/%')"
    )
    verdict = judged(seeds, "rosbag2-sqlite3", tmp_path, edit)
    assert verdict.startswith("ok: inspected, then clean error"), verdict


@pytest.mark.parametrize(
    ("file", "column", "new"),
    [
        ("cameras/left/frames.csv", 0, b"-1180591620717411303424"),
        ("wheels.csv", 0, b"99999999999999999999"),
        ("wheels.csv", 1, b"9223372036854775808"),
    ],
)
def test_regression_integers_beyond_64_bits_in_a_folder(
    file: str, column: int, new: bytes, seeds: Seeds, tmp_path: Path
) -> None:
    # a stamp of 23 digits was "OverflowError: Python int too large to convert to C long"
    # from the frame index and the wheel reader; a tick count alike
    line = (seeds.recordings["folder"] / file).read_bytes().splitlines()[3]
    cells = line.split(b",")
    m = _replace(
        seeds, "folder", file, line, b",".join([*cells[:column], new, *cells[column + 1 :]])
    )
    verdict = check(seeds, "folder", tmp_path, m)
    assert verdict == "ok: clean error, then clean error", verdict


@pytest.mark.parametrize("stamp", [b"1e999999999", b"99999999999999999999"])
def test_regression_tum_stamps_beyond_64_bits(stamp: bytes, seeds: Seeds, tmp_path: Path) -> None:
    # a TUM stamp of 1e999999999 s was "decimal.Overflow", one of 1e20 s an OverflowError
    last = seeds.texts["est.tum"].read_bytes().splitlines()[-1].split()[0]
    m = _replace(seeds, "est.tum", "", last, stamp)
    verdict = check(seeds, "tum", tmp_path, m)
    assert verdict == "ok: clean error", verdict


@pytest.mark.parametrize("key", [b"1", b"null", b"[a]"])
def test_regression_rig_key_that_is_not_text(key: bytes, seeds: Seeds, tmp_path: Path) -> None:
    # a rig key YAML reads as a number was "TypeError: can only concatenate str (not
    # "int") to str" while naming it unknown
    m = _replace(seeds, "rig.yaml", "", b"wheelbase_m", key)
    verdict = check(seeds, "rig-yaml", tmp_path, m)
    assert verdict == "ok: clean error", verdict


# ------------------------------------------------------------- the oracle itself


def _run(err: str = "", out: str = "", rc: int = 0, raw: str = "", raised: str = "") -> Run:
    return Run(rc, out, err, raw, raised, 0.01)


def test_oracle_sees_a_wrong_result_and_a_short_one(seeds: Seeds, tmp_path: Path) -> None:
    # the seed's own output, its visiodometry path bent by 3 mm at the end: silent wrong,
    # unless something flagged it; then cut to its first half
    out = tmp_path / "out"
    shutil.copytree(seeds.decoys["folder"], out)
    traj = read_tum(out / "trajectory_vis.tum")
    bend = np.linspace(0.0, 3e-3, len(traj))[:, None] * np.array([1.0, 0.0, 0.0])
    write_tum(out / "trajectory_vis.tum", Trajectory(traj.stamps_ns, traj.poses + bend))
    assert judge_result(seeds, "folder", _run(), out).kind == "silent_wrong"
    flagged = _run(err="visiodometry: warning: rec: wheels.csv (wheels): covers 0.6 s\n")
    assert judge_result(seeds, "folder", flagged, out).note.startswith("flagged: ")
    half = len(traj) // 2
    write_tum(out / "trajectory_vis.tum", Trajectory(traj.stamps_ns[:half], traj.poses[:half]))
    verdict = judge_result(seeds, "folder", _run(), out)
    assert verdict.kind == "silent_wrong" and "covers" in verdict.note, verdict
    shutil.rmtree(out)
    shutil.copytree(seeds.decoys["folder"], out)
    assert judge_result(seeds, "folder", _run(), out) == Verdict("ok", "correct result")


def test_oracle_sees_tracebacks_library_lines_and_lost_outputs(tmp_path: Path) -> None:
    tb = 'Traceback (most recent call last):\n  File "x.py", line 1, in f\nKeyError: 3\n'
    assert cli_verdict(_run(rc=None, raised=tb), "smooth").kind == "traceback"  # type: ignore[arg-type]
    line = "visiodometry smooth: error: rec: cut short\n"
    assert cli_verdict(_run(line, rc=1), "smooth") == Verdict("ok", "clean error")
    assert cli_verdict(_run(line, rc=1, raw="libpng error: IDAT\n"), "smooth").kind == "traceback"
    assert cli_verdict(_run(line * 2, rc=1), "smooth").kind == "traceback"
    assert cli_verdict(_run("usage: x\nx: error: y\n", rc=2), "smooth").kind == "traceback"
    # a run that failed must leave the earlier output, the inputs and the working folder
    case = Sandbox(tmp_path)
    (case.inp / "rig.yaml").write_text("rig")
    case.out.mkdir()
    (case.out / "trajectory_fused.tum").write_text("earlier")
    case.keep()
    assert case.losses(_run(rc=1)) is None
    (case.out / "trajectory_fused.tum").write_text("half written")
    assert case.losses(_run(rc=1)).kind == "data_loss"  # type: ignore[union-attr]
    case.keep()
    (case.work / "notes.txt").unlink()
    assert case.losses(_run(rc=0)).kind == "data_loss"  # type: ignore[union-attr]


def test_regression_a_frame_file_name_with_a_nul_byte(seeds: Seeds, tmp_path: Path) -> None:
    # frames.csv naming "000001\0.png" was "ValueError: embedded null byte" from opening it
    m = _replace(seeds, "folder", "cameras/right/frames.csv", b"000001.png", b"000001\0.png")
    verdict = check(seeds, "folder", tmp_path, m)
    assert verdict == "ok: clean error, then clean error", verdict
