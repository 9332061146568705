"""``kneeclinic plugins [--json]``: every registered plugin with its kind, name, source and version."""

from __future__ import annotations

import argparse

from kneeclinic.cli.common import EXIT_OK, add_common_arguments, print_json, registry_from


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("plugins", help="list the registered controllers, plants and protocol kinds")
    add_common_arguments(parser)
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    registry = registry_from(args)
    if args.json:
        print_json(
            {
                "plugins": [reg.as_json() for reg in registry.all()],
                "errors": [{"source": e.source, "message": e.message} for e in registry.errors],
            }
        )
        return EXIT_OK
    for reg in registry.all():
        print(f"{reg.kind:<14} {reg.name:<16} {reg.version:<10} {reg.description}")
        print(f"{'':<14} {'':<16} from {reg.source}")
    for error in registry.errors:
        print(f"{'error':<14} {error.source}: {error.message}")
    return EXIT_OK
