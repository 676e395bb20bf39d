"""Issue 12, section 4: every expected problem is one line naming the file, field or frame.

The catalogue lists each case of the section with its input and the fragment its one-line
message must hold, run through :func:`visiodometry.app.cli.main` as a user runs it. Output is
captured at the file-descriptor level, so a line printed by a library (libpng, OpenCV)
straight to the terminal fails the case as a Python traceback would.

A full disk is real: the outputs go to a small tmpfs mounted in a user namespace (skipped,
saying so, where unprivileged namespaces are not allowed), and, on any Unix, to a folder
under a file-size limit (``RLIMIT_FSIZE``: the same write path, ``EFBIG`` for ``ENOSPC``).
"""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from tests.calibration.synthetic_tape import synthetic_tape, tape_lines
from visiodometry.app import cli
from visiodometry.core.rig import dump_rig, save_rig
from visiodometry.datasets import open_recording, write_marks
from visiodometry.datasets.simulator.presets import SimConfig
from visiodometry.datasets.simulator.robot import still, straight, turn
from visiodometry.datasets.simulator.run import simulate

PLAN = (still(0.1), straight(0.05, 0.1), turn(0.2, 0.4), still(0.1))  # 45 frames, 1.8 s
PNG = b"\x89PNG\r\n\x1a\n"


@dataclass(frozen=True)
class World:
    """Inputs every case starts from (module scope: made once)."""

    folder: Path  # plain folder recording
    bag: Path  # rosbag2 mcap recording with PNG (CompressedImage) frames
    rig_text: str  # the true rig as YAML
    rig: Path
    marks: Path  # tape marks CSV
    wheelbase_m: float


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> World:
    root = tmp_path_factory.mktemp("catalogue")
    cfg = SimConfig("catalogue", PLAN, ground="gravel", seed=3)
    simulate(root / "folder", cfg, format="folder", quiet=True)
    simulate(root / "bag", cfg, format="mcap", image_format="png", quiet=True)
    with open_recording(root / "folder") as rec:
        truth = rec.truth_rig
    assert truth is not None
    save_rig(truth, root / "rig.yaml")
    rng = np.random.default_rng(0)
    marks = synthetic_tape(truth.cameras, tape_lines(truth.cameras, rng), rng).marks
    write_marks(root / "marks.csv", replace(marks, placement=np.char.lstrip(marks.placement, "p")))
    return World(
        root / "folder",
        root / "bag",
        dump_rig(truth),
        root / "rig.yaml",
        root / "marks.csv",
        truth.wheels.wheelbase_m,
    )


# --------------------------------------------------------------------------- inputs


def copy_folder(w: World, tmp: Path) -> Path:
    out = tmp / "rec"
    shutil.copytree(w.folder, out)
    return out


def copy_bag(w: World, tmp: Path) -> Path:
    out = tmp / "bag"
    shutil.copytree(w.bag, out)
    return out


def rig_file(w: World, tmp: Path, edit: Callable[[str], str]) -> str:
    text = edit(w.rig_text)
    assert text != w.rig_text
    path = tmp / "bad_rig.yaml"
    path.write_text(text)
    return str(path)


def with_uncertainty(entries: str) -> Callable[[str], str]:
    return lambda text: text + f"uncertainty:\n  {entries}\n"


def set_yaw(value: str) -> Callable[[str], str]:
    return lambda text: re.sub(r"(T_robot_vis: \{.*yaw_rad: )[^}]+", rf"\g<1>{value}", text)


def set_wheelbase(value: str) -> Callable[[str], str]:
    return lambda text: re.sub(r"wheelbase_m: [^,}\n]+", f"wheelbase_m: {value}", text)


def flip_byte(path: Path, pos: int) -> None:
    data = bytearray(path.read_bytes())
    data[pos] ^= 0xFF
    path.write_bytes(bytes(data))


Setup = Callable[[World, Path], tuple[list[str], str]]  # -> argv, message fragment


def csv_not_utf8(w: World, tmp: Path) -> tuple[list[str], str]:
    rec = copy_folder(w, tmp)
    csv = rec / "wheels.csv"
    text = csv.read_bytes()
    pos = [i for i, b in enumerate(text) if b == ord("\n")][2] + 5  # line 4, column 5
    flip_byte(csv, pos)
    byte = text[pos] ^ 0xFF  # a digit flipped: not UTF-8
    return ["inspect", str(rec)], f"{csv}: line 4, column 5: byte 0x{byte:02x} is not UTF-8 text"


def config_float_for_integer(w: World, tmp: Path) -> tuple[list[str], str]:
    cfg = tmp / "c.yaml"
    cfg.write_text("threads: 1.5\n")
    argv = ["track", str(w.folder), "--rig", str(w.rig), "--config", str(cfg)]
    return argv, f"{cfg}: threads: expected an integer, got 1.5"


def config_quoted_number(w: World, tmp: Path) -> tuple[list[str], str]:
    cfg = tmp / "c.yaml"
    cfg.write_text("track:\n  max-speed: '0.6'\n")
    argv = ["track", str(w.folder), "--rig", str(w.rig), "--config", str(cfg)]
    return argv, "track: max-speed: expected a number, got '0.6'; write the number without quotes"


def config_is_a_folder(w: World, tmp: Path) -> tuple[list[str], str]:
    argv = ["track", str(w.folder), "--rig", str(w.rig), "--config", str(tmp)]
    return argv, f"{tmp}: is a folder; expected a configuration file"


def nan_frame(w: World, tmp: Path) -> tuple[list[str], str]:
    # a float TIFF with a NaN under a frame's name: OpenCV would read it by its content
    rec = copy_folder(w, tmp)
    frame = rec / "cameras" / "left" / "000002.png"
    img = cv2.imread(str(frame), cv2.IMREAD_UNCHANGED).astype(np.float32)
    img[5, 5] = np.nan
    frame.write_bytes(cv2.imencode(".tiff", img)[1].tobytes())
    argv = ["track", str(rec), "--rig", str(w.rig)]
    return argv, (
        f"{rec}: cameras/left message 2 (t=1700000000.080 s): 000002.png is not a readable "
        "image: neither PNG nor JPEG data (a TIFF image)"
    )


def rosbag2_metadata_empty(w: World, tmp: Path) -> tuple[list[str], str]:
    bag = copy_bag(w, tmp)
    (bag / "metadata.yaml").write_text("")
    return ["inspect", str(bag)], f"{bag / 'metadata.yaml'}: empty; expected a rosbag2 bag's"


def rosbag2_metadata_no_storage(w: World, tmp: Path) -> tuple[list[str], str]:
    bag = copy_bag(w, tmp)
    meta = bag / "metadata.yaml"
    meta.write_text(re.sub(r"\n *storage_identifier: \w+", "", meta.read_text()))
    return ["inspect", str(bag)], (
        f"{meta}: rosbag2_bagfile_information.storage_identifier: missing; "
        "expected one of ['mcap', 'sqlite3']"
    )


def rosbag2_metadata_without_info(w: World, tmp: Path) -> tuple[list[str], str]:
    bag = copy_bag(w, tmp)
    (bag / "metadata.yaml").write_text("rosbag2_bagfile_information:\n")
    return ["inspect", str(bag)], "rosbag2_bagfile_information: missing or not a mapping"


def yaml_quoted_number(w: World, tmp: Path) -> tuple[list[str], str]:
    rig = rig_file(w, tmp, set_wheelbase("'3e-1'"))
    return ["track", str(w.folder), "--rig", rig], (
        f"{rig}: wheels.wheelbase_m: expected a number, got str '3e-1'; "
        "write the number without quotes (3e-1)"
    )


def frames_csv_cut_short(w: World, tmp: Path) -> tuple[list[str], str]:
    rec = copy_folder(w, tmp)
    csv = rec / "cameras" / "left" / "frames.csv"
    text = csv.read_text()
    csv.write_text(text[:-5])  # "...,000044.png\n" -> "...,00004"
    lines = text.count("\n")
    argv = ["track", str(rec), "--rig", str(w.rig)]
    return argv, (
        f"{csv}: line {lines}: the file is cut short in its last line "
        "(file '000044' does not exist)"
    )


def frame_file_missing(w: World, tmp: Path) -> tuple[list[str], str]:
    rec = copy_folder(w, tmp)
    (rec / "cameras" / "right" / "000003.png").unlink()
    argv = ["track", str(rec), "--rig", str(w.rig)]
    return argv, "cameras/right message 3 (t=1700000000.120 s): 000003.png is missing"


def png_damaged_in_folder(w: World, tmp: Path) -> tuple[list[str], str]:
    rec = copy_folder(w, tmp)
    flip_byte(rec / "cameras" / "left" / "000003.png", 300)  # inside the first IDAT chunk
    argv = ["track", str(rec), "--rig", str(w.rig)]
    return argv, (
        "cameras/left message 3 (t=1700000000.120 s): 000003.png is not a readable image: "
        "damaged: the IDAT chunk at byte 33 fails its CRC check"
    )


def png_damaged_in_bag(w: World, tmp: Path) -> tuple[list[str], str]:
    bag = copy_bag(w, tmp)
    mcap = next(bag.glob("*.mcap"))
    data = mcap.read_bytes()
    pos = -1
    for _ in range(7):  # the 7th PNG in the file: a frame of the 4th set
        pos = data.index(PNG, pos + 1)
    flip_byte(mcap, pos + 300)
    argv = ["track", str(bag), "--rig", str(w.rig)]
    return argv, (
        "image_raw/compressed message 3 (t=1700000000.120 s): cannot decode the "
        "'png' image data: damaged: the IDAT chunk at byte 33 fails its CRC check"
    )


def uncertainty_negative(w: World, tmp: Path) -> tuple[list[str], str]:
    rig = rig_file(w, tmp, with_uncertainty("wheels.wheelbase_m: -0.001"))
    return ["track", str(w.folder), "--rig", rig], (
        f"{rig}: uncertainty.wheels.wheelbase_m: expected a 1-sigma value >= 0, got -0.001"
    )


def uncertainty_unknown_key(w: World, tmp: Path) -> tuple[list[str], str]:
    rig = rig_file(w, tmp, with_uncertainty("wheels.wheelbase: 0.001"))
    return ["track", str(w.folder), "--rig", rig], (
        f"{rig}: uncertainty.wheels.wheelbase: unknown key; expected cameras[i].scale_m_per_px"
    )


def uncertainty_absent_camera(w: World, tmp: Path) -> tuple[list[str], str]:
    rig = rig_file(w, tmp, with_uncertainty("'cameras[2].yaw_rad': 0.001"))
    return ["track", str(w.folder), "--rig", rig], (
        "uncertainty.cameras[2].yaw_rad: the rig has 2 camera(s), numbered from 0"
    )


def uncertainty_not_finite(w: World, tmp: Path) -> tuple[list[str], str]:
    rig = rig_file(w, tmp, with_uncertainty("T_robot_vis.x_m: .inf"))
    return ["track", str(w.folder), "--rig", rig], (
        "uncertainty.T_robot_vis.x_m: expected a finite number, got inf"
    )


def uncertainty_larger_than_value(w: World, tmp: Path) -> tuple[list[str], str]:
    rig = rig_file(w, tmp, with_uncertainty("wheels.wheelbase_m: 0.5"))
    return ["track", str(w.folder), "--rig", rig], (
        "uncertainty.wheels.wheelbase_m: 1-sigma 0.5 m is absurd: more than the value itself "
        f"({w.wheelbase_m:g} m)"
    )


def uncertainty_over_a_metre(w: World, tmp: Path) -> tuple[list[str], str]:
    rig = rig_file(w, tmp, with_uncertainty("T_robot_vis.y_m: 2"))
    return ["track", str(w.folder), "--rig", rig], (
        "uncertainty.T_robot_vis.y_m: 1-sigma 2 m is absurd: more than a metre"
    )


def uncertainty_yaw_in_degrees(w: World, tmp: Path) -> tuple[list[str], str]:
    rig = rig_file(w, tmp, with_uncertainty("T_robot_vis.yaw_rad: 5"))
    return ["track", str(w.folder), "--rig", rig], (
        "uncertainty.T_robot_vis.yaw_rad: 1-sigma 5 rad is absurd: more than pi rad"
    )


def yaw_absurd(w: World, tmp: Path) -> tuple[list[str], str]:
    rig = rig_file(w, tmp, set_yaw("1e10"))
    return ["track", str(w.folder), "--rig", rig], (
        f"{rig}: T_robot_vis.yaw_rad: 1e+10 rad is more than a full turn; "
        "expected radians within +-2 pi"
    )


def yaw_in_degrees(w: World, tmp: Path) -> tuple[list[str], str]:
    rig = rig_file(w, tmp, set_yaw("90"))
    return ["track", str(w.folder), "--rig", rig], (
        "T_robot_vis.yaw_rad: 90 rad is more than a full turn; expected radians within "
        "+-2 pi (6.283); if 90 is in degrees, write 1.5708"
    )


def unknown_flag(w: World, tmp: Path) -> tuple[list[str], str]:
    return ["smooth", str(w.folder), "--bogus"], "unrecognized arguments: --bogus"


def unknown_flag_of_a_subcommand(w: World, tmp: Path) -> tuple[list[str], str]:
    argv = ["calibrate", "tape", str(w.marks), "-o", str(tmp / "c.yaml"), "--bogus", "1"]
    return argv, "unrecognized arguments: --bogus 1"


def full_disk_case(command: str, output: str) -> Setup:
    def setup(w: World, tmp: Path) -> tuple[list[str], str]:
        return [], f"{{disk}}/{output}: cannot write it: {{why}}; the existing {output} is kept"

    return setup


@dataclass(frozen=True)
class Case:
    """``setup`` makes the input and returns the argv and the message fragment. ``kind``:
    ``error`` (exit 1, one line), ``usage`` (exit 2, the command's usage, then the error),
    or a full-disk fixture's name (``full_disk``, ``size_limit``) with the ``command`` run
    there."""

    setup: Setup
    kind: str = "error"
    command: str = ""


DISK_CASES = {
    "smooth": "run",
    "tape": "camera.yaml",
    **{f"simulate-{fmt}": f"sim-{fmt}" for fmt in ("mcap", "sqlite3", "folder")},
}

CASES: dict[str, Case] = {
    "csv-not-utf8": Case(csv_not_utf8),
    "config-float-for-integer": Case(config_float_for_integer),
    "config-quoted-number": Case(config_quoted_number),
    "config-is-a-folder": Case(config_is_a_folder),
    **{
        f"{mode.replace('_', '-')}-{command}": Case(full_disk_case(command, output), mode, command)
        for mode in ("full_disk", "size_limit")
        for command, output in DISK_CASES.items()
    },
    "nan-frame": Case(nan_frame),
    "rosbag2-metadata-empty": Case(rosbag2_metadata_empty),
    "rosbag2-metadata-no-storage": Case(rosbag2_metadata_no_storage),
    "rosbag2-metadata-without-info": Case(rosbag2_metadata_without_info),
    "yaml-quoted-number": Case(yaml_quoted_number),
    "frames-csv-cut-short": Case(frames_csv_cut_short),
    "frame-file-missing": Case(frame_file_missing),
    "png-damaged-in-folder": Case(png_damaged_in_folder),
    "png-damaged-in-bag": Case(png_damaged_in_bag),
    "unknown-flag": Case(unknown_flag, "usage"),
    "unknown-flag-of-a-subcommand": Case(unknown_flag_of_a_subcommand, "usage"),
    "uncertainty-negative": Case(uncertainty_negative),
    "uncertainty-unknown-key": Case(uncertainty_unknown_key),
    "uncertainty-absent-camera": Case(uncertainty_absent_camera),
    "uncertainty-not-finite": Case(uncertainty_not_finite),
    "uncertainty-larger-than-value": Case(uncertainty_larger_than_value),
    "uncertainty-over-a-metre": Case(uncertainty_over_a_metre),
    "uncertainty-yaw-in-degrees": Case(uncertainty_yaw_in_degrees),
    "yaw-absurd": Case(yaw_absurd),
    "yaw-in-degrees": Case(yaw_in_degrees),
}


@pytest.mark.parametrize("name", list(CASES))
def test_catalogue(
    name: str,
    world: World,
    tmp_path: Path,
    capfd: pytest.CaptureFixture[str],
    request: pytest.FixtureRequest,
) -> None:
    case = CASES[name]
    argv, fragment = case.setup(world, tmp_path)
    if case.kind in ("full_disk", "size_limit"):
        results = request.getfixturevalue(case.kind)  # skips where it cannot be made
        res = results[case.command]
        why = {
            "full_disk": "no space left on device",
            "size_limit": "file too large for the file-size limit (ulimit -f)",
        }[case.kind]
        verb = {"tape": "calibrate"}.get(case.command, case.command.split("-")[0])
        line = f"visiodometry {verb}: error: " + fragment.format(disk=results["disk"], why=why)
        assert (res["rc"], res["err"]) == (1, line + "\n")
        # the earlier output as it was, and no partial output or temporary beside it
        run = next(r for r in _disk_runs(world, Path(results["disk"])) if r["name"] == case.command)
        assert res["earlier"] == run["earlier"]
        assert res["files"] == EARLIER_FILES, res["files"]
        return
    if argv[0] in ("track", "smooth"):
        argv = [*argv, "-o", str(tmp_path / "out"), "-q"]
    if case.kind == "usage":
        with pytest.raises(SystemExit) as exit_info:
            cli.main(argv)
        err = capfd.readouterr().err
        prog = "visiodometry " + " ".join(argv[:2] if argv[0] == "calibrate" else argv[:1])
        assert exit_info.value.code == 2
        assert err.startswith(f"usage: {prog} [-h]"), err
        assert err.endswith(f"\n{prog}: error: {fragment}\n"), err
        return
    rc = cli.main(argv)
    err = capfd.readouterr().err
    assert rc == 1, err
    # exactly one line on the terminal: the error, nothing from a library before it
    assert err.count("\n") == 1 and err.startswith(f"visiodometry {argv[0]}: error: "), err
    assert fragment in err, err
    assert not (tmp_path / "out").exists()


def test_plain_exponent_numbers_are_numbers(
    world: World, tmp_path: Path, capfd: pytest.CaptureFixture[str]
) -> None:
    # YAML 1.1 (PyYAML) reads 3e-1 as text, YAML 1.2 and JSON as a number: a number here,
    # in a rig as in a configuration
    rig = rig_file(world, tmp_path, set_wheelbase("3.3e-1"))
    cfg = tmp_path / "c.yaml"
    cfg.write_text("max_speed: 6e-1\nthreads: 1\n")
    out = tmp_path / "out"
    argv = ["smooth", str(world.folder), "--rig", rig, "--config", str(cfg), "-o", str(out), "-q"]
    assert cli.main(argv) == 0, capfd.readouterr().err
    settings = (out / "config.yaml").read_text()
    assert "max_speed: 0.6" in settings
    from visiodometry.core.rig import load_rig

    assert load_rig(rig).wheels.wheelbase_m == 0.33


# --------------------------------------------------------------------------- full disk

_DISK_SCRIPT = r"""
import json, os, resource, sys
from pathlib import Path

# imported before the disk is full or a limit set (numba writes its cache on import)
import visiodometry.datasets.simulator.run, visiodometry.fusion.fuse
import visiodometry.vision._kernels, visiodometry.app.calibrate
import visiodometry.app.commands.calibrate, visiodometry.app.commands.process
import visiodometry.app.commands.simulate, visiodometry.app.outputs
from visiodometry.app import cli

spec = json.loads(sys.argv[1])
disk, log = Path(spec["disk"]), Path(spec["log"])


def fill(free):
    # leave `free` bytes on the disk (a tmpfs): write until it is full, then give some back
    path = disk / "fill"
    with open(path, "ab", buffering=0) as f:
        for chunk in (1 << 20, 4096, 1):
            try:
                while True:
                    f.write(b"\0" * chunk)
            except OSError:
                pass
    os.truncate(path, max(path.stat().st_size - free, 0))


def run(argv, limit):
    soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
    saved = os.dup(2), os.dup(1)
    with open(log, "w+b") as f, open(os.devnull, "wb") as null:
        os.dup2(f.fileno(), 2)
        os.dup2(null.fileno(), 1)
        if limit:
            resource.setrlimit(resource.RLIMIT_FSIZE, (limit, hard))
        try:
            rc = cli.main(argv)
        except SystemExit as exit:
            rc = exit.code
        finally:
            sys.stdout.flush()
            sys.stderr.flush()
            resource.setrlimit(resource.RLIMIT_FSIZE, (soft, hard))
            os.dup2(saved[0], 2)
            os.dup2(saved[1], 1)
        f.seek(0)
        return rc, f.read().decode()


for run_spec in spec["runs"]:
    for rel, text in run_spec["earlier"].items():
        (disk / rel).parent.mkdir(parents=True, exist_ok=True)
        (disk / rel).write_text(text)
results = {}
for run_spec in spec["runs"]:
    if spec["mode"] == "full":
        fill(run_spec["free"])
    rc, err = run(run_spec["argv"], run_spec["limit"] if spec["mode"] == "limit" else 0)
    results[run_spec["name"]] = {
        "rc": rc,
        "err": err,
        "files": sorted(str(p.relative_to(disk)) for p in disk.rglob("*") if p.name != "fill"),
        "earlier": {rel: (disk / rel).read_text() for rel in run_spec["earlier"]},
    }
print(json.dumps(results))
"""


def _disk_runs(w: World, disk: Path) -> list[dict[str, Any]]:
    """smooth, calibrate tape and simulate onto ``disk``, each over an earlier output; the
    free space (tmpfs) or file-size limit lets each start writing before it fails."""
    return [
        {
            "name": "smooth",
            "argv": [
                "smooth",
                str(w.folder),
                "--rig",
                str(w.rig),
                "-o",
                str(disk / "run"),
                "-q",
                "--threads",
                "1",
            ],
            # an earlier smooth output: its marker says so (anything else is not replaced)
            "earlier": {
                "run/trajectory_fused.tum": "earlier smooth\n",
                "run/.visiodometry-output.json": '{"format": "visiodometry-output/1", '
                '"kind": "smooth"}\n',
            },
            "free": 16 << 10,
            "limit": 4 << 10,
        },
        {
            "name": "tape",
            "argv": ["calibrate", "tape", str(w.marks), "-o", str(disk / "camera.yaml")],
            "earlier": {"camera.yaml": "format: visiodometry-rig/1\n# earlier rig\n"},
            "free": 0,
            "limit": 1 << 10,
        },
        *(
            {
                "name": f"simulate-{fmt}",
                "argv": [
                    "simulate",
                    str(disk / f"sim-{fmt}"),
                    "--preset",
                    "slip",
                    "--format",
                    fmt,
                    "--overwrite",
                    "-q",
                ],
                "earlier": {f"sim-{fmt}/metadata.yaml": "earlier recording\n"},
                "free": 1 << 20,
                "limit": limit,
            }
            # a folder's largest files are its PNG frames, about 40 kB each
            for fmt, limit in (("mcap", 256 << 10), ("sqlite3", 256 << 10), ("folder", 16 << 10))
        ),
    ]


def _run_disk_script(w: World, tmp: Path, mode: str, prefix: list[str]) -> dict[str, Any]:
    disk = tmp / "disk"
    disk.mkdir()
    spec = {"disk": str(disk), "log": str(tmp / "stderr.log"), "mode": mode}
    spec["runs"] = _disk_runs(w, disk)  # type: ignore[assignment]
    script = tmp / "disk_script.py"
    script.write_text(_DISK_SCRIPT)
    out = subprocess.run(
        [*prefix, sys.executable, str(script), json.dumps(spec)],
        capture_output=True,
        text=True,
        cwd=Path(__file__).resolve().parents[1],
        check=False,
        timeout=300,
    )
    assert out.returncode == 0, out.stderr
    results: dict[str, Any] = json.loads(out.stdout)
    results["disk"] = str(disk)
    return results


def _namespace_tmpfs() -> list[str] | None:
    """The command prefix that runs a program with a 4 MB tmpfs mounted at its first
    argument, in a user and mount namespace of its own; ``None`` where not allowed."""
    unshare = shutil.which("unshare")
    if unshare is None:
        return None
    prefix = [
        unshare,
        "--user",
        "--map-root-user",
        "--mount",
        "sh",
        "-c",
        'mount -t tmpfs -o size=4m tmpfs "$1" && shift && exec "$@"',
        "sh",
    ]
    return prefix


@pytest.fixture(scope="module")
def full_disk(world: World, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    prefix = _namespace_tmpfs()
    tmp = tmp_path_factory.mktemp("full")
    probe = (
        subprocess.run([*prefix, str(tmp), "true"], capture_output=True, check=False)
        if prefix
        else None
    )
    if prefix is None or probe is None or probe.returncode != 0:
        pytest.skip(
            "cannot mount a small tmpfs in a user namespace here (unshare missing or "
            "unprivileged namespaces not allowed): the file-size-limit cases cover the path"
        )
    return _run_disk_script(world, tmp, "full", [*prefix, str(tmp / "disk")])


@pytest.fixture(scope="module")
def size_limit(world: World, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    if sys.platform == "win32":
        pytest.skip("no file-size limit (RLIMIT_FSIZE) on Windows")
    return _run_disk_script(world, tmp_path_factory.mktemp("limit"), "limit", [])


EARLIER_FILES = sorted(
    ["camera.yaml", "run", "run/.visiodometry-output.json", "run/trajectory_fused.tum"]
    + [f"sim-{fmt}{f}" for fmt in ("mcap", "sqlite3", "folder") for f in ("", "/metadata.yaml")]
)
