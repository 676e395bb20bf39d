"""The demo's report page and figures, on short generated runs instead of the whole demo."""

from __future__ import annotations

from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

from tests._plots import data_under_legends
from tests.fusion.synthetic import generate_run
from visiodometry.app import demo_figures, demo_report
from visiodometry.app.demo_results import DemoResults
from visiodometry.core import se2
from visiodometry.core.rig import default_rig, perturbed
from visiodometry.fusion.fuse import fuse_run
from visiodometry.fusion.metrics import trajectory_metrics


def _run(seed: int, *, slip: bool) -> tuple[Any, Any]:
    """A generated run fused, as the demo's run results: poses of every method, truth."""
    run = generate_run(duration_s=20, seed=seed, slip=slip, invalid_fraction=0.0, drop_fraction=0.0)
    s = run.samples
    fused = fuse_run(
        run.wheels, run.steps, stamps_ns=s.stamps_ns, left_rad=s.left_rad, right_rad=s.right_rad
    )
    truth = run.truth_poses
    poses = {
        "vis": se2.accumulate(truth[0], run.steps.motion),
        "wheels": se2.accumulate(truth[0], np.nan_to_num(fused.wheel_motion)),
        "fused": se2.compose(
            np.broadcast_to(truth[0], truth.shape),
            se2.between(fused.trajectory.poses[:1], fused.trajectory.poses),
        ),
    }

    def metrics() -> dict[str, Any]:
        return {m: trajectory_metrics(p, truth) for m, p in poses.items()}

    result = SimpleNamespace(
        truth=truth,
        poses=poses,
        stamps_ns=run.truth_stamps_ns,
        fusion=fused,
        metrics=metrics,
    )
    return result, run.events


@pytest.fixture(scope="module")
def results() -> DemoResults:
    """What the demo's report needs, from three 20 s generated runs (a few seconds)."""
    res = DemoResults(seed=0)
    for name, seed, slip in (("paper-run1", 1, False), ("paper-run2", 2, False), ("slip", 3, True)):
        res.runs[name], res.labels[name] = _run(seed, slip=slip)
    res.nominal = default_rig()
    res.truth = perturbed(res.nominal, "T_robot_vis.x_m", 2e-3)
    res.rig = res.truth.with_values(uncertainty={"T_robot_vis.x_m": 1e-4})
    res.tape = SimpleNamespace(
        calibration=SimpleNamespace(
            residual_stats=lambda: {"marks": 400, "placements": 10, "rms_px": 0.04}
        )
    )
    res.joint = SimpleNamespace(
        steps=1900, joint=SimpleNamespace(residual_stats=lambda: {"outliers": 0})
    )
    res.slip_scores = SimpleNamespace(n_events=1, matched=1, false_alarms=0, attribution=1.0)
    res.timings_s = {"total": 1.0}
    return res


def test_ground_plots_show_how_far_apart_the_paths_are(results: DemoResults) -> None:
    # issue 11 section 6: at the scale of the paths the methods lie on top of each other;
    # the error panel below (log scale) separates wheel odometry's millimetres from
    # visiodometry's tenths
    names = ("paper-run1", "paper-run2")
    fig = demo_figures.ground_figure(results, names)
    fig.canvas.draw()
    for j, name in enumerate(names):
        r = results.runs[name]
        paths, errors = fig.axes[j], fig.axes[len(names) + j]
        assert errors.get_yscale() == "log" and "error" in errors.get_ylabel()
        lines = {ln.get_label(): ln for ln in paths.get_lines()}
        err_lines = dict(zip(("wheels", "vis", "fused"), errors.get_lines()))
        d = demo_figures.distance_m(r.truth)
        for m, ln in err_lines.items():
            # what is drawn is each method's position error (mm) over the distance (m)
            e_mm = np.linalg.norm(r.poses[m][:, :2] - r.truth[:, :2], axis=1) * 1e3
            np.testing.assert_allclose(ln.get_xdata(), d)
            np.testing.assert_allclose(ln.get_ydata()[1:], e_mm[1:], rtol=1e-12)

        # at the end, the wheels' error (mm) and visiodometry's (tenths) are lines well apart
        wheels_mm, vis_mm = err_lines["wheels"].get_ydata()[-1], err_lines["vis"].get_ydata()[-1]
        assert wheels_mm > 3 * vis_mm, (name, wheels_mm, vis_mm)
        ends = errors.transData.transform([(d[-1], wheels_mm), (d[-1], vis_mm)])
        gap_px = ends[0, 1] - ends[1, 1]
        assert gap_px > 10 * err_lines["wheels"].get_linewidth(), (name, gap_px)
        assert "visiodometry" in lines and "wheel odometry" in lines and "fused" in lines


def test_no_legend_covers_data(results: DemoResults) -> None:
    # issue 11 section 6: the run-2 heading legend covered the wheel odometry's line
    from visiodometry.app.slip_report import SlipReport

    figures = {
        "ground": demo_figures.ground_figure(results, ("paper-run1", "paper-run2")),
        "ground slip": demo_figures.ground_figure(results, ("slip",)),
        "pose errors": demo_figures.pose_error_figure(results, ("paper-run1", "paper-run2")),
        "slip trajectory": SlipReport(results.runs["slip"].fusion).trajectory_figure(),
        "slip ratio": SlipReport(results.runs["slip"].fusion).slip_ratio_figure(),
    }
    for name, fig in figures.items():
        assert fig.legends or any(ax.get_legend() for ax in fig.axes), name
        assert data_under_legends(fig) == [], name


def test_report_page_links_the_slip_report(results: DemoResults) -> None:
    page = demo_report.report_html(results)
    assert '<a href="slip/report.html">' in page
    assert page.count("data:image/png;base64,") == 4
    assert "um apart" in page  # the caption says how far visiodometry and fused are apart
