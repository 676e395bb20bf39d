"""The demo report's figures: the paper's fig. 7 ground plots, the pose errors over the
distance travelled, and the slip timeline, as PNG bytes; their colours, line styles and
labels, which the report's tables share."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from visiodometry.app.slip_report import figure_png, pyplot, windowed_ratio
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
