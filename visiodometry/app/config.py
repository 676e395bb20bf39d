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

from visiodometry.core.errors import ConfigError
from visiodometry.core.fileio import load_yaml, number_text_hint
from visiodometry.core.plain import plain

_DEFAULTS = "_config_defaults"
_CHOICES = "_config_choices"
_KINDS = "_config_kinds"
_SKIP = {"help", "config", "version"}
_FLAG_ACTIONS = (
    argparse._StoreTrueAction,
    argparse._StoreFalseAction,
    argparse.BooleanOptionalAction,
)
#: Options only the command line sets, never a file: a run's saved configuration must not
#: let a later run replace what it names.
COMMAND_LINE_ONLY = {"overwrite"}


def add_config_option(parser: argparse.ArgumentParser) -> None:
    """Add ``--config FILE`` and remember every option's default and type for layering.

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
    kinds: dict[str, type] = {}
    for action in parser._actions:
        if action.dest in _SKIP | COMMAND_LINE_ONLY or action.dest == argparse.SUPPRESS:
            continue
        if isinstance(action, argparse._SubParsersAction):
            continue
        defaults[action.dest] = action.default
        if action.choices is not None:
            choices[action.dest] = list(action.choices)
        kind = _kind(action)
        if kind is not None:
            kinds[action.dest] = kind
        if action.option_strings:  # positional arguments are always given on the line
            action.default = argparse.SUPPRESS
    parser.set_defaults(**{_DEFAULTS: defaults, _CHOICES: choices, _KINDS: kinds})


def _kind(action: argparse.Action) -> type | None:
    """The type a configuration value of ``action`` must have (what its flag parses to)."""
    if isinstance(action, _FLAG_ACTIONS):
        return bool
    if action.nargs not in (None, "?"):
        return None
    if action.type is None:
        return str
    return action.type if action.type in (int, float, str) else None  # type: ignore[return-value]


def _check_type(key: str, value: Any, kind: type | None, source: str) -> Any:
    """``value`` of option ``key`` as its flag would give it; one place for every option.

    Numbers are read as YAML numbers (:func:`visiodometry.core.fileio.load_yaml`: ``6e-1`` is a
    number); a quoted number is text, refused with a hint, as an integer written ``2.0``.
    """
    if value is None or kind is None:
        return value
    where = f"{source}: {key}"
    if kind is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true or false, got {value!r}")
        return value
    if kind is int:
        if isinstance(value, bool) or not isinstance(value, int):
            hint = number_text_hint(value)
            if isinstance(value, float) and value.is_integer():
                hint = f"; write it as an integer ({int(value)})"
            raise ConfigError(f"{where}: expected an integer, got {value!r}{hint}")
        return value
    if kind is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: expected a number, got {value!r}{number_text_hint(value)}")
        return float(value)
    if not isinstance(value, str):
        raise ConfigError(f"{where}: expected a string, got {value!r}")
    return value


def load_config_file(
    path: str | Path,
    verb: str,
    known: Mapping[str, Any],
    choices: Mapping[str, list[Any]] | None = None,
    kinds: Mapping[str, type] | None = None,
) -> dict[str, Any]:
    """Option values for ``verb`` from a YAML file; unknown keys (typos), values of another
    type than the option's flag takes (``kinds``, as :func:`add_config_option` records
    them) and values outside an option's ``choices`` are errors."""
    p = Path(path)
    data = load_yaml(p, "configuration")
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
            if value is None and known[dest] is not None:
                raise ConfigError(
                    f"{where}: {key}: no value; give one, or remove the key for the default "
                    f"({known[dest]!r})"
                )
            values[dest] = _check_type(str(key), value, (kinds or {}).get(dest), where)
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
        kinds = getattr(args, _KINDS, {})
        settings.update(load_config_file(config_path, str(args.verb), defaults, choices, kinds))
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
