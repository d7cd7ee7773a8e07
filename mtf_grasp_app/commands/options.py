"""Command-line options shared by the ``mtf-grasp`` commands, all read into one :class:`RunSettings`.

``--run-config FILE|K=V`` takes run-config overrides the way ``flwr run`` does; a command may also
offer a few run-config keys as their own flags (``--beta 0.7``). Defaults and choices come from
:class:`~mtf_grasp_app.settings.RunSettings` and its checks, never from the command.
"""

from __future__ import annotations

import argparse
import re
import tomllib
from collections.abc import Sequence
from dataclasses import fields
from pathlib import Path

from mtf_grasp_app.errors import ArgumentError
from mtf_grasp_app.settings import CHOICES, ConfigError, RunSettings, check_data_paths, load_settings

__all__ = ["add_run_config_option", "add_setting_options", "read_run_config_args", "settings_from_args"]

_DEFAULTS = RunSettings()
_TYPES = {f.name.replace("_", "-"): type(getattr(_DEFAULTS, f.name)) for f in fields(RunSettings)}


def add_run_config_option(parser: argparse.ArgumentParser) -> None:
    """The ``--run-config FILE|K=V`` option of every command that starts or inspects a run."""
    parser.add_argument("--run-config", action="append", default=[], metavar="FILE|K=V",
                        help="a TOML file of run-config overrides, or KEY=VALUE (TOML value); repeatable")


def add_setting_options(parser: argparse.ArgumentParser, keys: Sequence[str]) -> None:
    """One ``--KEY`` flag per run-config key, with the settings' default and choices in its help."""
    for key in keys:
        kind = _TYPES[key]
        default = getattr(_DEFAULTS, key.replace("-", "_"))
        choices = CHOICES.get(key.replace("-", "_"))
        help_text = f"run config {key} (default {default!r})"
        if kind is bool:
            parser.add_argument(f"--{key}", action=argparse.BooleanOptionalAction, default=None, help=help_text)
        else:
            parser.add_argument(f"--{key}", type=kind, default=None, choices=choices, help=help_text)


# A KEY=VALUE pair as ``flwr run --run-config`` splits them: a quoted value may hold spaces.
_PAIR = re.compile(r"""(\S+?)=('[^']*'|"[^"]*"|\S+)""")
_BARE_WORD = re.compile(r"^[A-Za-z_][\w.+-]*$")


def _toml_value(key: str, text: str, item: str) -> object:
    """One ``--run-config`` value, read as TOML; a bare word gets the quoting hint.

    ``flwr run --run-config 'strategy=fedavg'`` stops with a generic "invalid format" message that
    names no key; here the key and the fix are named.
    """
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError as error:
        if _BARE_WORD.match(text):
            hint = (f"a string needs double quotes: {key}=\"{text}\" (in a shell: --run-config "
                    f"'{key}=\"{text}\"')")
        else:
            hint = f"{error}; a string needs double quotes, e.g. {key}=\"...\""
        raise ConfigError(key, f"--run-config {item!r}: {text!r} is not a TOML value: {hint}") from None


def _read_toml_file(path: Path) -> dict[str, object]:
    """A ``--run-config`` TOML file, with errors naming the file."""
    try:
        return dict(tomllib.loads(path.read_bytes().decode("utf-8")))
    except UnicodeDecodeError as error:
        raise ArgumentError(f"--run-config {path}: not UTF-8 text (byte offset {error.start})") from None
    except tomllib.TOMLDecodeError as error:
        raise ArgumentError(f"--run-config {path}: not valid TOML ({error}); strings need double quotes") from None


def read_run_config_args(items: Sequence[str]) -> dict[str, object]:
    """Merge ``--run-config`` arguments, in order: TOML files and ``KEY=VALUE`` pairs.

    ``flwr run`` accepts one kind or the other, not both, so they are merged here. One argument
    may hold several space-separated pairs, as with ``flwr run`` (``'lr=0.01 strategy="fedavg"'``).

    Raises
    ------
    ConfigError
        A value that is not TOML, naming the key (an unquoted string gets the quoted form).
    ArgumentError
        An argument that is neither a file nor KEY=VALUE pairs, or a file that is not TOML.
    FileNotFoundError
        A ``.toml`` argument that names no file.
    """
    values: dict[str, object] = {}
    for item in items:
        path = Path(item)
        if path.suffix == ".toml" or path.is_file():
            if not path.is_file():
                raise FileNotFoundError(f"--run-config: no file {path}")
            values.update(_read_toml_file(path))
            continue
        pairs = _PAIR.findall(item)
        for key, text in pairs:  # first, so that 'run-name=my run' gets the quoting hint
            values[key.strip()] = _toml_value(key.strip(), text.strip(), item)
        leftover = _PAIR.sub("", item).strip()
        if not pairs or leftover:
            raise ArgumentError(f"--run-config {item!r}: expected a TOML file or KEY=VALUE pairs"
                                + (f" (cannot read {leftover!r})" if pairs else ""))
    return values


def settings_from_args(args: argparse.Namespace, keys: Sequence[str] = (), check_paths: bool = False) -> RunSettings:
    """``--run-config`` overrides, then the given ``--KEY`` flags, validated as one run config.

    The dataset's ``data-dir`` and ``categories`` are checked too (the commands that build their
    settings here read the dataset), so a missing one stops before anything is loaded; with
    ``check_paths`` every path the server reads is (:func:`~mtf_grasp_app.settings.load_settings`).
    """
    values = read_run_config_args(getattr(args, "run_config", []))
    for key in keys:
        value = getattr(args, key.replace("-", "_"))
        if value is not None:
            values[key] = value
    settings = load_settings(values, check_paths=check_paths)
    check_data_paths(settings)
    return settings
