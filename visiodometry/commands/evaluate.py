"""``visiodometry evaluate EST --gt GT``: metrics between two trajectory files.

Poses are associated by time stamp (nearest ground-truth stamp within ``--max-dt``, as
evo's ``--t_max_diff``); the metrics are those of :mod:`fusion.metrics` (the paper's
percentage heading error, end-pose error, ATE and RPE with evo's definitions, drift, and
NEES when the estimate carries covariances).
"""

from __future__ import annotations

import argparse
import math

import numpy as np
import numpy.typing as npt


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("estimate", metavar="EST", help="estimated trajectory (TUM or CSV)")
    parser.add_argument("--gt", required=True, metavar="GT", help="ground truth (TUM or CSV)")
    parser.add_argument(
        "--max-dt",
        type=float,
        default=0.01,
        metavar="S",
        help="largest stamp difference of associated poses, seconds",
    )
    parser.add_argument(
        "--alignment",
        default="origin",
        choices=["origin", "se2"],
        help="origin: start poses made to coincide; se2: best rigid fit (Umeyama)",
    )
    parser.add_argument("-o", "--output", metavar="JSON", help="also write the metrics as JSON")


def associate(
    est_ns: npt.NDArray[np.int64], gt_ns: npt.NDArray[np.int64], max_dt_ns: int
) -> tuple[npt.NDArray[np.intp], npt.NDArray[np.intp]]:
    """Indices of estimate and ground-truth poses paired by nearest stamp."""
    e = np.asarray(est_ns, dtype=np.int64)
    g = np.asarray(gt_ns, dtype=np.int64)
    if len(g) == 0 or len(e) == 0:
        return np.zeros(0, dtype=np.intp), np.zeros(0, dtype=np.intp)
    j = np.clip(np.searchsorted(g, e), 0, len(g) - 1)
    prev = np.clip(j - 1, 0, len(g) - 1)
    j = np.where(np.abs(e - g[prev]) <= np.abs(g[j] - e), prev, j)
    ok = np.abs(g[j] - e) <= max_dt_ns
    return np.flatnonzero(ok), j[ok].astype(np.intp)


def run(args: argparse.Namespace) -> int:
    from calibration.atomic import write_text_atomic
    from calibration.errors import InputError
    from datasets import read_trajectory
    from fusion.metrics import trajectory_metrics

    est = read_trajectory(args.estimate)
    gt = read_trajectory(args.gt)
    if not (math.isfinite(args.max_dt) and args.max_dt >= 0):
        raise InputError(f"--max-dt: expected seconds >= 0, got {args.max_dt}")
    ie, ig = associate(est.stamps_ns, gt.stamps_ns, int(args.max_dt * 1e9))
    n = len(ie)
    if n < 2:
        raise InputError(
            f"{args.estimate}: only {n} pose(s) within {args.max_dt} s of a stamp of "
            f"{args.gt}; expected trajectories over the same time (check the stamps or --max-dt)"
        )
    cov = est.cov[ie] if est.cov is not None else None
    m = trajectory_metrics(est.poses[ie], gt.poses[ig], covariances=cov, alignment=args.alignment)
    turned = math.degrees(m.total_turned_rad)
    rows = [
        ("poses associated", f"{n} of {len(est)}"),
        ("heading error (paper)", f"{m.heading_error_pct:.3f} % of {turned:.1f} deg turned"),
        (
            "end pose error",
            f"{m.end_translation_m * 1e3:.2f} mm, {math.degrees(m.end_heading_rad):.3f} deg",
        ),
        ("ATE RMSE", f"{m.ate_rmse_m * 1e3:.2f} mm ({m.alignment} alignment)"),
        ("RPE RMSE", f"{m.rpe_rmse_m_per_m * 1e3:.2f} mm per m"),
        ("drift", f"{m.drift_pct:.3f} % of {m.path_length_m:.2f} m"),
    ]
    if cov is not None:
        within = m.nees_within_95 * 100
        rows.append(("NEES", f"{m.mean_nees:.2f} (3 if honest), {within:.0f} % within 95 % bound"))
    width = max(len(r[0]) for r in rows)
    for k, v in rows:
        print(f"{k:<{width}}  {v}")
    if args.output:
        from visiodometry.outputs import json_text

        write_text_atomic(args.output, json_text({"associated": n, **m.to_dict()}))
        print(f"wrote {args.output}")
    return 0
