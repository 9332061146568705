"""Small deterministic plants for runner tests: a first-order knee, with fault injection.

They stand in for hardware faults that the simulated participant cannot produce on its
own (a cable pulled, a frozen IMU, a plugin that raises); physics tests use the real
``simulated-leg``.
"""

from __future__ import annotations

import numpy as np

from kneeclinic.api import Plant, PlantContext, PlantDisconnected, SensorFrame


class LagKnee(Plant):
    """angle' = (90 + 40 * duty - angle) / tau, sampled exactly; optional faults from a tick on."""

    def __init__(self, *, tau_s: float = 0.2, fault: str | None = None, fault_tick: int = 10**9) -> None:
        self.tau_s = tau_s
        self.fault = fault
        self.fault_tick = fault_tick
        self.commands: list[tuple[float, bool]] = []
        self.closed = False

    def start(self, context: PlantContext) -> SensorFrame:
        self.t = 0.0
        self.k = 0
        self.angle = 90.0
        self.commands.clear()
        return self._frame()

    def _frame(self) -> SensorFrame:
        angles = np.array([self.angle, self.angle])
        imu_time = self.t
        connected = True
        if self.fault == "frozen" and self.k >= self.fault_tick:
            angles = np.array([95.0, 95.0])
        if self.fault == "stale" and self.k >= self.fault_tick:
            angles = np.empty(0)
            imu_time = self.fault_tick * 0.02
        if self.fault == "link" and self.k >= self.fault_tick:
            connected = False
        emg = np.full((40, 2), 5.0) * np.sin(np.arange(40) * 0.9)[:, None]
        return SensorFrame(time_s=self.t, imu_angle_deg=angles, imu_time_s=imu_time, emg_uv=emg, connected=connected)

    def step(self, duty: float, *, vent: bool = False) -> SensorFrame:
        self.commands.append((duty, vent))
        if self.fault == "raise" and self.k >= self.fault_tick:
            raise RuntimeError("plant driver crashed")
        if self.fault == "unplug" and self.k >= self.fault_tick:
            raise PlantDisconnected("serial port vanished")
        target = 90.0 + 40.0 * (0.0 if vent else duty)
        self.angle = target + (self.angle - target) * np.exp(-0.02 / self.tau_s)
        self.t += 0.02
        self.k += 1
        return self._frame()

    def close(self) -> None:
        self.closed = True
