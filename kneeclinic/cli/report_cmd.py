"""``kneeclinic report PARTICIPANT``: a participant's progress report as Markdown or HTML, with figures.

Sessions over time, RMSE per protocol and mode, the models used, safety events, how each
session ended (armed vs total time) and the calibration, read from the data folder. A bad
or unknown participant ID is refused (exit 2, nothing written); a session file that cannot
be read is listed in the report.
"""

from __future__ import annotations

import argparse
from dataclasses import asdict
from pathlib import Path

from kneeclinic.cli.common import EXIT_OK, CliError, json_safe, print_json
from kneeclinic.store.ids import DataLayout


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "report",
        help="a participant's progress report (Markdown or HTML, with figures)",
        description="Write a participant's progress report: sessions over time, RMSE per protocol and mode, "
        "the models used, safety events, how each session ended, and the calibration. Example: "
        "kneeclinic report P1 --format html",
    )
    parser.add_argument("participant", metavar="PARTICIPANT", help="the participant's ID")
    parser.add_argument(
        "--data-dir", type=Path, default=argparse.SUPPRESS, help="the data folder (default: sessions)"
    )
    parser.add_argument(
        "--format", choices=("md", "html"), default=None,
        help="md: Markdown with PNG figures beside it; html: one file with the figures embedded "
        "(default: from --out's suffix, else md)",
    )
    parser.add_argument(
        "--out", type=Path, metavar="PATH",
        help="the report file (default: <data dir>/participants/<ID>/reports/<UTC time>_progress.md or .html)",
    )
    parser.add_argument("--json", action="store_true", help="print one JSON object: the files written and the RMSE table")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from kneeclinic.report import ProgressReportError, create_progress_report
    from kneeclinic.report.compose import rmse_table

    try:
        written = create_progress_report(DataLayout(args.data_dir), args.participant, args.format, out=args.out)
    except ProgressReportError as exc:
        raise CliError(str(exc)) from None
    facts = written.facts
    if args.json:
        print_json(json_safe({
            "participant": facts.pid,
            "report": str(written.path),
            "format": written.format,
            "figures": [str(p) for p in written.figures],
            "sessions": len(facts.sessions),
            "rmse": [asdict(row) for row in rmse_table(facts.sessions)],
            "safety_events": sum(len(s.safety_events) for s in facts.sessions),
            "problems": facts.problems,
        }))
    else:
        print(f"progress report for {facts.pid}: {written.path}")
        print(f"  {len(facts.sessions)} session(s), {len(facts.models)} model(s)"
              + (f", {len(written.figures)} figure file(s) beside it" if written.figures else ""))
        for problem in facts.problems:
            print(f"  could not read: {problem}")
    return EXIT_OK
