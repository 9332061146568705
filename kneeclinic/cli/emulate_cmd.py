"""``kneeclinic emulate``: the exoskeleton's microcontroller on a pseudo-terminal, backed by a simulated participant.

It prints the device path on its first line (stdout), then serves until SIGINT or
SIGTERM, so that ``kneeclinic run --plant serial --option port=PATH`` runs a whole
session over a real serial link without hardware. The participant comes from the
plugin registry (plant ``simulated-leg`` unless ``--plant`` says otherwise).
``--device c`` serves the protocol from the C firmware core (``firmware/``, built
with the system's C compiler on first use) instead of the Python emulator; the
participant stays in Python either way.

The emulator stands in for a microcontroller, which never pauses and never sleeps
deeply: it serves with real-time scheduling and the CPUs kept awake where permitted
(:func:`kneeclinic.priority.realtime_loop`), and with what it imported frozen out of
Python's garbage collector (a full collection of those 80 000 objects took 47 ms, six
ticks' worth of the host's window; the collector still runs for what the session makes).
"""

from __future__ import annotations

import argparse
import gc
import os
import signal
import sys
import threading
from pathlib import Path
from typing import Any

from kneeclinic.cli.common import EXIT_OK, CliError, add_common_arguments, registry_from
from kneeclinic.link.emulator import DeviceEmulator
from kneeclinic.link.faults import FaultPlan, TimedFault
from kneeclinic.link.pty_port import PtyPort
from kneeclinic.priority import realtime_loop
from kneeclinic.protocols import load_protocol


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "emulate",
        help="emulate the exoskeleton's microcontroller on a pseudo-terminal",
        description="Emulate the exoskeleton's microcontroller on a pseudo-terminal; prints the device path, "
        "then serves until interrupted. Example: kneeclinic emulate --participant P1 --fault silence@5:0.5",
    )
    add_common_arguments(parser)
    parser.add_argument("--participant", required=True, help="simulated participant: P1..P5, D0, random:SEED, or a TOML file")
    parser.add_argument(
        "--device", choices=("python", "c"), default="python",
        help="the device side: the Python emulator, or the C firmware core built from firmware/ (default: python)",
    )
    parser.add_argument("--plant", default="simulated-leg", help="the simulated plant behind the device (default: simulated-leg)")
    parser.add_argument("--seed", type=int, help="the simulated plant's own seed (option seed)")
    parser.add_argument("--params", help="TOML file of parameter overrides (option params)")
    parser.add_argument("--drop", type=float, default=0.0, metavar="P", help="probability of losing each frame sent")
    parser.add_argument("--corrupt", type=float, default=0.0, metavar="P", help="probability of corrupting each frame sent")
    parser.add_argument(
        "--fault", action="append", default=[], metavar="KIND@T[:D]",
        help="timed fault, seconds after START: silence, delay, deaf or disconnect (repeatable)",
    )
    parser.add_argument("--fault-seed", type=int, default=0, help="seed for --drop and --corrupt")
    parser.add_argument("--link", type=Path, help="also make this symlink point at the device path")
    parser.add_argument("--quiet", action="store_true", help="log nothing but errors to stderr")
    parser.set_defaults(func=run)


def _participant_options(args: argparse.Namespace) -> dict[str, Any]:
    options: dict[str, Any] = {"participant": args.participant}
    if args.seed is not None:
        options["seed"] = args.seed
    if args.params:
        options["params"] = args.params
    return options


def _device(kind: str) -> type[DeviceEmulator]:
    """The emulator class for ``--device``; the C core is built (or found up to date) here."""
    if kind == "python":
        return DeviceEmulator
    from kneeclinic.link.firmware_build import FirmwareUnavailable  # only --device c needs ctypes and a compiler

    try:
        from kneeclinic.link.c_device import CDeviceEmulator
        from kneeclinic.link.c_core import library

        library()
    except FirmwareUnavailable as exc:
        raise CliError(f"--device c: {exc}") from None
    return CDeviceEmulator


def _firmware_name(args: argparse.Namespace) -> str:
    """What INFO reports (at most 64 bytes), naming the device side and the participant behind it."""
    prefix = "kneeclinic-emulator" if args.device == "python" else "kneeclinic-firmware 1.0 host"
    name = f"{prefix} ({args.plant} {args.participant})"
    return name if len(name.encode("utf-8")) <= 64 else name.encode("utf-8")[:64].decode("utf-8", "ignore")


def run(args: argparse.Namespace) -> int:
    registry = registry_from(args)
    try:
        faults = FaultPlan(
            drop=args.drop,
            corrupt=args.corrupt,
            timed=tuple(TimedFault.parse(text) for text in args.fault),
            seed=args.fault_seed,
        )
    except ValueError as exc:
        raise CliError(str(exc)) from None
    participant, _ = registry.make_plant(args.plant, _participant_options(args))
    protocol_dirs = [args.data_dir / "protocols"]

    def log(message: str) -> None:
        if not args.quiet:
            print(f"emulator: {message}", file=sys.stderr, flush=True)

    emulator = _device(args.device)(
        participant,
        faults=faults,
        resolve_reference=lambda name: load_protocol(name, registry, search_dirs=protocol_dirs),
        hard_limits_deg=participant.hard_limits_deg,
        firmware=_firmware_name(args),
        log=log,
    )
    port = PtyPort.open()
    stop = threading.Event()
    previous = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        if args.link is not None:
            args.link.unlink(missing_ok=True)
            os.symlink(port.path, args.link)
        print(port.path, flush=True)
        log(f"serving {args.participant} on {port.path}; stop with Ctrl-C")
        gc.collect()
        gc.freeze()
        with realtime_loop() as grant:
            log(f"scheduling: {grant.describe()}")
            reason = emulator.serve(port.master_fd, stop)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        port.close()
        if args.link is not None:
            args.link.unlink(missing_ok=True)
    stats = emulator.stats
    log(
        f"{reason}: {stats.starts} session(s), {stats.ticks} ticks, {stats.commands_ok} commands, "
        f"{stats.late_commands} late, {len(stats.watchdog_trips)} watchdog trip(s), "
        f"{emulator.parser.stats.rejected} frame(s) rejected"
        + (f"; late at device ticks {stats.late_ticks[:20]}" if stats.late_ticks else "")
    )
    return EXIT_OK
