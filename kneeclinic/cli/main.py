"""The ``kneeclinic`` command: the TUI by default, headless subcommands otherwise.

Headless subcommands never import textual; only the bare ``kneeclinic`` (the TUI)
does, and only after its arguments have been parsed.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from kneeclinic import __version__
from kneeclinic.api import PluginError
from kneeclinic.cli import (
    batch_cmd,
    bench_cmd,
    emulate_cmd,
    export_cmd,
    inspect_cmd,
    plugins_cmd,
    ports_cmd,
    protocols_cmd,
    recover_cmd,
    report_cmd,
    run_cmd,
    train_cmd,
    tune_cmd,
)
from kneeclinic.cli.common import EXIT_BAD_INPUT, EXIT_FAILED, CliError, fill_common_defaults


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="kneeclinic",
        description="Knee rehabilitation on a soft pneumatic exoskeleton. With no command: the clinician TUI.",
    )
    parser.add_argument("--version", action="version", version=f"kneeclinic {__version__}")
    # For the TUI, and for any command (each also takes them after its name).
    parser.add_argument("--data-dir", type=Path, default=argparse.SUPPRESS, help="the data folder (default: sessions)")
    parser.add_argument(
        "--plugins-dir", type=Path, action="append", default=argparse.SUPPRESS, metavar="DIR",
        help="load every *.py plugin in DIR (repeatable)",
    )
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    for module in (
        run_cmd, batch_cmd, plugins_cmd, protocols_cmd, inspect_cmd, recover_cmd, export_cmd, bench_cmd, emulate_cmd,
        ports_cmd, train_cmd, tune_cmd, report_cmd,
    ):
        module.add_parser(subparsers)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = fill_common_defaults(parser.parse_args(argv))
    try:
        if args.command is None:
            from kneeclinic.tui.app import run_app  # the only place textual is imported

            return run_app(data_dir=args.data_dir, plugins_dirs=args.plugins_dir)
        return int(args.func(args))
    except CliError as exc:
        print(f"kneeclinic: {exc}", file=sys.stderr)
        return exc.code
    except (PluginError, ValueError, OSError) as exc:
        # Bad input from files, names, IDs and plugin options: one clear line, nothing written.
        print(f"kneeclinic: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print("kneeclinic: interrupted", file=sys.stderr)
        return EXIT_FAILED


if __name__ == "__main__":
    sys.exit(main())
