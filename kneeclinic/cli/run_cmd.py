"""``kneeclinic run``: one session, headless, into one session file."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from kneeclinic.api import MODES
from kneeclinic.cli.common import (
    EXIT_FAILED,
    EXIT_OK,
    CliError,
    add_common_arguments,
    json_safe,
    parse_options,
    print_json,
    registry_from,
)
from kneeclinic.emg_notch import PowerlineNotch
from kneeclinic.excitation import Excitation, parse_excitation
from kneeclinic.safety import SafetyLimits
from kneeclinic.session import SessionConfig, prepare_session, run_prepared, summary_of


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "run",
        help="run one session headless and write its session file",
        description="Run one session headless. Example: kneeclinic run --participant P1 --controller pid "
        "--protocol sine-0.20hz-90-120 --mode passive --duration 60 --json",
    )
    add_common_arguments(parser)
    parser.add_argument("--plant", default="simulated-leg", help="plant plugin (default: simulated-leg)")
    parser.add_argument(
        "--participant",
        required=True,
        help="participant: a simulated preset (P1..P5, D0), random:SEED, a parameter TOML file, or an ID",
    )
    parser.add_argument("--participant-id", help="storage ID when it differs from --participant")
    parser.add_argument("--controller", default="pid", help="controller plugin (default: pid)")
    parser.add_argument("--protocol", default="sine-0.20hz-90-120", help="protocol name or TOML file")
    parser.add_argument("--mode", choices=MODES, default="passive")
    parser.add_argument("--duration", type=float, default=60.0, help="seconds (default 60)")
    parser.add_argument("--model", type=Path, help="Koopman model file for kmpc/klqr (written by kneeclinic train)")
    parser.add_argument("--out", type=Path, help="folder for the session file (default: <data dir>/<participant>/sessions)")
    parser.add_argument("--realtime", action="store_true", help="pace a simulated plant at wall-clock speed")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--powerline-hz", type=float, choices=(50.0, 60.0), default=None,
        help="EMG powerline notch at 50 or 60 Hz and harmonics (default: the clinic's setting in <data dir>/clinic.json, else off)",
    )
    parser.add_argument(
        "--excitation",
        default="none",
        metavar="KIND[:AMPLITUDE]",
        help="informative collection: a seeded dither added to the controller's duty, 'telegraph' "
        "(+-0.15 duty, holds 0.1-0.5 s) or 'telegraph:0.10'; default none",
    )
    parser.add_argument("--excitation-seed", type=int, help="the dither's seed (default: --seed)")
    parser.add_argument(
        "--safe-range",
        type=_parse_range,
        default=SafetyLimits().safe_range_deg,
        metavar="LO-HI",
        help="the participant's safe range of motion in degrees (default %(default)s)",
    )
    parser.add_argument(
        "--option",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="plugin option, offered to plant and controller; prefix plant. or controller. to address one",
    )
    parser.add_argument("--json", action="store_true", help="print one JSON object (the keys of a summary.json run)")
    parser.set_defaults(func=run)


def _parse_range(text: str) -> tuple[float, float]:
    lo, sep, hi = text.partition("-")
    try:
        if not sep:
            raise ValueError
        return float(lo), float(hi)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected LO-HI in degrees, for example 85-140") from None


def _split_options(pairs: list[str]) -> tuple[dict[str, str], dict[str, str], dict[str, str]]:
    shared: dict[str, str] = {}
    plant: dict[str, str] = {}
    controller: dict[str, str] = {}
    for key, value in parse_options(pairs).items():
        if key.startswith("plant."):
            plant[key.removeprefix("plant.")] = value
        elif key.startswith("controller."):
            controller[key.removeprefix("controller.")] = value
        else:
            shared[key] = value
    return shared, plant, controller


def _excitation(args: argparse.Namespace) -> Excitation | None:
    seed = args.excitation_seed if args.excitation_seed is not None else args.seed
    try:
        return parse_excitation(args.excitation, seed=seed)
    except ValueError as exc:
        raise CliError(f"--excitation: {exc}") from None


def run(args: argparse.Namespace) -> int:
    registry = registry_from(args)
    excitation = _excitation(args)
    shared, plant_options, controller_options = _split_options(args.option)
    config = SessionConfig(
        participant=args.participant,
        participant_id=args.participant_id,
        mode=args.mode,
        plant=args.plant,
        plant_options=plant_options,
        controller=args.controller,
        controller_options=controller_options,
        options=shared,
        protocol=args.protocol,
        duration_s=args.duration,
        realtime=args.realtime,
        seed=args.seed,
        data_dir=args.data_dir,
        out_dir=args.out,
        safety=SafetyLimits(safe_range_deg=args.safe_range),
        model_path=args.model,
        powerline=PowerlineNotch(mains_hz=args.powerline_hz) if args.powerline_hz else None,
        excitation=excitation,
    )
    prepared = prepare_session(config, registry)
    if not args.json:
        print(f"session file: {prepared.path}", file=sys.stderr)
    try:
        result = run_prepared(prepared)
    except KeyboardInterrupt:
        raise CliError(f"interrupted; the session file {prepared.path} holds everything up to the stop", EXIT_FAILED)
    summary = summary_of(result)
    record = {
        "participant": prepared.participant_id,
        "mode": config.mode,
        "controller": config.controller,
        "model": prepared.metadata["model"]["label"],
        "protocol": prepared.reference.name or config.protocol,
        "rmse_deg": summary["rmse_deg"],
        "duration_s": summary["duration_s"],
        "safety_events": summary["safety_events"],
        "file": str(prepared.path),
        "tick_ms_p50": summary["tick_ms_p50"],
        "tick_ms_p99": summary["tick_ms_p99"],
        "status": result.status,
        "excitation": prepared.metadata["excitation"],
        "events": [{"time_s": e.time_s, "kind": e.kind, "message": e.message} for e in result.events],
        "wall_s": result.wall_s,
        "realtime_factor": (result.duration_s / result.wall_s) if result.wall_s > 0 else None,
        "realtime": result.realtime,
    }
    if args.json:
        print_json(json_safe(record))
    else:
        print(
            f"{result.status}: {result.duration_s:.1f} s, RMSE {result.rmse_deg:.2f} deg, "
            f"{result.safety_trips} safety event(s), controller tick p50 {result.tick_ms_p50:.3f} ms "
            f"p99 {result.tick_ms_p99:.3f} ms; {record['realtime_factor']:.0f}x real time"
        )
        for event in result.events:
            print(f"  t={event.time_s:7.2f} s  {event.kind}: {event.message}")
    if result.error:
        print(f"kneeclinic: {result.error}", file=sys.stderr)
    return EXIT_OK if result.status == "completed" else EXIT_FAILED
