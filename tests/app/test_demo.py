"""``visiodometry demo`` end to end."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import pytest

from visiodometry.app import cli
from visiodometry.core.rig import load_rig


@pytest.fixture(scope="module")
def demo_folder(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("demo") / "report"
    # the quick configuration (demo.QUICK_S): the same workflow and targets on shortened
    # runs; the full runs' figures are measured by tests/bench/bench_pipeline.py
    assert cli.main(["demo", "-o", str(out), "--quiet", "--quick"]) == 0
    return out


def test_demo_reproduces_and_beats_the_paper(demo_folder: Path) -> None:
    summary = json.loads((demo_folder / "summary.json").read_text())
    runs = summary["runs"]
    for name in ("paper-run1", "paper-run2"):
        m = runs[name]["metrics"]
        # The targets: visiodometry within 0.25 % of the angle turned (ten times the
        # paper's 2.1-4.1 %), and the fused estimate no worse than the better of the two.
        assert m["vis"]["heading_error_pct"] <= 0.25
        best = min(m["vis"]["heading_error_pct"], m["wheels"]["heading_error_pct"])
        assert m["fused"]["heading_error_pct"] <= best + 1e-3
        # Both runs turn about 360 degrees over 4 m: a few millimetres at the end at most.
        assert m["fused"]["end_translation_m"] < 5e-3
    assert summary["quick"] is True
    scores = runs["slip"]["slip_scores"]
    # the quick slip run keeps four of the seven events: a spin of either wheel, a slide
    # and the lateral skid
    kinds = {(lab["wheel"], lab["kind"]) for lab in runs["slip"]["slip_labels"]}
    assert kinds == {("left", "spin"), ("right", "slide"), ("right", "spin"), ("both", "lateral")}
    assert scores["matched"] == scores["n_events"] == 4
    assert scores["false_alarms"] == 0 and scores["attribution"] == 1.0
    assert all(
        summary["targets"][r][k]
        for r in summary["targets"]
        for k in summary["targets"][r]
        if isinstance(summary["targets"][r][k], bool)
    )


def test_demo_calibrates_close_to_the_truth(demo_folder: Path) -> None:
    cal = summary_calibration(demo_folder)
    est, true = cal["calibrated"]["wheels"], cal["true"]["wheels"]
    # Joint calibration over a 78 s drive: radii and wheelbase to 0.05 %, mounting to 0.5 mm.
    for key in ("radius_left_m", "radius_right_m", "wheelbase_m"):
        assert abs(est[key] / true[key] - 1) < 5e-4, key
    te, tt = cal["calibrated"]["T_robot_vis"], cal["true"]["T_robot_vis"]
    assert math.hypot(te["x_m"] - tt["x_m"], te["y_m"] - tt["y_m"]) < 5e-4
    assert abs(te["yaw_rad"] - tt["yaw_rad"]) < math.radians(0.05)
    rig = load_rig(demo_folder / "rig.yaml")
    assert rig.uncertainty["wheels.wheelbase_m"] > 0


def test_demo_writes_a_report_and_deletes_its_recordings(demo_folder: Path) -> None:
    names = {p.name for p in demo_folder.iterdir()}
    assert {"report.html", "summary.json", "rig.yaml", "paper-run1", "paper-run2", "slip"} <= names
    assert "recordings" not in names
    page = (demo_folder / "report.html").read_text()
    assert page.count("data:image/png;base64,") >= 4 and "4.1" in page
    assert '<a href="slip/report.html">' in page
    assert (demo_folder / "slip" / "report.html").exists()
    assert (demo_folder / "paper-run2" / "trajectory_fused.tum").exists()


def summary_calibration(folder: Path) -> dict[str, Any]:
    return dict(json.loads((folder / "summary.json").read_text())["calibration"])
