"""``kneeclinic tune``: identify the actuator and tune the collection PID for one participant and device."""

from __future__ import annotations

import argparse
import sys
from typing import Any

from kneeclinic.cli.common import EXIT_FAILED, EXIT_OK, add_common_arguments, print_json, registry_from
from kneeclinic.jsonio import json_safe
from kneeclinic.participants import ParticipantError, load_participant
from kneeclinic.safety import SafetyLimits
from kneeclinic.session import SessionConfig, derive_participant_id
from kneeclinic.store.ids import DataLayout
from kneeclinic.tuning.rule import derivative_in_words
from kneeclinic.tuning.step import accept_tuning, gains_in_use, run_tuning


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "tune",
        help="identify the actuator (relay test) and store tuned collection-PID gains for a participant",
        description="Run the relay-feedback identification test (at most 60 s, passive, through the safety "
        "supervisor, in a 90-120 deg window) and store the collection-PID gains it gives with the participant, "
        "for this device. Later PID sessions of that participant use them unless gains are given by --option. "
        "Example: kneeclinic tune --plant simulated-leg --participant P1 --json",
    )
    add_common_arguments(parser)
    parser.add_argument("--plant", default="simulated-leg", help="plant plugin (default: simulated-leg)")
    parser.add_argument(
        "--participant", required=True,
        help="participant: a simulated preset (P1..P5, D0), random:SEED, a parameter TOML file, or an ID",
    )
    parser.add_argument("--participant-id", help="storage ID when it differs from --participant")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--option", action="append", default=[], metavar="KEY=VALUE",
        help="plant option (for example port=/dev/pts/5 or params=FILE.toml)",
    )
    parser.add_argument("--json", action="store_true", help="print one JSON object: accepted, gains, duration_s, reason")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from kneeclinic.cli.run_cmd import _split_options

    registry = registry_from(args)
    shared, plant_options, _ = _split_options(args.option)
    pid = args.participant_id or derive_participant_id(args.participant)
    layout = DataLayout(args.data_dir)
    safety = SafetyLimits()
    try:
        record = load_participant(layout, pid)
        safety = record.safety_limits(safety)
    except ParticipantError:
        pass  # not registered: the default safe range, as for kneeclinic run
    base = SessionConfig(
        participant=args.participant,
        participant_id=args.participant_id,
        plant=args.plant,
        plant_options={**plant_options, **shared},
        seed=args.seed,
        data_dir=args.data_dir,
        safety=safety,
    )
    result = run_tuning(registry, base)
    stored = accept_tuning(args.data_dir, result) if result.accepted else None
    gains, source = gains_in_use(result, registry)
    record: dict[str, Any] = {**result.to_dict(), "gains": gains, "gains_source": source,
                              "stored": str(stored) if stored else None}
    if args.json:
        print_json(json_safe(record))
    else:
        lo, hi = result.knee_range_deg
        head = "accepted" if result.accepted else f"refused: {result.reason}"
        print(f"{head}\n  test {result.duration_s:.1f} s, knee {lo:.1f}-{hi:.1f} deg, file {result.path}")
        if result.estimate is not None:
            e = result.estimate
            print(f"  deadband (breakaway duty) {e.breakaway_duty:.2f}, Ku {e.ultimate_gain:.4f} duty/deg, "
                  f"Tu {e.ultimate_period_s:.2f} s, delay {e.lag_s:.2f} s, {e.cycles} cycles")
        print(f"  gains ({source}): kp {gains.get('kp', float('nan')):.4f}, ki {gains.get('ki', float('nan')):.4f}, "
              f"kd {gains.get('kd', float('nan')):.4f}, derivative {derivative_in_words(gains.get('derivative_weight', 0.0))}"
              + (f"; stored in {stored}" if stored else ""))
    if not result.accepted:
        print(f"kneeclinic: tuning refused: {result.reason}", file=sys.stderr)
    return EXIT_OK if result.accepted else EXIT_FAILED
