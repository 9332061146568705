"""What every subcommand shares: the data folder, plugin loading, options, and error reporting."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from kneeclinic.jsonio import json_default, json_safe
from kneeclinic.plugins import PluginRegistry, load_plugins

EXIT_OK = 0
EXIT_FAILED = 1
"""The command ran but what it did failed (a session faulted, a run was interrupted)."""
EXIT_BAD_INPUT = 2
"""Bad input: a malformed file, an unknown name, a bad participant ID. Nothing was written."""


class CliError(Exception):
    """A message for the user and an exit code; raised by subcommands, printed by main."""

    def __init__(self, message: str, code: int = EXIT_BAD_INPUT) -> None:
        super().__init__(message)
        self.code = code


DEFAULT_DATA_DIR = Path("sessions")


def add_common_arguments(parser: argparse.ArgumentParser) -> None:
    """A subcommand's ``--data-dir`` and ``--plugins-dir``, which may also come before its name.

    Their defaults are filled in by :func:`fill_common_defaults` after parsing: a subparser's
    own default would overwrite what was given before the command (``kneeclinic --data-dir X
    tune ...`` once wrote into ``./sessions``).
    """
    parser.add_argument(
        "--data-dir",
        type=Path,
        default=argparse.SUPPRESS,
        help="the data folder: participants, session files, models, and plugins/ (default: sessions)",
    )
    parser.add_argument(
        "--plugins-dir",
        type=Path,
        action="append",
        default=argparse.SUPPRESS,
        metavar="DIR",
        help="load every *.py plugin in DIR (repeatable); <data dir>/plugins is always loaded",
    )


def fill_common_defaults(args: argparse.Namespace) -> argparse.Namespace:
    """``data_dir`` and ``plugins_dir`` where neither the command nor the line before it gave them."""
    if not hasattr(args, "data_dir"):
        args.data_dir = DEFAULT_DATA_DIR
    if not hasattr(args, "plugins_dir"):
        args.plugins_dir = []
    return args


def registry_from(args: argparse.Namespace) -> PluginRegistry:
    """Load every plugin; a plugin that failed to load is reported on stderr, never fatal."""
    dirs: list[Path] = list(args.plugins_dir) + [args.data_dir / "plugins"]
    for folder in args.plugins_dir:
        if not folder.is_dir():
            raise CliError(f"--plugins-dir {folder}: not a folder")
    registry = load_plugins(dirs)
    for error in registry.errors:
        print(f"kneeclinic: plugin {error.source} failed to load: {error.message}", file=sys.stderr)
    return registry


def parse_options(pairs: Sequence[str], flag: str = "--option") -> dict[str, str]:
    """``key=value`` pairs into a dict; a malformed pair names itself."""
    options: dict[str, str] = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or not key.strip():
            raise CliError(f"{flag} {pair!r}: expected key=value")
        options[key.strip()] = value.strip()
    return options


def print_json(data: Any) -> None:
    print(json.dumps(data, indent=2, sort_keys=False, allow_nan=False, default=json_default))


Command = Callable[[argparse.Namespace], int]
