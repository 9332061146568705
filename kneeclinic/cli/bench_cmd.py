"""``kneeclinic bench [--json]``: this computer's control-tick latency, simulation speed and training throughput."""

from __future__ import annotations

import argparse
from pathlib import Path

from kneeclinic.bench import bench, format_report
from kneeclinic.cli.common import EXIT_OK, add_common_arguments, json_safe, print_json, registry_from


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("bench", help="measure control-tick latency and simulation speed on this computer")
    add_common_arguments(parser)
    parser.add_argument("--participant", default="P1", help="simulated participant (default P1)")
    parser.add_argument("--duration", type=float, default=60.0, help="seconds per session (default 60)")
    parser.add_argument("--repeats", type=int, default=3, help="sessions per controller (default 3)")
    parser.add_argument("--controller", action="append", help="only these controllers (repeatable)")
    parser.add_argument("--model", type=Path, help="Koopman model for kmpc/klqr (default: train a small one, timed)")
    parser.add_argument("--train-epochs", type=int, default=30, help="epochs for the benchmark's own model")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    report = bench(
        registry_from(args),
        participant=args.participant,
        duration_s=args.duration,
        repeats=args.repeats,
        controllers=args.controller,
        model_path=args.model,
        train_epochs=args.train_epochs,
    )
    if args.json:
        print_json(json_safe(report))
    else:
        print(format_report(report))
    return EXIT_OK
