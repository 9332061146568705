"""What a running session publishes for the UI: a lock-protected ring of recent ticks.

The control loop writes one row per tick (cheap: a few array stores under a lock);
the UI takes a :meth:`LiveBuffer.snapshot` at 10-20 Hz from a timer and never
touches the loop's own state.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from kneeclinic.safety import SafetyEvent, SafetyState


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


class LiveBuffer:
    """A fixed-size ring of the last ``capacity`` ticks plus running statistics."""

    def __init__(self, capacity: int = 1500) -> None:
        self.capacity = capacity
        self._lock = threading.Lock()
        self._time = np.zeros(capacity)
        self._angle = np.zeros(capacity)
        self._reference = np.zeros(capacity)
        self._duty = np.zeros(capacity)
        self._emg = np.zeros((capacity, 2))
        self._ticks = 0
        self._sq_error_sum = 0.0
        self._armed_ticks = 0
        self._state = SafetyState.ARMED
        self._events: list[SafetyEvent] = []
        self._finished = False
        self._status = "starting"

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
            i = self._ticks % self.capacity
            self._time[i] = time_s
            self._angle[i] = angle_deg
            self._reference[i] = reference_deg
            self._duty[i] = duty
            self._emg[i] = emg
            self._ticks += 1
            self._state = state
            if state is SafetyState.ARMED:
                self._sq_error_sum += (angle_deg - reference_deg) ** 2
                self._armed_ticks += 1
            self._status = "running"

    def add_events(self, events: list[SafetyEvent]) -> None:
        with self._lock:
            self._events.extend(events)

    def finish(self, status: str) -> None:
        with self._lock:
            self._finished = True
            self._status = status

    def snapshot(self) -> LiveSnapshot:
        with self._lock:
            n = min(self._ticks, self.capacity)
            start = self._ticks - n
            order = (np.arange(start, self._ticks)) % self.capacity
            rmse = (self._sq_error_sum / self._armed_ticks) ** 0.5 if self._armed_ticks else float("nan")
            return LiveSnapshot(
                time_s=self._time[order].copy(),
                angle_deg=self._angle[order].copy(),
                reference_deg=self._reference[order].copy(),
                duty=self._duty[order].copy(),
                emg=self._emg[order].copy(),
                ticks=self._ticks,
                running_rmse_deg=rmse,
                state=self._state,
                events=tuple(self._events),
                finished=self._finished,
                status=self._status,
            )
