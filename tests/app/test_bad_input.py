"""Recordings with bad input (issue 12, section 2): each gives a clear error, a flag, or a
result as right as the input allows, never a silent wrong one; checked against the
simulator's ground truth.

One short simulated run in the folder format is made once; each case is a copy of it
(hard links, with the files a case changes written anew) with one thing broken.
"""

from __future__ import annotations

import json
import math
import os
import shutil
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from visiodometry.app import cli
from visiodometry.datasets.simulator.presets import SimConfig
from visiodometry.datasets.simulator.robot import still, straight, turn
from visiodometry.datasets.simulator.run import simulate

# 0.12 m, a 60 degree spot turn, 0.12 m more: about 9 s, 230 frames per camera
PLAN = (still(0.3), straight(0.12, 0.08), turn(math.pi / 3, 0.3), straight(0.12, 0.08), still(0.3))


@pytest.fixture(scope="module")
def clean(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("bad-input") / "clean"
    cfg = SimConfig("bad-input", PLAN, ground="gravel", seed=7)
    simulate(out, cfg, format="folder", quiet=True)
    return out


def variant(clean: Path, where: Path, name: str) -> Path:
    """A copy of the clean run sharing its files (hard links): change files only through
    :func:`rewrite`, never in place."""
    out = where / name
    shutil.copytree(clean, out, copy_function=os.link)
    return out


def rewrite(path: Path, data: bytes | str) -> None:
    path.unlink()
    if isinstance(data, str):
        path.write_text(data, encoding="utf-8")
    else:
        path.write_bytes(data)


def frame_files(run: Path, camera: str) -> list[tuple[int, Path]]:
    """``(stamp_ns, png path)`` of a camera's frames, from its ``frames.csv``."""
    rows = (run / "cameras" / camera / "frames.csv").read_text().splitlines()[1:]
    return [(int(r.split(",")[0]), run / "cameras" / camera / r.split(",")[1]) for r in rows]


def write_png(path: Path, image: np.ndarray) -> None:
    ok, data = cv2.imencode(".png", image)
    assert ok
    rewrite(path, data.tobytes())


def one_line_error(capsys: pytest.CaptureFixture[str], argv: list[str], *parts: str) -> str:
    assert cli.main(argv) == 1
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "Traceback" not in err, err
    for part in parts:
        assert part in err, (part, err)
    return err


def test_frames_not_the_rigs_size_are_an_error(
    clean: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # issue 12: frames of 128x128 px with a rig for 256x256 gave 50 % heading error and exit
    # 0 (each pixel is twice the ground the rig says). Now the first frame is an error.
    small = variant(clean, tmp_path, "small")
    for _, png in frame_files(small, "left")[:3]:  # (the first is where the check is)
        img = cv2.imread(str(png), cv2.IMREAD_UNCHANGED)
        write_png(png, cv2.resize(img, (128, 128), interpolation=cv2.INTER_AREA))
    rig = small / "truth_rig.yaml"
    argv = ["smooth", str(small), "--rig", str(rig), "-o", str(tmp_path / "o"), "-q"]
    one_line_error(
        capsys,
        argv,
        "cameras/left message 0 (t=",
        "camera 'left' gives 128x128 px frames",
        f"the rig (--rig {rig}) says 256x256 px",
    )
    # in one tracking process and in one per camera alike
    one_line_error(capsys, [*argv, "--threads", "1"], "camera 'left' gives 128x128 px frames")
    # a size change mid-stream names the frame, its stamp and topic
    changed = variant(clean, tmp_path, "changed")
    stamp, png = frame_files(changed, "right")[40]
    write_png(png, np.zeros((200, 256), np.uint8))
    one_line_error(
        capsys,
        ["track", str(changed), "-o", str(tmp_path / "o"), "-q"],
        f"cameras/right message 40 (t={stamp * 1e-9:.3f} s): image size changed from "
        "256x256 to 256x200 mid-stream",
    )
    assert not (tmp_path / "o").exists()


def test_a_run_whose_frame_plan_fails_does_not_warn_first(
    clean: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # One frame of the left camera left: its stream covers almost none of the recording (a
    # coverage warning) and no two frame sets can be made (an error). The frame plan is
    # built and checked before the coverage is reported: the error is the only line.
    run = variant(clean, tmp_path, "one-frame")
    rows = (run / "cameras" / "left" / "frames.csv").read_text().splitlines(keepends=True)
    rewrite(run / "cameras" / "left" / "frames.csv", "".join(rows[:2]))
    argv = ["track", str(run), "-o", str(tmp_path / "o"), "-q"]
    err = one_line_error(capsys, argv, "synchronised frame set(s)")
    assert "warning" not in err


def run_folder(
    capsys: pytest.CaptureFixture[str], verb: str, run: Path, out: Path, *extra: str
) -> tuple[dict[str, Any], str, str]:
    """Run ``verb`` on ``run`` with its true rig; returns the output folder's JSON files by
    name and what was printed on stdout and on stderr."""
    argv = [verb, str(run), "--rig", str(run / "truth_rig.yaml"), "-o", str(out), "-q", *extra]
    assert cli.main(argv) == 0
    printed = capsys.readouterr()
    files = {p.stem: json.loads(p.read_text()) for p in out.glob("*.json")}
    return files, printed.out, printed.err


@pytest.fixture(scope="module")
def clean_result(clean: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """The clean run's ``slip`` output (JSON files by name)."""
    out = tmp_path_factory.mktemp("clean-out") / "slip"
    argv = ["slip", str(clean), "--rig", str(clean / "truth_rig.yaml"), "-o", str(out), "-q"]
    assert cli.main(argv) == 0
    return {p.stem: json.loads(p.read_text()) for p in out.glob("*.json")}


def end_error_mm(files: dict[str, Any], method: str) -> float:
    return float(files["metrics"]["methods"][method]["end_translation_m"]) * 1e3


def freeze(run: Path, cameras: tuple[str, ...], first: int, count: int) -> None:
    """Frames ``first + 1 .. first + count`` of ``cameras`` repeat frame ``first``: a stalled
    driver sending its last image again (with the stamps going on)."""
    for cam in cameras:
        frames = frame_files(run, cam)
        data = frames[first][1].read_bytes()
        for _, png in frames[first + 1 : first + 1 + count]:
            rewrite(png, data)


FROZEN_AT, FROZEN_FOR = 60, 50  # 2 s from 2.4 s: the end of the first straight and the turn


def test_both_cameras_frozen_the_wheels_carry_and_no_slip(
    clean: Path, clean_result: dict[str, Any], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # issue 12: 100 bit-identical frames in both cameras gave a fused path 57.5 % and
    # 324 mm off and a slip report of both wheels spinning. Now the 49 repeats and the
    # step after them are "camera frozen", invalid; the wheels carry the 2 s, and there is
    # no slip.
    run = variant(clean, tmp_path, "frozen")
    freeze(run, ("left", "right"), FROZEN_AT, FROZEN_FOR - 1)
    files, _, _ = run_folder(capsys, "slip", run, tmp_path / "out")
    counts = files["summary"]["counts"]
    assert counts["invalid: camera frozen"] == FROZEN_FOR
    assert counts["invalid steps"] == FROZEN_FOR
    assert files["slip"]["intervals"] == []
    (stretch,) = files["slip"]["input_stretches"]
    assert stretch["problem"] == "camera frozen: left, right"
    assert (stretch["first_step"], stretch["steps"], stretch["valid_steps"]) == (
        FROZEN_AT,
        FROZEN_FOR,
        0,
    )
    assert stretch["duration_s"] == pytest.approx(FROZEN_FOR * 0.04, abs=1e-6)
    # the wheels alone over 2 s: encoder quantisation (1.2 mm per tick, 3.7 mrad of heading
    # on the 0.33 m wheelbase, over the 0.12 m after it: 0.5 mm) with the true rig
    assert end_error_mm(files, "fused") < end_error_mm(clean_result, "fused") + 2.0
    page = (tmp_path / "out" / "report.html").read_text()
    assert "Input problems (not slip)" in page and "camera frozen: left, right" in page


def test_one_camera_frozen_the_other_and_the_wheels_carry(
    clean: Path, clean_result: dict[str, Any], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # The right camera frozen for 2 s: the fusion gets one-camera steps (the left camera's
    # shift fixes its ground point's motion, the wheels the rotation); the fused path stays
    # within a millimetre of the truth (the left camera's point is measured to about 2 um
    # per step, the heading then rests on the wheels and their skid allowance), and no
    # slip is found.
    run = variant(clean, tmp_path, "frozen-right")
    freeze(run, ("right",), FROZEN_AT, FROZEN_FOR - 1)
    files, _, _ = run_folder(capsys, "slip", run, tmp_path / "out")
    counts = files["summary"]["counts"]
    assert counts["invalid: camera frozen"] == FROZEN_FOR
    assert counts["one-camera steps fused"] == FROZEN_FOR
    assert files["slip"]["intervals"] == []
    (stretch,) = files["slip"]["input_stretches"]
    assert stretch["problem"] == "camera frozen: right"
    assert stretch["valid_steps"] == FROZEN_FOR
    fused = files["metrics"]["methods"]["fused"]
    assert end_error_mm(files, "fused") < end_error_mm(clean_result, "fused") + 1.0
    assert fused["ate_rmse_m_align_none"] < 1e-3


def test_a_still_robot_with_live_cameras_is_not_frozen(clean_result: dict[str, Any]) -> None:
    # The run starts and ends with the robot standing 0.3 s: consecutive frames differ only
    # by the sensor's noise, so no step is flagged frozen (or invalid at all)
    counts = clean_result["summary"]["counts"]
    assert not any("frozen" in k for k in counts), counts
    assert clean_result["summary"]["valid_steps"] == clean_result["summary"]["steps"]
    assert clean_result["slip"]["input_stretches"] == []


def test_wheels_that_stop_early_are_reported_and_fail_under_strict(
    clean: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # issue 12: wheels.csv cut at a line end (here 30 of its rows, 0.6 s of 9 s): inspect
    # said "problems: none" and smooth exited 0 with the gap only in summary.json
    run = variant(clean, tmp_path, "wheels-cut")
    lines = (run / "wheels.csv").read_text().splitlines(keepends=True)
    rewrite(run / "wheels.csv", "".join(lines[:31]))
    assert cli.main(["inspect", str(run)]) == 0
    out = capsys.readouterr().out
    assert "problems: none" not in out
    (line,) = [x for x in out.splitlines() if x.strip().startswith("wheels ") and "%" in x]
    assert "(too short)" in line
    assert "wheels.csv (wheels): covers 0.6 s of the recording's" in out
    one_line_error(capsys, ["inspect", str(run), "--strict"], "1 problem(s) (--strict)")
    files, _, err = run_folder(capsys, "smooth", run, tmp_path / "out")
    (warning,) = err.strip().splitlines()
    assert warning.startswith("visiodometry: warning: ") and "wheels.csv (wheels)" in warning
    assert files["summary"]["warnings"] == [warning[len("visiodometry: warning: ") :]]
    argv = ["smooth", str(run), "--strict", "-o", str(tmp_path / "strict"), "-q"]
    one_line_error(capsys, argv, "wheels.csv (wheels): covers 0.6 s", "--strict")
    assert not (tmp_path / "strict").exists()
    # track does not use the wheels: nothing to warn about
    _, _, err = run_folder(capsys, "track", run, tmp_path / "track", "--strict")
    assert "warning" not in err


def test_a_black_first_frame_starts_the_run_at_the_next(
    clean: Path, clean_result: dict[str, Any], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # issue 12: one black first frame refused the whole run ("step 0: neither a valid
    # exteroceptive motion nor wheel data": the first frame comes before the first encoder
    # reading) while track worked. Now the run starts at step 1, said so.
    run = variant(clean, tmp_path, "black")
    for cam in ("left", "right"):
        write_png(frame_files(run, cam)[0][1], np.zeros((256, 256), np.uint8))
    files, out, _ = run_folder(capsys, "smooth", run, tmp_path / "out")
    assert "the run starts after 1 step(s)" in out
    counts = files["summary"]["counts"]
    assert counts["steps before the start (no usable motion)"] == 1
    assert files["summary"]["steps"] == clean_result["summary"]["steps"] - 1
    assert end_error_mm(files, "fused") < end_error_mm(clean_result, "fused") + 0.1
    files, _, _ = run_folder(capsys, "track", run, tmp_path / "track")
    assert files["summary"]["steps"] == clean_result["summary"]["steps"]


def test_a_camera_drop_out_keeps_the_wheels_at_their_own_rate(
    clean: Path, clean_result: dict[str, Any], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # issue 12: a 5 s drop-out of both cameras integrated the wheels as one arc over the
    # gap (wheels-only end error 0.4 mm became 8.9 mm). Here the gap holds the end of the
    # first straight and the whole 60 degree turn; each encoder interval is its own arc, so
    # the wheels-only path is the clean run's: both integrate the same readings, the
    # clean one split at the frame stamps, where linear interpolation inside an interval
    # keeps its arc. What remains is the wheels' own error, the same in both runs.
    run = variant(clean, tmp_path, "drop-out")
    for cam in ("left", "right"):
        path = run / "cameras" / cam / "frames.csv"
        rows = path.read_text().splitlines(keepends=True)
        t0 = int(rows[1].split(",")[0])
        keep = [r for r in rows[1:] if not 1.5e9 <= int(r.split(",")[0]) - t0 < 6.5e9]
        rewrite(path, rows[0] + "".join(keep))
    files, _, _ = run_folder(capsys, "smooth", run, tmp_path / "out")
    wheels = end_error_mm(files, "wheels")
    assert wheels == pytest.approx(end_error_mm(clean_result, "wheels"), abs=1e-3)
    # and that error is the quantisation of the true rig's encoders: about a tick
    assert wheels < 2.0
    assert end_error_mm(files, "fused") < 2.0
    assert files["summary"]["counts"]["frame periods skipped"] == 125
