"""The rig model: camera maps, mirror, YAML round trip and validation."""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pytest

from calibration.errors import ConfigError
from calibration.rig import (
    PAL_ASPECT,
    Camera,
    default_rig,
    dump_rig,
    load_rig,
    rig_from_dict,
    rig_to_dict,
    save_rig,
)


def test_downward_camera_is_mirrored() -> None:
    cam = Camera.from_parameters("c", scale_m_per_px=1e-4)
    assert np.linalg.det(cam.pixel_to_ground) < 0
    # u right maps to +x, v down maps to -y of the scene frame
    np.testing.assert_allclose(cam.shift_to_metric([1.0, 0.0]), [1e-4, 0.0])
    np.testing.assert_allclose(cam.shift_to_metric([0.0, 1.0]), [0.0, -1e-4])


@pytest.mark.parametrize("mirrored", [True, False])
def test_parameters_roundtrip(mirrored: bool) -> None:
    rng = np.random.default_rng(1)
    for _ in range(20):
        kw = dict(
            scale_m_per_px=float(rng.uniform(5e-5, 2e-4)),
            aspect=float(rng.uniform(0.8, 1.2)),
            shear=float(rng.uniform(-0.05, 0.05)),
            yaw_rad=float(rng.uniform(-math.pi, math.pi)),
            mirrored=mirrored,
        )
        cam = Camera.from_parameters("c", **kw)
        got = cam.parameters()
        for key, value in kw.items():
            assert got[key] == pytest.approx(value, abs=1e-12), key


def test_pixel_vis_maps_are_inverse_and_centred() -> None:
    cam = Camera.from_parameters(
        "c", scale_m_per_px=1e-4, aspect=PAL_ASPECT, yaw_rad=0.4, origin_m=(0.1, -0.5)
    )
    np.testing.assert_allclose(cam.pixel_to_vis(cam.centre_px), [0.1, -0.5])
    uv = np.random.default_rng(2).uniform(0, 255, size=(100, 2))
    np.testing.assert_allclose(cam.vis_to_pixel(cam.pixel_to_vis(uv)), uv, atol=1e-9)


def test_pal_aspect_value() -> None:
    # 792x582 CCD of square pixels resampled to 720x576
    assert pytest.approx((582 / 576) / (792 / 720)) == PAL_ASPECT
    assert 0.91 < PAL_ASPECT < 0.92


def test_default_rig_geometry() -> None:
    rig = default_rig()
    assert [c.name for c in rig.cameras] == ["left", "right"]
    origins = rig.scene_origins_robot()
    assert origins[0, 1] > 0 > origins[1, 1]  # left camera on the left (+y)
    assert np.linalg.norm(origins[0] - origins[1]) == pytest.approx(0.48)
    assert rig.wheels.metres_per_tick[0] == pytest.approx(2 * math.pi * 0.0975 / 500)


def test_vis_robot_motion_conjugation_roundtrip() -> None:
    rig = default_rig().with_values(T_robot_vis=np.array([0.05, 0.24, 0.3]))
    V = np.array([0.004, -0.001, 0.02])
    np.testing.assert_allclose(rig.robot_to_vis_motion(rig.vis_to_robot_motion(V)), V, atol=1e-15)
    # a spot rotation of the robot moves V's origin on a circle about the robot origin
    M = np.array([0.0, 0.0, 0.1])
    Vm = rig.robot_to_vis_motion(M)
    assert np.linalg.norm(Vm[:2]) == pytest.approx(2 * 0.2450 * math.sin(0.05), rel=1e-3)


def test_wheel_motion_and_angles_roundtrip() -> None:
    w = default_rig().wheels
    m = w.motion(0.3, 0.35)
    al, ar = w.angles_for(m)
    assert al == pytest.approx(0.3) and ar == pytest.approx(0.35)


def test_yaml_roundtrip(tmp_path: Path) -> None:
    rig = default_rig().with_values(
        uncertainty={"wheels.wheelbase_m": 1e-4}, residuals={"rms_mm": 0.1}
    )
    path = tmp_path / "rig.yaml"
    save_rig(rig, path)
    back = load_rig(path)
    assert rig_to_dict(back) == rig_to_dict(rig)
    assert "mm/px" in path.read_text()
    assert not list(tmp_path.glob(".*tmp"))  # no temporary left behind


def test_yaml_parameter_form() -> None:
    data = rig_to_dict(default_rig())
    data["cameras"][0] = {
        "name": "left",
        "width_px": 256,
        "height_px": 256,
        "origin_m": [0, 0],
        "scale_m_per_px": 1e-4,
        "aspect": PAL_ASPECT,
    }
    rig = rig_from_dict(data)
    np.testing.assert_allclose(
        rig.cameras[0].pixel_to_ground, default_rig().cameras[0].pixel_to_ground
    )


def _bad(mutate, match: str) -> None:
    data = rig_to_dict(default_rig())
    mutate(data)
    with pytest.raises(ConfigError, match=match) as info:
        rig_from_dict(data, source="rig.yaml")
    assert "\n" not in str(info.value)
    assert str(info.value).startswith("rig.yaml: ")


def test_validation_messages_name_the_key() -> None:
    _bad(lambda d: d["wheels"].pop("wheelbase_m"), r"wheels\.wheelbase_m: missing")
    _bad(
        lambda d: d["wheels"].update(radius_left_m=-0.1),
        r"wheels\.radius_left_m: expected a positive",
    )
    _bad(
        lambda d: d["wheels"].update(ticks_per_rev="500"),
        r"wheels\.ticks_per_rev: expected an integer",
    )
    _bad(
        lambda d: d["wheels"].update(radius_left_m=float("nan")),
        r"radius_left_m: expected a finite",
    )
    _bad(
        lambda d: d["cameras"][1].update(pixel_to_ground=[[1e-4, 2e-4], [1e-4, 2e-4]]),
        r"cameras\[1\]\.pixel_to_ground: singular",
    )
    _bad(lambda d: d["cameras"][0].update(width_px=0), r"cameras\[0\]\.width_px")
    _bad(lambda d: d.pop("T_robot_vis"), r"T_robot_vis: missing")
    _bad(lambda d: d["T_robot_vis"].update(yaw="0"), r"T_robot_vis\.yaw: unknown key")
    _bad(lambda d: d.update(camera=[]), r"camera: unknown key")
    _bad(lambda d: d["cameras"][0].update(scale_m_per_px=1e-4), r"either the matrix")
    _bad(
        lambda d: d["cameras"][0].update(origin_m=[0.0]),
        r"cameras\[0\]\.origin_m: expected a list of 2",
    )


def test_load_rig_file_errors(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="rig file not found"):
        load_rig(tmp_path / "none.yaml")
    p = tmp_path / "bad.yaml"
    p.write_text("cameras: [\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_rig(p)
    p.write_text("")
    with pytest.raises(ConfigError, match="empty rig file"):
        load_rig(p)


def test_save_does_not_destroy_on_failure(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / "rig.yaml"
    save_rig(default_rig(), path)
    before = path.read_text()
    import calibration.rig as rigmod

    def boom(_rig: object) -> str:
        raise RuntimeError("disk full")

    monkeypatch.setattr(rigmod, "dump_rig", boom)
    with pytest.raises(RuntimeError):
        rigmod.save_rig(default_rig(), path)
    assert path.read_text() == before
    assert dump_rig(default_rig()) == before


def test_shift_for_motion_midpoint_model() -> None:
    rng = np.random.default_rng(5)
    cam = Camera.from_parameters(
        "c", scale_m_per_px=1e-4, aspect=PAL_ASPECT, yaw_rad=0.7, origin_m=(0.02, -0.45)
    )
    for _ in range(50):
        motion = np.array([*rng.normal(scale=0.004, size=2), rng.uniform(-0.03, 0.03)])
        s = cam.shift_for_motion(motion)
        a, b = cam.midpoint_points(s)
        R = np.array(
            [[np.cos(motion[2]), -np.sin(motion[2])], [np.sin(motion[2]), np.cos(motion[2])]]
        )
        np.testing.assert_allclose(a, R @ b + motion[:2], atol=1e-15)
        np.testing.assert_allclose((a + b) / 2, cam.origin_m, atol=1e-15)


def test_shift_for_pure_translation_is_content_moving_backwards() -> None:
    cam = Camera.from_parameters("c", scale_m_per_px=1e-4, origin_m=(0.0, -0.48))
    # V moves 1 mm forward (+x): ground content moves 10 px towards -u in the image
    np.testing.assert_allclose(cam.shift_for_motion([1e-3, 0.0, 0.0]), [-10.0, 0.0], atol=1e-12)
    # V moves 1 mm left (+y): content moves towards -y on the ground, +v (down) in the image
    np.testing.assert_allclose(cam.shift_for_motion([0.0, 1e-3, 0.0]), [0.0, 10.0], atol=1e-12)


def test_plain_data_for_yaml_and_json() -> None:
    import json

    from calibration.plain import plain

    data = {"a": np.float32(1.5), 2: np.arange(3), "b": [np.int64(4), (float("nan"),)]}
    assert plain(data) == {"a": 1.5, "2": [0, 1, 2], "b": [4, [data["b"][1][0]]]}
    assert json.dumps(plain(data, finite=True)) == '{"a": 1.5, "2": [0, 1, 2], "b": [4, [null]]}'
    # other values (paths, objects) through ``other``; plain values are kept as they are
    from pathlib import Path

    odd = {"path": Path("/tmp/x"), "flag": True, "none": None, "n": np.int32(3)}
    assert plain(odd, other=str) == {"path": "/tmp/x", "flag": True, "none": None, "n": 3}
    assert plain(odd)["path"] == Path("/tmp/x")


def test_perturbed_changes_one_named_parameter() -> None:
    from calibration.rig import perturbed

    rig = default_rig()
    cam = rig.cameras[1]
    for name in ("scale_m_per_px", "aspect", "shear", "yaw_rad"):
        moved = perturbed(rig, f"cameras[1].{name}", 1e-6)
        before, after = cam.parameters(), moved.cameras[1].parameters()
        for k in before:
            expect = float(before[k]) + (1e-6 if k == name else 0.0)
            assert float(after[k]) == pytest.approx(expect, abs=1e-12), (name, k)
        assert moved.cameras[0] is rig.cameras[0]
    moved = perturbed(rig, "cameras[1].origin_m[1]", 0.002)
    np.testing.assert_allclose(moved.cameras[1].origin_m, cam.origin_m + np.array([0.0, 0.002]))
    moved = perturbed(rig, "T_robot_vis.yaw_rad", 0.01)
    np.testing.assert_allclose(moved.T_robot_vis, rig.T_robot_vis + np.array([0.0, 0.0, 0.01]))
    moved = perturbed(rig, "wheels.wheelbase_m", 0.001)
    assert moved.wheels.wheelbase_m == pytest.approx(rig.wheels.wheelbase_m + 0.001)
    for bad in ("cameras[5].aspect", "cameras[0].mirrored", "wheels.ticks_per_rev", "x"):
        with pytest.raises(ConfigError, match=re.escape(bad)):
            perturbed(rig, bad, 1.0)
