"""``kneeclinic ports [--json]``: the serial ports this computer has (pyserial's ``list_ports``).

For a USB serial adapter with a latency timer (FTDI-style, ``kneeclinic.link.usb_latency``)
it also shows the timer, and whether connecting will have to lower it: the first thing to
look at when a new device's commands arrive late.
"""

from __future__ import annotations

import argparse

from serial.tools import list_ports

from kneeclinic.cli.common import EXIT_OK, print_json
from kneeclinic.link.usb_latency import MAX_MS, TARGET_MS, read_latency_timer


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "ports",
        help="list serial ports (for --plant serial --option port=...)",
        description="List the serial ports with their description and USB identity. A pseudo-terminal from "
        "`kneeclinic emulate` is not listed: use the path it prints.",
    )
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.set_defaults(func=run)


def available_ports() -> list[dict[str, str | int | None]]:
    """Every port pyserial finds, sorted by device path."""
    ports = []
    for info in sorted(list_ports.comports(), key=lambda p: p.device):
        ports.append({
            "device": info.device,
            "description": info.description,
            "hwid": info.hwid,
            "vid": info.vid,
            "pid": info.pid,
            "serial_number": info.serial_number,
            "manufacturer": info.manufacturer,
            "latency_timer_ms": read_latency_timer(info.device),
        })
    return ports


def latency_note(timer_ms: int | None) -> str:
    """What the port's latency timer means for a session, in a few words (empty: no such timer)."""
    if timer_ms is None:
        return ""
    if timer_ms <= MAX_MS:
        return f"  latency timer {timer_ms} ms"
    return f"  latency timer {timer_ms} ms: connecting sets it to {TARGET_MS} ms, or asks an administrator to"


def run(args: argparse.Namespace) -> int:
    ports = available_ports()
    if args.json:
        print_json({"ports": ports})
        return EXIT_OK
    if not ports:
        print("no serial ports found (an emulator's pty is not listed: use the path `kneeclinic emulate` prints)")
    for port in ports:
        timer = port["latency_timer_ms"]
        print(f"{port['device']:<24} {port['description']}  [{port['hwid']}]"
              f"{latency_note(timer if isinstance(timer, int) else None)}")
    return EXIT_OK
