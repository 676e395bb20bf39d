"""The rig model: camera maps, mirror, YAML round trip and validation."""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pytest

from visiodometry.core.errors import ConfigError
from visiodometry.core.rig import (
    PAL_ASPECT,
    Camera,
    Rig,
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


HAND_WRITTEN = """
cameras:
- {name: left, width_px: 256, height_px: 256, origin_m: [0, 0], scale_m_per_px: 1e-4}
- {name: right, width_px: 256, height_px: 256, origin_m: [0, -48e-2], scale_m_per_px: 1.0e-4}
T_robot_vis: {x_m: 5e-2, y_m: 2.4E-1, yaw_rad: 0}
wheels: {radius_left_m: 9.75e-2, radius_right_m: 0.0975, wheelbase_m: 3.3e-1, ticks_per_rev: 500}
uncertainty: {wheels.wheelbase_m: 1e-3}
"""


def test_plain_exponent_numbers_are_numbers(tmp_path: Path) -> None:
    # YAML 1.1 (PyYAML) reads 1e-4 and 3.3e-1 as text; YAML 1.2, JSON and ROS 2 as numbers
    path = tmp_path / "rig.yaml"
    path.write_text(HAND_WRITTEN)
    rig = load_rig(path)
    assert rig.cameras[0].parameters()["scale_m_per_px"] == pytest.approx(1e-4, rel=1e-12)
    np.testing.assert_allclose(rig.cameras[1].origin_m, [0.0, -0.48])
    np.testing.assert_allclose(rig.T_robot_vis, [0.05, 0.24, 0.0])
    assert (rig.wheels.radius_left_m, rig.wheels.wheelbase_m) == (0.0975, 0.33)
    assert rig.uncertainty == {"wheels.wheelbase_m": 1e-3}
    # quoted, a number is text in every YAML version: refused, saying how to write it
    path.write_text(HAND_WRITTEN.replace("wheelbase_m: 3.3e-1", "wheelbase_m: '3.3e-1'"))
    with pytest.raises(
        ConfigError,
        match=r"wheels\.wheelbase_m: expected a number, got str "
        r"'3\.3e-1'; write the number without quotes \(3\.3e-1\)$",
    ):
        load_rig(path)
    path.write_text(HAND_WRITTEN.replace("ticks_per_rev: 500", "ticks_per_rev: 5e2"))
    with pytest.raises(
        ConfigError,
        match=r"ticks_per_rev: expected an integer, got float "
        r"500\.0; write it as an integer \(500\)$",
    ):
        load_rig(path)


def _all_uncertainty_keys(n_cameras: int) -> list[str]:
    cams = ["scale_m_per_px", "aspect", "shear", "yaw_rad", "origin_m[0]", "origin_m[1]"]
    return (
        [f"cameras[{i}].{k}" for i in range(n_cameras) for k in cams]
        + [f"T_robot_vis.{k}" for k in ("x_m", "y_m", "yaw_rad")]
        + [f"wheels.{k}" for k in ("radius_left_m", "radius_right_m", "wheelbase_m")]
    )


def test_uncertainty_keys_are_the_calibrations_and_perturbed_s(tmp_path: Path) -> None:
    from visiodometry.calibration.joint import PARAMETER_NAMES
    from visiodometry.core.rig import perturbed

    keys = _all_uncertainty_keys(2)
    assert set(PARAMETER_NAMES) <= set(keys)  # the joint calibration's keys
    sigmas = {k: 1e-3 * (i + 1) for i, k in enumerate(keys)}  # 1 mm, 1 mrad, 0.1 %...
    sigmas.update({k: 1e-7 for k in keys if k.endswith("scale_m_per_px")})  # 0.1 % of it
    rig = default_rig().with_values(uncertainty=sigmas)
    save_rig(rig, tmp_path / "rig.yaml")
    assert load_rig(tmp_path / "rig.yaml").uncertainty == sigmas

    def values(r: Rig) -> np.ndarray:
        w = r.wheels
        cams = [np.r_[c.pixel_to_ground.ravel(), c.origin_m] for c in r.cameras]
        return np.concatenate(
            [*cams, r.T_robot_vis, [w.radius_left_m, w.radius_right_m, w.wheelbase_m]]
        )

    for key in keys:  # every key the file may hold names a parameter the pipeline can move
        assert not np.array_equal(values(perturbed(rig, key, sigmas[key])), values(rig)), key


@pytest.mark.parametrize(
    ("entry", "match"),
    [
        (
            {"wheels.wheelbase_m": -1e-3},
            r"uncertainty\.wheels\.wheelbase_m: expected a 1-sigma value >= 0",
        ),
        (
            {"wheel.wheelbase_m": 1e-3},
            r"uncertainty\.wheel\.wheelbase_m: unknown key; expected cameras",
        ),
        ({"cameras[2].aspect": 1e-3}, r"the rig has 2 camera\(s\), numbered from 0"),
        ({"T_robot_vis.yaw_rad": float("nan")}, r"yaw_rad: expected a finite number, got nan"),
        (
            {"cameras[0].scale_m_per_px": 2e-4},
            r"1-sigma 0\.0002 m/px is absurd: more than the value itself \(0\.0001 m/px\)",
        ),
        (
            {"cameras[1].aspect": 1.5},
            r"1-sigma 1\.5 is absurd: more than the value itself \(0\.9185",
        ),
        ({"cameras[1].shear": 1.5}, r"cameras\[1\]\.shear: 1-sigma 1\.5 is absurd: more than 1"),
        ({"cameras[0].origin_m[1]": 1.5}, r"1-sigma 1\.5 m is absurd: more than a metre"),
        ({"cameras[0].yaw_rad": 4.0}, r"1-sigma 4 rad is absurd: more than pi rad"),
        (
            {"wheels.radius_left_m": 0.1},
            r"1-sigma 0\.1 m is absurd: more than the value itself \(0\.0975 m\)",
        ),
    ],
)
def test_uncertainty_values_are_checked(entry: dict[str, float], match: str) -> None:
    _bad(lambda d: d.update(uncertainty=entry), match)


def test_angles_beyond_a_turn_are_refused() -> None:
    _bad(
        lambda d: d["T_robot_vis"].update(yaw_rad=1e10),
        r"T_robot_vis\.yaw_rad: 1e\+10 rad is more than a full turn",
    )
    _bad(
        lambda d: d["T_robot_vis"].update(yaw_rad=-180.0), r"if -180 is in degrees, write -3\.14159"
    )
    data = rig_to_dict(default_rig())
    data["T_robot_vis"]["yaw_rad"] = -2 * math.pi  # a full turn is still an angle
    assert rig_from_dict(data).T_robot_vis[2] == -2 * math.pi
    camera = {
        "name": "c",
        "width_px": 8,
        "height_px": 8,
        "origin_m": [0, 0],
        "scale_m_per_px": 1e-4,
    }
    _bad(lambda d: d.update(cameras=[{**camera, "yaw_rad": 90}]), r"cameras\[0\]\.yaw_rad: 90 rad")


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
    import visiodometry.core.rig as rigmod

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

    from visiodometry.core.plain import plain

    data = {"a": np.float32(1.5), 2: np.arange(3), "b": [np.int64(4), (float("nan"),)]}
    assert plain(data) == {"a": 1.5, "2": [0, 1, 2], "b": [4, [data["b"][1][0]]]}
    assert json.dumps(plain(data, finite=True)) == '{"a": 1.5, "2": [0, 1, 2], "b": [4, [null]]}'
    # other values (paths, objects) through ``other``; plain values are kept as they are
    from pathlib import Path

    odd = {"path": Path("/tmp/x"), "flag": True, "none": None, "n": np.int32(3)}
    assert plain(odd, other=str) == {"path": "/tmp/x", "flag": True, "none": None, "n": 3}
    assert plain(odd)["path"] == Path("/tmp/x")


def test_perturbed_changes_one_named_parameter() -> None:
    from visiodometry.core.rig import perturbed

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
