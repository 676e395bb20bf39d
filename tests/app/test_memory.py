"""Per-step results on disk (issue 12, section 5): a run's arrays are mapped from its
spool, and everything made from them a block at a time is what the whole arrays give.

The reference here is the computation before the spool, on the whole arrays in memory:
the trajectories integrated in one piece, the files formatted in one piece (the former
``steps_csv``, ``tum_text``/``csv_text`` of whole trajectories, ``metrics.json`` from the
whole files' text), byte for byte. Blocks of a third of the run, with one pose left for
the last, make every pass cross block boundaries (the memory growth itself is measured by
``tests/bench/bench_pipeline.py``: it needs long runs).
"""

from __future__ import annotations

import io
import itertools
import json
import math
import shutil
from collections.abc import Iterator
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import visiodometry.core.spool
from visiodometry.app.outputs import json_text, write_run_files
from visiodometry.app.pipeline import (
    METHODS,
    PipelineOptions,
    PipelineResult,
    Steps,
    _Path,
    run_pipeline,
)
from visiodometry.core import se2
from visiodometry.core.rig import Rig, perturbed
from visiodometry.core.spool import Strings, is_mapped
from visiodometry.datasets import open_recording
from visiodometry.datasets.simulator.presets import SimConfig
from visiodometry.datasets.simulator.robot import still, straight, turn
from visiodometry.datasets.simulator.run import simulate
from visiodometry.datasets.trajectory import (
    Trajectory,
    csv_text,
    parse_trajectory_csv,
    parse_tum,
    tum_text,
)
from visiodometry.fusion.metrics import EVO_EQUIVALENTS, trajectory_metrics
from visiodometry.vision.motion import solve_vis_motion_batch

# 0.12 m, a 60 degree spot turn, 0.12 m more: about 9 s, 230 frames per camera
PLAN = (still(0.3), straight(0.12, 0.08), turn(math.pi / 3, 0.3), straight(0.12, 0.08), still(0.3))
FROZEN_AT, FROZEN_FOR = 60, 40  # the right camera repeats a frame for 1.6 s


@dataclass
class Run:
    result: PipelineResult
    spool: Path
    out: Path
    truth: Any  # the recording's ground truth (PoseSeries)
    rig: Rig


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Run]:
    where = tmp_path_factory.mktemp("memory")
    rec_path = where / "rec"
    simulate(
        rec_path, SimConfig("memory", PLAN, ground="gravel", seed=7), format="folder", quiet=True
    )
    # a stalled driver repeats the right camera's image: invalid steps with their reasons,
    # one-camera steps, an input stretch
    lines = (rec_path / "cameras" / "right" / "frames.csv").read_text().splitlines()[1:]
    pngs = [rec_path / "cameras" / "right" / r.split(",")[1] for r in lines]
    data = pngs[FROZEN_AT].read_bytes()
    for png in pngs[FROZEN_AT + 1 : FROZEN_AT + 1 + FROZEN_FOR]:
        png.write_bytes(data)
    with open_recording(rec_path) as rec:
        true = rec.truth_rig
        sigma = {
            "cameras[0].scale_m_per_px": 2e-8,
            "cameras[1].yaw_rad": 5e-5,
            "T_robot_vis.x_m": 1e-4,
            "T_robot_vis.yaw_rad": 3e-4,
        }
        rig = true.with_values(uncertainty=sigma)
        n_sets = len(rec.frame_plan())
        with pytest.MonkeyPatch.context() as mp:
            mp.setattr(visiodometry.core.spool, "BLOCK_ROWS", (n_sets - 1) // 3)
            result = run_pipeline(
                rec, rig, options=PipelineOptions(progress=False), spool_dir=where / "spool"
            )
            out = where / "out"
            out.mkdir()
            write_run_files(
                out, result, methods=METHODS, command="smooth", recording="rec", config_yaml=""
            )
        truth = rec.ground_truth
    assert len(result.stamps_ns) == n_sets  # poses: three blocks and one pose
    yield Run(result, where / "spool", out, truth, rig)
    shutil.rmtree(where, ignore_errors=True)


def _arrays(res: PipelineResult) -> dict[str, np.ndarray]:
    assert res.fusion is not None and res.truth is not None
    out = {f"steps.{k}": v for k, v in vars(res.steps).items() if k != "reason"}
    out |= {f"poses.{k}": v for k, v in res.poses.items()}
    out |= {f"covariances.{k}": v for k, v in res.covariances.items()}
    f = res.fusion
    out |= {f"visiodometry.fusion.steps.{k}": v for k, v in f.steps.items()}
    out |= {
        "truth": res.truth,
        "fusion.trajectory.stamps_ns": f.trajectory.stamps_ns,
        "fusion.trajectory.poses": f.trajectory.poses,
        "fusion.wheel_motion": f.wheel_motion,
        "fusion.ext_motion": f.ext_motion,
    }
    return out


def test_the_per_step_arrays_are_mapped_from_the_spool(run: Run) -> None:
    res = run.result
    arrays = _arrays(res)
    assert len(arrays) > 40
    for name, arr in arrays.items():
        assert is_mapped(arr), name
        if isinstance(arr, np.memmap):
            assert Path(str(arr.filename)).parent.parent == run.spool, name
    assert isinstance(res.steps.reason, Strings)
    assert res.spool is not None and res.spool.folder.parent == run.spool
    # the reasons, spooled as text: those of the frozen steps (and of no other)
    counts = res.counts
    frozen = [r for r in res.steps.reason if r]
    assert counts["invalid: camera frozen"] == len(frozen) >= FROZEN_FOR
    assert all(r.startswith("camera frozen: right (") for r in frozen)
    assert counts["one-camera steps fused"] > 0
    assert counts["calibration parameters propagated"] == 4


def _in_memory(steps: Steps) -> Steps:
    fields = {k: np.array(v) for k, v in vars(steps).items() if k != "reason"}
    return Steps(**fields, reason=list(steps.reason))


# ------------------------------------------------------------------ the whole-array reference


def _old_integrate_vis(start: np.ndarray, steps: Steps) -> np.ndarray:
    motion = steps.robot_motion.copy()
    last = np.zeros(3)
    for k in range(len(motion)):
        if steps.valid[k]:
            last = motion[k]
        else:
            motion[k] = last
    return se2.accumulate(start, motion)


def _old_calibration_covariance(rig: Rig, steps: Steps, start: np.ndarray) -> np.ndarray:
    keys = [k for k in rig.uncertainty if k.startswith(("cameras[", "T_robot_vis."))]
    ok = steps.valid & np.all(np.isfinite(steps.robot_motion), axis=1)
    use = steps.shift_valid & ok[:, None]
    last_valid = np.maximum.accumulate(np.where(ok, np.arange(len(ok)), -1))

    def trajectory(r: Rig) -> np.ndarray:
        batch = solve_vis_motion_batch(
            r,
            steps.shift_px,
            steps.shift_cov_px2,
            valid=use,
            points_px=steps.shift_point_px,
            iterations=0,
        )
        motion = r.vis_to_robot_motion(batch.motion)
        motion = np.where(last_valid[:, None] >= 0, motion[np.maximum(last_valid, 0)], 0.0)
        return se2.accumulate(start, np.where(np.isfinite(motion), motion, 0.0))

    base = trajectory(rig)
    cov = np.zeros((len(base), 3, 3))
    for key in keys:
        d = trajectory(perturbed(rig, key, float(rig.uncertainty[key]))) - base
        d[:, 2] = se2.wrap_angle(d[:, 2])
        cov += d[:, :, None] * d[:, None, :]
    return cov


def _old_to_local(cov_world: np.ndarray, poses: np.ndarray) -> np.ndarray:
    c, s = np.cos(poses[:, 2]), np.sin(poses[:, 2])
    R = np.zeros((len(poses), 3, 3))
    R[:, 0, 0], R[:, 0, 1], R[:, 1, 0], R[:, 1, 1], R[:, 2, 2] = c, s, -s, c, 1.0
    return np.asarray(R @ cov_world @ np.transpose(R, (0, 2, 1)))


def _reference(run: Run) -> dict[str, Any]:
    res = run.result
    assert res.fusion is not None
    steps = _in_memory(res.steps)
    stamps = steps.stamps_ns
    t = np.clip(stamps, run.truth.stamps_ns[0], run.truth.stamps_ns[-1])
    truth = run.truth.at(t)
    start = truth[0]
    fused = np.array(res.fusion.trajectory.poses)
    poses = {
        "vis": _old_integrate_vis(start, steps),
        "wheels": se2.accumulate(start, np.nan_to_num(np.array(res.fusion.wheel_motion), nan=0.0)),
        "fused": se2.compose(np.broadcast_to(start, fused.shape), se2.between(fused[:1], fused)),
    }
    calib = _old_calibration_covariance(run.rig, steps, start)
    cov = np.array(res.fusion.trajectory.cov) + _old_to_local(calib, poses["fused"])
    return {"steps": steps, "truth": truth, "poses": poses, "cov": cov}


def _old_steps_csv(s: Steps, names: list[str]) -> str:
    cols = ["stamp_ns_start", "stamp_ns_end"]
    for n in names:
        cols += [f"{n}_du_px", f"{n}_dv_px", f"{n}_sigma_px", f"{n}_quality", f"{n}_valid"]
    cols += ["dx_m", "dy_m", "dtheta_rad", "sigma_theta_rad", "rigidity_um", "valid", "reason"]
    buf = io.StringIO()
    buf.write(",".join(cols) + "\n")
    sigma = np.sqrt(np.maximum(np.trace(s.shift_cov_px2, axis1=2, axis2=3) / 2.0, 0.0))
    sig_th = np.sqrt(np.abs(s.robot_cov[:, 2, 2]))
    rig_um = s.rigidity_residual_m * 1e6
    for k in range(len(s)):
        row = [str(int(s.stamps_ns[k])), str(int(s.stamps_ns[k + 1]))]
        for c in range(len(names)):
            ok = bool(s.shift_valid[k, c])
            row += [
                f"{s.shift_px[k, c, 0]:.5f}" if ok else "",
                f"{s.shift_px[k, c, 1]:.5f}" if ok else "",
                f"{sigma[k, c]:.5f}" if ok else "",
                f"{s.quality[k, c]:.2f}" if np.isfinite(s.quality[k, c]) else "",
                "1" if ok else "0",
            ]
        ok = bool(s.valid[k])
        m = s.robot_motion[k]
        row += [
            f"{m[0]:.9f}" if ok else "",
            f"{m[1]:.9f}" if ok else "",
            f"{m[2]:.10f}" if ok else "",
            f"{sig_th[k]:.3e}" if ok else "",
            f"{rig_um[k]:.3f}" if np.isfinite(rig_um[k]) else "",
            "1" if ok else "0",
            '"' + s.reason[k].replace('"', "'") + '"' if s.reason[k] else "",
        ]
        buf.write(",".join(row) + "\n")
    return buf.getvalue()


def _old_metrics(files: dict[str, str]) -> dict[str, Any]:
    out: dict[str, Any] = {
        "format": "visiodometry-metrics/2",
        "evo": {
            key: f"{tool} tum ground_truth.tum trajectory_<method>.tum {flags}".rstrip()
            for key, (tool, flags) in EVO_EQUIVALENTS.items()
        },
        "methods": {},
    }
    gt = parse_tum(files["ground_truth.tum"]).poses
    for name in METHODS:
        m = trajectory_metrics(parse_tum(files[f"trajectory_{name}.tum"]).poses, gt)
        if f"trajectory_{name}.csv" in files:
            csv = parse_trajectory_csv(files[f"trajectory_{name}.csv"])
            with_cov = trajectory_metrics(csv.poses, gt, covariances=csv.cov)
            m = replace(m, mean_nees=with_cov.mean_nees, nees_within_95=with_cov.nees_within_95)
        out["methods"][name] = m.to_dict()
    return out


# ------------------------------------------------------------------ the comparisons


def test_trajectories_made_a_block_at_a_time_are_the_whole_arrays_digit_for_digit(
    run: Run,
) -> None:
    ref = _reference(run)
    res = run.result
    assert res.truth is not None
    np.testing.assert_array_equal(res.truth, ref["truth"])
    assert list(res.poses) == list(METHODS)
    for name in METHODS:
        np.testing.assert_array_equal(res.poses[name], ref["poses"][name], err_msg=name)
    np.testing.assert_array_equal(res.covariances["fused"], ref["cov"])
    # the metrics from the maps are those of the whole arrays
    for name, m in res.metrics().items():
        cov = ref["cov"] if name == "fused" else None
        whole = trajectory_metrics(ref["poses"][name], ref["truth"], covariances=cov)
        assert repr(m.to_dict()) == repr(whole.to_dict()), name


def test_the_run_folder_written_a_block_at_a_time_is_the_whole_arrays_byte_for_byte(
    run: Run,
) -> None:
    ref = _reference(run)
    res = run.result
    stamps = ref["steps"].stamps_ns
    files = {}
    for name in METHODS:
        cov = ref["cov"] if name == "fused" else None
        traj = Trajectory(stamps, ref["poses"][name], cov)
        files[f"trajectory_{name}.tum"] = tum_text(traj)
        if cov is not None:
            files[f"trajectory_{name}.csv"] = csv_text(traj)
    files["ground_truth.tum"] = tum_text(Trajectory(stamps, ref["truth"]))
    files["steps.csv"] = _old_steps_csv(ref["steps"], [c.name for c in res.rig.cameras])
    files["metrics.json"] = json_text(_old_metrics(files))
    written = {p.name for p in run.out.iterdir()}
    assert set(files) <= written
    for name, text in files.items():
        assert (run.out / name).read_bytes() == text.encode("utf-8"), name
    summary = json.loads((run.out / "summary.json").read_text())
    assert summary["steps"] == len(ref["steps"])
    assert summary["valid_steps"] == int(np.count_nonzero(ref["steps"].valid))
    assert summary["duration_s"] == float((stamps[-1] - stamps[0]) * 1e-9)


def test_block_wise_integration_is_se2_accumulate_digit_for_digit() -> None:
    # the running sums carried across blocks: the poses do not depend on where blocks end
    rng = np.random.default_rng(5)
    steps = rng.normal(scale=(0.01, 0.002, 0.02), size=(1000, 3))
    start = np.array([1.0, -2.0, 3.1])
    whole = se2.accumulate(start, steps)
    for sizes in ([1000], [1, 999], [333, 0, 1, 666], [7] * 142 + [6]):
        path = _Path(start)
        bounds = np.cumsum([0, *sizes]).tolist()
        parts = [path.add(steps[a:b]) for a, b in itertools.pairwise(bounds)]
        np.testing.assert_array_equal(np.concatenate(parts), whole)
