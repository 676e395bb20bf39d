"""The simulator: presets, the robot's true motion, encoders, slip labels, dropped frames,
the stored truth, and short simulated recordings in every format."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import numpy.typing as npt
import pytest

from visiodometry.core import kinematics, se2
from visiodometry.core.errors import ConfigError
from visiodometry.core.rig import default_rig
from visiodometry.datasets import open_recording, survey_end_pose
from visiodometry.datasets.simulator.presets import PRESETS, SimConfig, duration_ns, preset
from visiodometry.datasets.simulator.robot import (
    DT_NS,
    Motion,
    RigErrors,
    SlipEvent,
    arc,
    plan_twists,
    still,
    straight,
    true_rig,
    turn,
)
from visiodometry.datasets.simulator.run import T0_NS, SimResult, prepare, simulate, survey_lengths

NOMINAL = default_rig()
TRUTH = true_rig(NOMINAL)
TICK = 2 * math.pi / NOMINAL.wheels.ticks_per_rev


def short_config(**kw: object) -> SimConfig:
    plan = (
        still(0.3),
        straight(0.25, 0.12),
        turn(math.pi / 3, 0.6),
        arc(0.2, -0.4, 0.1),
        still(0.3),
    )
    return SimConfig("short", plan, **kw)  # type: ignore[arg-type]


# --------------------------------------------------------------------------- presets


def test_paper_presets_follow_the_paper() -> None:
    run1, run2 = preset("paper-run1"), preset("paper-run2")
    assert (run1.n_frames, run2.n_frames) == (1745, 2945)
    assert duration_ns(run1) == 69_800_000_000 and duration_ns(run2) == 117_800_000_000
    for cfg, total_deg in ((run1, 351.3), (run2, -358.0)):
        tw = plan_twists(cfg.plan)
        dt = DT_NS * 1e-9
        assert np.degrees(tw[:, 2].sum() * dt) == pytest.approx(total_deg, abs=1e-6)
        assert np.abs(tw[:, 0]).sum() * dt == pytest.approx(4.0, abs=1e-9)  # four 1 m legs
        turns = [s for s in cfg.plan if s.kind == "turn"]
        assert len(turns) == 4 and all(abs(math.degrees(s.angle_rad)) > 87 for s in turns)
        assert tw.shape[0] * dt <= duration_ns(cfg) * 1e-9  # the plan fits, a still end follows
    # run 1 is counter-clockwise and about twice as fast as run 2 (paper §4.3)
    v1 = plan_twists(run1.plan)[:, 0].max()
    v2 = plan_twists(run2.plan)[:, 0].max()
    assert 1.5 < v1 / v2 < 2.2


def test_other_presets() -> None:
    slip = preset("slip")
    kinds = {(e.kind, e.wheel) for e in slip.slip}
    assert {"spin", "slide", "lateral"} == {k for k, _ in kinds}
    assert {"left", "right", "both"} == {w for _, w in kinds}
    assert all(e.end_s - e.start_s >= 0.2 for e in slip.slip)
    cal = plan_twists(preset("calibration").plan)
    spot = cal[:, 0] == 0
    assert (cal[spot, 2] > 0).any() and (cal[spot, 2] < 0).any()  # spot rotations both ways
    assert (cal[cal[:, 2] == 0, 0] > 0).any() and (cal[cal[:, 2] == 0, 0] < 0).any()
    r1, r2, r3 = (plan_twists(preset("random", seed=s).plan) for s in (1, 1, 2))
    np.testing.assert_array_equal(r1, r2)
    assert r1.shape != r3.shape or not np.array_equal(r1, r3)
    assert preset("random", duration_s=20.0).plan != preset("random").plan
    assert preset("tape").tape
    assert set(PRESETS) == {"paper-run1", "paper-run2", "slip", "calibration", "tape", "random"}
    with pytest.raises(ConfigError, match="unknown preset 'fast'"):
        preset("fast")
    with pytest.raises(ConfigError, match="drop_rate"):
        preset("random", drop_rate=0.9)


def test_true_rig_differs_from_nominal_by_the_configured_amounts() -> None:
    e = RigErrors()
    w, n = TRUTH.wheels, NOMINAL.wheels
    assert w.radius_left_m / n.radius_left_m - 1 == pytest.approx(e.radius_left_rel)
    assert w.radius_right_m / n.radius_right_m - 1 == pytest.approx(e.radius_right_rel)
    assert w.wheelbase_m / n.wheelbase_m - 1 == pytest.approx(e.wheelbase_rel)
    for i in range(2):
        pt, pn = TRUTH.cameras[i].parameters(), NOMINAL.cameras[i].parameters()
        assert float(pt["scale_m_per_px"]) / float(pn["scale_m_per_px"]) - 1 == pytest.approx(
            e.scale_rel[i]
        )
        assert float(pt["aspect"]) == pytest.approx(float(pn["aspect"]))
        assert pt["mirrored"]
    np.testing.assert_allclose(
        TRUTH.cameras[1].origin_m - NOMINAL.cameras[1].origin_m, e.origin_offset_m[1]
    )
    np.testing.assert_allclose(TRUTH.T_robot_vis - NOMINAL.T_robot_vis, e.T_robot_vis_offset)
    assert true_rig(NOMINAL, RigErrors(0, 0, 0, (), (), (), (0, 0, 0))).wheels == NOMINAL.wheels


# --------------------------------------------------------------------------- motion, encoders


def test_motion_is_the_exact_integral_of_its_twists() -> None:
    tw = plan_twists([straight(0.5, 0.2), arc(0.4, 0.3, 0.1), turn(-1.0, 0.5)])
    m = Motion.from_twists(0, tw, (1.0, 2.0, 0.3))
    # between grid points the pose follows the constant twist exactly
    t = np.array([1234567, 2_500_000_000, m.end_ns - 300_000])
    k = t // DT_NS
    expect = se2.compose(m.poses[k], se2.expmap(tw[k] * ((t - k * DT_NS) * 1e-9)[:, None]))
    np.testing.assert_allclose(m.pose_at(t), expect, atol=1e-12)
    # an arc of 0.4 m on radius 0.3 turns by 0.4 / 0.3 rad
    assert float(np.sum(tw[:, 2]) * 1e-3) == pytest.approx(0.4 / 0.3 - 1.0, abs=1e-9)


@pytest.mark.parametrize("units", ["ticks", "rad"])
def test_encoders_integrate_back_to_the_true_trajectory(units: str) -> None:
    # The encoder readings, turned into motion with the TRUE wheel parameters, reproduce the
    # true trajectory up to tick quantisation (1 tick = 1.2 mm of travel); with the nominal
    # parameters they do not (the true rig differs by the configured errors).
    run = prepare(preset("calibration", wheel_units=units), TRUTH)
    from visiodometry.datasets.model import WheelSamples

    samples = WheelSamples(run.enc_t, run.wheel_left, run.wheel_right, units)  # type: ignore[arg-type]
    start = run.motion.pose_at(run.enc_t[0])
    for wheels, ok in ((TRUTH.wheels, True), (NOMINAL.wheels, False)):
        al, ar = samples.angles(wheels)
        odo = se2.accumulate(start, wheels.motion(np.diff(al), np.diff(ar)))
        gt = run.motion.pose_at(run.enc_t)
        err_xy = np.hypot(*(odo[:, :2] - gt[:, :2]).T).max()
        err_th = np.abs(se2.wrap_angle(odo[:, 2] - gt[:, 2])).max()
        # quantisation: at most one tick per wheel -> 2 * 1.2 mm / 0.33 m = 7.4 mrad
        bound = 2 * TICK * wheels.radius_left_m / wheels.wheelbase_m
        if ok:
            assert err_th < bound + 1e-6
            assert err_xy < 0.01
        else:  # a 1.2 % wheelbase error over half-turns: about 40 mrad, far beyond quantisation
            assert err_th > 4 * bound
    if units == "ticks":
        raw = np.stack([run.wheel_left, run.wheel_right]).astype(np.int64)
        assert raw.max() < 2**16 and raw.min() >= 0
        assert (np.abs(np.diff(raw, axis=1)) > 30000).any()  # a 16-bit counter wrapped
    # encoders have their own rate and phase, not the cameras'
    d = np.diff(run.enc_t)
    assert np.all(np.abs(d - 20_000_000) <= 1)
    assert (run.enc_t[0] - T0_NS) % 40_000_000 != 0


def test_slip_labels_match_the_injected_intervals_and_the_encoders() -> None:
    events = (
        SlipEvent(1.0, 2.0, "left", "spin", 0.2),
        SlipEvent(2.5, 3.0, "right", "slide", -0.3),
        SlipEvent(3.5, 4.5, "both", "lateral", 0.04),
    )
    cfg = SimConfig("s", (still(0.5), straight(0.8, 0.16), still(0.5)), slip=events)
    run = prepare(cfg, TRUTH)
    assert len(run.labels) == 3
    for ev, lb in zip(events, run.labels):
        assert lb.start_ns == T0_NS + int(ev.start_s * 1e9)
        assert lb.end_ns == T0_NS + int(ev.end_s * 1e9)
        assert (lb.wheel, lb.kind) == (ev.wheel, ev.kind)
        assert lb.slip_ratio == pytest.approx(ev.ratio, abs=1e-9)
    # measured from what is written: encoder ticks vs the ground-truth contact distance
    from visiodometry.datasets.model import WheelSamples

    samples = WheelSamples(run.enc_t, run.wheel_left, run.wheel_right, "ticks")
    al, ar = samples.angles(TRUTH.wheels)
    for lb in run.labels[:2]:
        i0, i1 = np.searchsorted(run.enc_t, [lb.start_ns, lb.end_ns])
        p0, p1 = run.motion.pose_at(run.enc_t[[i0, i1]])
        dl, dr, _ = kinematics.contact_distances(se2.between(p0, p1), TRUTH.wheels.wheelbase_m)
        if lb.wheel == "left":
            enc, gnd = (al[i1] - al[i0]) * TRUTH.wheels.radius_left_m, dl
        else:
            enc, gnd = (ar[i1] - ar[i0]) * TRUTH.wheels.radius_right_m, dr
        # one tick (1.2 mm) of quantisation on 0.16-0.32 m of travel
        assert float(kinematics.slip_ratio(enc, gnd)) == pytest.approx(lb.slip_ratio, abs=0.01)
    # the lateral skid moved the robot sideways by ratio x forward distance; no encoder saw it
    lb = run.labels[2]
    p0, p1 = run.motion.pose_at(np.array([lb.start_ns, lb.end_ns]))
    rel = se2.between(p0, p1)
    assert rel[1] == pytest.approx(0.04 * rel[0], rel=0.05)
    i0, i1 = np.searchsorted(run.enc_t, [lb.start_ns, lb.end_ns])
    assert (al[i1] - al[i0]) == pytest.approx(ar[i1] - ar[i0], abs=2 * TICK)


def test_survey_of_a_paper_run_gives_its_end_pose() -> None:
    cfg = preset("paper-run1")
    run = prepare(cfg, TRUTH)
    lengths = survey_lengths(cfg, run.motion, TRUTH, int(run.frame_t[0]), int(run.frame_t[-1]))
    start, end = run.motion.pose_at(run.frame_t[[0, -1]])
    truth = se2.between(start, end)
    res = survey_end_pose(lengths, prior_end_pose=truth + 0.01)
    # 0.5 mm tape noise: about a millimetre and a few tenths of a degree, as in the paper
    assert np.hypot(*(res.end_pose[:2] - truth[:2])) < 3e-3
    assert abs(float(se2.wrap_angle(res.end_pose[2] - truth[2]))) < math.radians(0.5)
    assert math.degrees(truth[2]) == pytest.approx(351.3 - 360.0, abs=1e-6)


# --------------------------------------------------------------------------- recordings


FORMATS = ("mcap", "sqlite3", "bag1", "folder")


def short_run(seed: int = 5, **kw: object) -> SimConfig:
    """189 frames per camera with dropped frames: long enough for the two cameras'
    rendering threads to run side by side many times (where shared state would collide)."""
    return short_config(drop_rate=0.03, seed=seed, **kw)


@pytest.fixture(scope="module")
def short_runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, tuple[Path, SimResult]]:
    """The short run in every format and again in mcap; its first second with another seed."""
    tmp = tmp_path_factory.mktemp("short")
    runs = {}
    for key, fmt, cfg in (
        *((f, f, short_run()) for f in FORMATS),
        ("again", "mcap", short_run()),
        ("seed 6", "mcap", short_run(6, n_frames=25)),
    ):
        out = tmp / (f"{key}.bag" if fmt == "bag1" else key.replace(" ", "_"))
        runs[key] = (out, simulate(out, cfg, format=fmt, quiet=True))
    return runs


def decoded_frames(path: Path) -> dict[tuple[str, int], npt.NDArray[np.generic]]:
    """Every camera's every frame of a recording, by camera name and stamp."""
    with open_recording(path) as rec:
        return {(cam, stamp): frame for cam in rec.camera_names for stamp, frame in rec.frames(cam)}


@pytest.mark.parametrize("fmt", FORMATS)
def test_short_simulation_in_every_format(
    short_runs: dict[str, tuple[Path, SimResult]], fmt: str
) -> None:
    out, res = short_runs[fmt]
    cfg = short_run()
    run = prepare(cfg, TRUTH)
    with open_recording(out) as rec:
        assert rec.rig is not None and rec.truth_rig is not None
        np.testing.assert_allclose(rec.truth_rig.wheels.wheelbase_m, TRUTH.wheels.wheelbase_m)
        np.testing.assert_allclose(rec.rig.wheels.wheelbase_m, NOMINAL.wheels.wheelbase_m)
        assert rec.metadata.extra["simulator"]["preset"] == "short"
        gt = rec.ground_truth
        assert gt is not None
        np.testing.assert_array_equal(gt.stamps_ns, run.frame_t)  # every frame stamp
        np.testing.assert_allclose(gt.poses, run.motion.pose_at(run.frame_t), atol=1e-9)
        sets = list(rec)
        dropped = res.extra["frames_dropped"]
        assert sum(dropped.values()) > 0
        n_frames = run.frame_t.size
        assert len(sets) <= n_frames - max(dropped.values())
        assert rec.warnings.counts.get("dropped frames", 0) == sum(dropped.values())
        for fs in sets:
            assert fs.frames[0].shape == (256, 256) and fs.frames[0].dtype == np.uint8
            assert fs.stamps_ns[0] == fs.stamps_ns[1]  # hardware-synchronised cameras
        assert sum(fs.skipped for fs in sets) == n_frames - len(sets)
        w = rec.wheels
        assert w is not None
        np.testing.assert_array_equal(w.stamps_ns, run.enc_t)
        np.testing.assert_array_equal(w.left, run.wheel_left)
    assert res.frames_per_camera == run.frame_t.size


def test_same_seed_gives_the_same_frames_in_every_run_and_format(
    short_runs: dict[str, tuple[Path, SimResult]],
) -> None:
    # Byte for byte: the frames are a function of the seed and the configuration alone, not
    # of the threads' timing (which the output format and the machine's load change).
    ref = decoded_frames(short_runs["mcap"][0])
    n_frames = short_runs["mcap"][1].frames_per_camera
    dropped = short_runs["mcap"][1].extra["frames_dropped"]
    assert len(ref) == 2 * n_frames - sum(dropped.values())
    for key in ("again", "sqlite3", "bag1", "folder"):
        frames = decoded_frames(short_runs[key][0])
        assert frames.keys() == ref.keys(), key
        differ = sorted(k for k in ref if not np.array_equal(frames[k], ref[k]))
        assert not differ, f"{key}: {len(differ)} of {len(ref)} frames differ, first {differ[:3]}"
    # another seed: another ground and other noise, every frame differs
    other = decoded_frames(short_runs["seed 6"][0])
    common = ref.keys() & other.keys()
    assert len(common) > 40
    assert all(not np.array_equal(other[k], ref[k]) for k in common)


def test_tape_preset_recording(tmp_path: Path) -> None:
    out = tmp_path / "tape"
    simulate(out, "tape", format="folder", quiet=True)
    with open_recording(out) as rec:
        marks = rec.tape_marks
        assert marks is not None and len(marks) > 100
        notes = rec.tape_notes
        sets = list(rec)
        assert len(sets) == max(int(p) for p in marks.placement) + 1
        for note in notes:
            fs = sets[note.placement]
            assert fs.stamp_ns == note.stamp_ns
            m = marks.select(placement=note.placement, camera=note.camera)
            assert np.any(np.isclose(m.reading_m, note.reading_m))
        assert (
            (out / "tape_marks.csv").read_text().startswith("placement,camera,u_px,v_px,reading_m")
        )
