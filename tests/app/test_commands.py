"""The command line as a user runs it: outputs, and one-line errors on bad input."""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import os
import shlex
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from tests.datasets.test_recording import cam_items, joint_items, pose_items, stamps, write_bag
from visiodometry.app import cli
from visiodometry.core.rig import load_rig, save_rig
from visiodometry.datasets import DataError, open_recording, read_trajectory
from visiodometry.datasets import messages as msgs
from visiodometry.datasets.simulator.presets import SimConfig
from visiodometry.datasets.simulator.robot import still, straight, turn
from visiodometry.datasets.simulator.run import simulate

PLAN = (still(0.2), straight(0.15, 0.08), turn(math.pi / 4, 0.3), straight(0.1, 0.08), still(0.2))


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("cli") / "run"
    simulate(out, SimConfig("cli", PLAN, ground="gravel", seed=5), format="mcap", quiet=True)
    return out


@pytest.fixture(scope="module")
def true_rig_file(recording: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("rig") / "rig.yaml"
    with open_recording(recording) as rec:
        save_rig(rec.truth_rig, path)
    return path


def one_line_error(capsys: pytest.CaptureFixture[str], argv: list[str], match: str) -> None:
    assert cli.main(argv) == 1
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "Traceback" not in err, err
    assert match in err, err


def test_smooth_writes_trajectories_metrics_and_config(
    recording: Path, true_rig_file: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "out"
    assert (
        cli.main(["smooth", str(recording), "--rig", str(true_rig_file), "-o", str(out), "-q"]) == 0
    )
    names = {p.name for p in out.iterdir()}
    assert {
        "trajectory_fused.tum",
        "trajectory_fused.csv",
        "trajectory_vis.tum",
        "trajectory_wheels.tum",
        "ground_truth.tum",
        "metrics.json",
        "summary.json",
        "config.yaml",
        "steps.csv",
        ".visiodometry-output.json",
    } == names
    # issue 11 section 4: a clean run reports no problems; the first frame comes 9 ms before
    # the first encoder reading (the simulator's latencies), which is not one
    summary = json.loads((out / "summary.json").read_text())
    assert summary["fusion"]["problems"] == {"counts": {}, "examples": []}, summary["fusion"]
    assert summary["counts"]["steps before the first or after the last wheel reading"] == 1
    fused = read_trajectory(out / "trajectory_fused.csv")
    assert fused.cov is not None and len(fused) > 100
    metrics = json.loads((out / "metrics.json").read_text())["methods"]
    assert metrics["fused"]["end_translation_m"] < 1e-3  # true rig: sub-millimetre
    config = yaml.safe_load((out / "config.yaml").read_text())["smooth"]
    assert config["rig"] == str(true_rig_file) and config["max_speed"] == 0.6
    # the written configuration reproduces the run
    out2 = tmp_path / "again"
    assert (
        cli.main(
            ["smooth", "--config", str(out / "config.yaml"), str(recording), "-o", str(out2), "-q"]
        )
        == 0
    )
    assert (out2 / "trajectory_fused.tum").read_text() == (out / "trajectory_fused.tum").read_text()
    # evaluate reads the files back and agrees with metrics.json
    capsys.readouterr()
    assert (
        cli.main(
            ["evaluate", str(out / "trajectory_fused.csv"), "--gt", str(out / "ground_truth.tum")]
        )
        == 0
    )
    text = capsys.readouterr().out
    assert f"{metrics['fused']['heading_error_pct']:.3f} %" in text and "NEES" in text


def test_track_and_slip_outputs(recording: Path, true_rig_file: Path, tmp_path: Path) -> None:
    assert (
        cli.main(
            ["track", str(recording), "--rig", str(true_rig_file), "-o", str(tmp_path / "t"), "-q"]
        )
        == 0
    )
    assert (tmp_path / "t" / "trajectory_vis.tum").exists()
    assert not (tmp_path / "t" / "trajectory_fused.tum").exists()
    # fixed windows: the faster tracker, recorded in the configuration; on this short run
    # both end within a millimetre of the truth
    fixed = tmp_path / "tf"
    argv = ["track", str(recording), "--rig", str(true_rig_file), "-o", str(fixed), "-q"]
    assert cli.main([*argv, "--windows", "fixed"]) == 0
    assert yaml.safe_load((fixed / "config.yaml").read_text())["track"]["windows"] == "fixed"
    for run in ("t", "tf"):
        end = json.loads((tmp_path / run / "metrics.json").read_text())["methods"]["vis"]
        assert end["end_translation_m"] < 1e-3, (run, end)
    assert (
        cli.main(
            ["slip", str(recording), "--rig", str(true_rig_file), "-o", str(tmp_path / "s"), "-q"]
        )
        == 0
    )
    slip = json.loads((tmp_path / "s" / "slip.json").read_text())
    assert slip["intervals"] == []  # no slip in this run
    assert slip["problems"] == {"counts": {}, "examples": []}  # nor any input problem
    page = (tmp_path / "s" / "report.html").read_text()
    assert page.startswith("<!DOCTYPE html>") and "input problem" not in page
    # what each folder holds, exactly as visiodometry.app.outputs and the README list it
    common = {"steps.csv", "ground_truth.tum", "metrics.json", "summary.json", "config.yaml"}
    common |= {".visiodometry-output.json"}
    assert {p.name for p in (tmp_path / "t").iterdir()} == common | {"trajectory_vis.tum"}
    fused = {"trajectory_vis.tum", "trajectory_wheels.tum", "trajectory_fused.tum"}
    fused |= {"trajectory_fused.csv"}
    report = {"slip.json", "slip_steps.csv", "trajectory_slip.png", "slip_ratio.png"}
    report |= {"report.html"}
    assert {p.name for p in (tmp_path / "s").iterdir()} == common | fused | report


def test_inspect_lists_topics(recording: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["inspect", str(recording)]) == 0
    out = capsys.readouterr().out
    assert "/camera/left/image_raw" in out and "frame sets" in out


def test_bad_inputs_give_one_line_errors(
    recording: Path, true_rig_file: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    rig = str(true_rig_file)
    one_line_error(capsys, ["smooth", str(tmp_path / "nope"), "--rig", rig], "recording not found")
    one_line_error(
        capsys, ["smooth", str(recording), "--rig", str(tmp_path / "r.yaml")], "rig file not found"
    )
    empty = tmp_path / "empty"
    empty.mkdir()
    one_line_error(capsys, ["smooth", str(empty), "--rig", rig], str(empty))
    one_line_error(
        capsys,
        ["smooth", str(recording), "--rig", rig, "--wheel-topic", "/no/such/topic"],
        "/no/such/topic",
    )
    bad_rig = tmp_path / "bad.yaml"
    bad_rig.write_text(true_rig_file.read_text().replace("wheelbase_m:", "wheelbase:"))
    one_line_error(capsys, ["smooth", str(recording), "--rig", str(bad_rig)], "wheels.wheelbase")
    corrupt = tmp_path / "corrupt"
    shutil.copytree(recording, corrupt)
    for f in corrupt.glob("*.mcap"):
        f.write_bytes(f.read_bytes()[:5000])
    one_line_error(capsys, ["smooth", str(corrupt), "--rig", rig], str(corrupt))
    # nothing was written for the failed runs
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.yaml", "corrupt", "empty"]


def test_failed_run_keeps_the_previous_output(
    recording: Path, true_rig_file: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "out"
    assert (
        cli.main(["track", str(recording), "--rig", str(true_rig_file), "-o", str(out), "-q"]) == 0
    )
    before = (out / "trajectory_vis.tum").read_text()
    one_line_error(
        capsys,
        ["track", str(recording), "--rig", str(true_rig_file), "-o", str(out), "--max-speed", "-1"],
        "--max-speed",
    )
    assert (out / "trajectory_vis.tum").read_text() == before


def test_evaluate_takes_evo_s_options(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from visiodometry.core import se2
    from visiodometry.datasets import write_tum
    from visiodometry.datasets.trajectory import Trajectory

    # a 3 m arc at 25 Hz, the estimate 1 % too long and started 5 cm off; the truth at 5 Hz
    n = 301
    gt = se2.accumulate(np.zeros(3), np.tile([0.01, 0.0, 0.003], (n - 1, 1)))
    est = se2.accumulate(np.array([0.05, 0.0, 0.0]), np.tile([0.0101, 0.0, 0.003], (n - 1, 1)))
    stamps = 1_000_000_000 + 40_000_000 * np.arange(n)
    write_tum(tmp_path / "est.tum", Trajectory(stamps, est))
    write_tum(tmp_path / "gt.tum", Trajectory(stamps[::5], gt[::5]))
    base = ["evaluate", str(tmp_path / "est.tum"), "--gt", str(tmp_path / "gt.tum")]

    def evaluate(*flags: str) -> dict[str, Any]:
        out = tmp_path / "m.json"
        assert cli.main([*base, "--max-dt", "0.05", *flags, "-o", str(out)]) == 0
        data: dict[str, Any] = json.loads(out.read_text())
        return data

    # as evo, the shorter trajectory drives the association: each truth pose once, though
    # three estimate poses lie within 50 ms of it
    plain = evaluate()
    assert plain["associated"] == len(gt[::5])
    assert plain["ape"]["alignment"] == "none" and plain["ape"]["evo_ape_flags"] == ""
    assert plain["ape"]["rmse_m"] == plain["ate_rmse_m_align_none"] > 0.05  # the 5 cm start
    assert plain["rpe"]["rmse_m"] == plain["rpe_rmse_m_per_m_pairs_est"]
    assert plain["rpe"]["rmse_m"] == pytest.approx(0.01, rel=0.05)  # 1 % of about a metre
    assert "(evo_rpe --delta 1 --delta_unit m)" in capsys.readouterr().out
    aligned = evaluate("-a", "--pairs_from_reference")
    assert aligned["ape"]["rmse_m"] == aligned["ate_rmse_m_align_se2"] < 0.02
    assert aligned["rpe"]["rmse_m"] == pytest.approx(aligned["rpe_rmse_m_per_m_pairs_gt"])
    assert (
        aligned["rpe"]["evo_rpe_flags"] == "--delta 1 --delta_unit m --pairs_from_reference --align"
    )
    origin = evaluate("--align-origin")
    assert origin["ape"]["rmse_m"] == origin["ate_rmse_m_align_origin"] < plain["ape"]["rmse_m"]
    half = evaluate("--delta", "0.5", "--delta_unit", "m", "--all_pairs", "--delta_tol", "0.05")
    assert half["rpe"]["pairs"] > 2 * plain["rpe"]["pairs"]
    assert half["rpe"]["rmse_m"] == pytest.approx(0.005, rel=0.1)
    one_line_error(capsys, [*base, "--correct-scale", "--align-origin"], "--correct-scale")
    one_line_error(capsys, [*base, "--delta", "0"], "--delta: expected metres > 0")
    with pytest.raises(SystemExit):  # argparse: not allowed together
        cli.main([*base, "--align", "--align_origin"])


def _bag(
    path: Path, cameras: tuple[str, ...], wheels: dict[str, list[str]], truth: tuple[str, ...] = ()
) -> str:
    """A small mcap recording with image, JointState and PoseStamped topics as given."""
    items = []
    for topic in cameras:
        items += cam_items("mcap", topic, stamps(4))
    for topic, names in wheels.items():
        items += joint_items("mcap", topic, stamps(8, 20_000_000), names, [[0.0] * len(names)] * 8)
    for topic in truth:
        items += pose_items("mcap", topic, msgs.POSE_STAMPED, stamps(4))
    write_bag(path, "mcap", sorted(items, key=lambda x: x[2]))
    return str(path)


def test_errors_name_the_flags_a_user_types(
    recording: Path, true_rig_file: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # issue 11 section 4: the library names its Python parameters (camera_topics); the
    # command line names the flags (--camera-topics), in every message that names an option
    rig = ["--rig", str(true_rig_file)]
    rec = str(recording)
    cams = ("/camera/left/image_raw", "/camera/right/image_raw")
    joints = {"/joint_states": ["left_wheel_joint", "right_wheel_joint"]}
    four = ["front_left_wheel", "front_right_wheel", "rear_left_wheel", "rear_right_wheel"]
    plain = _bag(tmp_path / "plain", cams, joints)
    two_lefts = _bag(tmp_path / "c", (*cams, "/camera/left/image_rect"), joints)
    two_wheels = _bag(tmp_path / "w", cams, {**joints, "/base/joint_states": four[:2]})
    four_joints = _bag(tmp_path / "j", cams, {"/joint_states": four})
    two_truths = _bag(tmp_path / "g", cams, joints, ("/ground_truth/pose", "/vicon/robot"))
    one_camera = tmp_path / "one.yaml"
    true_rig = load_rig(true_rig_file)
    save_rig(true_rig.with_values(cameras=true_rig.cameras[:1]), one_camera)
    cases = [
        # camera topics: ambiguous, missing, not images, one name twice, not the rig's names
        (["track", two_lefts, *rig], "camera 'left', choose with --camera-topics"),
        (["track", rec, *rig, "--camera-topics", "/nope"], "--camera-topics: no camera topic"),
        (
            ["track", rec, *rig, "--camera-topics", f"/ground_truth/pose,{cams[0]}"],
            "--camera-topics: /ground_truth/pose",
        ),
        (
            ["track", rec, *rig, "--camera-topics", f"{cams[0]},{cams[0]}"],
            "name each camera in --camera-topics",
        ),
        (
            ["track", rec, *rig, "--camera-topics", f"a={cams[0]},b={cams[1]}"],
            "give their topics with --camera-topics",
        ),
        # wheel topic and joints
        (["smooth", two_wheels, *rig], "several wheel topics, choose one with --wheel-topic"),
        (["smooth", rec, *rig, "--wheel-topic", "/nope"], "--wheel-topic: no wheel topic '/nope'"),
        (
            ["smooth", rec, *rig, "--wheel-topic", "/ground_truth/pose"],
            "--wheel-topic: /ground_truth/pose",
        ),
        (["smooth", four_joints, *rig], "choose them with --wheel-joints"),
        (
            ["smooth", plain, *rig, "--wheel-joints", "a,b"],
            "no wheel joint(s) ['a', 'b'] (from --wheel-joints)",
        ),
        # ground truth: ambiguous (found before the run is tracked), missing
        (["track", two_truths, *rig], "choose one with --ground-truth-topic"),
        (
            ["smooth", rec, *rig, "--ground-truth-topic", "/nope"],
            "--ground-truth-topic: no ground-truth topic '/nope'",
        ),
        # the rig, and options the pipeline checks
        (["track", plain], "give one with --rig FILE"),
        (["track", rec, "--rig", str(one_camera)], "--rig: the rig has 1 camera(s)"),
        (["track", rec, *rig, "--threads", "0"], "--threads: expected at least 1 process"),
        # simulate onto an existing path
        (["simulate", rec, "--preset", "paper-run1", "-q"], "or replace it with --overwrite"),
    ]
    for argv, match in cases:
        one_line_error(capsys, argv, match)
    # a configuration file's keys are named as written in it
    cfg = tmp_path / "c.yaml"
    cfg.write_text("smooth:\n  wheel_topics: /joint_states\n")
    one_line_error(
        capsys, ["smooth", rec, *rig, "--config", str(cfg)], "smooth: wheel_topics: unknown option"
    )
    # outside the command line the library names its parameters
    with (
        open_recording(two_lefts) as r,
        pytest.raises(DataError, match="choose with camera_topics"),
    ):
        _ = r.camera_names


# ----------------------------------------------------------------- issue 12: outputs, processes


def snapshot(*folders: Path) -> dict[str, str]:
    """Every entry under ``folders`` (hidden ones too): a file's SHA-256, ``dir`` for folders."""
    out = {}
    for folder in folders:
        entries = [folder] if folder.is_file() else sorted(folder.rglob("*"))
        for p in entries:
            out[str(p)] = "dir" if p.is_dir() else hashlib.sha256(p.read_bytes()).hexdigest()
    return out


def test_output_never_replaces_what_is_not_its_own(
    recording: Path,
    true_rig_file: Path,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    # issue 12 section 1: `-o` replaced whatever stood at the path
    work = tmp_path / "lab" / "work"
    work.mkdir(parents=True)
    (work / "notes.txt").write_text("field notes")
    photos = tmp_path / "photos"
    photos.mkdir()
    (photos / "robot.jpg").write_bytes(b"\xff\xd8 a photograph")
    rig_dir = tmp_path / "rigs"
    rig_dir.mkdir()
    home = tmp_path / "home"
    home.mkdir()
    monkeypatch.chdir(work)
    monkeypatch.setenv("HOME", str(home))
    survey, config = work / "lengths.csv", work / "run.yaml"
    survey.write_text("name,length_m\n")  # refused before it is read
    config.write_text("{}\n")
    rec, rig = str(recording), str(true_rig_file)
    smooth = ["smooth", rec, "--rig", rig, "-q", "-o"]
    before = snapshot(tmp_path, recording, true_rig_file)
    cases = [
        ([*smooth, rig], f"{rig}: is an input of this run; an output never replaces it"),
        ([*smooth, rec], f"{rec}: is an input of this run"),
        ([*smooth, f"{rec}/out"], f"{rec}/out: lies inside {rec}, an input of this run"),
        ([*smooth, str(recording.parent)], f"contains {rec}, an input of this run"),
        ([*smooth, "lengths.csv", "--survey", "lengths.csv"], "lengths.csv: is an input of"),
        ([*smooth, "run.yaml", "--config", "run.yaml"], "run.yaml: is an input of this run"),
        ([*smooth, "."], ".: is the working directory; an output never replaces it, choose "),
        ([*smooth, ".."], "..: contains the working directory"),
        ([*smooth, str(tmp_path)], "contains the working directory"),
        ([*smooth, "/"], "/: is a filesystem root"),
        ([*smooth, str(home)], "home: is the home folder"),
        ([*smooth, str(photos)], "photos: exists and is not a 'smooth' output folder (a "),
        ([*smooth, "notes.txt"], "notes.txt: is a file, and a 'smooth' output folder goes there"),
        (["calibrate", "tape", rec, "-o", str(rig_dir)], "rigs: is a folder with 0 entries, "),
        (["simulate", ".", "--preset", "paper-run1", "-q"], ".: is the working directory"),
    ]
    for argv, match in cases:
        for flags in ([], ["--overwrite"]):
            if flags and "photos" in match:
                continue  # replaced on request: below
            one_line_error(capsys, [*argv, *flags], match)
    one_line_error(capsys, [*smooth, str(photos)], "choose another --output, or replace it with")
    assert snapshot(tmp_path, recording, true_rig_file) == before
    # what --overwrite may replace: an unrelated folder
    argv = ["track", rec, "--rig", rig, "-q", "-o", str(photos), "--overwrite"]
    assert cli.main(argv) == 0
    marker = json.loads((photos / ".visiodometry-output.json").read_text())
    assert marker["kind"] == "track" and marker["command"] == shlex.join(["visiodometry", *argv])
    # a saved configuration never carries --overwrite to a later run, nor does a file set it
    assert "overwrite" not in (photos / "config.yaml").read_text()
    config.write_text("overwrite: true\n")
    one_line_error(capsys, [*smooth, "x", "--config", "run.yaml"], "overwrite: only on the command")
    assert (photos / "trajectory_vis.tum").exists() and not (photos / "robot.jpg").exists()
    # now an earlier 'track' output: another command still needs --overwrite
    one_line_error(capsys, [*smooth, str(photos)], "photos: exists and is not a 'smooth' output")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["home", "lab", "photos", "rigs"]
    assert sorted(p.name for p in work.iterdir()) == ["lengths.csv", "notes.txt", "run.yaml"]


class _Run:
    """``visiodometry ARGV`` in a process of its own; its output in files (the trackers
    inherit them: a pipe would stay open as long as any of them lives)."""

    def __init__(self, argv: list[str], cwd: Path) -> None:
        root = Path(__file__).resolve().parents[1]
        (out_fd, out), (err_fd, err) = tempfile.mkstemp(), tempfile.mkstemp()
        self.logs = (Path(out), Path(err))
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "visiodometry.app.cli", *argv],
            cwd=cwd,
            env={**os.environ, "PYTHONPATH": str(root)},
            stdout=out_fd,
            stderr=err_fd,
        )
        os.close(out_fd)
        os.close(err_fd)
        self.pid = self.proc.pid

    def finish(self, timeout_s: float = 60.0) -> tuple[int, str, str]:
        """Exit status, standard output and standard error once it ended."""
        status = self.proc.wait(timeout=timeout_s)
        out, err = (p.read_text() for p in self.logs)
        for p in self.logs:
            p.unlink()
        return status, out, err


def _children(pid: int) -> list[int]:
    kids = []
    for f in Path(f"/proc/{pid}/task").glob("*/children"):
        with contextlib.suppress(OSError):
            kids += [int(k) for k in f.read_text().split()]
    return kids


def _running(pid: int) -> bool:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat[stat.rindex(")") + 2] not in "ZX"  # a zombie has ended


def _trackers(run: _Run, timeout_s: float = 60.0) -> list[int]:
    """The camera tracker processes of ``run``, once both are tracking (have used 50 ms of
    processor time: past their start, far from their end)."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end and run.proc.poll() is None:
        kids = [k for k in _children(run.pid) if _running(k) and _cpu_s(k) >= 0.05]
        if len(kids) == 2:
            return kids
        time.sleep(0.005)
    raise AssertionError(f"no two trackers seen: {run.finish()}")


def _cpu_s(pid: int) -> float:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return 0.0
    fields = stat[stat.rindex(")") + 2 :].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _gone(pids: list[int], timeout_s: float = 2.0) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if not any(_running(p) for p in pids):
            return True
        time.sleep(0.02)
    return False


@pytest.fixture(scope="module")
def previous_output(
    recording: Path, true_rig_file: Path, tmp_path_factory: pytest.TempPathFactory
) -> Path:
    """An earlier ``smooth`` output, copied by the tests that must not lose it."""
    out = tmp_path_factory.mktemp("previous") / "out"
    argv = ["smooth", str(recording), "--rig", str(true_rig_file), "-o", str(out), "-q"]
    assert cli.main(argv) == 0
    return out


@pytest.mark.skipif(not Path("/proc/self/task").is_dir(), reason="needs Linux /proc")
@pytest.mark.parametrize("how", ["SIGTERM", "SIGKILL", "SIGKILL to a tracker"])
def test_killed_runs_leave_no_process_and_lose_no_output(
    how: str,
    recording: Path,
    true_rig_file: Path,
    previous_output: Path,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    # issue 12 section 3: the trackers outlived a killed run (blocked on a dead pipe), a
    # killed tracker was a RuntimeError, a SIGKILL left its temporary folder forever
    out = tmp_path / "out"
    shutil.copytree(previous_output, out)
    before = snapshot(out)
    argv = ["smooth", str(recording), "--rig", str(true_rig_file), "-o", str(out), "-q"]
    run = _Run(argv, tmp_path)
    trackers = _trackers(run)
    try:
        if how == "SIGKILL":
            # paused, the trackers can neither finish their part nor write to the dead
            # pipe: only dying with their parent ends them
            for pid in trackers:
                os.kill(pid, signal.SIGSTOP)
        victim = trackers[0] if how.endswith("tracker") else run.pid
        os.kill(victim, signal.SIGTERM if how == "SIGTERM" else signal.SIGKILL)
        status, _, err = run.finish()
        assert _gone(trackers, 2.0), [p for p in trackers if _running(p)]
    finally:
        for pid in trackers:  # survivors of a failed test
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
    assert snapshot(out) == before
    left = sorted(p.name for p in tmp_path.iterdir())
    if how == "SIGTERM":
        # handled as Ctrl-C: 128 + 15, one line, nothing left behind
        assert (status, err) == (143, "visiodometry smooth: terminated\n")
        assert left == ["out"]
    elif how == "SIGKILL":
        assert status == -signal.SIGKILL
        assert ".out.lock" in left and any(n.startswith(f".out.{run.pid}.") for n in left)
        # the next run removes the dead run's temporary and replaces the output
        assert cli.main([*argv[:-1], "-q"]) == 0
        assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]
        assert json.loads((out / "summary.json").read_text())["command"] == "smooth"
    else:
        assert status == 1, err
        assert err.count("\n") == 1 and "Traceback" not in err, err
        assert err.startswith("visiodometry smooth: error: shift tracking of camera '")
        assert f"its process (pid {victim}) was killed by SIGKILL" in err
        assert left == ["out"]


@pytest.mark.skipif(not Path("/proc/self/task").is_dir(), reason="needs Linux /proc")
def test_a_second_run_into_the_same_output_refuses(
    recording: Path, true_rig_file: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # issue 12 section 3: two runs into one folder both exited 0, the later silently won
    out = tmp_path / "out"
    argv = ["smooth", str(recording), "--rig", str(true_rig_file), "-o", str(out), "-q"]
    first = _Run(argv, tmp_path)
    _trackers(first)  # it holds the output from its start
    assert cli.main([*argv, "--overwrite"]) == 1
    err = capsys.readouterr().err
    assert err.startswith(f"visiodometry smooth: error: {out}: another run is writing it ")
    assert f"(process {first.pid}, `visiodometry {shlex.join(argv)}`, started 20" in err
    assert err.count("\n") == 1
    status, stdout, stderr = first.finish()
    assert status == 0, stderr
    assert f"wrote {out}" in stdout
    assert (out / "trajectory_fused.tum").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]
