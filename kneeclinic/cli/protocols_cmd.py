"""``kneeclinic protocols [--json]``: the named reference-trajectory protocols."""

from __future__ import annotations

import argparse

from kneeclinic.cli.common import EXIT_OK, add_common_arguments, print_json, registry_from
from kneeclinic.protocols import list_protocols, load_protocol


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("protocols", help="list the named protocols (built-in and <data dir>/protocols)")
    add_common_arguments(parser)
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    registry = registry_from(args)
    search_dirs = [args.data_dir / "protocols"]
    rows = []
    for info in list_protocols(search_dirs):
        reference = load_protocol(str(info.path), registry)
        lo, hi = reference.bounds_deg()
        rows.append(
            {
                "name": info.name,
                "kind": info.kind,
                "description": info.description,
                "range_deg": [round(lo, 2), round(hi, 2)],
                "path": str(info.path),
            }
        )
    if args.json:
        print_json({"protocols": rows})
    else:
        for row in rows:
            lo, hi = row["range_deg"]
            print(f"{row['name']:<24} {row['kind']:<10} {lo:5.1f}-{hi:5.1f} deg  {row['description']}")
    return EXIT_OK
