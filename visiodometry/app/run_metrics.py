"""``metrics.json`` of a run, computed from the values its files hold (parsed back from
their text as ``visiodometry evaluate`` reads them), not from the full-precision poses."""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import replace
from functools import partial
from typing import Any

import numpy as np
import numpy.typing as npt

from visiodometry.app.pipeline import PipelineResult, streamed_metrics, streamed_nees
from visiodometry.app.run_files import run_file_blocks
from visiodometry.core.spool import Spool, read_rows, row_blocks
from visiodometry.datasets.errors import DataError
from visiodometry.datasets.trajectory import (
    parse_trajectory_csv,
    parse_tum,
)

Array = npt.NDArray[np.float64]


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
