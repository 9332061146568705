"""Registers the ``serial`` plant with kneeclinic (entry point ``kneeclinic_plugins.serial_plant.plugin``).

Options (``--option key=value``):

- ``port`` (required): a device path (``/dev/ttyACM0``, ``COM3``, the path ``kneeclinic
  emulate`` prints) or any pyserial URL (``socket://host:7000``, ``loop://``);
- ``baud``: default 921600 (a pseudo-terminal ignores it);
- ``timeout_ms``: silence after which the link counts as lost, 20..100, default 75;
- ``connect_timeout_s``: how long to wait for the handshake and the first sample, default 2;
- ``max_link_errors``: rejected frames per second tolerated before fault ``link-errors``, default 10;
- ``watchdog_ms``: asks the device for a shorter watchdog than its 100 ms, 20..100.

``participant`` is accepted and ignored: on hardware the participant is whoever sits in it.
"""

from __future__ import annotations

from collections.abc import Callable

from kneeclinic import hookimpl
from kneeclinic.api import OptionError, Options, Plant

from .plant import SerialPlant

__version__ = "0.1.0"

DESCRIPTION = "the exoskeleton's microcontroller over a serial port (or `kneeclinic emulate` on a pty)"


def make_serial_plant(options: Options) -> Plant:
    """Open the port named by option ``port`` and handshake with the device."""
    baud = options.int("baud", 921_600)
    if baud <= 0:
        raise OptionError("plant 'serial': option 'baud' must be positive")
    max_errors = options.int("max_link_errors", 10)
    if max_errors < 0:
        raise OptionError("plant 'serial': option 'max_link_errors' must be >= 0")
    connect_timeout = options.float("connect_timeout_s", 2.0)
    if connect_timeout <= 0:
        raise OptionError("plant 'serial': option 'connect_timeout_s' must be positive")
    return SerialPlant(
        options.str("port"),
        baud=baud,
        timeout_ms=options.float("timeout_ms", 75.0),
        connect_timeout_s=connect_timeout,
        max_link_errors=max_errors,
        watchdog_ms=options.int("watchdog_ms", 100),
    )


@hookimpl
def register_plants(register: Callable[..., None]) -> None:
    register("serial", make_serial_plant, DESCRIPTION)
