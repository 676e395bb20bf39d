"""Output folders of ``track``, ``smooth`` and ``slip``: files a person or a program can use.

Every folder is claimed at the start of its run and written atomically
(:func:`visiodometry.core.atomic.claim_output`): it appears complete or not at all, an earlier
result is replaced only once the new one is whole, and only an earlier output of the same
command is replaced without ``--overwrite``. What each command writes is an
:class:`~visiodometry.core.atomic.OutputKind` here (:data:`RUN_KINDS`, :data:`DEMO`,
:data:`RIG_FILE`, :data:`DIFF_DRIVE_FILE`, :data:`EVALUATION_FILE`).

* ``trajectory_<method>.tum``: TUM trajectories (``t x y z qx qy qz qw``, evo reads them):
  ``track`` writes ``vis`` (visiodometry alone) only; ``smooth`` and ``slip`` write ``vis``,
  ``wheels`` (wheel odometry alone) and ``fused``, and ``trajectory_fused.csv``, the same
  with the 3x3 covariance per pose;
* ``ground_truth.tum`` when the recording has ground truth;
* ``steps.csv`` (every command): per step the shifts, their standard deviations and quality
  per camera, the robot motion and the rigidity check, and why a step was rejected;
* ``slip`` adds the slip report (:mod:`visiodometry.app.slip_report`): ``slip.json``,
  ``slip_steps.csv``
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
  command's output (:data:`visiodometry.core.atomic.MARKER`).
"""

from __future__ import annotations

import io
import json
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import replace
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from visiodometry.app.pipeline import PipelineResult, streamed_metrics, streamed_nees
from visiodometry.calibration.export import ROS_DIFF_DRIVE_HEADER
from visiodometry.core.atomic import Output, OutputKind, claim_output
from visiodometry.core.plain import plain
from visiodometry.core.rig import RIG_FORMAT
from visiodometry.core.spool import Spool, count_nonzero, read_rows, read_strings, row_blocks
from visiodometry.datasets.errors import DataError
from visiodometry.datasets.trajectory import (
    Trajectory,
    csv_text,
    parse_trajectory_csv,
    parse_tum,
    tum_text,
)

Array = npt.NDArray[np.float64]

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
    return "".join(steps_csv_blocks(result))


def steps_csv_blocks(result: PipelineResult) -> Iterator[str]:
    """:func:`steps_csv` a block of steps at a time, read from the run's spool."""
    s = result.steps
    names = [c.name for c in result.rig.cameras]
    cols = ["stamp_ns_start", "stamp_ns_end"]
    for n in names:
        cols += [f"{n}_du_px", f"{n}_dv_px", f"{n}_sigma_px", f"{n}_quality", f"{n}_valid"]
    cols += ["dx_m", "dy_m", "dtheta_rad", "sigma_theta_rad", "rigidity_um", "valid", "reason"]
    yield ",".join(cols) + "\n"
    for a, b in row_blocks(len(s)):
        stamps = read_rows(s.stamps_ns, a, b + 1)
        shift, shift_valid = read_rows(s.shift_px, a, b), read_rows(s.shift_valid, a, b)
        quality, valid = read_rows(s.quality, a, b), read_rows(s.valid, a, b)
        motion, reasons = read_rows(s.robot_motion, a, b), read_strings(s.reason, a, b)
        trace = np.trace(read_rows(s.shift_cov_px2, a, b), axis1=2, axis2=3)
        sigma = np.sqrt(np.maximum(trace / 2.0, 0.0))
        sig_th = np.sqrt(np.abs(read_rows(s.robot_cov, a, b)[:, 2, 2]))
        rig_um = read_rows(s.rigidity_residual_m, a, b) * 1e6
        buf = io.StringIO()
        for k in range(b - a):
            row = [str(int(stamps[k])), str(int(stamps[k + 1]))]
            for c in range(len(names)):
                ok = bool(shift_valid[k, c])
                row += [
                    f"{shift[k, c, 0]:.5f}" if ok else "",
                    f"{shift[k, c, 1]:.5f}" if ok else "",
                    f"{sigma[k, c]:.5f}" if ok else "",
                    f"{quality[k, c]:.2f}" if np.isfinite(quality[k, c]) else "",
                    "1" if ok else "0",
                ]
            ok = bool(valid[k])
            m = motion[k]
            row += [
                f"{m[0]:.9f}" if ok else "",
                f"{m[1]:.9f}" if ok else "",
                f"{m[2]:.10f}" if ok else "",
                f"{sig_th[k]:.3e}" if ok else "",
                f"{rig_um[k]:.3f}" if np.isfinite(rig_um[k]) else "",
                "1" if ok else "0",
                '"' + reasons[k].replace('"', "'") + '"' if reasons[k] else "",
            ]
            buf.write(",".join(row) + "\n")
        yield buf.getvalue()


def trajectories(result: PipelineResult) -> dict[str, Trajectory]:
    """The run's trajectories by method, with covariances where known."""
    out = {}
    for name, poses in result.poses.items():
        out[name] = Trajectory(result.stamps_ns, poses, result.covariances.get(name))
    return out


def _text_blocks(
    form: Callable[[Trajectory], str],
    stamps: npt.NDArray[np.int64],
    poses: Array,
    cov: Array | None,
) -> Iterator[str]:
    """The text ``form`` gives a trajectory (a header line, then one line per pose), made a
    block of poses at a time from arrays read from the spool."""
    n = len(stamps)
    for a, b in row_blocks(n) if n else [(0, 0)]:
        part = Trajectory(
            read_rows(stamps, a, b),
            read_rows(poses, a, b),
            None if cov is None else read_rows(cov, a, b),
        )
        text = form(part)
        yield text if a == 0 else text.split("\n", 1)[1]


def run_file_blocks(result: PipelineResult) -> dict[str, Callable[[], Iterator[str]]]:
    """The trajectory files of the run (as :func:`run_files` names them), each as a
    function that makes its text a block of poses at a time."""
    files: dict[str, Callable[[], Iterator[str]]] = {}
    stamps = result.stamps_ns
    for name, poses in result.poses.items():
        cov = result.covariances.get(name)
        files[f"trajectory_{name}.tum"] = partial(_text_blocks, tum_text, stamps, poses, None)
        if cov is not None:
            files[f"trajectory_{name}.csv"] = partial(_text_blocks, csv_text, stamps, poses, cov)
    if result.truth is not None:
        files["ground_truth.tum"] = partial(_text_blocks, tum_text, stamps, result.truth, None)
    return files


def run_files(result: PipelineResult) -> dict[str, str]:
    """The text of every trajectory file of the run: ``trajectory_<method>.tum`` and, where
    covariances are known, ``trajectory_<method>.csv``; ``ground_truth.tum`` with truth."""
    return {name: "".join(blocks()) for name, blocks in run_file_blocks(result).items()}


class _FileValues:
    """The values the run's trajectory files hold, parsed back from their text a block at
    a time (as ``visiodometry evaluate`` reads the files) into a table of a spool."""

    def __init__(self, spool: Spool) -> None:
        self.spool = spool  # (a temporary one lives as long as this)
        self.cols = spool.columns("file_values")

    def parse(self, name: str, blocks: Iterable[str]) -> Iterator[str]:
        """Pass the blocks of file ``name`` on, keeping the values they hold."""
        header = ""
        for text in blocks:
            if name.endswith(".csv"):
                if header:
                    rows = text
                else:
                    header, _, rows = text.partition("\n")
                    header += "\n"
                if rows:
                    t = parse_trajectory_csv(header + rows, source=name)
                    if t.cov is None:
                        raise DataError(f"{name}: no covariances")
                    self.cols.add(**{f"{name}.poses": t.poses, f"{name}.cov": t.cov})
            elif any(line and not line.startswith("#") for line in text.splitlines()):
                self.cols.add(**{f"{name}.poses": parse_tum(text, source=name).poses})
            yield text

    def has(self, name: str) -> bool:
        return self.cols.rows(f"{name}.poses") > 0

    def poses(self, name: str) -> Array:
        return self.cols.get(f"{name}.poses", (3,))

    def cov(self, name: str) -> Array:
        return self.cols.get(f"{name}.cov", (3, 3))


def _line_blocks(text: str) -> Iterator[str]:
    """``text`` in blocks of whole lines (the header with the first)."""
    lines = text.splitlines(keepends=True)
    for a, b in row_blocks(len(lines)):
        yield "".join(lines[a:b])


def metrics_json(result: PipelineResult, files: Mapping[str, str] | None = None) -> dict[str, Any]:
    """Metrics of every method against ground truth, in the units of their names.

    Computed from the values the run's files hold (``files``, by default made as
    :func:`run_files` makes them, a block at a time), not from the run's full-precision
    poses: the TUM files round positions to 9 decimals, and an RPE pair whose path length
    falls on a metre can change with the last digit. So each method's entry is exactly what
    ``visiodometry evaluate trajectory_<method>.tum --gt ground_truth.tum -o JSON`` writes,
    with the NEES of ``trajectory_<method>.csv`` (its covariances), and evo's
    ``evo_ape``/``evo_rpe`` give the ATE and RPE on the same files (to 1e-6 relative) with
    the flags under ``evo``.
    """
    blocks: Mapping[str, Callable[[], Iterable[str]]]
    if files is None:
        blocks = run_file_blocks(result)
    else:
        blocks = {name: partial(_line_blocks, text) for name, text in files.items()}
    values = _FileValues(result.spool or Spool())
    for name, make in blocks.items():
        for _ in values.parse(name, make()):
            pass
    return _metrics_of(result, values)


def _metrics_of(result: PipelineResult, values: _FileValues) -> dict[str, Any]:
    """The content of ``metrics.json`` from the values of the run's files (one trajectory
    in memory at a time, the NEES a block at a time: :func:`streamed_metrics`)."""
    from visiodometry.fusion.metrics import EVO_EQUIVALENTS

    out: dict[str, Any] = {
        "format": "visiodometry-metrics/2",
        "evo": {
            key: f"{tool} tum ground_truth.tum trajectory_<method>.tum {flags}".rstrip()
            for key, (tool, flags) in EVO_EQUIVALENTS.items()
        },
        "methods": {},
    }
    if not values.has("ground_truth.tum"):
        return out
    gt = read_rows(values.poses("ground_truth.tum"))
    for name in result.poses:
        m = streamed_metrics(values.poses(f"trajectory_{name}.tum"), gt)
        csv_name = f"trajectory_{name}.csv"
        if values.has(csv_name):
            mean_nees, within = streamed_nees(values.poses(csv_name), gt, values.cov(csv_name))
            m = replace(m, mean_nees=mean_nees, nees_within_95=within)
        out["methods"][name] = m.to_dict()
    return out


def summary_json(
    result: PipelineResult, *, recording: str, command: str, extra: Mapping[str, Any] | None = None
) -> dict[str, Any]:
    from visiodometry._version import __version__

    s = result.steps
    n = len(s.stamps_ns)
    first, last = read_rows(s.stamps_ns, 0, 1)[0], read_rows(s.stamps_ns, n - 1, n)[0]
    out: dict[str, Any] = {
        "format": "visiodometry-summary/1",
        "version": __version__,
        "command": command,
        "recording": recording,
        "cameras": [c.name for c in result.rig.cameras],
        "steps": len(s),
        "duration_s": float((last - first) * 1e-9),
        "valid_steps": count_nonzero(s.valid),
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
    """Write a run's files (module docstring) into the existing folder ``folder``.

    Each file is written a block of steps at a time from the run's spool, and the
    trajectory files are parsed back as they are written, for ``metrics.json``: memory
    holds a block, and for the metrics one trajectory, however long the run.
    """
    tmp = folder
    wanted = {f"trajectory_{name}.{ext}" for name in methods for ext in ("tum", "csv")} | {
        "ground_truth.tum"
    }
    values = _FileValues(result.spool or Spool()) if result.truth is not None else None
    for fname, make in run_file_blocks(result).items():
        blocks: Iterable[str] = make()
        if values is not None:
            blocks = values.parse(fname, blocks)
        if fname in wanted:
            _write_blocks(tmp / fname, blocks)
        else:
            for _ in blocks:  # a method's metrics without its file
                pass
    if values is not None:
        metrics = _metrics_of(result, values)
        (tmp / "metrics.json").write_text(json_text(metrics), encoding="utf-8")
    _write_blocks(tmp / "steps.csv", steps_csv_blocks(result))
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


def _write_blocks(path: Path, blocks: Iterable[str]) -> None:
    """Write text made a block at a time (UTF-8, as ``Path.write_text`` writes it)."""
    with open(path, "w", encoding="utf-8") as f:
        for text in blocks:
            f.write(text)
