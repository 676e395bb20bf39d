"""Layered configuration: built-in defaults < ``--config FILE`` (YAML) < command-line flags.

Every verb's options can be set in a YAML file, either at the top level or under a section
named after the verb (the section wins). The resolved configuration of a run is written into
its output folder (``config.yaml``), so every result says how it was made.
"""

from __future__ import annotations

import argparse
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from calibration.errors import ConfigError
from calibration.plain import plain

_DEFAULTS = "_config_defaults"
_CHOICES = "_config_choices"
_SKIP = {"help", "config", "version"}
#: Options only the command line sets, never a file: a run's saved configuration must not
#: let a later run replace what it names.
COMMAND_LINE_ONLY = {"overwrite"}


def add_config_option(parser: argparse.ArgumentParser) -> None:
    """Add ``--config FILE`` and remember every option's default for layering.

    Call after all of a verb's options are added: each option's default is recorded and
    replaced by ``SUPPRESS``, so that after parsing only the flags actually given are set.
    A verb with sub-commands (``calibrate tape``) gets the option on each sub-command.
    """
    subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    if subs:
        for choice in subs[0].choices.values():
            add_config_option(choice)
        return
    parser.add_argument(
        "--config",
        metavar="FILE",
        help="YAML file of option values (top level or under a section named after the "
        "command); command-line flags override it",
    )
    defaults: dict[str, Any] = {}
    choices: dict[str, list[Any]] = {}
    for action in parser._actions:
        if action.dest in _SKIP | COMMAND_LINE_ONLY or action.dest == argparse.SUPPRESS:
            continue
        if isinstance(action, argparse._SubParsersAction):
            continue
        defaults[action.dest] = action.default
        if action.choices is not None:
            choices[action.dest] = list(action.choices)
        if action.option_strings:  # positional arguments are always given on the line
            action.default = argparse.SUPPRESS
    parser.set_defaults(**{_DEFAULTS: defaults, _CHOICES: choices})


def _check_type(key: str, value: Any, default: Any, source: str) -> Any:
    if default is None or value is None:
        return value
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise ConfigError(f"{source}: {key}: expected true or false, got {value!r}")
        return value
    if isinstance(default, (int, float)) and not isinstance(default, bool):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{source}: {key}: expected a number, got {value!r}")
        return type(default)(value) if isinstance(default, float) else value
    if isinstance(default, str) and not isinstance(value, str):
        raise ConfigError(f"{source}: {key}: expected a string, got {value!r}")
    return value


def load_config_file(
    path: str | Path,
    verb: str,
    known: Mapping[str, Any],
    choices: Mapping[str, list[Any]] | None = None,
) -> dict[str, Any]:
    """Option values for ``verb`` from a YAML file; unknown keys (typos) and values outside an
    option's ``choices`` are errors."""
    import yaml

    p = Path(path)
    try:
        data = yaml.safe_load(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"{p}: configuration file not found") from None
    except yaml.YAMLError as err:
        raise ConfigError(f"{p}: not valid YAML") from err
    if data is None:
        return {}
    if not isinstance(data, Mapping):
        raise ConfigError(f"{p}: expected a mapping of option names to values")
    values: dict[str, Any] = {}
    section = data.get(verb)
    top = {k: v for k, v in data.items() if not isinstance(v, Mapping) or k in known}
    for layer, where in ((top, str(p)), (section or {}, f"{p}: {verb}")):
        if not isinstance(layer, Mapping):
            raise ConfigError(f"{where}: expected a mapping of option names to values")
        for key, value in layer.items():
            dest = str(key).replace("-", "_")
            if dest in COMMAND_LINE_ONLY:
                raise ConfigError(
                    f"{where}: {key}: only on the command line (--{dest.replace('_', '-')})"
                )
            if dest not in known:
                raise ConfigError(
                    f"{where}: {key}: unknown option for '{verb}'; expected one of "
                    f"{sorted(k.replace('_', '-') for k in known)}"
                )
            values[dest] = _check_type(str(key), value, known[dest], where)
            allowed = (choices or {}).get(dest)
            if allowed is not None and value not in allowed:
                raise ConfigError(f"{where}: {key}: expected one of {allowed}, got {value!r}")
    return values


def resolve(args: argparse.Namespace) -> dict[str, Any]:
    """Fill ``args`` with defaults < config file < flags; return the resolved settings."""
    defaults: dict[str, Any] = dict(getattr(args, _DEFAULTS, {}))
    given = {k: v for k, v in vars(args).items() if not k.startswith("_")}
    settings = dict(defaults)
    config_path = given.pop("config", None)
    if config_path:
        choices = getattr(args, _CHOICES, {})
        settings.update(load_config_file(config_path, str(args.verb), defaults, choices))
    settings.update(given)
    settings.pop("verb", None)
    for key, value in settings.items():
        setattr(args, key, value)
    return {
        k: plain(v, other=str) for k, v in sorted(settings.items()) if k not in COMMAND_LINE_ONLY
    }


def dump_settings(verb: str, settings: Mapping[str, Any]) -> str:
    """The resolved configuration as YAML, loadable again with ``--config``."""
    import yaml

    from visiodometry._version import __version__

    header = f"# visiodometry {__version__}: resolved configuration of '{verb}'\n"
    return header + yaml.safe_dump({verb: dict(settings)}, sort_keys=True)
