"""Tape-measure images: the true marks lie on the rendered graduations, readings follow the
documented direction convention, and the marks CSV file round-trips."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from visiodometry.core.rig import default_rig
from visiodometry.datasets.errors import DataError
from visiodometry.datasets.marks import TapeMarks, parse_marks, read_marks, write_marks
from visiodometry.datasets.simulator.tape import (
    GRADUATION_M,
    TapePlacement,
    render_tape_views,
    true_marks,
)

RIG = default_rig()


@pytest.fixture(scope="module")
def views():  # type: ignore[no-untyped-def]
    return render_tape_views(RIG, seed=11)


def test_views_cover_both_cameras_at_several_angles(views) -> None:  # type: ignore[no-untyped-def]
    n_p, n_c, h, w = views.images.shape
    assert (n_c, h, w) == (2, 256, 256)
    crossing = [
        p
        for p in range(n_p)
        if all(len(views.marks.select(placement=p, camera=c)) >= 10 for c in views.camera_names)
    ]
    assert len(crossing) >= 5
    angles = [views.placements[p].angle_rad for p in crossing]
    spread = max(math.remainder(a - angles[0], math.pi) for a in angles) - min(
        math.remainder(a - angles[0], math.pi) for a in angles
    )
    assert spread > math.radians(1.5)
    # readings are whole millimetres
    mm = views.marks.reading_m / GRADUATION_M
    np.testing.assert_allclose(mm, np.rint(mm), atol=1e-9)


def test_marks_sit_on_the_dark_graduations_at_the_edge(views) -> None:  # type: ignore[no-untyped-def]
    # Half a millimetre into the body along each graduation the image is dark; half a
    # millimetre further along the tape (between graduations) it is bright; half a
    # millimetre outside the edge is the ground.
    dark, bright, ground = [], [], []
    for p, placement in enumerate(views.placements):
        for ci, name in enumerate(views.camera_names):
            cam = RIG.camera(name)
            img = views.images[p, ci].astype(float)
            m = views.marks.select(placement=p, camera=name)
            for r in m.reading_m:
                edge = (
                    np.asarray(placement.point_m) + (r - placement.reading_m) * placement.direction
                )
                for pt, out in (
                    (edge + 0.6e-3 * placement.body_normal, dark),
                    (edge + 0.6e-3 * placement.body_normal + 0.5e-3 * placement.direction, bright),
                    (edge - 0.8e-3 * placement.body_normal, ground),
                ):
                    u, v = cam.vis_to_pixel(pt)
                    if 0 <= u <= 255 and 0 <= v <= 255:
                        out.append(img[round(float(v)), round(float(u))])
    assert np.median(dark) < 0.4 * np.median(bright)
    assert np.median(ground) < 0.75 * np.median(bright)
    assert np.median(dark) < np.median(ground)


def test_body_lies_right_of_increasing_readings() -> None:
    # A tape along V's -y axis (left camera to right camera): readings increase toward -y,
    # so seen from above the body is on the right, at -x. In the left camera, +x is +u.
    placement = TapePlacement((0.0, 0.012), -math.pi / 2, 0.5)
    np.testing.assert_allclose(placement.body_normal, [-1.0, 0.0], atol=1e-12)
    views = render_tape_views(RIG, seed=2, placements=[placement])
    img = views.images[0, 0].astype(float)
    cam = RIG.cameras[0]
    uc = cam.vis_to_pixel(np.array([0.0, 0.0]))[0]
    assert img[:, int(uc) - 40].mean() > img[:, int(uc) + 40].mean() + 40
    m = views.marks.select(placement=0, camera=cam.name)
    order = np.argsort(m.v_px)  # V's -y is image +v for this camera
    assert np.all(np.diff(m.reading_m[order]) > 0)


def test_centre_reading_is_the_graduation_nearest_the_centre(views) -> None:  # type: ignore[no-untyped-def]
    for p, placement in enumerate(views.placements):
        for ci, name in enumerate(views.camera_names):
            cam = RIG.camera(name)
            m = views.marks.select(placement=p, camera=name)
            noted = views.centre_reading_m[p, ci]
            if len(m) == 0:
                assert math.isnan(noted)
                continue
            rc = float(placement.reading_at(cam.origin_m))
            assert abs(noted - rc) <= 0.5 * GRADUATION_M + 1e-9
            assert np.any(np.isclose(m.reading_m, noted))


def test_true_marks_are_where_the_rig_puts_them() -> None:
    cam = RIG.cameras[1]
    placement = TapePlacement((0.002, -0.47), math.radians(95.0), 1.2345)
    uv, readings = true_marks(cam, placement)
    pts = cam.pixel_to_vis(uv)
    np.testing.assert_allclose(placement.across(pts), 0.0, atol=1e-12)
    np.testing.assert_allclose(placement.reading_at(pts), readings, atol=1e-12)


def test_marks_csv_round_trip(tmp_path: Path, views) -> None:  # type: ignore[no-untyped-def]
    path = tmp_path / "marks.csv"
    write_marks(path, views.marks)
    assert path.read_text().splitlines()[0] == "placement,camera,u_px,v_px,reading_m"
    back = read_marks(path)
    np.testing.assert_array_equal(back.placement, views.marks.placement)
    np.testing.assert_array_equal(back.camera, views.marks.camera)
    np.testing.assert_allclose(back.uv_px, views.marks.uv_px, atol=1e-6)
    np.testing.assert_allclose(back.reading_m, views.marks.reading_m, atol=1e-6)


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("", "empty file"),
        ("placement,camera,u,v,reading\n", "line 1: expected the header"),
        ("placement,camera,u_px,v_px,reading_m\n0,left,1.0,2.0\n", "line 2: .*5 entries"),
        ("placement,camera,u_px,v_px,reading_m\nA,left,1,2,0.1\n", "line 2: placement"),
        ("placement,camera,u_px,v_px,reading_m\n-1,left,1,2,0.1\n", "line 2: placement"),
        ("placement,camera,u_px,v_px,reading_m\n0,,1,2,0.1\n", "camera name is empty"),
        ("placement,camera,u_px,v_px,reading_m\n0,left,x,2,0.1\n", "line 2: u_px must be a number"),
        ("placement,camera,u_px,v_px,reading_m\n0,left,1,nan,0.1\n", "v_px must be finite"),
    ],
)
def test_marks_csv_bad_input(text: str, match: str) -> None:
    with pytest.raises(DataError, match=match):
        parse_marks(text, source="m.csv")


def test_missing_marks_file(tmp_path: Path) -> None:
    with pytest.raises(DataError, match="marks file not found"):
        read_marks(tmp_path / "nope.csv")


def test_tape_marks_validate_their_arrays() -> None:
    from visiodometry.core.errors import InputError

    with pytest.raises(InputError, match=r"marks v_px: expected shape \(1\), got \(2,\)"):
        TapeMarks(np.array([0, 0]), ("a", "b"), np.array([1.0]), np.array([1.0, 2.0]), np.zeros(2))
    assert len(TapeMarks.empty()) == 0


def test_marks_files_need_numbered_placements(tmp_path: Path) -> None:
    # the solver's labels may be any text; the marks file numbers its placements
    from visiodometry.core.errors import InputError

    marks = TapeMarks(["p1"], ["left"], [1.0], [2.0], [0.1])
    with pytest.raises(InputError, match="placement 'p1' is not a non-negative integer"):
        write_marks(tmp_path / "m.csv", marks)
    assert not (tmp_path / "m.csv").exists()
