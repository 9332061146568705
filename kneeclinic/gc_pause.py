"""Python's cyclic garbage collector held off while any control loop runs (process-wide, counted).

A full collection of a large heap (a UI's, or a batch worker's after many sessions) takes
tens of milliseconds of CPU in whichever thread triggers it. Inside a controller's
compute it exceeds the controller's budget and trips the supervisor: a batch once saw a
0.7 ms KMPC tick take 62 ms of CPU time, in one session of 210, depending on what the
worker had run before. In another thread it holds the GIL and delays the loop.
"""

from __future__ import annotations

import gc
import threading
from collections.abc import Iterator
from contextlib import contextmanager


class GcPause:
    """Counted, so that overlapping loops (a session and the device monitor) share one pause.

    A full collection of a UI's heap takes 50-100 ms and holds the GIL throughout; the
    control loop, in another thread of the same interpreter, would miss its deadlines
    (and a controller interrupted mid-compute would exceed its budget and trip the
    supervisor). So before a loop starts, the heap is collected once and frozen
    (existing objects are never scanned again) and automatic collection is switched
    off; when the last loop ends it is switched back on. Reference counting still frees
    everything acyclic meanwhile; ``benchmarks/tui_deadline.py`` measures the effect.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._holders = 0
        self._was_enabled = True

    def acquire(self) -> None:
        with self._lock:
            if self._holders == 0:
                self._was_enabled = gc.isenabled()
                gc.collect()
                gc.freeze()
                gc.disable()
            self._holders += 1

    def release(self) -> None:
        with self._lock:
            self._holders -= 1
            if self._holders == 0:
                gc.unfreeze()
                if self._was_enabled:
                    gc.enable()

    @property
    def paused(self) -> bool:
        return self._holders > 0

    @contextmanager
    def held(self) -> Iterator[None]:
        """``with GC_PAUSE.held():`` acquire and release around a block."""
        self.acquire()
        try:
            yield
        finally:
            self.release()


GC_PAUSE = GcPause()
"""The one process-wide pause every loop and recording uses."""

__all__ = ["GC_PAUSE", "GcPause"]
