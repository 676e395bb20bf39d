"""The slip report folder: files, contents, extra sections, atomic replacement."""

from __future__ import annotations

import base64
import csv
import json
from dataclasses import replace
from functools import lru_cache
from pathlib import Path

import numpy as np
import pytest

from tests.fusion.synthetic import generate_run
from visiodometry.app.slip_report import (
    ReportSection,
    SlipReport,
    figure_png,
    ratio_limit,
    windowed_ratio,
    write_slip_report,
)
from visiodometry.fusion.fuse import FusionResult, fuse_run
from visiodometry.fusion.steps import InputStretch

PNG = b"\x89PNG\r\n\x1a\n"


@lru_cache(maxsize=1)
def _result() -> FusionResult:
    run = generate_run(duration_s=40, seed=1)
    s = run.samples
    return fuse_run(
        run.wheels, run.steps, stamps_ns=s.stamps_ns, left_rad=s.left_rad, right_rad=s.right_rad
    )


def test_report_folder(tmp_path: Path) -> None:
    res = _result()
    assert res.intervals
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots()
    ax.plot([0, 1], [0, 1])
    extra = ReportSection(
        "Trajectory comparison <b>",
        paragraphs=["fused vs wheels & vis"],
        tables=[("errors", ["method", "ATE (mm)"], [["fused", 1.25], ["wheels", 80.0]])],
        figures=[("comparison", figure_png(fig))],
    )
    out = write_slip_report(res, tmp_path / "slip", sections=[extra], config={"run": "test"})
    names = sorted(p.name for p in out.iterdir())
    assert names == [
        ".visiodometry-output.json",  # the marker that makes it replaceable by the next report
        "report.html",
        "slip.json",
        "slip_ratio.png",
        "slip_steps.csv",
        "trajectory_slip.png",
    ]
    data = json.loads((out / "slip.json").read_text())
    assert data["format"] == "visiodometry-slip/1"
    assert len(data["intervals"]) == len(res.intervals)
    assert data["config"]["run"] == "test" and data["config"]["mode"] == "fixed_lag"
    assert set(data["summary"]) == {"left", "right", "lateral"}
    iv = data["intervals"][0]
    assert {
        "start_ns",
        "end_ns",
        "wheels",
        "kind",
        "peak_ratio",
        "mean_ratio",
        "displacement_lost_m",
    } <= set(iv)
    with open(out / "slip_steps.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == len(res.steps["d2"])
    assert {
        "t_s",
        "d2",
        "p_value",
        "slip_left_m",
        "slip_right_m",
        "skid_m",
        "slip_left",
        "skid",
    } <= set(rows[0])
    flagged = sum(int(r["slip_left"]) + int(r["slip_right"]) + int(r["skid"]) for r in rows)
    assert flagged > 0
    for name in ("slip_ratio.png", "trajectory_slip.png"):
        assert (out / name).read_bytes().startswith(PNG)
    page = (out / "report.html").read_text()
    assert page.count("data:image/png;base64,") == 3  # two built-in plots + the extra one
    assert "Trajectory comparison &lt;b&gt;" in page and "fused vs wheels &amp; vis" in page
    assert 'src="http' not in page  # self-contained
    first = page.split("data:image/png;base64,")[1].split('"')[0]
    assert base64.b64decode(first).startswith(PNG)


def test_input_problems_are_listed_apart_from_slip() -> None:
    # stretches whose exteroceptive input was at fault (a frozen camera): in slip.json,
    # the summary table and a section of their own; a clean run has neither
    res = _result()
    assert "input problem" not in SlipReport(res).html(_NO_IMAGES).lower()
    t0 = int(res.steps["stamp_ns_start"][0])
    frozen = InputStretch("camera frozen: right", t0 + 2 * 10**9, t0 + 4 * 10**9, 50, 99, 50)
    report = SlipReport(replace(res, input_stretches=[frozen]))
    (entry,) = report.slip_json()["input_stretches"]
    assert entry == {
        "problem": "camera frozen: right",
        "start_ns": t0 + 2 * 10**9,
        "end_ns": t0 + 4 * 10**9,
        "duration_s": 2.0,
        "first_step": 50,
        "last_step": 99,
        "steps": 50,
        "valid_steps": 50,
    }
    page = report.html(_NO_IMAGES)
    assert "Input problems (not slip)" in page
    assert "<td>2.00</td><td>4.00</td><td>2.00</td><td>50</td><td>50</td>" in page
    assert "input problem: camera frozen: right</td><td>50 steps, 2.00 s in 1 stretch(es)" in page


_NO_IMAGES = {"trajectory_slip.png": PNG, "slip_ratio.png": PNG}


def test_report_is_replaced_atomically(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    res = _result()
    out = write_slip_report(res, tmp_path / "slip")
    before = (out / "slip.json").read_text()

    def broken(self: SlipReport) -> str:
        raise RuntimeError("disk full")

    monkeypatch.setattr(SlipReport, "steps_csv", broken)
    with pytest.raises(RuntimeError, match="disk full"):
        write_slip_report(res, tmp_path / "slip")
    assert (out / "slip.json").read_text() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["slip"]


def test_slip_panels_scale_to_the_data() -> None:
    # issue 11 section 6: a 5 % lateral skid was a twentieth of a panel fixed at +-1
    run = generate_run(duration_s=30, seed=2, kinds=("lateral",), events_per_minute=4)
    s = run.samples
    res = fuse_run(
        run.wheels, run.steps, stamps_ns=s.stamps_ns, left_rad=s.left_rad, right_rad=s.right_rad
    )
    injected = max(abs(e.slip_ratio) for e in run.events)
    assert any(iv.kind == "lateral" for iv in res.intervals)
    fig = SlipReport(res).slip_ratio_figure()
    left, right, lateral = fig.axes[:3]
    skid = np.nanmax(np.abs(windowed_ratio(res.steps, "lateral")))
    assert skid == pytest.approx(injected, rel=0.05)  # measured over 0.2 s
    low, high = lateral.get_ylim()
    assert low == -high and skid < high <= 1.2 * skid + 1e-12  # it fills its half-panel
    for ax, wheel in ((left, "left"), (right, "right")):
        ratio = np.nanmax(np.abs(windowed_ratio(res.steps, wheel)))
        assert ratio < ax.get_ylim()[1] <= 1.05  # a slip ratio lies in [-1, 1]
    # the scale of a 5 % skid, of a quiet panel, of a wheel that slides fully
    assert ratio_limit(np.array([0.0, 0.05, np.nan]), [], "lateral") == pytest.approx(0.06)
    assert ratio_limit(np.full(3, 1e-3), [], "lateral") == 0.02
    assert ratio_limit(np.full(3, 1e-3), [], "left") == 0.1
    assert ratio_limit(np.array([-1.0]), [], "left") == 1.05
