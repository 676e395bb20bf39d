"""The demo's report page: tables and figures of
:class:`visiodometry.app.demo_results.DemoResults`."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from visiodometry.app.demo_results import PAPER_HEADING_PCT, targets
from visiodometry.app.pipeline import METHODS
from visiodometry.app.slip_report import (
    ReportSection,
    figure_png,
    html_page,
    pyplot,
    windowed_ratio,
)
from visiodometry.core import se2

COLOURS = {"truth": "black", "vis": "#1f77b4", "wheels": "#d62728", "fused": "#2ca02c"}
LABELS = {
    "truth": "ground truth",
    "vis": "visiodometry",
    "wheels": "wheel odometry",
    "fused": "fused",
}
KIND_COLOURS = {"spin": "#d62728", "slide": "#1f77b4", "lateral": "#ff7f0e"}


def _fmt(v: float, digits: int = 3) -> str:
    return "-" if v is None or not math.isfinite(v) else f"{v:.{digits}f}"


#: How each method's line is drawn: visiodometry wide beneath, fused dashed on top of it, so
#: that both show where they coincide (on the demo's runs, to within a micrometre).
STYLES: dict[str, dict[str, Any]] = {
    "truth": {"color": COLOURS["truth"], "lw": 3.0, "ls": "-", "zorder": 1},
    "wheels": {"color": COLOURS["wheels"], "lw": 1.2, "ls": "--", "zorder": 2},
    "vis": {"color": COLOURS["vis"], "lw": 2.2, "ls": "-", "alpha": 0.75, "zorder": 3},
    "fused": {"color": COLOURS["fused"], "lw": 1.0, "ls": "--", "zorder": 4},
}
ESTIMATES = ("wheels", "vis", "fused")


def distance_m(poses: Any) -> Any:
    """Distance travelled along a path ``(n, 3)`` up to each pose (m)."""
    step = np.linalg.norm(np.diff(np.asarray(poses)[:, :2], axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(step)])


def ground_figure(res: Any, names: tuple[str, ...]) -> Any:
    """The paper's fig. 7 and what the reader needs to tell the paths apart.

    Per run, a column: the paths of every method and the ground truth (top; at this scale,
    paths a few millimetres apart lie on top of each other), and below, each method's
    position error against the distance travelled on a logarithmic scale, which shows the
    paper runs' wheel odometry (about a millimetre) and visiodometry (tenths) alike, and
    the slip run's wheels (decimetres) beside them. One legend below the panels, over no
    data.
    """
    plt = pyplot()
    n = len(names)
    fig, axes = plt.subplots(
        2,
        n,
        figsize=(5.2 * n, 8.4),
        squeeze=False,
        layout="constrained",
        gridspec_kw={"height_ratios": [3, 2]},
    )
    for j, name in enumerate(names):
        r = res.runs[name]
        ax, err = axes[0, j], axes[1, j]
        if r.truth is not None:
            ax.plot(r.truth[:, 0], r.truth[:, 1], label=LABELS["truth"], **STYLES["truth"])
        for m in ESTIMATES:
            if m in r.poses:
                p = r.poses[m]
                ax.plot(p[:, 0], p[:, 1], label=LABELS[m], **STYLES[m])
        ax.plot(r.poses["vis"][0, 0], r.poses["vis"][0, 1], "ko", ms=5, zorder=5, label="start")
        ax.set_title(name)
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(alpha=0.3)
        if r.truth is None:
            err.set_axis_off()
            continue
        d = distance_m(r.truth)
        for m in ESTIMATES:
            if m in r.poses:
                e = np.linalg.norm(r.poses[m][:, :2] - r.truth[:, :2], axis=1) * 1e3
                err.plot(d, np.where(e > 0, e, np.nan), **STYLES[m])
        err.set_yscale("log")
        err.set_xlabel("distance travelled (m)")
        err.set_ylabel("position error (mm)")
        err.grid(alpha=0.3, which="both")
    handles, labels = axes[0, 0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside lower center", ncol=len(labels), fontsize=9)
    return fig


def ground_plots(res: Any, names: tuple[str, ...]) -> bytes:
    """PNG of :func:`ground_figure`."""
    return figure_png(ground_figure(res, names))


def ground_caption(res: Any, names: tuple[str, ...], what: str) -> str:
    """The caption of :func:`ground_figure`: what it shows, and how far apart the lines
    that coincide are."""
    apart = [
        float(np.max(np.linalg.norm(r.poses["vis"][:, :2] - r.poses["fused"][:, :2], axis=1)))
        for r in (res.runs[n] for n in names)
        if "fused" in r.poses
    ]
    text = (
        f"{what}: top, the paths (at this scale, paths a few millimetres apart overlap); "
        "bottom, each method's position error against the distance travelled, on a "
        "logarithmic scale"
    )
    if apart:
        text += f"; visiodometry and fused are at most {max(apart) * 1e6:.1f} um apart"
    return text


def pose_error_figure(res: Any, names: tuple[str, ...]) -> Any:
    """Heading and position error against the ground truth over time, per run and method
    (one legend below the panels, over no data)."""
    plt = pyplot()
    fig, axes = plt.subplots(
        2, len(names), figsize=(5.2 * len(names), 6.4), squeeze=False, layout="constrained"
    )
    for j, name in enumerate(names):
        r = res.runs[name]
        if r.truth is None:
            continue
        t = (r.stamps_ns - r.stamps_ns[0]) * 1e-9
        for m in ESTIMATES:
            if m not in r.poses:
                continue
            p = r.poses[m]
            style = {**STYLES[m], "lw": 0.8 * STYLES[m]["lw"]}
            head = np.degrees(se2.wrap_angle(p[:, 2] - r.truth[:, 2]))
            pos = np.linalg.norm(p[:, :2] - r.truth[:, :2], axis=1) * 1e3
            axes[0, j].plot(t, head, label=LABELS[m], **style)
            axes[1, j].plot(t, pos, label=LABELS[m], **style)
        axes[0, j].set_title(name)
        axes[0, j].set_ylabel("heading error (deg)")
        axes[1, j].set_ylabel("position error (mm)")
        axes[1, j].set_xlabel("time (s)")
        for ax in axes[:, j]:
            ax.grid(alpha=0.3)
    handles, labels = axes[0, 0].get_legend_handles_labels()
    if handles:
        fig.legend(handles, labels, loc="outside lower center", ncol=len(labels), fontsize=9)
    return fig


def pose_errors(res: Any, names: tuple[str, ...]) -> bytes:
    """PNG of :func:`pose_error_figure`."""
    return figure_png(pose_error_figure(res, names))


def slip_timeline(res: Any, name: str = "slip") -> bytes:
    """True slip intervals against detected ones, with the measured slip ratio per wheel."""
    plt = pyplot()
    r = res.runs[name]
    f = r.fusion
    t0 = int(r.stamps_ns[0])
    steps = f.steps
    t = (np.asarray(steps["stamp_ns_end"]) - t0) * 1e-9
    fig, axes = plt.subplots(3, 1, figsize=(10, 6.2), sharex=True)
    for ax, wheel in zip(axes, ("left", "right", "lateral")):
        # ratios over 5-step sums: single steps are a few encoder ticks long
        y = windowed_ratio(steps, wheel)
        ax.set_ylabel("skid per metre" if wheel == "lateral" else f"{wheel} slip ratio")
        ax.plot(t, y, color="0.3", lw=0.7)
        for lab in res.labels.get(name, ()):
            hit = lab.wheel == wheel or (lab.wheel == "both" and wheel == "lateral")
            if lab.kind == "lateral":
                hit = wheel == "lateral"
            if hit:
                ax.axvspan(
                    (lab.start_ns - t0) * 1e-9,
                    (lab.end_ns - t0) * 1e-9,
                    color=KIND_COLOURS[lab.kind],
                    alpha=0.18,
                    lw=0,
                )
        for iv in f.intervals:
            hit = wheel == "lateral" if iv.kind == "lateral" else wheel in iv.wheels
            if hit:
                a, b = (iv.start_ns - t0) * 1e-9, (iv.end_ns - t0) * 1e-9
                top = ax.get_ylim()[1]
                ax.plot(
                    [a, b], [top, top], color=KIND_COLOURS[iv.kind], lw=5, solid_capstyle="butt"
                )
        ax.grid(alpha=0.3)
    axes[0].set_title(
        "slip run: shaded = injected (truth), bars = detected; red spin, blue slide, orange skid"
    )
    axes[-1].set_xlabel("time (s)")
    return figure_png(fig)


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
