"""Output folders of ``track``, ``smooth`` and ``slip``: files a person or a program can use.

Every folder is claimed at the start of its run and written atomically
(:func:`calibration.atomic.claim_output`): it appears complete or not at all, an earlier
result is replaced only once the new one is whole, and only an earlier output of the same
command is replaced without ``--overwrite``. What each command writes is an
:class:`~calibration.atomic.OutputKind` here (:data:`RUN_KINDS`, :data:`DEMO`,
:data:`RIG_FILE`, :data:`DIFF_DRIVE_FILE`, :data:`EVALUATION_FILE`).

* ``trajectory_<method>.tum``: TUM trajectories (``t x y z qx qy qz qw``, evo reads them):
  ``track`` writes ``vis`` (visiodometry alone) only; ``smooth`` and ``slip`` write ``vis``,
  ``wheels`` (wheel odometry alone) and ``fused``, and ``trajectory_fused.csv``, the same
  with the 3x3 covariance per pose;
* ``ground_truth.tum`` when the recording has ground truth;
* ``steps.csv`` (every command): per step the shifts, their standard deviations and quality
  per camera, the robot motion and the rigidity check, and why a step was rejected;
* ``slip`` adds the slip report (:mod:`fusion.report`): ``slip.json``, ``slip_steps.csv``
  (the detector's per-step table), ``trajectory_slip.png``, ``slip_ratio.png`` and
  ``report.html``;
* ``metrics.json``: the metrics of each trajectory against ground truth (when there is
  some), with the paper's percentage heading error, computed from the values the folder's
  files hold (:func:`metrics_json`): what ``visiodometry evaluate trajectory_<method>.tum
  --gt ground_truth.tum`` prints, and for every ATE and RPE the evo command that gives it;
* ``summary.json``: counts (frame sets, invalid steps and why, bridged steps), warnings
  (streams that cover much less of the recording than the others), timings,
  problems, the recording's path and the toolkit version;
* ``config.yaml``: the resolved configuration of the command;
* ``.visiodometry-output.json``: the marker that makes the folder recognisable as this
  command's output (:data:`calibration.atomic.MARKER`).
"""

from __future__ import annotations

import io
import json
from collections.abc import Iterable, Mapping
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from calibration.atomic import Output, OutputKind, claim_output
from calibration.export import ROS_DIFF_DRIVE_HEADER
from calibration.plain import plain
from calibration.rig import RIG_FORMAT
from datasets.trajectory import (
    Trajectory,
    csv_text,
    parse_trajectory_csv,
    parse_tum,
    tum_text,
)
from visiodometry.pipeline import PipelineResult

#: The output folders of ``track``, ``smooth`` and ``slip``, by command.
RUN_KINDS = {
    verb: OutputKind(verb, f"a '{verb}' output folder", folder=True)
    for verb in ("track", "smooth", "slip")
}
#: The report folder of ``demo``.
DEMO = OutputKind("demo", "a 'demo' report folder", folder=True)
#: A rig YAML file (``calibrate``), recognised by its format line.
RIG_FILE = OutputKind("rig", "a rig YAML file", folder=False, signature=f"format: {RIG_FORMAT}")
#: The ``diff_drive_controller`` parameters of ``calibrate joint``, by their first line.
DIFF_DRIVE_FILE = OutputKind(
    "diff-drive",
    "a diff_drive_controller YAML file of 'calibrate joint'",
    folder=False,
    signature=ROS_DIFF_DRIVE_HEADER,
)
#: Format of the metrics JSON of ``evaluate -o``.
EVALUATION_FORMAT = "visiodometry-evaluation/1"
#: The metrics JSON of ``evaluate -o``, by its format field.
EVALUATION_FILE = OutputKind(
    "evaluation",
    "a metrics JSON file of 'evaluate'",
    folder=False,
    signature=f'"format": "{EVALUATION_FORMAT}"',
)


def json_text(data: Any) -> str:
    return json.dumps(plain(data, finite=True), indent=2) + "\n"


def steps_csv(result: PipelineResult) -> str:
    """Per-step visiodometry table (module docstring)."""
    s = result.steps
    names = [c.name for c in result.rig.cameras]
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


def trajectories(result: PipelineResult) -> dict[str, Trajectory]:
    """The run's trajectories by method, with covariances where known."""
    out = {}
    for name, poses in result.poses.items():
        out[name] = Trajectory(result.stamps_ns, poses, result.covariances.get(name))
    return out


def run_files(result: PipelineResult) -> dict[str, str]:
    """The text of every trajectory file of the run: ``trajectory_<method>.tum`` and, where
    covariances are known, ``trajectory_<method>.csv``; ``ground_truth.tum`` with truth."""
    files = {}
    for name, traj in trajectories(result).items():
        files[f"trajectory_{name}.tum"] = tum_text(traj)
        if traj.cov is not None:
            files[f"trajectory_{name}.csv"] = csv_text(traj)
    if result.truth is not None:
        files["ground_truth.tum"] = tum_text(Trajectory(result.stamps_ns, result.truth))
    return files


def metrics_json(result: PipelineResult, files: Mapping[str, str] | None = None) -> dict[str, Any]:
    """Metrics of every method against ground truth, in the units of their names.

    Computed from the values the run's files hold (``files``, by default
    :func:`run_files`), not from the run's full-precision poses: the TUM files round
    positions to 9 decimals, and an RPE pair whose path length falls on a metre can change
    with the last digit. So each method's entry is exactly what ``visiodometry evaluate
    trajectory_<method>.tum --gt ground_truth.tum -o JSON`` writes, with the NEES of
    ``trajectory_<method>.csv`` (its covariances), and evo's ``evo_ape``/``evo_rpe`` give
    the ATE and RPE on the same files (to 1e-6 relative) with the flags under ``evo``.
    """
    from fusion.metrics import EVO_EQUIVALENTS, trajectory_metrics

    files = run_files(result) if files is None else files
    out: dict[str, Any] = {
        "format": "visiodometry-metrics/2",
        "evo": {
            key: f"{tool} tum ground_truth.tum trajectory_<method>.tum {flags}".rstrip()
            for key, (tool, flags) in EVO_EQUIVALENTS.items()
        },
        "methods": {},
    }
    if "ground_truth.tum" not in files:
        return out
    gt = parse_tum(files["ground_truth.tum"], source="ground_truth.tum").poses
    for name in result.poses:
        tum = parse_tum(files[f"trajectory_{name}.tum"], source=f"trajectory_{name}.tum")
        m = trajectory_metrics(tum.poses, gt)
        csv_name = f"trajectory_{name}.csv"
        if csv_name in files:
            csv = parse_trajectory_csv(files[csv_name], source=csv_name)
            with_cov = trajectory_metrics(csv.poses, gt, covariances=csv.cov)
            m = replace(m, mean_nees=with_cov.mean_nees, nees_within_95=with_cov.nees_within_95)
        out["methods"][name] = m.to_dict()
    return out


def summary_json(
    result: PipelineResult, *, recording: str, command: str, extra: Mapping[str, Any] | None = None
) -> dict[str, Any]:
    from visiodometry._version import __version__

    s = result.steps
    out: dict[str, Any] = {
        "format": "visiodometry-summary/1",
        "version": __version__,
        "command": command,
        "recording": recording,
        "cameras": [c.name for c in result.rig.cameras],
        "steps": len(s),
        "duration_s": float((s.stamps_ns[-1] - s.stamps_ns[0]) * 1e-9),
        "valid_steps": int(np.count_nonzero(s.valid)),
        "counts": dict(result.counts),
        "warnings": list(result.warnings),
        "timings_s": dict(result.timings_s),
    }
    if result.fusion is not None:
        f = result.fusion
        out["fusion"] = {
            "slip_intervals": len(f.intervals),
            "downweighted_steps": f.downweighted_steps,
            "problems": {"counts": f.problems.counts, "examples": f.problems.examples},
            "config": f.config,
        }
    if extra:
        out.update(extra)
    return out


def write_run_folder(
    out_dir: str | Path | Output,
    result: PipelineResult,
    *,
    methods: Iterable[str],
    command: str,
    recording: str,
    config_yaml: str,
    extra_files: Mapping[str, str | bytes] | None = None,
    slip_report: Any = None,
    overwrite: bool = False,
) -> Path:
    """Write one command's output folder atomically (module docstring).

    ``out_dir`` is a path (claimed here as an output of ``command``, one of
    :data:`RUN_KINDS`, replacing what ``overwrite`` allows) or an output the caller
    claimed at the start of its run. Returns the path as given.
    """
    if isinstance(out_dir, Output):
        out = out_dir
    else:
        out = claim_output(out_dir, RUN_KINDS[command], overwrite=overwrite)
    with out:
        out.staging.mkdir()
        write_run_files(
            out.staging,
            result,
            methods=methods,
            command=command,
            recording=recording,
            config_yaml=config_yaml,
            extra_files=extra_files,
            slip_report=slip_report,
        )
    return Path(out.shown)


def write_run_files(
    folder: Path,
    result: PipelineResult,
    *,
    methods: Iterable[str],
    command: str,
    recording: str,
    config_yaml: str,
    extra_files: Mapping[str, str | bytes] | None = None,
    slip_report: Any = None,
) -> None:
    """Write a run's files (module docstring) into the existing folder ``folder``."""
    files = run_files(result)
    tmp = folder
    for name in methods:
        for fname in (f"trajectory_{name}.tum", f"trajectory_{name}.csv"):
            if fname in files:
                (tmp / fname).write_text(files[fname], encoding="utf-8")
    if result.truth is not None:
        (tmp / "ground_truth.tum").write_text(files["ground_truth.tum"], encoding="utf-8")
        metrics = metrics_json(result, files)
        (tmp / "metrics.json").write_text(json_text(metrics), encoding="utf-8")
    (tmp / "steps.csv").write_text(steps_csv(result), encoding="utf-8")
    (tmp / "summary.json").write_text(
        json_text(summary_json(result, recording=recording, command=command)),
        encoding="utf-8",
    )
    (tmp / "config.yaml").write_text(config_yaml, encoding="utf-8")
    for fname, data in (extra_files or {}).items():
        if isinstance(data, bytes):
            (tmp / fname).write_bytes(data)
        else:
            (tmp / fname).write_text(data, encoding="utf-8")
    if slip_report is not None:
        slip_report.write_into(tmp)
