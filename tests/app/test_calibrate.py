"""``visiodometry calibrate tape|joint`` on simulated recordings with known true rigs."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import yaml

from visiodometry.app import cli
from visiodometry.app.calibrate import wheel_increments
from visiodometry.core.rig import default_rig, load_rig, save_rig
from visiodometry.datasets import open_recording, write_marks
from visiodometry.datasets.simulator.presets import SimConfig
from visiodometry.datasets.simulator.robot import still, straight, turn
from visiodometry.datasets.simulator.run import simulate
from visiodometry.fusion.wheels import WheelAngles


@pytest.fixture(scope="module")
def tape(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("tape") / "tape"
    simulate(out, "tape", format="mcap", quiet=True)
    return out


@pytest.fixture(scope="module")
def drive(tmp_path_factory: pytest.TempPathFactory) -> Path:
    # Spot rotations both ways and straight drives both ways: everything the joint
    # calibration needs, in 24 s.
    plan = (
        still(0.5),
        turn(math.pi, 0.35),
        turn(-math.pi, 0.35),
        straight(0.6, 0.08),
        straight(-0.6, 0.08),
        still(0.5),
    )
    out = tmp_path_factory.mktemp("drive") / "drive"
    simulate(out, SimConfig("drive", plan, seed=2), format="mcap", quiet=True)
    return out


def scales(rig: object) -> np.ndarray:
    return np.array([c.parameters()["scale_m_per_px"] for c in rig.cameras])  # type: ignore[attr-defined]


def test_tape_images_calibrate_the_cameras(tape: Path, tmp_path: Path) -> None:
    out = tmp_path / "camera.yaml"
    assert cli.main(["calibrate", "tape", str(tape), "-o", str(out)]) == 0
    rig = load_rig(out)
    with open_recording(tape) as rec:
        truth, nominal = rec.truth_rig, rec.rig
    # Marks are found to about 0.04 px over ~40 marks per image and 10 placements: the
    # scale to well under 0.05 %, the 0.48 m camera separation to 0.1 mm.
    np.testing.assert_allclose(scales(rig), scales(truth), rtol=5e-4)
    assert not np.allclose(scales(nominal), scales(truth), rtol=5e-4)  # it did calibrate
    sep = [np.linalg.norm(r.cameras[1].origin_m - r.cameras[0].origin_m) for r in (rig, truth)]
    assert abs(sep[0] - sep[1]) < 1e-4
    assert "cameras[0].scale_m_per_px" in rig.uncertainty


def test_tape_marks_csv_gives_the_same_cameras(tape: Path, tmp_path: Path) -> None:
    with open_recording(tape) as rec:
        marks, truth = rec.tape_marks, rec.truth_rig
    assert marks is not None
    csv = tmp_path / "marks.csv"
    write_marks(csv, marks)  # the true mark positions, as a person might have clicked them
    out = tmp_path / "camera.yaml"
    assert cli.main(["calibrate", "tape", str(csv), "-o", str(out)]) == 0
    np.testing.assert_allclose(scales(load_rig(out)), scales(truth), rtol=2e-4)


def test_joint_calibration_from_a_drive(
    drive: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    with open_recording(drive) as rec:
        truth = rec.truth_rig
    # Give the true cameras (what the tape calibration provides) and the nominal wheels.
    cam = tmp_path / "camera.yaml"
    with open_recording(drive) as rec:
        save_rig(rec.rig.with_values(cameras=truth.cameras), cam)
    out = tmp_path / "rig.yaml"
    assert (
        cli.main(["calibrate", "joint", str(drive), "--rig", str(cam), "-o", str(out), "-q"]) == 0
    )
    # a clean drive: every step the encoders reach is used, none skipped as NaN (the first
    # frame comes before the first encoder reading, which is not a problem)
    said = capsys.readouterr()
    assert "NaN" not in said.err and "skipped" not in said.err, said.err
    with open_recording(drive) as rec:
        steps = len(rec.frame_plan()) - 1
    assert f"joint: {steps - 1} of {steps} steps used" in said.out, said.out
    rig = load_rig(out)
    # Two half turns and 2.4 m of straights with 1.2 mm encoder ticks: radii and wheelbase
    # to 0.1 %, the mounting to 0.5 mm and 0.05 degree (the nominal values are off by
    # 0.2-1.2 % and 5 mm).
    for key in ("radius_left_m", "radius_right_m", "wheelbase_m"):
        assert getattr(rig.wheels, key) == pytest.approx(getattr(truth.wheels, key), rel=1e-3)
    assert np.hypot(*(rig.T_robot_vis[:2] - truth.T_robot_vis[:2])) < 5e-4
    assert abs(rig.T_robot_vis[2] - truth.T_robot_vis[2]) < math.radians(0.05)
    ros = yaml.safe_load((tmp_path / "rig.diff_drive.yaml").read_text())
    params = ros["diff_drive_controller"]["ros__parameters"]
    assert params["wheel_separation"] == pytest.approx(rig.wheels.wheelbase_m)
    assert params["left_wheel_radius_multiplier"] * params["wheel_radius"] == pytest.approx(
        rig.wheels.radius_left_m
    )


def test_calibrate_errors_are_one_line(
    tape: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    for argv, match in (
        (["calibrate", "tape", str(tmp_path / "none.csv"), "-o", "x.yaml"], "not found"),
        (
            ["calibrate", "joint", str(tape), "--rig", str(tmp_path / "r.yaml"), "-o", "x"],
            "rig file not found",
        ),
    ):
        assert cli.main(argv) == 1
        err = capsys.readouterr().err.strip()
        assert "\n" not in err and match in err, err
    # a recording without wheel motion cannot calibrate wheels: it says what is missing
    rig = tmp_path / "rig.yaml"
    with open_recording(tape) as rec:
        save_rig(rec.rig, rig)
    assert (
        cli.main(
            [
                "calibrate",
                "joint",
                str(tape),
                "--rig",
                str(rig),
                "-o",
                str(tmp_path / "o.yaml"),
                "-q",
            ]
        )
        == 1
    )
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err.startswith("visiodometry calibrate: error:"), err
    assert not (tmp_path / "o.yaml").exists()


def test_wheel_increments_leave_out_only_steps_just_outside_the_readings() -> None:
    # issue 11 section 4: frames at 25 Hz from 0 s, encoders at 50 Hz from 9 ms turning at
    # 2 rad/s: the first step starts before the first reading, which is no gap in the data
    wheels = default_rig().wheels
    stamps = np.arange(0, 101) * 40_000_000
    t = 9_000_000 + np.arange(0, 201) * 20_000_000  # to 4.009 s, past the last frame
    angle = 2.0 * t * 1e-9

    def increments(keep: np.ndarray) -> tuple[np.ndarray, np.ndarray, slice]:
        return wheel_increments(WheelAngles(t[keep], angle[keep], angle[keep]), wheels, stamps)

    dphi, covered, use = increments(np.ones(t.size, dtype=bool))
    assert use == slice(1, 100) and covered[use].all() and not covered[0]
    np.testing.assert_allclose(dphi[use], 2.0 * 0.04, rtol=1e-9)  # 2 rad/s over 40 ms
    # encoders stopping 30 ms before the last frame: the last step is left out too
    _, covered, use = increments(t < stamps[-1] - 30_000_000)
    assert use == slice(1, 99) and covered[use].all()
    # encoders starting 0.5 s late, or a 0.5 s hole: those steps stay, to be reported
    _, covered, use = increments(t > 500_000_000)
    assert use == slice(0, 100) and not covered[:12].any() and covered[13:].all()
    _, covered, use = increments((t < 1_500_000_000) | (t > 2_000_000_000))
    assert use == slice(1, 100) and not covered[38:50].any() and covered[51:].all()
