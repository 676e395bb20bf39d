"""The slip report: an output folder a person or a program can read.

Files (written atomically: the folder appears complete or not at all; it replaces only an
earlier slip report, which its marker file ``.visiodometry-output.json`` makes recognisable):

* ``slip.json``: format tag, the intervals (:meth:`visiodometry.fusion.slip.SlipInterval.to_dict`),
  a
  per-wheel summary (intervals, time slipping and displacement lost, by kind), input
  problems, the stretches of steps whose exteroceptive input had a problem (a frozen
  camera, missing frames: :meth:`visiodometry.fusion.steps.InputStretch.to_dict`; no slip is
  inferred
  there) and the configuration;
* ``slip_steps.csv``: one row per step: ``stamp_ns`` (end of the step), ``t_s`` (since the first
  stamp), ``d2`` and ``p_value`` (joint 3-dof test), ``slip_left_m``, ``slip_right_m``,
  ``skid_m``, ``ratio_left``, ``ratio_right``, the windowed statistics ``z2_left``,
  ``z2_right``, ``z2_lateral``, and 0/1 flags ``disagree`` (p below ``alpha_step``),
  ``slip_left``, ``slip_right``, ``skid`` (inside a detected interval), ``usable``;
* ``trajectory_slip.png``: the fused path coloured by slip ratio, intervals marked;
* ``slip_ratio.png``: slip ratio per wheel and lateral skid ratio over time, intervals
  shaded by kind;
* ``report.html``: one self-contained page (images embedded as base64) with a summary
  table, the intervals, the input problems (when there are any), the plots and any
  sections the caller adds
  (:meth:`SlipReport.add_section`): the application adds its own trajectory comparisons.
"""

from __future__ import annotations

import base64
import html
import io
import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from visiodometry.core import kinematics
from visiodometry.core.atomic import OutputKind, claim_output
from visiodometry.core.plain import plain
from visiodometry.fusion.fuse import FusionResult
from visiodometry.fusion.slip import SlipInterval
from visiodometry.fusion.steps import InputStretch

Array = npt.NDArray[np.float64]

FORMAT = "visiodometry-slip/1"
#: A slip report folder written by :meth:`SlipReport.write` (recognised by its marker).
SLIP_REPORT = OutputKind("slip-report", "a slip report folder", folder=True)
KIND_COLOURS = {"spin": "#d62728", "slide": "#1f77b4", "lateral": "#ff7f0e"}

STEP_COLUMNS = (
    "d2",
    "p_value",
    "slip_left_m",
    "slip_right_m",
    "skid_m",
    "ratio_left",
    "ratio_right",
    "z2_left",
    "z2_right",
    "z2_lateral",
)
FLAG_COLUMNS = ("disagree", "slip_left", "slip_right", "skid", "usable")


@dataclass
class ReportSection:
    """A section of ``report.html``.

    ``paragraphs`` are plain text (escaped); ``tables`` are ``(caption, header, rows)``;
    ``figures`` are ``(caption, png_bytes)``; ``raw_html`` is inserted as is (trusted).
    """

    title: str
    paragraphs: list[str] = field(default_factory=list)
    tables: list[tuple[str, list[str], list[list[Any]]]] = field(default_factory=list)
    figures: list[tuple[str, bytes]] = field(default_factory=list)
    raw_html: str = ""


def html_page(title: str, sections: list[ReportSection]) -> str:
    """One self-contained HTML page (images embedded) of ``sections``."""
    body = "\n".join(_section_html(s) for s in sections)
    return (
        '<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
        f"<title>{html.escape(title)}</title><style>{_CSS}</style></head>"
        f"<body><h1>{html.escape(title)}</h1>\n{body}\n</body></html>\n"
    )


def pyplot() -> Any:
    """matplotlib's pyplot on the Agg backend (no display needed)."""
    return _pyplot()


def figure_png(fig: Any, *, dpi: int = 110) -> bytes:
    """PNG bytes of a matplotlib figure (closed afterwards)."""
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, bbox_inches="tight")
    plt.close(fig)
    return buf.getvalue()


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def wheel_summary(intervals: list[SlipInterval]) -> dict[str, Any]:
    """Per wheel (and lateral): number of intervals, time and displacement lost, by kind."""
    out: dict[str, Any] = {}
    for wheel in ("left", "right"):
        ivs = [iv for iv in intervals if wheel in iv.wheels and iv.kind != "lateral"]
        out[wheel] = {
            "intervals": len(ivs),
            "time_slipping_s": float(sum(iv.duration_s for iv in ivs)),
            "displacement_lost_m": float(
                sum(iv.lost_by_wheel_m[iv.wheels.index(wheel)] for iv in ivs)
            ),
            "by_kind": {k: sum(1 for iv in ivs if iv.kind == k) for k in ("spin", "slide")},
        }
    lat = [iv for iv in intervals if iv.kind == "lateral"]
    out["lateral"] = {
        "intervals": len(lat),
        "time_skidding_s": float(sum(iv.duration_s for iv in lat)),
        "skid_m": float(sum(iv.displacement_lost_m for iv in lat)),
    }
    return out


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        if math.isnan(v):
            return ""
        return f"{v:.6g}"
    return str(v)


class SlipReport:
    """Builds the report folder from a :class:`visiodometry.fusion.fuse.FusionResult`.

    Parameters
    ----------
    result
        The fused run.
    title
        Page title.
    config
        Resolved configuration to store in ``slip.json`` (merged over the result's own).
    """

    def __init__(
        self,
        result: FusionResult,
        *,
        title: str = "Slip report",
        config: dict[str, Any] | None = None,
    ) -> None:
        self.result = result
        self.title = title
        self.config = {**result.config, **(config or {})}
        self.sections: list[ReportSection] = []

    def add_section(self, section: ReportSection) -> None:
        """Append a section to ``report.html`` (after the built-in ones)."""
        self.sections.append(section)

    # ------------------------------------------------------------------ data files

    def slip_json(self) -> dict[str, Any]:
        """The content of ``slip.json``."""
        r = self.result
        t = r.steps
        n = int(t["stamp_ns_end"].shape[0])
        return {
            "format": FORMAT,
            "steps": n,
            "start_ns": int(t["stamp_ns_start"][0]) if n else None,
            "end_ns": int(t["stamp_ns_end"][-1]) if n else None,
            "intervals": [iv.to_dict() for iv in r.intervals],
            "summary": wheel_summary(r.intervals),
            "problems": {"counts": dict(r.problems.counts), "examples": list(r.problems.examples)},
            "input_stretches": [x.to_dict() for x in r.input_stretches],
            "downweighted_steps": r.downweighted_steps,
            "config": plain(self.config, other=str),
        }

    def steps_csv(self) -> str:
        """The content of ``slip_steps.csv``."""
        t = self.result.steps
        end = t["stamp_ns_end"]
        t0 = int(t["stamp_ns_start"][0]) if end.size else 0
        cols = ["stamp_ns", "t_s", *STEP_COLUMNS, *FLAG_COLUMNS]
        lines = [",".join(cols)]
        ts = (end - t0) * 1e-9
        floats = np.stack([np.asarray(t[c], dtype=float) for c in STEP_COLUMNS], axis=1)
        flags = np.stack([np.asarray(t[c], dtype=np.int64) for c in FLAG_COLUMNS], axis=1)
        for i in range(end.size):
            fv = ",".join("" if math.isnan(x) else f"{x:.6g}" for x in floats[i])
            lines.append(
                f"{int(end[i])},{ts[i]:.6f},{fv}," + ",".join(str(int(x)) for x in flags[i])
            )
        return "\n".join(lines) + "\n"

    # ------------------------------------------------------------------ plots

    def trajectory_png(self) -> bytes:
        """The fused path coloured by the larger wheel slip ratio of each step."""
        return figure_png(self.trajectory_figure())

    def trajectory_figure(self) -> Any:
        """The figure of :meth:`trajectory_png` (a matplotlib figure)."""
        plt = _pyplot()
        from matplotlib.collections import LineCollection

        r = self.result
        xy = r.trajectory.poses[:, :2]
        t = r.steps
        ratio = np.fmax(np.abs(windowed_ratio(t, "left")), np.abs(windowed_ratio(t, "right")))
        fig, ax = plt.subplots(figsize=(7, 6))
        if xy.shape[0] > 1:
            segs = np.stack([xy[:-1], xy[1:]], axis=1)
            lc = LineCollection(list(segs), cmap="viridis", linewidths=2)
            lc.set_array(np.nan_to_num(np.minimum(ratio[: segs.shape[0]], 0.5)))
            lc.set_clim(0, 0.5)
            ax.add_collection(lc)
            fig.colorbar(lc, ax=ax, label="|slip ratio| (0.2 s mean, clipped at 0.5)")
            for iv in r.intervals:
                sl = slice(iv.first_step, iv.last_step + 2)
                ax.plot(xy[sl, 0], xy[sl, 1], color=KIND_COLOURS[iv.kind], lw=5, alpha=0.5)
            ax.plot(xy[0, 0], xy[0, 1], "k^", label="start")
            ax.plot(xy[-1, 0], xy[-1, 1], "ks", label="end")
            for kind, colour in KIND_COLOURS.items():
                ax.plot([], [], color=colour, lw=5, alpha=0.5, label=kind)
            # below the axes: a path can pass anywhere inside them
            ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.1), ncol=5, fontsize=8)
        ax.set_aspect("equal", adjustable="datalim")
        ax.autoscale()
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.set_title("Fused trajectory coloured by slip")
        return fig

    def slip_ratio_png(self) -> bytes:
        """Slip ratio per wheel and lateral skid ratio over time, intervals shaded."""
        return figure_png(self.slip_ratio_figure())

    def slip_ratio_figure(self) -> Any:
        """The figure of :meth:`slip_ratio_png` (a matplotlib figure).

        Each panel's scale follows its 0.2 s ratio and the detected intervals' peaks
        (:func:`ratio_limit`), so that a 5 % skid fills its panel instead of a twentieth of
        a fixed +-1; per-step values beyond it (single steps are a few encoder ticks long)
        are clipped.
        """
        plt = _pyplot()
        t = self.result.steps
        end = t["stamp_ns_end"]
        t0 = int(t["stamp_ns_start"][0]) if end.size else 0
        ts = (end - t0) * 1e-9
        fig, axes = plt.subplots(3, 1, figsize=(10, 7), sharex=True, layout="constrained")
        path = np.where(t["path_m"] > 1e-4, t["path_m"], np.nan)
        series = [
            ("left", "left wheel slip ratio", t["ratio_left"], windowed_ratio(t, "left")),
            ("right", "right wheel slip ratio", t["ratio_right"], windowed_ratio(t, "right")),
            ("lateral", "lateral skid per metre", t["skid_m"] / path, windowed_ratio(t, "lateral")),
        ]
        for ax, (which, label, raw, win) in zip(axes, series):
            ax.plot(ts, raw, ".", ms=1.5, color="0.75", label="per step")
            ax.plot(ts, win, color="k", lw=1, label="over 0.2 s")
            ax.set_ylabel(label, fontsize=8)
            lim = ratio_limit(win, self.result.intervals, which)
            ax.set_ylim(-lim, lim)
            ax.axhline(0, color="0.5", lw=0.5)
            ax.grid(alpha=0.3)
        for iv in self.result.intervals:
            a, b = (iv.start_ns - t0) * 1e-9, (iv.end_ns - t0) * 1e-9
            rows = [2] if iv.kind == "lateral" else [0 if w == "left" else 1 for w in iv.wheels]
            for r_ in rows:
                axes[r_].axvspan(a, b, color=KIND_COLOURS[iv.kind], alpha=0.3)
        axes[-1].set_xlabel("time (s)")
        fig.suptitle(
            "Slip over time (shaded: detected intervals; red spin, blue slide, orange lateral)"
        )
        handles, labels = axes[0].get_legend_handles_labels()
        fig.legend(handles, labels, loc="outside lower center", ncol=2, fontsize=8)
        return fig

    # ------------------------------------------------------------------ html

    def _summary_rows(self) -> list[list[Any]]:
        s = wheel_summary(self.result.intervals)
        n = int(self.result.steps["stamp_ns_end"].shape[0])
        rows: list[list[Any]] = [["steps", n]]
        for w in ("left", "right"):
            rows.append(
                [
                    f"{w} wheel: intervals (spin / slide)",
                    f"{s[w]['intervals']} ({s[w]['by_kind']['spin']} / {s[w]['by_kind']['slide']})",
                ]
            )
            rows.append([f"{w} wheel: time slipping (s)", f"{s[w]['time_slipping_s']:.2f}"])
            rows.append(
                [f"{w} wheel: displacement lost (mm)", f"{s[w]['displacement_lost_m'] * 1e3:.1f}"]
            )
        rows.append(["lateral skid intervals", s["lateral"]["intervals"]])
        rows.append(["lateral skid (mm)", f"{s['lateral']['skid_m'] * 1e3:.1f}"])
        rows.append(["wheel factors down-weighted", self.result.downweighted_steps])
        for reason, count in self.result.problems.counts.items():
            rows.append([f"input problem: {reason}", count])
        by_problem: dict[str, list[InputStretch]] = {}
        for x in self.result.input_stretches:
            by_problem.setdefault(x.problem, []).append(x)
        for problem, found in by_problem.items():
            rows.append(
                [
                    f"input problem: {problem}",
                    f"{sum(x.steps for x in found)} steps, "
                    f"{sum(x.duration_s for x in found):.2f} s in {len(found)} stretch(es)",
                ]
            )
        return rows

    def _stretch_section(self, limit: int = 50) -> ReportSection | None:
        """The stretches of steps with an input problem, or ``None`` without any."""
        found = self.result.input_stretches
        if not found:
            return None
        t = self.result.steps
        t0 = int(t["stamp_ns_start"][0]) if t["stamp_ns_start"].size else 0
        rows: list[list[Any]] = [
            [
                f"{(x.start_ns - t0) * 1e-9:.2f}",
                f"{(x.end_ns - t0) * 1e-9:.2f}",
                f"{x.duration_s:.2f}",
                x.steps,
                x.valid_steps,
                x.problem,
            ]
            for x in found[:limit]
        ]
        paragraphs = [
            "Stretches where the exteroceptive input itself was at fault: no slip is "
            "inferred there (a step without a valid exteroceptive motion is not tested; the "
            "wheels carry the estimate). Valid steps: those that still had one (a "
            "one-camera step, say)."
        ]
        if len(found) > limit:
            paragraphs.append(f"The first {limit} of {len(found)} stretches (all in slip.json).")
        header = ["start (s)", "end (s)", "duration (s)", "steps", "valid steps", "problem"]
        return ReportSection(
            "Input problems (not slip)", paragraphs=paragraphs, tables=[("", header, rows)]
        )

    def _interval_rows(self) -> list[list[Any]]:
        t = self.result.steps
        t0 = int(t["stamp_ns_start"][0]) if t["stamp_ns_start"].size else 0
        return [
            [
                f"{(iv.start_ns - t0) * 1e-9:.2f}",
                f"{(iv.end_ns - t0) * 1e-9:.2f}",
                f"{iv.duration_s:.2f}",
                "+".join(iv.wheels),
                iv.kind,
                f"{iv.peak_ratio:+.3f}",
                f"{iv.mean_ratio:+.3f}",
                f"{iv.displacement_lost_m * 1e3:.1f}",
                f"{(iv.detected_ns - iv.start_ns) * 1e-9:.2f}",
            ]
            for iv in self.result.intervals
        ]

    def html(self, images: dict[str, bytes]) -> str:
        """The self-contained page."""
        builtin = [
            ReportSection("Summary", tables=[("", ["quantity", "value"], self._summary_rows())]),
            ReportSection(
                "Slip intervals",
                paragraphs=[
                    "Slip ratio: (encoder - ground) / larger of the two; positive = spin, "
                    "negative = slide. Lateral: skid per metre travelled. Detected after: "
                    "time from the reported start to the detector's decision."
                ],
                tables=[
                    (
                        "",
                        [
                            "start (s)",
                            "end (s)",
                            "duration (s)",
                            "wheels",
                            "kind",
                            "peak ratio",
                            "mean ratio",
                            "lost (mm)",
                            "detected after (s)",
                        ],
                        self._interval_rows(),
                    )
                ],
            ),
            *filter(None, [self._stretch_section()]),
            ReportSection(
                "Plots",
                figures=[
                    ("Fused trajectory coloured by slip", images["trajectory_slip.png"]),
                    ("Slip ratio per wheel over time", images["slip_ratio.png"]),
                ],
            ),
        ]
        return html_page(self.title, [*builtin, *self.sections])

    def write(self, out_dir: str | os.PathLike[str], *, overwrite: bool = False) -> Path:
        """Write the folder atomically; returns its path.

        An earlier slip report there is replaced; anything else only with ``overwrite``
        (:func:`visiodometry.core.atomic.claim_output` says what never is).
        """
        with claim_output(out_dir, SLIP_REPORT, overwrite=overwrite) as out:
            out.staging.mkdir()
            self.write_into(out.staging)
        return Path(out_dir)

    def write_into(self, folder: Path) -> None:
        """Write the report's files into an existing (temporary) folder, for callers that
        assemble a larger output folder atomically themselves."""
        images = {
            "trajectory_slip.png": self.trajectory_png(),
            "slip_ratio.png": self.slip_ratio_png(),
        }
        page = self.html(images)
        (folder / "slip.json").write_text(
            json.dumps(self.slip_json(), indent=2) + "\n", encoding="utf-8"
        )
        (folder / "slip_steps.csv").write_text(self.steps_csv(), encoding="utf-8")
        for name, data in images.items():
            (folder / name).write_bytes(data)
        (folder / "report.html").write_text(page, encoding="utf-8")


def write_slip_report(
    result: FusionResult,
    out_dir: str | os.PathLike[str],
    *,
    title: str = "Slip report",
    sections: list[ReportSection] | None = None,
    config: dict[str, Any] | None = None,
    overwrite: bool = False,
) -> Path:
    """Write the slip report folder (module docstring) for ``result``; ``overwrite`` as
    :meth:`SlipReport.write`."""
    report = SlipReport(result, title=title, config=config)
    for s in sections or []:
        report.add_section(s)
    return report.write(out_dir, overwrite=overwrite)


def ratio_limit(windowed: Array, intervals: list[SlipInterval], which: str) -> float:
    """Half-height of a slip-ratio panel: 1.2 times the largest 0.2 s ratio or detected
    peak of ``which`` (``left``, ``right`` or ``lateral``), at least 0.1 for a wheel (its
    quantisation ripple stays small) and 0.02 for the skid, at most 1.05 for a wheel (a
    slip ratio lies in [-1, 1])."""
    peaks = [
        abs(iv.peak_ratio)
        for iv in intervals
        if (iv.kind == "lateral") == (which == "lateral")
        and (which == "lateral" or which in iv.wheels)
    ]
    finite = np.abs(np.asarray(windowed, dtype=float))
    finite = finite[np.isfinite(finite)]
    largest = max([float(finite.max()) if finite.size else 0.0, *peaks])
    if which == "lateral":
        return max(1.2 * largest, 0.02)
    return min(max(1.2 * largest, 0.1), 1.05)


def windowed_ratio(t: dict[str, Any], which: str, n: int = 5, min_m: float = 3e-3) -> Array:
    """Slip ratio of centred ``n``-step sums (``slip_ratio`` of the summed distances; for
    ``lateral`` summed skid over summed path); NaN where less than ``min_m`` was travelled,
    since the ratio of two quantisation-sized numbers means nothing."""
    k = np.ones(n)

    def run_sum(a: Array) -> Array:
        return np.asarray(np.convolve(np.nan_to_num(np.asarray(a, dtype=float)), k, mode="same"))

    if which == "lateral":
        num, den = run_sum(t["skid_m"]), run_sum(t["path_m"])
        return np.asarray(np.where(den > min_m, num / np.where(den > 0, den, 1.0), np.nan))
    enc, gnd = run_sum(t[f"encoder_{which}_m"]), run_sum(t[f"ground_{which}_m"])
    moved = np.maximum(np.abs(enc), np.abs(gnd)) > min_m
    return np.asarray(np.where(moved, kinematics.slip_ratio(enc, gnd), np.nan))


def _section_html(s: ReportSection) -> str:
    parts = [f"<section><h2>{html.escape(s.title)}</h2>"]
    parts.extend(f"<p>{html.escape(p)}</p>" for p in s.paragraphs)
    for caption, header, rows in s.tables:
        parts.append("<table>")
        if caption:
            parts.append(f"<caption>{html.escape(caption)}</caption>")
        parts.append("<tr>" + "".join(f"<th>{html.escape(str(h))}</th>" for h in header) + "</tr>")
        for row in rows:
            parts.append(
                "<tr>" + "".join(f"<td>{html.escape(_fmt(c))}</td>" for c in row) + "</tr>"
            )
        parts.append("</table>")
    for caption, png in s.figures:
        data = base64.b64encode(png).decode("ascii")
        parts.append(
            f'<figure><img alt="{html.escape(caption)}" src="data:image/png;base64,{data}">'
            f"<figcaption>{html.escape(caption)}</figcaption></figure>"
        )
    if s.raw_html:
        parts.append(s.raw_html)
    parts.append("</section>")
    return "\n".join(parts)


_CSS = (
    "body{font-family:sans-serif;max-width:1100px;margin:2em auto;color:#222}"
    "table{border-collapse:collapse;margin:1em 0}"
    "td,th{border:1px solid #ccc;padding:3px 8px;text-align:right}"
    "th{background:#f3f3f3}img{max-width:100%}figcaption{color:#555;font-size:90%}"
)
