"""Calibration benchmark: tape, mounting and joint calibration on data with known truth.

Run from the repository root: ``python tests/bench/bench_calibration.py [--seeds N]``.

For each seed a "true" robot is drawn around the paper's (``default_rig``): wheel radii and
wheelbase off nominal by up to 2 %, ``T_robot_vis`` off by up to 20 mm and 3 degrees, the
second camera's scale, yaw and origin off by up to 1 %, 1 degree and 5 mm. Then:

1. tape, end to end: the simulator's tape images of the true rig
   (``visiodometry.datasets.simulator.tape``: 6 placements across both views, 2 per camera at
   45 and -30 degrees to them), marks found by ``visiodometry.calibration.tape_detect`` from
   the noted readings, ``calibrate_tape`` with the pixel aspect; for comparison also
   hand-clicked-quality marks (``tests/calibration/synthetic_tape.py``, 0.15 px localisation
   noise, 2 misread graduations);
2. drive: the calibration drive of ``visiodometry.datasets.simulator.calibration_drive`` at
   25 fps (full spot rotations both ways, 1 m straight runs forward and back, four arcs):
   500-tick encoders (1.2 mm per tick), 0.03 px shift noise at 0.1 mm/px with cameras 0.48 m
   apart, V motions solved with the *tape-calibrated* cameras, 4 failed shifts and 2 slipping
   intervals; ``calibrate_mounting`` (paper §3.2) and ``calibrate_joint`` (started from
   nothing but the data);
3. end to end through the toolkit's own front end, once: the simulator's ``calibration``
   preset (78 s of spot half-turns, straight drives and arcs, rendered images, encoders on
   their own clock), the tape calibrated from its rendered tape images, the recording run
   through ``visiodometry.app.pipeline`` with the tape-calibrated cameras, wheel angles
   interpolated to the frame stamps, then ``calibrate_joint`` (shown in the table, not in
   the last line, which the issue defines on the generated data);
4. the real-data check: Censi et al.'s Khepera III ``l90`` tuples against the authors'
   result, within their 1-sigma (``absent`` where ``../shared/data`` is not there).

The last line reports the worst seed.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import math
import sys
import time
import warnings
from pathlib import Path
from types import ModuleType

import numpy as np

from visiodometry.calibration.joint import calibrate_joint
from visiodometry.calibration.mounting import calibrate_mounting
from visiodometry.calibration.tape import TapeCalibration, calibrate_tape
from visiodometry.calibration.tape_detect import detect_marks
from visiodometry.core import se2
from visiodometry.core.errors import CalibrationWarning
from visiodometry.core.rig import Rig, default_rig
from visiodometry.datasets.simulator.calibration_drive import calibration_drive, perturbed_rig
from visiodometry.datasets.simulator.tape import render_tape_views

TESTS = Path(__file__).resolve().parents[1]


def _helper(name: str) -> ModuleType:
    """A module of the test suite's own (``tests/<name>.py``, ``name`` may hold a folder),
    by path."""
    spec = importlib.util.spec_from_file_location(
        f"visiodometry_bench_{name.replace('/', '_')}", TESTS / f"{name}.py"
    )
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # (its dataclasses look their module up there)
    spec.loader.exec_module(module)
    return module


read_tuples = _helper("_censi").read_tuples
shared_data_dir = _helper("conftest").shared_data_dir
clicked_tape = _helper("calibration/synthetic_tape")

MARK_SIGMA_PX = 0.15

# detection accuracy over every rendered image of the run
DETECTION_ERRORS_PX: list[float] = []
DETECTION_WRONG: list[tuple[int, str, int]] = []
DETECTION_MISSED: list[int] = []


def scale_error(tape: TapeCalibration, truth: Rig) -> tuple[float, float]:
    """Worst relative scale error over the cameras, and the largest relative 1-sigma."""
    err = max(
        abs(float(c.parameters()["scale_m_per_px"]) / float(t.parameters()["scale_m_per_px"]) - 1)
        for c, t in zip(tape.cameras, truth.cameras)
    )
    sd = max(
        tape.uncertainty[f"cameras[{i}].scale_m_per_px"] / float(c.parameters()["scale_m_per_px"])
        for i, c in enumerate(tape.cameras)
    )
    return err, sd


def detected_tape(truth: Rig, nominal: Rig, seed: int) -> tuple[TapeCalibration, float, int]:
    """Render the tape images of ``truth``, find the marks, calibrate; with the time taken
    to detect and the number of marks."""
    views = render_tape_views(truth, seed=seed)
    n_p, n_c = views.images.shape[:2]
    t0 = time.perf_counter()
    marks, _ = detect_marks(
        [views.images[p, c] for p in range(n_p) for c in range(n_c)],
        [nominal.cameras[c] for _ in range(n_p) for c in range(n_c)],
        [views.centre_reading_m[p, c] for p in range(n_p) for c in range(n_c)],
        [p for p in range(n_p) for _ in range(n_c)],
    )
    t_detect = time.perf_counter() - t0
    # the detected marks against the simulator's true ones, matched by image and reading
    truth_at = {
        (int(p), str(c), round(float(r) * 1e4)): uv
        for p, c, r, uv in zip(
            views.marks.placement, views.marks.camera, views.marks.reading_m, views.marks.uv_px
        )
    }
    for p, c, r, uv in zip(marks.placement, marks.camera, marks.reading_m, marks.uv_px):
        key = (int(p), str(c), round(float(r) * 1e4))
        if key in truth_at:
            DETECTION_ERRORS_PX.append(float(np.hypot(*(uv - truth_at[key]))))
        else:
            DETECTION_WRONG.append(key)
    DETECTION_MISSED.append(len(views.marks) - len(marks))
    return calibrate_tape(marks, nominal.cameras, estimate_aspect=True), t_detect, len(marks)


def end_to_end(seed: int) -> None:
    """The simulator's calibration drive through the visiodometry pipeline (docstring, 3)."""
    import tempfile

    from visiodometry.app.pipeline import PipelineOptions, run_pipeline
    from visiodometry.datasets import open_recording
    from visiodometry.datasets.simulator.run import simulate

    with tempfile.TemporaryDirectory() as tmp, warnings.catch_warnings():
        warnings.simplefilter("ignore", CalibrationWarning)
        t0 = time.perf_counter()
        simulate(Path(tmp) / "cal", "calibration", format="folder", seed=seed, quiet=True)
        t_sim = time.perf_counter() - t0
        with open_recording(Path(tmp) / "cal") as rec:
            nominal, truth = rec.rig, rec.truth_rig
            tape, _, _ = detected_tape(truth, nominal, seed)
            rig = nominal.with_values(cameras=tape.cameras)
            t0 = time.perf_counter()
            steps = run_pipeline(
                rec, rig, options=PipelineOptions(fuse=False, progress=False)
            ).steps
            t_pipe = time.perf_counter() - t0
            left, right = rec.wheels.angles(nominal.wheels)
            t_w = rec.wheels.stamps_ns.astype(float)
            t_f = steps.stamps_ns.astype(float)
            dl = np.diff(np.interp(t_f, t_w, left))
            dr = np.diff(np.interp(t_f, t_w, right))
        vis = np.where(steps.valid[:, None], steps.vis_motion, np.nan)
        Ad = se2.adjoint(se2.inverse(rig.T_robot_vis))  # robot-frame covariance back to V
        cov = Ad @ steps.robot_cov @ Ad.T
        cov = np.where(steps.valid[:, None, None], cov, np.nan)
        tick = 2 * math.pi / nominal.wheels.ticks_per_rev
        _, scale_sd = scale_error(tape, truth)
        joint = calibrate_joint(
            dl,
            dr,
            vis,
            vis_covariance=cov,
            wheel_sigma_rad=tick / math.sqrt(12),
            scale_rel_sigma=scale_sd,
        )
    tv = np.array(
        [
            truth.wheels.radius_left_m,
            truth.wheels.radius_right_m,
            truth.wheels.wheelbase_m,
            *truth.T_robot_vis,
        ]
    )
    e = joint.values - tv
    print(
        f"\nend to end (simulated 'calibration' run, {len(steps)} steps, visiodometry pipeline,"
        f" tape from rendered images): r_L {100 * e[0] / tv[0]:+.4f} %, r_R "
        f"{100 * e[1] / tv[1]:+.4f} %, b {100 * e[2] / tv[2]:+.4f} %, extrinsic "
        f"{1e3 * np.hypot(e[3], e[4]):.3f} mm / {math.degrees(abs(e[5])):.4f} deg "
        f"(simulate {t_sim:.1f} s, pipeline {t_pipe:.1f} s)"
    )


def censi_check() -> tuple[str, str]:
    """``pass``/``fail``/``absent`` and a one-line comparison."""
    data = shared_data_dir()
    folder = data / "censi2013" if data is not None else None
    if folder is None or not (folder / "l90.tuple").is_file():
        return "absent", "censi l90: ../shared/data/censi2013 not found"
    dphi_l, dphi_r, sm = read_tuples(folder / "l90.tuple")
    ref = json.loads((folder / "l90_results.json").read_text(encoding="utf-8"))
    want = np.array(
        [ref["l_diam"] / 2, ref["r_diam"] / 2, ref["axle"], ref["l_x"], ref["l_y"], ref["l_theta"]]
    )
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", CalibrationWarning)
        res = calibrate_joint(dphi_l, dphi_r, sm)
    dt = time.perf_counter() - t0
    got = res.values
    sd = np.sqrt(np.diag(ref["covariance"]))
    z = (got - want) / sd
    rel = np.abs(got[:3] / want[:3] - 1)
    ok = (
        bool(np.all(rel < 0.03))
        and np.hypot(*(got[3:5] - want[3:5])) < 1.5e-3
        and abs(got[5] - want[5]) < math.radians(3.0)
    )
    print("\ncensi l90 (3295 tuples)   ours          authors       diff     diff/their-sigma")
    names = ["radius_left_m", "radius_right_m", "wheelbase_m", "x_m", "y_m", "yaw_rad"]
    for name, g, w, zz in zip(names, got, want, z):
        print(f"  {name:22s} {g:12.6f}  {w:12.6f}  {g - w:+.2e}  {zz:+.3f}")
    print(
        f"  outliers {int(np.count_nonzero(~res.inlier))}, solve {dt:.2f} s; our 1-sigma: "
        + ", ".join(f"{k.split('.')[-1]} {v:.2g}" for k, v in res.uncertainty.items())
    )
    return ("pass" if ok else "fail"), ""


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=5, help="number of true robots (default 5)")
    args = parser.parse_args()
    nominal = default_rig()
    rows = []
    print(
        "seed  marks  tape: detected  clicked  sigma_px | r_L%     r_R%     b%       ext_mm"
        "  ext_deg  | §3.2 ext_mm ext_deg | outl found  t_detect t_joint"
    )
    for seed in range(args.seeds):
        rng = np.random.default_rng(1000 + seed)
        truth = perturbed_rig(nominal, rng)
        lines = clicked_tape.tape_lines(truth.cameras, rng)
        clicked = clicked_tape.synthetic_tape(
            truth.cameras, lines, rng, mark_sigma_px=MARK_SIGMA_PX, n_misread=2
        )
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", CalibrationWarning)
            tape, t_detect, n_marks = detected_tape(truth, nominal, seed)
            scale_err, scale_sd = scale_error(tape, truth)
            clicked_err, _ = scale_error(calibrate_tape(clicked.marks, nominal.cameras), truth)
            drive = calibration_drive(truth, nominal=nominal, seed=seed, solve_cameras=tape.cameras)
            mount = calibrate_mounting(drive.dphi_left_rad, drive.dphi_right_rad, drive.vis_motion)
            t0 = time.perf_counter()
            joint = calibrate_joint(
                drive.dphi_left_rad,
                drive.dphi_right_rad,
                drive.vis_motion,
                vis_covariance=drive.vis_covariance,
                wheel_sigma_rad=drive.wheel_sigma_rad,
                nominal=nominal.wheels,
                scale_rel_sigma=scale_sd,
            )
            t_joint = time.perf_counter() - t0
        w, tw = joint.wheels, truth.wheels
        rl = abs(w.radius_left_m / tw.radius_left_m - 1) * 100
        rr = abs(w.radius_right_m / tw.radius_right_m - 1) * 100
        b = abs(w.wheelbase_m / tw.wheelbase_m - 1) * 100
        ext_mm = float(np.hypot(*(joint.T_robot_vis[:2] - truth.T_robot_vis[:2]))) * 1e3
        ext_deg = abs(math.degrees(joint.T_robot_vis[2] - truth.T_robot_vis[2]))
        m_mm = float(np.hypot(*(mount.T_robot_vis[:2] - truth.T_robot_vis[:2]))) * 1e3
        m_deg = abs(math.degrees(mount.T_robot_vis[2] - truth.T_robot_vis[2]))
        excluded = set(joint.screened.tolist())
        for a, e in joint.groups[~joint.inlier]:
            excluded |= set(range(int(a), int(e)))
        found = len(set(drive.outliers.tolist()) & excluded)
        rows.append((scale_err * 100, max(rl, rr), b, ext_mm, ext_deg))
        print(
            f"{seed:4d}  {n_marks:5d}  {scale_err * 100:14.4f}  {clicked_err * 100:7.4f}"
            f"  {tape.sigma_px:8.3f} |"
            f" {rl:7.4f}  {rr:7.4f}  {b:7.4f}  {ext_mm:6.3f}  {ext_deg:7.4f}  |"
            f" {m_mm:11.3f} {m_deg:7.4f} | {found}/{len(drive.outliers)}"
            f"        {t_detect:7.2f} {t_joint:7.3f}"
        )
    worst = np.max(np.array(rows), axis=0)
    err = np.array(DETECTION_ERRORS_PX)
    print(
        f"\ntape detection on the simulator's images: {len(err)} marks, "
        f"{np.sqrt(np.mean(err**2)):.3f} px RMS, {np.percentile(err, 99):.3f} px 99th "
        f"percentile, {err.max():.3f} px max; {len(DETECTION_WRONG)} wrong readings; "
        f"{sum(DETECTION_MISSED)} true marks not found (at the image border)"
    )
    end_to_end(args.seeds)
    censi, _ = censi_check()
    print(
        f"\nworst of {args.seeds}: tape scale (detected marks) {worst[0]:.4f} %, "
        f"radius {worst[1]:.4f} %, "
        f"wheelbase {worst[2]:.4f} %, extrinsic {worst[3]:.3f} mm / {worst[4]:.4f} deg"
    )
    print(
        f"calibration: radius_err_pct={worst[1]:.4f} wheelbase_err_pct={worst[2]:.4f} "
        f"extrinsic_err_mm={worst[3]:.4f} extrinsic_err_deg={worst[4]:.4f} "
        f"tape_scale_err_pct={worst[0]:.4f} censi_l90={censi}"
    )
    return 0


if __name__ == "__main__":
    import _report  # tests/bench/_report.py: the figures go to docs/pages/benchmarks.md

    sys.exit(_report.run(main, "calibration"))
