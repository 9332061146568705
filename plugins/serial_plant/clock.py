"""The host's estimate of the device's clock, to say how old the newest sample is.

Every sample carries its device time; it reaches the host some transport delay
later. The smallest ``arrival - device time`` seen is the best estimate of the
clock offset (the fastest delivery); it is allowed to creep up by 200 ppm, so a
device crystal slower than the host's cannot make fresh data look stale over a
long session. ``now - offset`` is then the device's time now, and the age of
the newest sample is that minus its device time: a few milliseconds on a healthy
link, growing in real time when the stream stops or the host falls behind.
"""

from __future__ import annotations

import math

DRIFT_ALLOWANCE = 2e-4


class DeviceClock:
    """Offset between host time (``time.monotonic``) and device time, from sample arrivals."""

    def __init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        self.offset_s = math.inf
        self._updated_at = 0.0

    def observe(self, device_time_s: float, arrival_s: float) -> None:
        if math.isfinite(self.offset_s):
            self.offset_s += DRIFT_ALLOWANCE * max(0.0, arrival_s - self._updated_at)
        self.offset_s = min(self.offset_s, arrival_s - device_time_s)
        self._updated_at = arrival_s

    def device_time(self, host_s: float) -> float:
        """The device's time at host time ``host_s`` (NaN before the first sample)."""
        return host_s - self.offset_s if math.isfinite(self.offset_s) else math.nan
