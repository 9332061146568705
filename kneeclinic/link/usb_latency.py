"""A USB serial adapter's receive latency timer: checked, and lowered where permitted, when the port opens.

FTDI adapters (Linux's ``ftdi_sio`` driver, and others that follow it) hold the bytes
they receive until 62 have arrived or their *latency timer* runs out: 16 ms unless
someone changed it. The device's sample frames are short, so each would reach the host
up to 16 ms late, after the device's 8 ms window for the next command has closed: every
command late, the device holding the previous duty at every tick. Real-time users of
these adapters set the timer to 1 ms; Linux exposes it as
``/sys/bus/usb-serial/devices/<ttyUSBn>/latency_timer`` (milliseconds).

When the port is such an adapter, :func:`ensure_low_latency` sets the timer to
:data:`TARGET_MS` if it is above :data:`MAX_MS` and the file is writable (root, or a
udev rule), and otherwise refuses the connection naming the value and the fix. Ports
without the file (a native USB device, a pseudo-terminal, ``socket://``) have no such
timer and pass unchanged.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

SYSFS = Path("/sys")
TARGET_MS = 1
MAX_MS = 2
"""The longest latency timer accepted: a quarter of the device's 8 ms command window."""


class LatencyTimerTooLong(ValueError):
    """The adapter's latency timer is too long and cannot be lowered here; the message says how to."""


@dataclass(frozen=True)
class LatencyTimer:
    """What was found and done: the file, the value found, the value now in force."""

    path: Path
    found_ms: int
    now_ms: int

    def describe(self) -> str:
        if self.found_ms == self.now_ms:
            return f"USB adapter latency timer {self.now_ms} ms"
        return f"USB adapter latency timer lowered from {self.found_ms} to {self.now_ms} ms"


def latency_timer_file(port: str, sysfs: Path | None = None) -> Path | None:
    """The latency-timer file of the adapter behind ``port`` (symlinks such as ``/dev/serial/by-id/...`` followed)."""
    if "://" in port:
        return None
    name = Path(os.path.realpath(port)).name
    candidate = (sysfs or SYSFS) / "bus" / "usb-serial" / "devices" / name / "latency_timer"
    return candidate if candidate.is_file() else None


def _read_ms(path: Path) -> int | None:
    try:
        return int(path.read_text().strip())
    except (OSError, ValueError):
        return None


def read_latency_timer(port: str, sysfs: Path | None = None) -> int | None:
    """The adapter's latency timer in milliseconds, or None when the port has none (or it cannot be read)."""
    path = latency_timer_file(port, sysfs)
    return _read_ms(path) if path is not None else None


def ensure_low_latency(port: str, sysfs: Path | None = None) -> LatencyTimer | None:
    """Check the adapter's latency timer and lower it if needed; None when the port has no such timer.

    Raises :class:`LatencyTimerTooLong` when the timer is above :data:`MAX_MS` and the
    file cannot be written.
    """
    path = latency_timer_file(port, sysfs)
    found = _read_ms(path) if path is not None else None
    if path is None or found is None:
        return None  # no timer, or unreadable: nothing known to check against
    if found <= MAX_MS:
        return LatencyTimer(path, found, found)
    try:
        path.write_text(f"{TARGET_MS}\n")
    except OSError:
        pass
    now = _read_ms(path)
    if now is None:
        now = found
    if now > MAX_MS:
        raise LatencyTimerTooLong(
            f"the USB serial adapter on {port} holds what it receives for {found} ms (its latency timer), "
            f"longer than the {MAX_MS} ms the device's 8 ms command window allows, and it could not be lowered "
            f"here. Set it to {TARGET_MS} ms as an administrator: echo {TARGET_MS} | sudo tee {path} "
            "(or a udev rule, docs/serial-protocol.md)"
        )
    return LatencyTimer(path, found, now)
