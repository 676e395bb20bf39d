"""ATE and RPE against evo itself (the ``test`` extra pins it): its Python API on TUM text the
project writes, its command line once on a ``smooth`` run's folder, and ``metrics.json``
against ``visiodometry evaluate`` on the same folder (issue 11, section 3)."""

from __future__ import annotations

import copy
import io
import json
import math
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from visiodometry.core import se2
from visiodometry.core.errors import InputError
from visiodometry.datasets.trajectory import Trajectory, parse_tum, tum_text
from visiodometry.fusion.metrics import (
    ALIGNMENTS,
    EVO_EQUIVALENTS,
    ape_translation,
    path_pairs,
    rpe_translation,
    trajectory_metrics,
)

evo_metrics = pytest.importorskip("evo.core.metrics", reason="evo (the test extra) is the oracle")
from evo.core import filters  # noqa: E402
from evo.core.geometry import GeometryException  # noqa: E402
from evo.main_ape import ape as evo_ape  # noqa: E402
from evo.main_rpe import rpe as evo_rpe  # noqa: E402
from evo.tools import file_interface  # noqa: E402

T0_NS = 1_700_000_000_000_000_000
PERIOD_NS = 40_000_000  # 25 Hz
REL = 1e-6  # the agreement asked for; the values agree to about 1e-12 here

EVO_ALIGN: dict[str, dict[str, bool]] = {
    "none": {},
    "origin": {"align_origin": True},
    "se2": {"align": True},
    "sim2": {"align": True, "correct_scale": True},
    "scale": {"correct_scale": True},
}


def _from_twists(start: tuple[float, float, float], twists: np.ndarray) -> np.ndarray:
    return se2.accumulate(np.array(start), se2.expmap(twists))


def _estimate(gt: np.ndarray, *, scale: float, yaw_per_m: float, seed: int) -> np.ndarray:
    # odometry-like: every step of the truth, a little too long and turning a little, plus
    # noise, integrated from the truth's start
    rng = np.random.default_rng(seed)
    steps = se2.between(gt[:-1], gt[1:])
    dist = np.hypot(steps[:, 0], steps[:, 1])
    steps[:, :2] *= scale
    steps[:, 2] += yaw_per_m * dist + rng.normal(0.0, 2e-4, dist.size)
    return se2.accumulate(gt[0], steps)


def _straight() -> tuple[np.ndarray, np.ndarray]:
    # 4 m at 0.25 m/s; the motion capture's 0.3 mm noise keeps the truth off a perfect
    # line, where evo's 3-D Umeyama fit refuses (module docstring of visiodometry.fusion.metrics)
    n = 400
    twists = np.tile([0.01, 0.0, 0.0], (n, 1))
    gt = _from_twists((1.0, -2.0, 0.3), twists)
    est = _estimate(gt, scale=1.01, yaw_per_m=0.004, seed=1)
    gt[:, :2] += np.random.default_rng(2).normal(0.0, 3e-4, gt[:, :2].shape)
    return est, gt


def _curved() -> tuple[np.ndarray, np.ndarray]:
    # an S-curve of 6 m with two stops (repeated poses: plateaus of the path length)
    v = np.concatenate([np.full(250, 0.012), np.zeros(25), np.full(250, 0.012), np.zeros(25)])
    w = np.concatenate([np.full(275, 0.02), np.full(275, -0.015)]) * (v > 0)
    gt = _from_twists((0.5, 0.5, -1.0), np.column_stack((v, np.zeros_like(v), w)))
    return _estimate(gt, scale=0.995, yaw_per_m=-0.01, seed=3), gt


def _square() -> tuple[np.ndarray, np.ndarray]:
    # the paper's run 1 (§4.2): four 1 m legs at 0.1 m/s, a spot turn of 351.3 / 4 degrees
    # after each at 0.35 rad/s, 25 Hz
    turn = math.radians(351.3 / 4)
    n_turn = round(turn / (0.35 / 25))
    leg = [[0.004, 0.0, 0.0]] * 250 + [[0.0, 0.0, turn / n_turn]] * n_turn
    gt = _from_twists((0.0, 0.0, 0.0), np.array(leg * 4))
    return _estimate(gt, scale=1.005, yaw_per_m=0.02, seed=4), gt


# steps of exactly 0.1 m (Pythagorean directions, so that the 9-decimal positions are exact
# decimals): in exact arithmetic every 10 steps are exactly 1 m, the delta's knife edge
_QUADRANT = [(10, 0), (8, 6), (6, 8)]
_DIRS = np.array(
    sorted(
        ((x, y) for a, b in _QUADRANT for x, y in ((a, b), (-b, a), (-a, -b), (b, -a))),
        key=lambda d: math.atan2(d[1], d[0]),
    )
)  # 12 directions, counter-clockwise


def _knife_path(seed: int, n: int = 300) -> np.ndarray:
    k = np.cumsum(np.random.default_rng(seed).choice([-1, 0, 0, 1], n)) % 12
    d = _DIRS[k]
    xy = np.vstack(([0, 0], np.cumsum(d, axis=0))) * 0.01 + [1.0, 2.0]
    th = np.arctan2(d[:, 1], d[:, 0])
    return np.column_stack((xy, np.append(th, th[-1])))


def _knife_edge() -> tuple[np.ndarray, np.ndarray]:
    return _knife_path(1), _knife_path(2)  # both paths on the knife edge, for either pairing


def _mirrored() -> tuple[np.ndarray, np.ndarray]:
    # the curved run's estimate mirrored (a camera's sign error): evo's --align fits it
    # turned over
    est, gt = _curved()
    return est * [1.0, -1.0, -1.0], gt


CASES = {
    "straight": _straight,
    "curved": _curved,
    "square": _square,
    "knife_edge": _knife_edge,
    "mirrored": _mirrored,
}


def _tum(poses: np.ndarray) -> str:
    return tum_text(Trajectory(T0_NS + PERIOD_NS * np.arange(len(poses)), poses))


@pytest.fixture(scope="module")
def cases() -> dict[str, dict[str, Any]]:
    """Per case: the TUM text of estimate and truth, as the project reads them and as evo
    reads them (from the same text, as it reads a file)."""
    out = {}
    for name, make in CASES.items():
        est, gt = make()
        texts = (_tum(est), _tum(gt))
        out[name] = {
            "est": parse_tum(texts[0]).poses,
            "gt": parse_tum(texts[1]).poses,
            "evo_est": file_interface.read_tum_trajectory_file(io.StringIO(texts[0])),
            "evo_gt": file_interface.read_tum_trajectory_file(io.StringIO(texts[1])),
        }
    return out


def _close(mine: np.ndarray, theirs: np.ndarray) -> None:
    assert mine.shape == theirs.shape
    np.testing.assert_allclose(mine, theirs, rtol=REL, atol=1e-12)


@pytest.mark.parametrize("alignment", ALIGNMENTS)
@pytest.mark.parametrize("case", list(CASES))
def test_ape_matches_evo(cases: dict[str, dict[str, Any]], case: str, alignment: str) -> None:
    c = cases[case]
    result = evo_ape(
        copy.deepcopy(c["evo_gt"]),
        copy.deepcopy(c["evo_est"]),
        evo_metrics.PoseRelation.translation_part,
        **EVO_ALIGN[alignment],
    )
    mine = ape_translation(c["est"], c["gt"], alignment=alignment)
    _close(mine, result.np_arrays["error_array"])
    rmse = float(np.sqrt(np.mean(mine**2)))
    assert rmse == pytest.approx(result.stats["rmse"], rel=REL)
    assert rmse > 1e-4  # a real error, not two zeros


@pytest.mark.parametrize("all_pairs", [False, True])
@pytest.mark.parametrize("from_reference", [False, True])
@pytest.mark.parametrize("case", list(CASES))
def test_rpe_matches_evo_pairs_and_errors(
    cases: dict[str, dict[str, Any]], case: str, from_reference: bool, all_pairs: bool
) -> None:
    c = cases[case]
    metric = evo_metrics.RPE(
        evo_metrics.PoseRelation.translation_part,
        delta=1.0,
        delta_unit=evo_metrics.Unit.meters,
        all_pairs=all_pairs,
        pairs_from_reference=from_reference,
    )
    metric.process_data((c["evo_gt"], c["evo_est"]))
    pairs = path_pairs(c["gt"] if from_reference else c["est"], 1.0, all_pairs=all_pairs)
    assert [j for _, j in pairs] == metric.delta_ids
    assert pairs[0][0] == 0  # evo's pair list starts at pose 0
    err = rpe_translation(
        c["est"], c["gt"], pairs_from_reference=from_reference, all_pairs=all_pairs
    )
    _close(err, metric.error)
    assert float(np.sqrt(np.mean(err**2))) == pytest.approx(
        metric.get_statistic(evo_metrics.StatisticsType.rmse), rel=REL
    )


@pytest.mark.parametrize("alignment", ALIGNMENTS)
@pytest.mark.parametrize("case", ["curved", "square", "mirrored"])
def test_rpe_after_alignment_matches_evo(
    cases: dict[str, dict[str, Any]], case: str, alignment: str
) -> None:
    # (not on the knife edge: an alignment's rounding may move a pair there, in evo too)
    c = cases[case]
    result = evo_rpe(
        copy.deepcopy(c["evo_gt"]),
        copy.deepcopy(c["evo_est"]),
        evo_metrics.PoseRelation.translation_part,
        delta=1.0,
        delta_unit=evo_metrics.Unit.meters,
        **EVO_ALIGN[alignment],
    )
    _close(rpe_translation(c["est"], c["gt"], alignment=alignment), result.np_arrays["error_array"])


def test_knife_edge_pairs_are_evo_s(cases: dict[str, dict[str, Any]]) -> None:
    c = cases["knife_edge"]
    for poses, traj in ((c["est"], c["evo_est"]), (c["gt"], c["evo_gt"])):
        theirs = filters.filter_pairs_by_path(traj.poses_se3, 1.0)
        # the path sums land on both sides of 1 m (10 or 11 steps of 0.1 m to a pair), so
        # only the very same floating-point sums choose the same pairs
        assert {j - i for i, j in theirs} == {10, 11}
        assert path_pairs(poses, 1.0) == theirs


def test_both_kinds_of_umeyama_fit_are_compared(cases: dict[str, dict[str, Any]]) -> None:
    # evo's 3-D fit turns the mirrored estimate over, and the straight one too (its noise
    # happens to fit better mirrored); the others it rotates about z: test_ape_matches_evo
    # checks the planar fit on both kinds
    for case, turned_over in (("mirrored", True), ("straight", True), ("curved", False)):
        result = evo_ape(
            copy.deepcopy(cases[case]["evo_gt"]),
            copy.deepcopy(cases[case]["evo_est"]),
            evo_metrics.PoseRelation.translation_part,
            align=True,
        )
        R = result.np_arrays["alignment_transformation_sim3"][:3, :3]
        assert (R[2, 2] < 0) == turned_over, case


def test_straight_line_truth_is_refused_as_evo_refuses_it(
    cases: dict[str, dict[str, Any]],
) -> None:
    gt = cases["straight"]["est"].copy()
    gt[:, 1] = 0.25  # a perfect line, as a simulator's straight drive
    est = cases["straight"]["est"]
    with pytest.raises(GeometryException, match="Degenerate"):
        evo_ape(
            file_interface.read_tum_trajectory_file(io.StringIO(_tum(gt))),
            file_interface.read_tum_trajectory_file(io.StringIO(_tum(est))),
            evo_metrics.PoseRelation.translation_part,
            align=True,
        )
    with pytest.raises(InputError, match="line"):
        ape_translation(est, gt, alignment="se2")
    assert math.isnan(trajectory_metrics(est, gt).ate_rmse_m_align_se2)


# ------------------------------------------------------------------ a smooth run, end to end


@pytest.fixture(scope="module")
def smooth_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from visiodometry.app import cli
    from visiodometry.datasets.simulator.presets import SimConfig
    from visiodometry.datasets.simulator.robot import still, straight, turn
    from visiodometry.datasets.simulator.run import simulate

    # 1.3 m of path: RPE pairs a metre apart on either path
    plan = (still(0.2), straight(0.7, 0.2), turn(math.pi / 3, 0.35), straight(0.6, 0.2))
    base = tmp_path_factory.mktemp("evo")
    simulate(base / "rec", SimConfig("evo", plan, ground="gravel", seed=11), quiet=True)
    out = base / "rec.smooth"
    assert cli.main(["smooth", str(base / "rec"), "-o", str(out), "-q"]) == 0
    return out


def _evaluate(argv: list[str], out_json: Path) -> dict[str, Any]:
    from visiodometry.app import cli

    assert cli.main(["evaluate", *argv, "-o", str(out_json)]) == 0
    data: dict[str, Any] = json.loads(out_json.read_text())
    return data


def test_metrics_json_is_what_evaluate_computes_from_the_files(
    smooth_run: Path, tmp_path: Path
) -> None:
    written = json.loads((smooth_run / "metrics.json").read_text())
    assert set(written["evo"]) == set(EVO_EQUIVALENTS)
    gt = str(smooth_run / "ground_truth.tum")
    for method, entry in written["methods"].items():
        tum = _evaluate([str(smooth_run / f"trajectory_{method}.tum"), "--gt", gt], tmp_path / "t")
        nees = {"mean_nees", "nees_within_95"}
        assert entry["rpe_pairs_est"] >= 1 and entry["rpe_pairs_gt"] >= 1
        # the same numbers, to the last bit
        assert {k: v for k, v in entry.items() if k not in nees} == {
            k: tum[k] for k in entry if k not in nees
        }
        csv = smooth_run / f"trajectory_{method}.csv"
        if csv.exists():
            cov = _evaluate([str(csv), "--gt", gt], tmp_path / "c")
            assert [entry[k] for k in sorted(nees)] == [cov[k] for k in sorted(nees)]
            assert entry["mean_nees"] > 0
        else:
            assert entry["mean_nees"] is None


def _evo_cli(tool: str, flags: str, folder: Path, home: Path) -> dict[str, float]:
    exe = Path(sys.executable).with_name(tool)
    if not exe.exists():
        pytest.skip(f"{tool} is not installed beside {sys.executable}")
    zip_path = home / f"{tool}.zip"
    argv = [str(exe), "tum", "ground_truth.tum", "trajectory_fused.tum", *flags.split()]
    argv += ["--save_results", str(zip_path), "--no_warnings", "--silent"]
    # evo keeps its settings in $HOME/.evo: a throwaway home, not the user's
    env = {**os.environ, "HOME": str(home), "MPLBACKEND": "Agg"}
    subprocess.run(argv, cwd=folder, env=env, check=True, capture_output=True, timeout=120)
    stats: dict[str, float] = file_interface.load_res_file(zip_path).stats
    return stats


def test_metrics_json_matches_the_evo_command_line(smooth_run: Path, tmp_path: Path) -> None:
    fused = json.loads((smooth_run / "metrics.json").read_text())["methods"]["fused"]
    for key in ("rpe_rmse_m_per_m_pairs_est", "ate_rmse_m_align_se2"):
        tool, flags = EVO_EQUIVALENTS[key]
        stats = _evo_cli(tool, flags, smooth_run, tmp_path)
        assert fused[key] == pytest.approx(stats["rmse"], rel=REL), key
