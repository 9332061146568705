"""Clocks for the control loop: as fast as possible, or paced to wall-clock time.

The loop asks its clock to wait for the start of tick k; a paced clock sleeps until
then and reports how late it woke (the deadline slip), a fast clock returns at once.
Injected, so tests drive the loop without sleeping.
"""

from __future__ import annotations

import threading
import time
from typing import Protocol


class LoopClock(Protocol):
    """Paces the control loop."""

    paced: bool
    """True when ticks follow the wall clock (the loop then asks for real-time scheduling)."""

    def start(self) -> None:
        """Mark tick 0 as now."""

    def wait_for_tick(self, tick: int, period_s: float) -> float:
        """Block until tick ``tick`` is due; return the lateness in milliseconds (0 if on time)."""


class FastClock:
    """Runs the loop as fast as the computer can (simulation, batch, tests)."""

    paced = False

    def start(self) -> None:
        pass

    def wait_for_tick(self, tick: int, period_s: float) -> float:
        return 0.0


class WallClock:
    """Paces the loop to wall-clock time, ``speed`` times faster (1.0 = real time).

    Sleeps coarsely, then spins for the last half millisecond, since ``time.sleep``
    can overshoot by a millisecond or more on a busy laptop.
    """

    SPIN_S = 0.0005
    paced = True

    def __init__(self, speed: float = 1.0) -> None:
        if not speed > 0:
            raise ValueError(f"clock speed must be positive, got {speed}")
        self.speed = speed
        self._t0 = time.perf_counter()

    def start(self) -> None:
        self._t0 = time.perf_counter()

    def wait_for_tick(self, tick: int, period_s: float) -> float:
        due = self._t0 + tick * period_s / self.speed
        remaining = due - time.perf_counter()
        if remaining > self.SPIN_S:
            time.sleep(remaining - self.SPIN_S)
        while time.perf_counter() < due:
            pass
        return max(0.0, (time.perf_counter() - due) * 1000.0)


class Cancelled(Exception):
    """Raised from a :class:`CancellableClock` when the user cancelled what it paces."""


class CancellableClock:
    """Wraps a clock so that whatever it paces can be abandoned between ticks.

    A vented calibration recording runs its own tick loop; wrapping its clock lets the
    clinician abort it (s or space) without that loop knowing about cancellation: the
    next tick raises :class:`Cancelled`, and the loop's own ``finally`` clauses tidy up.
    """

    def __init__(self, inner: LoopClock, cancel: threading.Event) -> None:
        self.inner = inner
        self.cancel = cancel
        self.paced = getattr(inner, "paced", True)

    def start(self) -> None:
        self.inner.start()

    def wait_for_tick(self, tick: int, period_s: float) -> float:
        if self.cancel.is_set():
            raise Cancelled("cancelled by the user")
        return self.inner.wait_for_tick(tick, period_s)

