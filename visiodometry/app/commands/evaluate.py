"""``visiodometry evaluate EST --gt GT``: metrics between two trajectory files.

Poses are associated by time stamp as evo's ``sync_with`` does: each pose of the file with
fewer poses (the estimate when both have as many) is paired with the nearest stamp of the
other within ``--max-dt`` (evo's ``--t_max_diff``). The metrics are those of
:mod:`visiodometry.fusion.metrics`: the paper's percentage heading error, end-pose error, drift,
NEES
when the estimate carries covariances, and every ATE and RPE of ``metrics.json``
(:class:`visiodometry.fusion.metrics.TrajectoryMetrics`). One ATE and one RPE are chosen with evo's
own
options and printed with the ``evo_ape``/``evo_rpe`` flags that compute the same number
(to 1e-6 relative, from the same files): no alignment by default (evo's default; this
command's default was the origin alignment before), ``--align``, ``--align_origin``,
``--correct_scale``; RPE pairs on the estimate's path by default (evo's default),
``--pairs_from_reference``, ``--all_pairs``, ``--delta`` metres, ``--delta_tol``.
"""

from __future__ import annotations

import argparse
import math
from typing import Any

import numpy as np
import numpy.typing as npt

from visiodometry.core.options import Alignment, DeltaUnit, choices


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("estimate", metavar="EST", help="estimated trajectory (TUM or CSV)")
    parser.add_argument("--gt", required=True, metavar="GT", help="ground truth (TUM or CSV)")
    parser.add_argument(
        "--max-dt",
        "--t_max_diff",
        dest="max_dt",
        type=float,
        default=0.01,
        metavar="S",
        help="largest stamp difference of associated poses, seconds (evo's --t_max_diff)",
    )
    align = parser.add_mutually_exclusive_group()
    align.add_argument(
        "-a",
        "--align",
        action="store_true",
        help="ATE and RPE after Umeyama's least-squares rotation and translation of the "
        "estimate's positions onto the truth's, no scale (as evo's --align). Default: no "
        "alignment, as evo",
    )
    align.add_argument(
        "--align-origin",
        "--align_origin",
        dest="align_origin",
        action="store_true",
        help="ATE and RPE after moving the estimate's first pose onto the truth's (as evo's "
        "--align_origin)",
    )
    parser.add_argument(
        "-s",
        "--correct-scale",
        "--correct_scale",
        dest="correct_scale",
        action="store_true",
        help="also correct the scale with Umeyama's method (as evo's --correct_scale; "
        "alone: the positions are only scaled, about the world origin)",
    )
    parser.add_argument(
        "-d",
        "--delta",
        type=float,
        default=1.0,
        metavar="M",
        help="path distance between the poses of an RPE pair, metres (evo's --delta with "
        "--delta_unit m; default 1)",
    )
    parser.add_argument(
        "-u",
        "--delta-unit",
        "--delta_unit",
        dest="delta_unit",
        default="m",
        choices=choices(DeltaUnit),
        help="unit of --delta: metres only (accepted so that evo's flags can be given as "
        "they are; evo's own default is frames)",
    )
    parser.add_argument(
        "--pairs-from-reference",
        "--pairs_from_reference",
        dest="pairs_from_reference",
        action="store_true",
        help="choose the RPE pairs on the ground truth's path (as evo's "
        "--pairs_from_reference); default: on the estimate's path, as evo",
    )
    parser.add_argument(
        "--all-pairs",
        "--all_pairs",
        dest="all_pairs",
        action="store_true",
        help="RPE from every pose to the pose --delta of path further, instead of "
        "consecutive pairs (as evo's --all_pairs)",
    )
    parser.add_argument(
        "-t",
        "--delta-tol",
        "--delta_tol",
        dest="delta_tol",
        type=float,
        default=0.1,
        metavar="REL",
        help="with --all-pairs: largest path distance error of a pair, relative to "
        "--delta (evo's --delta_tol; default 0.1)",
    )
    parser.add_argument(
        "-o",
        "--output",
        metavar="JSON",
        help="also write the metrics as JSON: the entries of a run's metrics.json (every ATE "
        "and RPE by name) and the chosen ATE and RPE with evo's statistics and flags",
    )
    parser.add_argument(
        "--overwrite",
        action="store_true",
        help="replace what is at --output even when it is not an earlier metrics file of "
        "this command (never EST, GT or the configuration)",
    )


def associate(
    est_ns: npt.NDArray[np.int64], gt_ns: npt.NDArray[np.int64], max_dt_ns: int
) -> tuple[npt.NDArray[np.intp], npt.NDArray[np.intp]]:
    """Indices of estimate and ground-truth poses paired by nearest stamp, as evo pairs them.

    Each stamp of the shorter trajectory (the estimate when both are as long) is paired with
    the nearest stamp of the other (the earlier one on a tie), if within ``max_dt_ns``;
    a stamp of the longer one may serve twice.
    """
    e = np.asarray(est_ns, dtype=np.int64)
    g = np.asarray(gt_ns, dtype=np.int64)
    if len(g) < len(e):
        ig, ie = _nearest(g, e, max_dt_ns)
        return ie, ig
    return _nearest(e, g, max_dt_ns)


def _nearest(
    short_ns: npt.NDArray[np.int64], long_ns: npt.NDArray[np.int64], max_dt_ns: int
) -> tuple[npt.NDArray[np.intp], npt.NDArray[np.intp]]:
    if len(short_ns) == 0 or len(long_ns) == 0:
        return np.zeros(0, dtype=np.intp), np.zeros(0, dtype=np.intp)
    j = np.clip(np.searchsorted(long_ns, short_ns), 0, len(long_ns) - 1)
    prev = np.clip(j - 1, 0, len(long_ns) - 1)
    j = np.where(np.abs(short_ns - long_ns[prev]) <= np.abs(long_ns[j] - short_ns), prev, j)
    ok = np.abs(long_ns[j] - short_ns) <= max_dt_ns
    return np.flatnonzero(ok), j[ok].astype(np.intp)


def alignment_from_flags(args: argparse.Namespace) -> Alignment:
    """The :data:`visiodometry.fusion.metrics.ALIGNMENTS` name of evo's alignment flags."""
    from visiodometry.core.errors import InputError

    if args.align and args.align_origin:
        raise InputError("--align and --align-origin: expected at most one of them")
    if args.correct_scale and args.align_origin:
        raise InputError(
            "--correct-scale with --align-origin is not supported; expected --correct-scale "
            "with --align, or alone"
        )
    if args.align:
        return "sim2" if args.correct_scale else "se2"
    if args.align_origin:
        return "origin"
    return "scale" if args.correct_scale else "none"


_ALIGNMENT_WORDS = {
    "none": "no alignment",
    "origin": "origin alignment",
    "se2": "Umeyama alignment (rotation, translation)",
    "sim2": "Umeyama alignment with scale",
    "scale": "scale corrected",
}


def evo_flags(
    alignment: str, *, delta_m: float, pairs_from_reference: bool, all_pairs: bool, delta_tol: float
) -> tuple[str, str]:
    """The flags of ``evo_ape`` and of ``evo_rpe`` that compute this command's ATE and RPE."""
    from visiodometry.fusion.metrics import EVO_ALIGNMENT_FLAGS

    align = EVO_ALIGNMENT_FLAGS[alignment]
    rpe = [f"--delta {delta_m:g} --delta_unit m"]
    if pairs_from_reference:
        rpe.append("--pairs_from_reference")
    if all_pairs:
        rpe.append(f"--all_pairs --delta_tol {delta_tol:g}")
    if align:
        rpe.append(align)
    return align, " ".join(rpe)


def statistics(err: npt.NDArray[np.float64]) -> dict[str, float]:
    """evo's statistics of an error array (``rmse``, ``mean``, ``median``, ``std``, ``min``,
    ``max``, ``sse``); NaN for an empty one."""
    if err.size == 0:
        return dict.fromkeys(("rmse", "mean", "median", "std", "min", "max", "sse"), math.nan)
    return {
        "rmse": float(np.sqrt(np.mean(err**2))),
        "mean": float(np.mean(err)),
        "median": float(np.median(err)),
        "std": float(np.std(err)),
        "min": float(np.min(err)),
        "max": float(np.max(err)),
        "sse": float(np.sum(err**2)),
    }


def _with_units(stats: dict[str, float]) -> dict[str, float]:
    return {f"{k}_m2" if k == "sse" else f"{k}_m": v for k, v in stats.items()}


def run(args: argparse.Namespace) -> int:
    if not args.output:
        return _evaluate(args, None)
    from visiodometry.app.commands.common import run_inputs
    from visiodometry.app.output_kinds import EVALUATION_FILE
    from visiodometry.core.atomic import claim_output

    with claim_output(
        args.output, EVALUATION_FILE, overwrite=args.overwrite, inputs=run_inputs(args)
    ) as out:
        return _evaluate(args, out)


def _evaluate(args: argparse.Namespace, out: Any) -> int:
    from visiodometry.core.errors import InputError
    from visiodometry.datasets import read_trajectory
    from visiodometry.fusion.metrics import ape_translation, rpe_translation, trajectory_metrics

    for flag, value, low in (("--max-dt", args.max_dt, 0.0), ("--delta-tol", args.delta_tol, 0.0)):
        if not (math.isfinite(value) and value >= low):
            raise InputError(f"{flag}: expected a number >= {low:g}, got {value}")
    if not (math.isfinite(args.delta) and args.delta > 0):
        raise InputError(f"--delta: expected metres > 0, got {args.delta}")
    alignment = alignment_from_flags(args)
    est = read_trajectory(args.estimate)
    gt = read_trajectory(args.gt)
    ie, ig = associate(est.stamps_ns, gt.stamps_ns, round(args.max_dt * 1e9))
    n = len(ie)
    if n < 2:
        raise InputError(
            f"{args.estimate}: only {n} pose(s) within {args.max_dt} s of a stamp of "
            f"{args.gt}; expected trajectories over the same time (check the stamps or --max-dt)"
        )
    e, g = est.poses[ie], gt.poses[ig]
    cov = est.cov[ie] if est.cov is not None else None
    m = trajectory_metrics(e, g, covariances=cov)
    ape = ape_translation(e, g, alignment=alignment)
    rpe = rpe_translation(
        e,
        g,
        delta_m=args.delta,
        pairs_from_reference=args.pairs_from_reference,
        all_pairs=args.all_pairs,
        rel_delta_tol=args.delta_tol,
        alignment=alignment,
    )
    ape_flags, rpe_flags = evo_flags(
        alignment,
        delta_m=args.delta,
        pairs_from_reference=args.pairs_from_reference,
        all_pairs=args.all_pairs,
        delta_tol=args.delta_tol,
    )
    ape_stats, rpe_stats = statistics(ape), statistics(rpe)
    path = "truth's" if args.pairs_from_reference else "estimate's"
    kind = "all" if args.all_pairs else "consecutive"
    if rpe.size:
        rpe_text = (
            f"{rpe_stats['rmse'] * 1e3:.2f} mm per {args.delta:g} m, {rpe.size} {kind} pairs "
            f"on the {path} path (evo_rpe {rpe_flags})"
        )
    else:
        rpe_text = f"none: no two poses {args.delta:g} m apart on the {path} path"
    turned = math.degrees(m.total_turned_rad)
    rows = [
        ("poses associated", f"{n} of {len(est)}"),
        ("heading error (paper)", f"{m.heading_error_pct:.3f} % of {turned:.1f} deg turned"),
        (
            "end pose error",
            f"{m.end_translation_m * 1e3:.2f} mm, {math.degrees(m.end_heading_rad):.3f} deg",
        ),
        (
            "ATE RMSE",
            f"{ape_stats['rmse'] * 1e3:.2f} mm, {_ALIGNMENT_WORDS[alignment]} "
            f"(evo_ape {ape_flags or 'without flags'})",
        ),
        ("RPE RMSE", rpe_text),
        ("drift", f"{m.drift_pct:.3f} % of {m.path_length_m:.2f} m"),
    ]
    if cov is not None:
        within = m.nees_within_95 * 100
        rows.append(("NEES", f"{m.mean_nees:.2f} (3 if honest), {within:.0f} % within 95 % bound"))
    width = max(len(r[0]) for r in rows)
    for k, v in rows:
        print(f"{k:<{width}}  {v}")
    if out is not None:
        from visiodometry.app.output_kinds import EVALUATION_FORMAT
        from visiodometry.app.outputs import json_text

        chosen: dict[str, Any] = {
            "ape": {
                "alignment": alignment,
                "evo_ape_flags": ape_flags,
                "poses": n,
                **_with_units(ape_stats),
            },
            "rpe": {
                "alignment": alignment,
                "delta_m": args.delta,
                "pairs_from_reference": args.pairs_from_reference,
                "all_pairs": args.all_pairs,
                "delta_tol": args.delta_tol,
                "evo_rpe_flags": rpe_flags,
                "pairs": int(rpe.size),
                **_with_units(rpe_stats),
            },
        }
        data = {"format": EVALUATION_FORMAT, "associated": n, **m.to_dict(), **chosen}
        out.staging.write_text(json_text(data), encoding="utf-8")
        out.commit()
        print(f"wrote {args.output}")
    return 0
