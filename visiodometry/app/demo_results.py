"""What the demo measured (:class:`DemoResults`) and the figures made of it: the report's
plain data (:func:`summary`, ``summary.json``) and the demo's targets (:func:`targets`).

Shared by the demo's workflow (:mod:`visiodometry.app.demo`) and its report page
(:mod:`visiodometry.app.demo_report`), which import this and not each other.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

#: The paper's percentage heading errors (§4.2): visiodometry and wheel odometry.
PAPER_HEADING_PCT = {
    "paper-run1": {"vis": 4.1, "wheels": 2.1},
    "paper-run2": {"vis": 2.1, "wheels": 0.5},
}


@dataclass
class DemoResults:
    """Everything the report shows."""

    seed: int
    quick: bool = False
    nominal: Any = None
    truth: Any = None
    rig: Any = None
    tape: Any = None
    joint: Any = None
    runs: dict[str, Any] = field(default_factory=dict)  # name -> PipelineResult
    labels: dict[str, Any] = field(default_factory=dict)
    slip_scores: Any = None
    shifts: dict[str, dict[str, float]] = field(default_factory=dict)
    timings_s: dict[str, float] = field(default_factory=dict)


def summary(res: DemoResults) -> dict[str, Any]:
    """Every figure of the report as plain data (``summary.json``)."""
    from visiodometry.core.rig import rig_to_dict

    runs: dict[str, Any] = {}
    for name, result in res.runs.items():
        metrics = {m: v.to_dict() for m, v in result.metrics().items()}
        runs[name] = {
            "steps": len(result.steps),
            "invalid_visiodometry_steps": int((~result.steps.valid).sum()),
            "metrics": metrics,
            "paper_heading_pct": PAPER_HEADING_PCT.get(name),
        }
        if name == "slip" and result.fusion is not None:
            runs[name]["slip_intervals"] = [i.to_dict() for i in result.fusion.intervals]
            runs[name]["slip_labels"] = [
                {
                    "start_ns": lab.start_ns,
                    "end_ns": lab.end_ns,
                    "wheel": lab.wheel,
                    "kind": lab.kind,
                    "slip_ratio": lab.slip_ratio,
                }
                for lab in res.labels[name]
            ]
            if res.slip_scores is not None:
                runs[name]["slip_scores"] = res.slip_scores.to_dict()
    return {
        "format": "visiodometry-demo/1",
        "seed": res.seed,
        "quick": res.quick,
        "targets": targets(res),
        "runs": runs,
        "calibration": {
            "nominal": rig_to_dict(res.nominal),
            "calibrated": rig_to_dict(res.rig),
            "true": rig_to_dict(res.truth),
            "tape_residuals": res.tape.calibration.residual_stats(),
            "joint_residuals": res.joint.joint.residual_stats(),
        },
        "shift_estimation": res.shifts,
        "timings_s": res.timings_s,
    }


def targets(res: DemoResults) -> dict[str, Any]:
    """The demo's targets (visiodometry <= 0.25 % heading error on both paper runs, fused
    no worse than the better of visiodometry and wheels, every slip event found, no false
    one) and whether they were met."""
    out: dict[str, Any] = {}
    for name in ("paper-run1", "paper-run2"):
        if name not in res.runs:
            continue
        m = res.runs[name].metrics()
        vis, wheels, fused = (m[k].heading_error_pct for k in ("vis", "wheels", "fused"))
        out[name] = {
            "vis_heading_pct": vis,
            "vis_within_0.25pct": bool(vis <= 0.25),
            "fused_heading_pct": fused,
            # equal to within the rounding of the table (0.001 percentage points)
            "fused_no_worse_than_best": bool(fused <= min(vis, wheels) + 1e-3),
        }
    if res.slip_scores is not None:
        s = res.slip_scores
        out["slip"] = {
            "events": s.n_events,
            "found": s.matched,
            "false_alarms": s.false_alarms,
            "all_found_none_false": bool(s.matched == s.n_events and s.false_alarms == 0),
            "right_wheel_and_kind": s.attribution,
        }
    return out
