"""``kneeclinic ports [--json]``: the serial ports this computer has (pyserial's ``list_ports``)."""

from __future__ import annotations

import argparse

from serial.tools import list_ports

from kneeclinic.cli.common import EXIT_OK, print_json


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
        })
    return ports


def run(args: argparse.Namespace) -> int:
    ports = available_ports()
    if args.json:
        print_json({"ports": ports})
        return EXIT_OK
    if not ports:
        print("no serial ports found (an emulator's pty is not listed: use the path `kneeclinic emulate` prints)")
    for port in ports:
        print(f"{port['device']:<24} {port['description']}  [{port['hwid']}]")
    return EXIT_OK
