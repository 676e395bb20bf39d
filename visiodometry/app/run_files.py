"""The text of a run's files, made a block of steps at a time from its spool: ``steps.csv``
and the trajectory files (``trajectory_<method>.tum``/``.csv``, ``ground_truth.tum``), as
:mod:`visiodometry.app.outputs` describes them."""

from __future__ import annotations

import io
from collections.abc import Callable, Iterator
from functools import partial

import numpy as np
import numpy.typing as npt

from visiodometry.app.pipeline import PipelineResult
from visiodometry.core.spool import read_rows, read_strings, row_blocks
from visiodometry.datasets.trajectory import (
    Trajectory,
    csv_text,
    tum_text,
)

Array = npt.NDArray[np.float64]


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
