"""The two IMUs' knee angle at 100 Hz: true angle + a per-session bias + white noise.

The paper's rig fuses a thigh and a shank IMU into a knee angle; what reaches
the host is that angle, slightly off (placement bias, removed by calibration)
and noisy (0.2-0.5 deg). Noise is pre-drawn in blocks to keep a tick cheap.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from .parameters import ParticipantParameters

_BLOCK = 2000


class Imu:
    """Turns true knee angles (deg) into raw IMU samples (deg)."""

    def __init__(self, p: ParticipantParameters, rng: np.random.Generator) -> None:
        self._rng = rng
        self._noise_sd = p.imu_noise_deg
        self.bias_deg = float(rng.normal(0.0, p.imu_bias_sd_deg)) if p.imu_bias_sd_deg > 0 else 0.0
        self._noise: list[float] = []
        self._cursor = 0

    def _next_noise(self) -> float:
        if self._cursor >= len(self._noise):
            self._noise = (self._rng.standard_normal(_BLOCK) * self._noise_sd).tolist()
            self._cursor = 0
        value = self._noise[self._cursor]
        self._cursor += 1
        return value

    def sample(self, first_deg: float, second_deg: float) -> NDArray[np.float64]:
        """The two raw samples of one tick, oldest first."""
        bias = self.bias_deg
        return np.array([first_deg + bias + self._next_noise(), second_deg + bias + self._next_noise()])
