"""Layered configuration: defaults < config file < flags, and one-line errors."""

from __future__ import annotations

import argparse
from pathlib import Path

import pytest
import yaml

from visiodometry.app.config import add_config_option, dump_settings, resolve
from visiodometry.core.errors import ConfigError


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser()
    p.add_argument("recording")
    p.add_argument("--max-speed", type=float, default=0.5)
    p.add_argument("--camera-topics", default=None)
    p.add_argument("--quiet", action="store_true")
    p.add_argument("--windows", choices=("aligned", "fixed"), default="aligned")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--survey", metavar="CSV")
    add_config_option(p)
    p.set_defaults(verb="smooth")
    return p


def test_defaults_then_file_then_flags(tmp_path: Path) -> None:
    cfg = tmp_path / "c.yaml"
    cfg.write_text("max-speed: 0.8\nsmooth:\n  quiet: true\n")
    args = parser().parse_args(["rec.bag", "--config", str(cfg)])
    settings = resolve(args)
    assert args.max_speed == 0.8 and args.quiet is True and args.camera_topics is None
    args = parser().parse_args(["rec.bag", "--config", str(cfg), "--max-speed", "0.3"])
    resolve(args)
    assert args.max_speed == 0.3
    # the written configuration loads back to the same settings
    out = tmp_path / "resolved.yaml"
    out.write_text(dump_settings("smooth", settings))
    again = parser().parse_args(["rec.bag", "--config", str(out)])
    assert resolve(again) == settings
    assert yaml.safe_load(out.read_text())["smooth"]["recording"] == "rec.bag"


def test_unknown_or_mistyped_keys_are_one_line_errors(tmp_path: Path) -> None:
    cfg = tmp_path / "c.yaml"
    cfg.write_text("max-sped: 0.8\n")
    with pytest.raises(ConfigError, match=r"c.yaml: max-sped: unknown option for 'smooth'"):
        resolve(parser().parse_args(["r", "--config", str(cfg)]))
    cfg.write_text("max-speed: fast\n")
    with pytest.raises(ConfigError, match=r"max-speed: expected a number"):
        resolve(parser().parse_args(["r", "--config", str(cfg)]))
    cfg.write_text("windows: fast\n")
    with pytest.raises(ConfigError, match=r"windows: expected one of \['aligned', 'fixed'\]"):
        resolve(parser().parse_args(["r", "--config", str(cfg)]))
    cfg.write_text("windows: fixed\n")
    args = parser().parse_args(["r", "--config", str(cfg)])
    resolve(args)
    assert args.windows == "fixed"
    with pytest.raises(ConfigError, match="configuration file not found"):
        resolve(parser().parse_args(["r", "--config", str(tmp_path / "none.yaml")]))


@pytest.mark.parametrize(
    ("text", "match"),
    [
        # each value is checked against what its flag parses to, not against its default
        ("threads: 1.5", r"c\.yaml: threads: expected an integer, got 1\.5$"),
        ("threads: 2.0", r"threads: expected an integer, got 2\.0; write it as an integer \(2\)"),
        ("threads: '2'", r"threads: expected an integer, got '2'; write the number without quotes"),
        (
            "max-speed: '6e-1'",
            r"max-speed: expected a number, got '6e-1'; write the number without",
        ),
        ("quiet: 1", r"quiet: expected true or false, got 1"),
        ("survey: 5", r"survey: expected a string, got 5"),  # default None, a file name
        ("camera-topics: [a, b]", r"camera-topics: expected a string, got \['a', 'b'\]"),
    ],
)
def test_values_have_their_flag_s_type(tmp_path: Path, text: str, match: str) -> None:
    cfg = tmp_path / "c.yaml"
    cfg.write_text(text + "\n")
    with pytest.raises(ConfigError, match=match):
        resolve(parser().parse_args(["r", "--config", str(cfg)]))


def test_plain_exponent_numbers_and_unreadable_files(tmp_path: Path) -> None:
    cfg = tmp_path / "c.yaml"
    cfg.write_text("max-speed: 6e-1\nthreads: 3\n")  # YAML 1.1 would read 6e-1 as text
    args = parser().parse_args(["r", "--config", str(cfg)])
    resolve(args)
    assert (args.max_speed, args.threads) == (0.6, 3)
    with pytest.raises(ConfigError, match=rf"{tmp_path}: is a folder; expected a configuration"):
        resolve(parser().parse_args(["r", "--config", str(tmp_path)]))
    cfg.write_bytes(b"threads: 3\nmax-speed: 0.\xb5\n")
    with pytest.raises(ConfigError, match=r"c\.yaml: line 2, column 14: byte 0xb5 is not UTF-8"):
        resolve(parser().parse_args(["r", "--config", str(cfg)]))
    cfg.write_text("threads: [3\n")
    with pytest.raises(ConfigError, match=r"c\.yaml: not valid YAML at line 2, column 1"):
        resolve(parser().parse_args(["r", "--config", str(cfg)]))
