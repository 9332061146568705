"""A pseudo-terminal pair for the emulator: the master side is the device's UART, the slave path the host's port."""

from __future__ import annotations

import os
import tty
from dataclasses import dataclass


@dataclass
class PtyPort:
    """An open pty pair in raw mode; the emulator keeps the slave open so the master never reads EIO."""

    master_fd: int
    slave_fd: int
    path: str

    @classmethod
    def open(cls) -> PtyPort:
        master, slave = os.openpty()
        tty.setraw(slave)  # no echo, no line editing, no CR/LF translation: a byte pipe
        return cls(master, slave, os.ttyname(slave))

    def close(self) -> None:
        """Close both ends: a host reading the slave sees the port vanish, as when a cable is pulled."""
        for fd in (self.master_fd, self.slave_fd):
            try:
                os.close(fd)
            except OSError:
                pass
