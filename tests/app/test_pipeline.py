"""The pipeline end to end on short simulated recordings with exact ground truth."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from visiodometry.app.pipeline import PipelineOptions, run_pipeline
from visiodometry.core.errors import InputError
from visiodometry.datasets import open_recording
from visiodometry.datasets.simulator.presets import SimConfig
from visiodometry.datasets.simulator.robot import SlipEvent, still, straight, turn
from visiodometry.datasets.simulator.run import simulate

# A 0.3 m drive, a 90 degree spot turn and 0.2 m more: about 9 s, 230 frames per camera.
PLAN = (still(0.2), straight(0.3, 0.08), turn(math.pi / 2, 0.3), straight(0.2, 0.08), still(0.2))
QUIET = PipelineOptions(progress=False)


@pytest.fixture(scope="module")
def clean_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("sim") / "clean"
    simulate(out, SimConfig("clean", PLAN, ground="gravel", seed=3), format="mcap", quiet=True)
    return out


@pytest.fixture(scope="module")
def slip_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("sim") / "slip"
    # the left wheel spins 20 % for a second of the first straight
    event = SlipEvent(1.0, 2.0, "left", "spin", 0.20)
    cfg = SimConfig("slip", PLAN, ground="gravel", seed=4, slip=(event,))
    simulate(out, cfg, format="mcap", quiet=True)
    return out


def test_visiodometry_recovers_the_true_path(clean_run: Path) -> None:
    with open_recording(clean_run) as rec:
        res = run_pipeline(rec, rec.truth_rig, options=QUIET)
    assert res.counts["frame sets"] == len(res.steps) + 1
    assert res.steps.valid.all()
    m = res.metrics()["vis"]
    # Shift noise ~0.02 px (2 um) per step and camera over ~230 steps, plus a shift-size
    # bias below 0.1 % of the motion: well under 1 mm and 0.1 degree over 0.5 m and 90 deg.
    assert m.end_translation_m < 1e-3
    assert abs(math.degrees(m.end_heading_rad)) < 0.1
    assert m.heading_error_pct < 0.12


def test_fused_is_as_good_as_visiodometry_and_covariances_cover_it(clean_run: Path) -> None:
    with open_recording(clean_run) as rec:
        res = run_pipeline(rec, rec.truth_rig, options=QUIET)
    metrics = res.metrics()
    assert metrics["fused"].end_translation_m < 1e-3
    assert metrics["fused"].heading_error_pct < 0.12
    assert res.fusion is not None and not res.fusion.intervals
    cov = res.covariances["fused"]
    assert cov.shape == (len(res.stamps_ns), 3, 3)
    assert np.all(np.linalg.eigvalsh(cov[1:]) > 0)


def test_slip_is_detected_and_does_not_spoil_the_fused_path(slip_run: Path) -> None:
    with open_recording(slip_run) as rec:
        res = run_pipeline(rec, rec.truth_rig, options=QUIET)
        t0 = rec.summary().start_ns
    assert res.fusion is not None
    found = [i for i in res.fusion.intervals if "left" in i.wheels and i.kind == "spin"]
    assert len(found) == 1, [i.to_dict() for i in res.fusion.intervals]
    start_s = (found[0].start_ns - t0) * 1e-9
    end_s = (found[0].end_ns - t0) * 1e-9
    assert abs(start_s - 1.0) < 0.2 and abs(end_s - 2.0) < 0.2
    m = res.metrics()
    # 20 % of 8 cm/s for 1 s is 16 mm of false travel on one wheel: the wheel-only path is
    # off by centimetres (heading error ~16 mm / 0.33 m ~ 2.8 deg), the fused one is not.
    assert m["wheels"].end_translation_m > 0.01
    assert m["fused"].end_translation_m < 1e-3


def test_camera_order_of_the_rig_is_respected(clean_run: Path) -> None:
    with open_recording(clean_run) as rec:
        rig = rec.truth_rig
        swapped = rig.with_values(cameras=tuple(reversed(rig.cameras)))
        a = run_pipeline(rec, rig, options=PipelineOptions(progress=False, fuse=False))
        b = run_pipeline(rec, swapped, options=PipelineOptions(progress=False, fuse=False))
    np.testing.assert_allclose(a.poses["vis"], b.poses["vis"], atol=1e-9)


def test_rig_camera_missing_from_recording_is_named(clean_run: Path) -> None:
    with open_recording(clean_run) as rec:
        rig = rec.truth_rig
        cams = (
            rig.cameras[0],
            rig.cameras[1].__class__(
                "front", 256, 256, rig.cameras[1].pixel_to_ground, rig.cameras[1].origin_m
            ),
        )
        with pytest.raises(InputError, match=r"no camera stream for rig camera\(s\) \['front'\]"):
            run_pipeline(rec, rig.with_values(cameras=cams), options=QUIET)


def test_trackers_fork_from_a_process_whose_opencv_threads_are_running(clean_run: Path) -> None:
    # The camera trackers are forked processes; the parent has usually just used OpenCV's
    # thread pool (simulating, calibrating). The run must finish (a child that touches the
    # pool's state would wait for threads it does not have) and give the same result.
    import os
    import subprocess
    import sys

    code = f"""
import cv2, numpy as np
cv2.setNumThreads(2)
for _ in range(20):
    cv2.GaussianBlur(np.ones((2000, 2000), np.float32), (31, 31), 5)
from visiodometry.datasets import open_recording
from visiodometry.app.pipeline import PipelineOptions, run_pipeline
with open_recording({str(clean_run)!r}) as rec:
    res = run_pipeline(rec, rec.truth_rig, options=PipelineOptions(threads=2, progress=False))
print(len(res.steps), int(res.steps.valid.sum()))
"""
    root = Path(__file__).resolve().parents[1]
    out = subprocess.run(
        [sys.executable, "-c", code],
        cwd=root,
        env={**os.environ, "PYTHONPATH": str(root)},
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 0, out.stderr
    n, valid = map(int, out.stdout.split())
    with open_recording(clean_run) as rec:
        alone = run_pipeline(rec, rec.truth_rig, options=PipelineOptions(threads=1, progress=False))
    assert (n, valid) == (len(alone.steps), int(alone.steps.valid.sum()))


def test_calibration_uncertainty_makes_the_fused_covariances_honest(clean_run: Path) -> None:
    # Both camera scales wrong by 0.05 % in opposite directions (a heading error of about
    # 0.07 % of the angle turned, 0.15 mm at the end), with that as the rig's stated
    # 1-sigma. The per-step covariances cannot know of an error that is the same at every
    # step: without the propagation the fused NEES is in the thousands (3 is honest); with
    # it the errors lie inside the covariances.
    from visiodometry.core.rig import perturbed

    with open_recording(clean_run) as rec:
        true = rec.truth_rig
        sigma = {}
        bad = true
        for i, sign in ((0, 1.0), (1, -1.0)):
            key = f"cameras[{i}].scale_m_per_px"
            sigma[key] = 5e-4 * float(true.cameras[i].parameters()["scale_m_per_px"])
            bad = perturbed(bad, key, sign * sigma[key])
        bad = bad.with_values(uncertainty=sigma)
        nees = {}
        for flag in (False, True):
            opts = PipelineOptions(progress=False, calibration_uncertainty=flag)
            res = run_pipeline(rec, bad, options=opts)
            m = res.metrics()["fused"]
            nees[flag] = m.mean_nees
            assert m.end_translation_m > 1e-4  # the calibration error shows
        assert res.counts["calibration parameters propagated"] == 2
    assert nees[False] > 100.0, nees
    assert nees[True] < 6.0, nees


def test_no_calibration_propagation_with_absolute_factors(clean_run: Path) -> None:
    # An absolute factor (here a no-op stand-in for a survey) pins the drift a calibration
    # error causes; the propagation, which cannot know that, is left out then.
    with open_recording(clean_run) as rec:
        rig = rec.truth_rig.with_values(uncertainty={"cameras[0].scale_m_per_px": 1e-8})
        full = PipelineOptions(progress=False, mode="full")
        free = run_pipeline(rec, rig, options=full)
        pinned = run_pipeline(rec, rig, options=full, absolute=lambda fuser: None)
    assert free.counts["calibration parameters propagated"] == 1
    assert "calibration parameters propagated" not in pinned.counts
    extra = free.covariances["fused"][-1] - pinned.covariances["fused"][-1]
    assert np.all(np.linalg.eigvalsh(extra) > -1e-15) and extra[0, 0] + extra[1, 1] > 0


def _running_children() -> list[int]:
    """This process's running children (not zombies), from Linux /proc."""
    kids = []
    for f in Path("/proc/self/task").glob("*/children"):
        for pid in f.read_text().split():
            try:
                stat = Path(f"/proc/{pid}/stat").read_text()
            except OSError:
                continue
            if stat[stat.rindex(")") + 2] not in "ZX":
                kids.append(int(pid))
    return kids


@pytest.mark.skipif(not Path("/proc/self/task").is_dir(), reason="needs Linux /proc")
def test_a_killed_tracker_is_an_error_naming_its_camera(clean_run: Path) -> None:
    # issue 12 section 3: a tracker killed mid-run (out of memory, by hand) ended the run in
    # "RuntimeError: shift tracking of camera 'left' stopped", with a traceback
    import os
    import signal
    import threading
    import time

    from visiodometry.core.errors import WorkerError

    before = set(_running_children())
    killed: list[int] = []

    def kill_a_tracker() -> None:
        end = time.monotonic() + 60
        while time.monotonic() < end:
            trackers = sorted(set(_running_children()) - before)
            if len(trackers) == 2:
                os.kill(trackers[0], signal.SIGKILL)
                killed.append(trackers[0])
                return
            time.sleep(0.005)

    killer = threading.Thread(target=kill_a_tracker, daemon=True)
    killer.start()
    with open_recording(clean_run) as rec, pytest.raises(WorkerError) as info:
        run_pipeline(rec, rec.truth_rig, options=PipelineOptions(threads=2, progress=False))
    killer.join()
    message = str(info.value)
    assert killed and f"its process (pid {killed[0]}) was killed by SIGKILL" in message
    assert "\n" not in message
    assert message.startswith("shift tracking of camera 'left'") or message.startswith(
        "shift tracking of camera 'right'"
    )
    # the other tracker was ended with the run
    assert not set(_running_children()) - before
