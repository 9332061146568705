"""What a Koopman controller remembers between ticks: recent angles, duties and EMG.

From these it builds, each tick, the encoder input (the lifted state z0 = phi(s)) and
the EMG preview over the horizon. The model's EMG input at tick k + t is the feature
measured at k + t - delta (the paper's u2_{k+t} = s_{k+t-delta}): known from the past
for t <= delta; beyond that the latest measurement is held.
"""

from __future__ import annotations

from collections import deque
from typing import Any

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]


class ControllerHistory:
    """Rolling buffers sized for one model; :meth:`reset` empties them (start and re-arm)."""

    def __init__(self, model: Any) -> None:
        self.model = model
        spec = model.spec
        self.angle_history = spec.angle_history
        self.duty_history = spec.duty_history
        self.delta = model.delta if model.emg else 0
        self.emg = bool(model.emg)
        self.reset()

    def reset(self) -> None:
        self._angles: deque[float] = deque(maxlen=self.angle_history)
        self._duties: deque[float] = deque(maxlen=max(self.duty_history, 1))
        self._emg: deque[Array] = deque(maxlen=self.delta + 1)

    def update(self, angle_deg: float, previous_duty: float, emg: Array) -> None:
        """Record this tick's measurements (the duty is the one applied over the last tick)."""
        if not self._angles:  # first tick after a reset: pad with the present, so nothing jumps
            self._angles.extend([angle_deg] * self.angle_history)
            self._duties.extend([previous_duty] * self._duties.maxlen)  # type: ignore[operator]
            self._emg.extend([np.asarray(emg, dtype=float)] * (self.delta + 1))
        self._angles.appendleft(angle_deg)
        self._duties.appendleft(previous_duty)
        self._emg.append(np.asarray(emg, dtype=float))

    def lifted_state(self) -> Array:
        s = self.model.encoder_input(list(self._angles), list(self._duties)[: self.duty_history])
        return self.model.lift(s)

    def emg_preview(self, horizon: int) -> Array:
        """(horizon, 2) model EMG inputs for t = 0 .. horizon-1, or (horizon, 0) without EMG."""
        if not self.emg:
            return np.zeros((horizon, 0))
        past = np.array(self._emg)  # oldest first: s_{k-delta} .. s_k
        rows = np.minimum(np.arange(horizon), self.delta)
        return past[rows]
