"""The demo's report page: tables of :class:`visiodometry.app.demo_results.DemoResults`
beside its figures (:mod:`visiodometry.app.demo_figures`)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from visiodometry.app.demo_figures import (
    LABELS,
    _fmt,
    ground_caption,
    ground_plots,
    pose_errors,
    slip_timeline,
)
from visiodometry.app.demo_results import PAPER_HEADING_PCT, targets
from visiodometry.app.pipeline import METHODS
from visiodometry.app.slip_report import ReportSection, html_page


def _run_rows(res: Any) -> list[list[Any]]:
    rows = []
    for name in ("paper-run1", "paper-run2", "slip"):
        if name not in res.runs:
            continue
        m = res.runs[name].metrics()
        for key in METHODS:
            paper = PAPER_HEADING_PCT.get(name, {}).get(key)
            rows.append(
                [
                    name,
                    LABELS[key],
                    "-" if paper is None else f"{paper:.1f}",
                    _fmt(m[key].heading_error_pct),
                    _fmt(m[key].end_translation_m * 1e3, 2),
                    _fmt(math.degrees(m[key].end_heading_rad), 4),
                    _fmt(m[key].ate_rmse_m_align_none * 1e3, 2),
                    _fmt(m[key].drift_pct, 3),
                    _fmt(m[key].mean_nees, 1) if key == "fused" else "",
                ]
            )
    return rows


def _calibration_rows(res: Any) -> list[list[Any]]:
    nom, cal, tru = res.nominal, res.rig, res.truth
    unc = cal.uncertainty

    def row(label: str, key: str, get: Any, scale: float, unit: str, digits: int = 4) -> list[Any]:
        n, c, t = get(nom) * scale, get(cal) * scale, get(tru) * scale
        sd = unc.get(key)
        sd_s = "" if sd is None else f"{sd * scale:.{digits}f}"
        return [
            label,
            unit,
            f"{n:.{digits}f}",
            f"{c:.{digits}f}",
            sd_s,
            f"{t:.{digits}f}",
            f"{c - t:+.{digits}f}",
        ]

    def scale_of(i: int) -> Any:
        return lambda r: float(r.cameras[i].parameters()["scale_m_per_px"])

    rows = [
        row(
            "left wheel radius", "wheels.radius_left_m", lambda r: r.wheels.radius_left_m, 1e3, "mm"
        ),
        row(
            "right wheel radius",
            "wheels.radius_right_m",
            lambda r: r.wheels.radius_right_m,
            1e3,
            "mm",
        ),
        row("wheelbase", "wheels.wheelbase_m", lambda r: r.wheels.wheelbase_m, 1e3, "mm"),
        row("T_robot_vis x", "T_robot_vis.x_m", lambda r: r.T_robot_vis[0], 1e3, "mm", 3),
        row("T_robot_vis y", "T_robot_vis.y_m", lambda r: r.T_robot_vis[1], 1e3, "mm", 3),
        row(
            "T_robot_vis yaw",
            "T_robot_vis.yaw_rad",
            lambda r: r.T_robot_vis[2],
            180 / math.pi,
            "deg",
            4,
        ),
    ]
    for i, cam in enumerate(cal.cameras):
        rows.append(
            row(f"{cam.name} scale", f"cameras[{i}].scale_m_per_px", scale_of(i), 1e6, "um/px", 4)
        )
    rows.append(
        row(
            "camera separation",
            "",
            lambda r: float(np.linalg.norm(r.cameras[1].origin_m - r.cameras[0].origin_m)),
            1e3,
            "mm",
            3,
        )
    )
    rows.append(
        row(
            "right camera yaw in V",
            "cameras[1].yaw_rad",
            lambda r: float(r.cameras[1].parameters()["yaw_rad"]),
            180 / math.pi,
            "deg",
            4,
        )
    )
    return rows


def _slip_rows(res: Any) -> list[list[Any]]:
    r = res.runs.get("slip")
    if r is None or r.fusion is None:
        return []
    t0 = int(r.stamps_ns[0])
    rows: list[list[Any]] = []
    found = list(r.fusion.intervals)
    for lab in res.labels.get("slip", ()):
        match = next(
            (i for i in found if i.start_ns <= lab.end_ns + 2e8 and i.end_ns >= lab.start_ns - 2e8),
            None,
        )
        rows.append(
            [
                f"{(lab.start_ns - t0) * 1e-9:.2f}-{(lab.end_ns - t0) * 1e-9:.2f}",
                lab.wheel,
                lab.kind,
                f"{lab.slip_ratio:+.2f}",
                "-"
                if match is None
                else f"{(match.start_ns - t0) * 1e-9:.2f}-{(match.end_ns - t0) * 1e-9:.2f}",
                "-" if match is None else "+".join(match.wheels),
                "-" if match is None else match.kind,
                "-" if match is None else f"{match.mean_ratio:+.2f}",
                "-" if match is None else f"{(match.detected_ns - lab.start_ns) * 1e-9:.2f}",
            ]
        )
        if match is not None:
            found.remove(match)
    for i in found:
        rows.append(
            [
                "(none)",
                "",
                "",
                "",
                f"{(i.start_ns - t0) * 1e-9:.2f}-{(i.end_ns - t0) * 1e-9:.2f}",
                "+".join(i.wheels),
                i.kind,
                f"{i.mean_ratio:+.2f}",
                "false alarm",
            ]
        )
    return rows


def report_html(res: Any) -> str:
    """The self-contained report page."""
    t = targets(res)
    paper_runs = tuple(n for n in ("paper-run1", "paper-run2") if n in res.runs)
    target_rows = []
    for name in paper_runs:
        target_rows.append(
            [
                name,
                "visiodometry heading error <= 0.25 %",
                f"{t[name]['vis_heading_pct']:.3f} %",
                "met" if t[name]["vis_within_0.25pct"] else "NOT met",
            ]
        )
        target_rows.append(
            [
                name,
                "fused no worse than the better of the two",
                f"{t[name]['fused_heading_pct']:.3f} %",
                "met" if t[name]["fused_no_worse_than_best"] else "NOT met",
            ]
        )
    if "slip" in t:
        s = t["slip"]
        target_rows.append(
            [
                "slip",
                "every slip event found, no false one",
                f"{s['found']} of {s['events']}, {s['false_alarms']} false",
                "met" if s["all_found_none_false"] else "NOT met",
            ]
        )
    sections = [
        ReportSection(
            "The paper's table beside ours",
            paragraphs=[
                "Percentage heading error = heading error at the end / total angle turned "
                "(paper §4.2). The paper measured its end pose with a tape survey; here the "
                "simulator's exact ground truth is used. Both runs are the paper's: four 1 m "
                "legs with a turn at the end of each, counter-clockwise in 70 s (1745 frames "
                "per camera) and clockwise in 118 s (2945 frames), on a plain low-contrast "
                "carpet. The rig used is the one calibrated below, not the true one. NEES is the "
                "fused covariances' consistency (3 if honest, above 3 too confident, below "
                "too cautious). The fused covariances hold the measurement noise of every step "
                "and, propagated through the motion solve, the calibration's stated "
                "uncertainty, whose errors are the same at every step and so grow over a run.",
                *(
                    [
                        "Quick demo (--quick): each run is cut short (the first two legs "
                        "and turns of each square, the first half of the slip run), so its "
                        "figures are not comparable with the paper's full runs; run the demo "
                        "without --quick for the paper's experiment."
                    ]
                    if getattr(res, "quick", False)
                    else []
                ),
            ],
            tables=[
                (
                    "",
                    [
                        "run",
                        "method",
                        "paper heading error %",
                        "ours heading error %",
                        "end position error (mm)",
                        "end heading error (deg)",
                        "ATE RMSE (mm)",
                        "drift (% of distance)",
                        "NEES (3 if honest)",
                    ],
                    _run_rows(res),
                ),
                ("Targets", ["run", "target", "ours", ""], target_rows),
            ],
        ),
        ReportSection(
            "Ground plots (the paper's fig. 7)",
            figures=[
                (
                    ground_caption(res, paper_runs, "Paths of the paper runs"),
                    ground_plots(res, paper_runs),
                ),
                (
                    "Heading and position error over time (the wheels' saw-tooth is encoder "
                    "quantisation: one tick is 1.2 mm of travel)",
                    pose_errors(res, paper_runs),
                ),
            ],
        ),
    ]
    if "slip" in res.runs and res.runs["slip"].fusion is not None:
        sections.append(
            ReportSection(
                "Wheel slip",
                paragraphs=[
                    "A run on gravel with injected slip: spinning and sliding (a locked, "
                    "dragged wheel) of either wheel and a sideways skid. Slip ratio = (encoder - "
                    "ground) / larger of the two: positive spin, negative slide. The detector "
                    "compares wheel odometry with visiodometry step by step (Mahalanobis "
                    "distance over sliding windows, hysteresis); the smoother down-weights the "
                    "slipping wheel's factors.",
                ],
                raw_html='<p>The full slip report: <a href="slip/report.html">'
                "slip/report.html</a>.</p>",
                tables=[
                    (
                        "Injected (truth) and detected slip",
                        [
                            "true interval (s)",
                            "wheel",
                            "kind",
                            "ratio",
                            "detected (s)",
                            "wheels",
                            "kind",
                            "mean ratio",
                            "decided after onset (s)",
                        ],
                        _slip_rows(res),
                    )
                ],
                figures=[
                    ("Slip timeline", slip_timeline(res)),
                    (
                        ground_caption(res, ("slip",), "Paths of the slip run"),
                        ground_plots(res, ("slip",)),
                    ),
                ],
            )
        )
    tape_stats = res.tape.calibration.residual_stats()
    joint_stats = res.joint.joint.residual_stats()
    sections.append(
        ReportSection(
            "Calibration",
            paragraphs=[
                f"Cameras from {tape_stats['marks']} tape graduation marks found automatically "
                f"in {tape_stats['placements']} placements (residual RMS "
                f"{tape_stats['rms_px']:.3f} px); "
                f"wheels and T_robot_vis from a {res.joint.steps}-step calibration drive "
                f"(spot rotations both ways and straight drives; {joint_stats['outliers']} outlier "
                "residuals). The true values are the simulator's and are used only in this table.",
            ],
            tables=[
                (
                    "",
                    ["parameter", "unit", "nominal", "calibrated", "1-sigma", "true", "error"],
                    _calibration_rows(res),
                )
            ],
        )
    )
    if res.shifts:
        sections.append(
            ReportSection(
                "Shift estimation",
                paragraphs=[
                    "Frame pairs from real texture photographs (grass, gravel, brick) and a plain "
                    "carpet with known sub-pixel shifts up to 20 px, rotation up to 1 degree, "
                    "motion blur up to 5 px, noise and lighting change; RMS error in pixels and "
                    "the share of errors over 1 px (python tests/bench/bench_shifts.py runs the "
                    "full set).",
                ],
                tables=[
                    (
                        "",
                        ["method", "textured RMS (px)", "carpet RMS (px)", "errors > 1 px (%)"],
                        [
                            [
                                {
                                    "ours": "ours (aligned windows)",
                                    "ours-fixed": "ours (fixed window)",
                                    "cv2": "cv2.phaseCorrelate",
                                    "paper": "paper (integer peak)",
                                }[m],
                                _fmt(v["textured_rms_px"], 4),
                                _fmt(v["carpet_rms_px"], 4),
                                _fmt(v["outliers_pct"], 1),
                            ]
                            for m, v in res.shifts.items()
                        ],
                    )
                ],
            )
        )
    sections.append(
        ReportSection(
            "Timings",
            tables=[
                ("", ["stage", "seconds"], [[k, f"{v:.1f}"] for k, v in res.timings_s.items()])
            ],
        )
    )
    return html_page("visiodometry demo: the paper's experiment, reproduced and beaten", sections)
