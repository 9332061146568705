"""``kneeclinic inspect FILE [--json]``: a session file's metadata and summary."""

from __future__ import annotations

import argparse
from pathlib import Path

from kneeclinic.cli.common import EXIT_OK, json_safe, print_json
from kneeclinic.store.reader import format_inspection, summarise


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("inspect", help="print a session file's metadata and summary")
    parser.add_argument("file", type=Path, metavar="FILE")
    parser.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if args.json:
        print_json(json_safe(summarise(args.file)))
    else:
        print(format_inspection(args.file))
    return EXIT_OK
