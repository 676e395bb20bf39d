"""The end-pose survey (paper §4.1, fig. 5) on constructed quadrilaterals with noise."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from visiodometry.core import se2
from visiodometry.core.errors import InputError
from visiodometry.datasets import (
    DataError,
    SurveyLengths,
    read_survey,
    survey_end_pose,
    write_survey,
)
from visiodometry.datasets.survey import PAIRS, parse_survey

HALF = 0.165  # markers beside wheels 0.33 m apart


def markers(end_pose: np.ndarray, half: float = HALF) -> dict[str, np.ndarray]:
    pts = {"SL": np.array([0.0, half]), "SR": np.array([0.0, -half])}
    for side, y in (("L", half), ("R", -half)):
        pts["E" + side] = se2.compose(end_pose, np.array([0.0, y, 0.0]))[:2]
    return pts


@pytest.mark.parametrize(
    "end_pose",
    [np.array([1.2, 0.3, 0.4]), np.array([0.08, -0.05, -0.15]), np.array([-0.6, 0.9, 2.5])],
)
def test_exact_lengths_give_the_exact_end_pose(end_pose: np.ndarray) -> None:
    lengths = SurveyLengths.from_points(markers(end_pose))
    prior = end_pose + np.array([0.02, -0.02, 0.05])  # a rough odometry estimate
    res = survey_end_pose(lengths, prior_end_pose=prior)
    np.testing.assert_allclose(res.end_pose, end_pose, atol=1e-9)
    np.testing.assert_allclose(res.residuals_m, 0.0, atol=1e-9)


def test_noisy_lengths_are_adjusted_within_their_uncertainty() -> None:
    # 1 mm tape readings (the paper's survey: about 1 mm and 0.25 degrees): the error of
    # the adjusted end pose follows its covariance (mean Mahalanobis^2 about 3 over trials).
    rng = np.random.default_rng(4)
    end = np.array([0.05, 0.12, -0.11])
    exact = SurveyLengths.from_points(markers(end)).vector()
    d2 = []
    for _ in range(300):
        noisy = exact + rng.normal(0.0, 1e-3, 6)
        res = survey_end_pose(SurveyLengths(dict(zip(PAIRS, noisy)), 1e-3), prior_end_pose=end)
        e = res.end_pose - end
        e[2] = float(se2.wrap_angle(e[2]))
        d2.append(float(e @ np.linalg.solve(res.cov, e)))
        assert abs(res.rms_m) < 5e-3
    assert 2.4 < float(np.mean(d2)) < 3.6
    # least squares: the residuals are measured minus adjusted lengths, and orthogonal to
    # every change of the five free coordinates (half axle, EL, ER) to first order
    noisy = exact + rng.normal(0.0, 1e-3, 6)
    res = survey_end_pose(SurveyLengths(dict(zip(PAIRS, noisy))), prior_end_pose=end)

    def lengths(x: np.ndarray) -> np.ndarray:
        pts = {
            "SL": np.array([0.0, x[0]]),
            "SR": np.array([0.0, -x[0]]),
            "EL": x[1:3],
            "ER": x[3:5],
        }
        return np.array([np.linalg.norm(pts[a] - pts[b]) for a, b in PAIRS])

    p = res.points
    x0 = np.array([p["SL"][1], *p["EL"], *p["ER"]])
    np.testing.assert_allclose(res.residuals_m, noisy - lengths(x0), atol=1e-12)
    J = np.array([(lengths(x0 + h) - lengths(x0 - h)) / 2e-7 for h in np.eye(5) * 1e-7]).T
    assert np.abs(J.T @ res.residuals_m).max() < 1e-9


def test_prior_chooses_between_mirror_solutions() -> None:
    end = np.array([-0.3, 0.2, 0.7])  # behind the start axle
    lengths = SurveyLengths.from_points(markers(end))
    ahead = survey_end_pose(lengths)
    assert ahead.end_pose[0] > 0  # without a prior the end is taken to be ahead
    behind = survey_end_pose(lengths, prior_end_pose=[-0.25, 0.2, 0.6])
    np.testing.assert_allclose(behind.end_pose, end, atol=1e-9)


def test_survey_file_round_trip_and_bad_input(tmp_path: Path) -> None:
    lengths = SurveyLengths.from_points(markers(np.array([0.5, 0.1, 0.2])))
    path = tmp_path / "lengths.csv"
    write_survey(path, lengths)
    back = read_survey(path)
    np.testing.assert_allclose(back.vector(), lengths.vector(), atol=1e-6)
    with pytest.raises(DataError, match="line 1: expected the header from,to,length_m"):
        parse_survey("a,b\n")
    with pytest.raises(DataError, match="line 2: markers must be among"):
        parse_survey("from,to,length_m\nSL,XX,1\n")
    with pytest.raises(DataError, match="line 3: length SR-SL given twice"):
        parse_survey("from,to,length_m\nSL,SR,0.3\nSR,SL,0.3\n")
    with pytest.raises(DataError, match="missing lengths"):
        parse_survey("from,to,length_m\nSL,SR,0.3\n")
    with pytest.raises(DataError, match="line 2: length_m must be a number"):
        parse_survey("from,to,length_m\nSL,SR,abc\n")
    with pytest.raises(InputError, match="not one of the six lengths"):
        SurveyLengths({("SL", "SL"): 1.0})
    with pytest.raises(DataError, match="survey file not found"):
        read_survey(tmp_path / "none.csv")
