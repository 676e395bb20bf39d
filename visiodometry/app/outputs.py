"""Output folders of ``track``, ``smooth`` and ``slip``: files a person or a program can use.

Every folder is claimed at the start of its run and written atomically
(:func:`visiodometry.core.atomic.claim_output`): it appears complete or not at all, an earlier
result is replaced only once the new one is whole, and only an earlier output of the same
command is replaced without ``--overwrite``. What each command writes is an
:class:`~visiodometry.core.atomic.OutputKind` of :mod:`visiodometry.app.output_kinds`; the
files' text is made by :mod:`visiodometry.app.run_files`, ``metrics.json`` by
:mod:`visiodometry.app.run_metrics`.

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
  files hold (:func:`visiodometry.app.run_metrics.metrics_json`): what ``visiodometry
  evaluate trajectory_<method>.tum --gt ground_truth.tum`` prints, and for every ATE and RPE
  the evo command that gives it;
* ``summary.json``: counts (frame sets, invalid steps and why, bridged steps), warnings
  (streams that cover much less of the recording than the others), timings,
  problems, the recording's path and the toolkit version;
* ``config.yaml``: the resolved configuration of the command;
* ``.visiodometry-output.json``: the marker that makes the folder recognisable as this
  command's output (:data:`visiodometry.core.atomic.MARKER`).
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from visiodometry.app.output_kinds import RUN_KINDS
from visiodometry.app.pipeline import PipelineResult
from visiodometry.app.run_files import run_file_blocks, steps_csv_blocks
from visiodometry.app.run_metrics import _FileValues, _metrics_of
from visiodometry.core.atomic import Output, claim_output
from visiodometry.core.plain import plain
from visiodometry.core.spool import Spool, count_nonzero, read_rows

Array = npt.NDArray[np.float64]


def json_text(data: Any) -> str:
    return json.dumps(plain(data, finite=True), indent=2) + "\n"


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
