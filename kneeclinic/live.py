"""What a running session publishes for the UI: a ring of recent ticks plus running statistics.

The control loop writes one row per tick (cheap: a few array stores); the UI takes a
:meth:`LiveBuffer.snapshot` at 10-20 Hz from a timer and never touches the loop's own state.

The ring can live in memory shared with another process (:meth:`LiveBuffer.share`,
:meth:`LiveBuffer.over`): the control process (:mod:`kneeclinic.control_process`)
writes it and the UI's process reads it, so the loop never waits for the UI (no pipe
that can fill, no lock held across processes). Writers bump a sequence number before
and after each row (a seqlock); a reader copies and retries if the number moved or was
odd meanwhile, so a snapshot is always one consistent state. Events, the finished flag
and the status are per process: the control process forwards events to the UI's copy.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from kneeclinic.api import CONTROL_PERIOD_S
from kneeclinic.safety import SafetyEvent, SafetyState

_TIME, _ANGLE, _REFERENCE, _DUTY, _EMG0, _EMG1 = range(6)
_COLUMNS = 6
_SEQ, _TICKS, _SQ_ERROR, _ARMED, _STATE = range(5)
_HEADER = 5


@dataclass(frozen=True)
class LiveSnapshot:
    """A consistent copy of the recent past, oldest first."""

    time_s: NDArray[np.float64]
    angle_deg: NDArray[np.float64]
    reference_deg: NDArray[np.float64]
    duty: NDArray[np.float64]
    emg: NDArray[np.float64]
    ticks: int
    running_rmse_deg: float
    state: SafetyState
    events: tuple[SafetyEvent, ...]
    finished: bool
    status: str

    @property
    def elapsed_s(self) -> float:
        """Session seconds behind this snapshot (its ticks at the control period)."""
        return self.ticks * CONTROL_PERIOD_S


def _views(block: NDArray[np.float64], capacity: int) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The header and the (capacity, columns) rows of one flat float64 block."""
    return block[:_HEADER], block[_HEADER:].reshape(capacity, _COLUMNS)


class LiveBuffer:
    """A fixed-size ring of the last ``capacity`` ticks plus running statistics."""

    def __init__(self, capacity: int = 1500, *, block: NDArray[np.float64] | None = None) -> None:
        if capacity <= 0:
            raise ValueError(f"a live buffer needs a positive capacity, got {capacity}")
        self.capacity = capacity
        self._lock = threading.Lock()
        if block is None:
            block = np.zeros(_HEADER + capacity * _COLUMNS)
            block[_STATE] = int(SafetyState.ARMED)
        self._block = block
        self._header, self._rows = _views(block, capacity)
        self._shared: Any = None
        self._events: list[SafetyEvent] = []
        self._finished = False
        self._status = "starting"

    # ------------------------------------------------------------ sharing

    def share(self, context: Any) -> Any:
        """Move the ring into memory another process can map; returns that memory (a ``RawArray``).

        ``context`` is the multiprocessing context the other process is started from; pass
        the returned array to it and build its writer with :meth:`over`.
        """
        with self._lock:
            if self._shared is None:
                raw = context.RawArray("d", self._block.size)
                block = np.frombuffer(raw, dtype=np.float64)
                block[:] = self._block
                self._shared = raw
                self._block = block
                self._header, self._rows = _views(block, self.capacity)
            return self._shared

    def unshare(self) -> None:
        """Copy the ring back into this process's own memory (once the other process has ended)."""
        with self._lock:
            if self._shared is not None:
                self._block = self._block.copy()
                self._header, self._rows = _views(self._block, self.capacity)
                self._shared = None

    @classmethod
    def over(cls, raw: Any, capacity: int) -> LiveBuffer:
        """A buffer that writes into ``raw``, a ring shared by :meth:`share` in another process."""
        block = np.frombuffer(raw, dtype=np.float64)
        if block.size != _HEADER + capacity * _COLUMNS:
            raise ValueError(f"shared live ring holds {block.size} values, not a ring of {capacity} ticks")
        return cls(capacity, block=block)

    # ------------------------------------------------------------ writing

    def push(
        self,
        time_s: float,
        angle_deg: float,
        reference_deg: float,
        duty: float,
        emg: NDArray[np.float64],
        state: SafetyState,
    ) -> None:
        with self._lock:
            header = self._header
            header[_SEQ] += 1.0  # odd: a row is being written
            ticks = int(header[_TICKS])
            row = self._rows[ticks % self.capacity]
            row[_TIME] = time_s
            row[_ANGLE] = angle_deg
            row[_REFERENCE] = reference_deg
            row[_DUTY] = duty
            row[_EMG0] = emg[0]
            row[_EMG1] = emg[1]
            header[_TICKS] = ticks + 1
            header[_STATE] = int(state)
            if state is SafetyState.ARMED:
                header[_SQ_ERROR] += (angle_deg - reference_deg) ** 2
                header[_ARMED] += 1.0
            header[_SEQ] += 1.0  # even again: consistent

    def add_events(self, events: list[SafetyEvent]) -> None:
        with self._lock:
            self._events.extend(events)

    def finish(self, status: str) -> None:
        with self._lock:
            self._finished = True
            self._status = status

    # ------------------------------------------------------------ reading

    @property
    def ticks(self) -> int:
        """Ticks pushed so far: one read of the header, no copy and no lock (a progress line needs no more)."""
        return int(self._header[_TICKS])

    @property
    def elapsed_s(self) -> float:
        """Session seconds pushed so far (:attr:`ticks` at the control period), for a progress line."""
        return self.ticks * CONTROL_PERIOD_S

    def events_since(self, count: int) -> list[SafetyEvent]:
        """The events after the first ``count`` (what a forwarder has not sent yet)."""
        with self._lock:
            return self._events[count:]

    def _consistent_copy(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Header and rows as of one moment, retrying while another process is mid-row."""
        for _ in range(1000):
            before = self._header[_SEQ]
            if before % 2 == 0:
                header = self._header.copy()
                rows = self._rows.copy()
                if self._header[_SEQ] == before and header[_SEQ] == before:
                    return header, rows
            time.sleep(0)  # let the writer finish its row
        return self._header.copy(), self._rows.copy()  # a writer stuck mid-row for 1000 tries: show what is there

    def snapshot(self) -> LiveSnapshot:
        with self._lock:
            header, rows = self._consistent_copy()
            events = tuple(self._events)
            finished, status = self._finished, self._status
        ticks = int(header[_TICKS])
        armed = int(header[_ARMED])
        n = min(ticks, self.capacity)
        order = np.arange(ticks - n, ticks) % self.capacity
        ordered = rows[order]
        rmse = (header[_SQ_ERROR] / armed) ** 0.5 if armed else float("nan")
        if status == "starting" and ticks:
            status = "running"  # rows written, here or by the control process
        return LiveSnapshot(
            time_s=ordered[:, _TIME].copy(),
            angle_deg=ordered[:, _ANGLE].copy(),
            reference_deg=ordered[:, _REFERENCE].copy(),
            duty=ordered[:, _DUTY].copy(),
            emg=ordered[:, _EMG0:_EMG1 + 1].copy(),
            ticks=ticks,
            running_rmse_deg=float(rmse),
            state=SafetyState(int(header[_STATE])),
            events=events,
            finished=finished,
            status=status,
        )
