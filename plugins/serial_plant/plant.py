"""The ``serial`` plant: a session over the serial link, exactly as on the simulated leg.

Lifecycle: the constructor opens the port and does the version handshake (so a
wrong port or device fails before any session file exists, and the device's hard
limits are known); :meth:`SerialPlant.start` sends START and waits for the new
session's first sample; every :meth:`SerialPlant.step` sends the tick's COMMAND
(the heartbeat) and returns once the device has streamed past the tick's end.

What reaches the safety supervisor (never an endless wait; ``step`` returns within
``timeout_ms`` or raises):

- the port fails or vanishes (emulator killed, cable pulled): :class:`PlantDisconnected`;
- no intact message for ``timeout_ms`` (default 75): ``connected=False``;
- the newest angle sample is old (stream stopped or host behind): ``time_s - imu_time_s``
  grows in real time, and the supervisor trips ``stale-data`` past 100 ms;
- more than ``max_link_errors`` rejected frames within one second: fault ``link-errors``;
- the device's own fault flags (``watchdog``, ``hard-limit``, ...): ``device_faults``.
"""

from __future__ import annotations

import math
import random
import time
from collections import deque
from typing import Any

import numpy as np

from kneeclinic.api import (
    CONTROL_PERIOD_S,
    EMG_RATE_HZ,
    IMU_RATE_HZ,
    CalibrationTask,
    DeviceLimits,
    Plant,
    PlantContext,
    PlantDisconnected,
    PluginError,
    SensorFrame,
)
from kneeclinic.link.connection import LinkConnection, LinkLost
from kneeclinic.link.messages import (
    PROTOCOL_MAJOR,
    PROTOCOL_MINOR,
    Command,
    Cue,
    Emg,
    Hello,
    Imu,
    Info,
    Message,
    Pressure,
    Start,
    Started,
    Status,
    Stop,
    fault_names,
)
from kneeclinic.link.usb_latency import LatencyTimer, LatencyTimerTooLong, ensure_low_latency

from .assembler import TickAssembler
from .clock import DeviceClock

LINK_ERRORS_FAULT = "link-errors"
NO_COMMAND = 0xFFFFFFFF
_RETRY_S = 0.2


class SerialPlant(Plant):
    """The exoskeleton's microcontroller (or ``kneeclinic emulate``) behind a pyserial URL."""

    paced_by_device = True

    def __init__(
        self,
        port: str,
        *,
        baud: int = 921_600,
        timeout_ms: float = 75.0,
        connect_timeout_s: float = 2.0,
        max_link_errors: int = 10,
        watchdog_ms: int = 100,
    ) -> None:
        if not 20.0 <= timeout_ms <= 100.0:
            raise PluginError(f"serial: timeout_ms={timeout_ms:g} must lie in 20..100, so a lost link trips within 100 ms")
        if not 20 <= watchdog_ms <= 100:
            raise PluginError(f"serial: watchdog_ms={watchdog_ms} must lie in 20..100 (the device never waits longer)")
        self.port = port
        self.baud = int(baud)
        self.timeout_s = timeout_ms / 1000.0
        self.connect_timeout_s = connect_timeout_s
        self.max_link_errors = max_link_errors
        self.watchdog_ms = watchdog_ms
        self.info: Info | None = None
        self.device_status: Status | None = None
        self.tick_latency_ms: list[float] = []
        """Per step: command written to the tick's data complete (the loop's wait on the device)."""
        self.command_latency_ms: list[float] = []
        """Per command: written to the first angle sample taken under it received."""
        self._link: LinkConnection | None = None
        self._last_link: LinkConnection | None = None
        self._assembler = TickAssembler(emg_uv_per_lsb=1.0)
        self._clock = DeviceClock()
        self._token = random.randrange(1, 0xFFFF)
        self._started = False
        self._streaming_token: int | None = None
        self._lost: str | None = None
        self._pending_task: CalibrationTask | None = None
        self._tick = 0
        self._pressure: float | None = None
        self._errors: deque[tuple[float, int]] = deque()
        self._sent_at: dict[int, float] = {}
        self._acked = -1
        self.lost_at_s: float | None = None
        """``time.monotonic()`` when the port failed (PlantDisconnected raised), or None."""
        self.link_down_after_ms: float | None = None
        """Silence (ms since the last intact message) when a frame first said ``connected=False``."""
        self.usb_latency: LatencyTimer | None = None
        """The USB adapter's latency timer as the connection found and left it (``usb_latency``), or None."""
        self._connect()

    # ------------------------------------------------------------------ link
    def _connect(self) -> None:
        try:
            self._link = LinkConnection.open(self.port, baud=self.baud)
        except LinkLost as exc:
            raise PluginError(f"serial: {exc}") from None
        self._last_link = self._link  # its counters stay readable after close
        try:
            self.usb_latency = ensure_low_latency(self.port)
        except LatencyTimerTooLong as exc:
            self._link.close()
            self._link = None
            raise PluginError(f"serial: {exc}") from None
        self._lost = None
        nonce = random.randrange(1 << 32)
        deadline = time.monotonic() + self.connect_timeout_s
        next_hello = 0.0
        while time.monotonic() < deadline:
            if time.monotonic() >= next_hello:
                self._send(Hello(PROTOCOL_MAJOR, PROTOCOL_MINOR, nonce), during="the handshake")
                next_hello = time.monotonic() + _RETRY_S
            for message in self._receive(0.02, during="the handshake"):
                if isinstance(message, Info) and message.nonce == nonce:
                    self._accept(message)
                    return
        self._link.close()
        self._link = None
        raise PluginError(
            f"serial: no answer from a device on {self.port} within {self.connect_timeout_s:g} s "
            "(is it the exoskeleton, powered, and is `kneeclinic emulate` still running?)"
        )

    def _accept(self, info: Info) -> None:
        if info.major != PROTOCOL_MAJOR:
            self.close()
            raise PluginError(
                f"serial: the device on {self.port} speaks protocol {info.major}.{info.minor}, "
                f"this host {PROTOCOL_MAJOR}.{PROTOCOL_MINOR}; update the firmware or kneeclinic"
            )
        if (info.imu_rate_hz, info.emg_rate_hz) != (IMU_RATE_HZ, EMG_RATE_HZ):
            self.close()
            raise PluginError(
                f"serial: the device streams at {info.imu_rate_hz} Hz IMU / {info.emg_rate_hz} Hz EMG, "
                f"expected {IMU_RATE_HZ} / {EMG_RATE_HZ}"
            )
        low, high = float(info.hard_low_deg), float(info.hard_high_deg)
        if not (math.isfinite(low) and math.isfinite(high) and low < high):
            self.close()
            raise PluginError(f"serial: the device reports implausible hard limits {low}-{high} deg")
        self.info = info
        self.hard_limits_deg = (low, high)
        self.measures_pressure = bool(info.has_pressure)
        self._assembler = TickAssembler(emg_uv_per_lsb=float(info.emg_uv_per_lsb))

    def _send(self, message: Message, *, during: str = "the session") -> None:
        if self._link is None:
            raise PlantDisconnected(f"serial: the port {self.port} is closed")
        try:
            self._link.send(message)
        except LinkLost as exc:
            self._lose(f"{exc} during {during}")

    def _receive(self, timeout_s: float, *, during: str = "the session") -> list[Message]:
        if self._link is None:
            raise PlantDisconnected(f"serial: the port {self.port} is closed")
        try:
            return self._link.receive(timeout_s)
        except LinkLost as exc:
            self._lose(f"{exc} during {during}")
        return []  # unreachable: _lose raises

    def _lose(self, why: str) -> None:
        silent_ms = (time.monotonic() - self._link.last_rx_s) * 1000.0 if self._link is not None else math.nan
        self.lost_at_s = time.monotonic()
        self._lost = f"serial link to {self.port} lost {silent_ms:.0f} ms after the last intact frame ({why})"
        if self._link is not None:
            self._link.close()
            self._link = None
        raise PlantDisconnected(self._lost)

    # ------------------------------------------------------------------ Plant API
    def start(self, context: PlantContext) -> SensorFrame:
        """Send START (actuator vented, counters reset) and return the new session's first sample."""
        if abs(context.control_period_s - CONTROL_PERIOD_S) > 1e-12:
            raise PluginError(f"serial: the device runs a {CONTROL_PERIOD_S * 1000:g} ms tick only")
        if self._link is None:
            self._connect()
        self._token = self._token % 0xFFFF + 1
        start = Start(self._token, self.watchdog_ms, context.mode, int(context.seed), (context.reference.name or "")[:64])
        self._assembler.reset()
        self._clock.reset()
        self._streaming_token = None
        self._tick = 0
        self._errors.clear()
        self._sent_at.clear()
        self._acked = -1
        self.link_down_after_ms = None
        deadline = time.monotonic() + self.connect_timeout_s
        next_start = 0.0
        while self._assembler.newest_imu_index < 0:
            now = time.monotonic()
            if now >= deadline:
                raise PlantDisconnected(f"serial: the device on {self.port} did not start streaming within "
                                        f"{self.connect_timeout_s:g} s")
            if self._streaming_token is None and now >= next_start:
                self._send(start, during="START")
                next_start = now + _RETRY_S
            self._dispatch(self._receive(0.02, during="START"))
        self._started = True
        if self._pending_task is not None:
            self._send(Cue(self._pending_task))
            self._pending_task = None
        angles, emg, faults = self._assembler.take(0)
        return self._frame(angles, emg, faults)

    def step(self, duty: float, *, vent: bool = False) -> SensorFrame:
        """Send this tick's command, then wait (at most ``timeout_ms``) until the device has streamed the tick."""
        if self._lost is not None:
            raise PlantDisconnected(self._lost)
        if not self._started:
            raise PluginError("serial: step() called before start()")
        duty = float(duty)
        if not math.isfinite(duty):
            duty, vent = 0.0, True  # never put a NaN on the wire; the supervisor has tripped already
        duty = min(1.0, max(-1.0, duty))
        seq = self._tick
        sent = time.monotonic()
        self._sent_at[seq] = sent
        self._send(Command(seq, duty, vent))
        target = seq + 1
        while not self._assembler.complete(target):
            remaining = self._wait_deadline(sent) - time.monotonic()
            if remaining <= 0:
                break
            self._dispatch(self._receive(min(remaining, 0.005)))
        complete = self._assembler.complete(target)
        if complete:
            self.tick_latency_ms.append((time.monotonic() - sent) * 1000.0)
        self._tick = target
        self._sent_at.pop(seq - 50, None)
        angles, emg, faults = self._assembler.take(target)
        return self._frame(angles, emg, faults)

    def _wait_deadline(self, sent: float) -> float:
        """Until the link has been silent for ``timeout_ms`` (then it is reported lost), at most that long per step.

        Once already silent, a step waits one control period only, so the loop (and its
        vent commands) keep their 50 Hz while the supervisor holds the safe state.
        """
        assert self._link is not None
        silent_until = self._link.last_rx_s + self.timeout_s
        return min(sent + self.timeout_s, max(silent_until, sent + CONTROL_PERIOD_S))

    def instruct(self, task: CalibrationTask) -> None:
        """Cue the participant (an emulated one obeys; on hardware the clinician says it)."""
        if self._started and self._link is not None:
            self._send(Cue(task))
        else:
            self._pending_task = task

    def close(self) -> None:
        """Vent and stop the device, then release the port; never raises."""
        if self._link is not None:
            try:
                self._link.send(Command(self._tick, 0.0, True))
                self._link.send(Stop())
                self._link.port.flush()
            except Exception:
                pass
            self._link.close()
            self._link = None
        self._started = False

    def device_limits(self) -> DeviceLimits:
        """What the device enforces: INFO's hard limits, the watchdog START asks for, protocol 1's duty range.

        Protocol 1.0's INFO carries the hard limits only; its watchdog is the one START
        sets (``watchdog_ms``, never above the device's 100 ms) and its command range is
        the protocol's [-1, 1] (anything else is vented as ``invalid-command``).
        """
        return DeviceLimits(hard_limits_deg=self.hard_limits_deg, watchdog_ms=float(self.watchdog_ms),
                            duty_range=(-1.0, 1.0))

    def describe(self) -> dict[str, Any]:
        info = self.info
        return {
            "device_id": f"{info.firmware or 'firmware'} {info.hard_low_deg:g}-{info.hard_high_deg:g}" if info else "",
            "port": self.port,
            "baud": self.baud,
            "timeout_ms": self.timeout_s * 1000.0,
            "watchdog_ms": self.watchdog_ms,
            "protocol": f"{info.major}.{info.minor}" if info else "",
            "firmware": info.firmware if info else "",
            "emg_uv_per_lsb": float(info.emg_uv_per_lsb) if info else math.nan,
            "usb_latency_timer": self.usb_latency.describe() if self.usb_latency is not None else "none (not an FTDI-style adapter)",
        }

    def link_stats(self) -> dict[str, Any]:
        """Counters for reports and benchmarks: rejected frames, missing samples, the device's own view."""
        link = self._last_link
        status = self.device_status
        return {
            "rejected_frames": link.rejected if link else 0,
            "imu_missing": self._assembler.imu_missing,
            "emg_missing": self._assembler.emg_missing,
            "device_late_commands": status.late_commands if status else 0,
            "device_rejected_frames": status.frames_rejected if status else 0,
            "device_watchdog_trips": status.watchdog_trips if status else 0,
        }

    # ------------------------------------------------------------------ helpers
    def _dispatch(self, messages: list[Message]) -> None:
        now = time.monotonic()
        for message in messages:
            if self._streaming_token is None:
                if isinstance(message, Started) and message.token == self._token:
                    self._streaming_token = message.token
                elif isinstance(message, Status):
                    self.device_status = message
                continue  # frames of an earlier session
            if isinstance(message, Imu):
                self._assembler.add_imu(message.index, message.angle_deg, message.faults)
                self._clock.observe(TickAssembler.imu_time_s(message.index), now)
                self._ack(message.command_seq, now)
            elif isinstance(message, Emg):
                self._assembler.add_emg(message.first_index, message.counts)
                last = message.first_index + message.counts.shape[0] - 1
                self._clock.observe(TickAssembler.emg_time_s(last), now)
            elif isinstance(message, Pressure):
                self._pressure = float(message.kpa)
            elif isinstance(message, Status):
                self.device_status = message

    def _ack(self, seq: int, now: float) -> None:
        if seq == NO_COMMAND or seq <= self._acked:
            return
        for s in range(self._acked + 1, seq + 1):
            sent = self._sent_at.get(s)
            if sent is not None:
                self.command_latency_ms.append((now - sent) * 1000.0)
        self._acked = seq

    def _link_faults(self, now: float) -> tuple[str, ...]:
        rejected = self._link.rejected if self._link is not None else 0
        self._errors.append((now, rejected))
        while self._errors and now - self._errors[0][0] > 1.0:
            self._errors.popleft()
        recent = rejected - self._errors[0][1]
        return (LINK_ERRORS_FAULT,) if recent > self.max_link_errors else ()

    def _frame(self, angles: np.ndarray, emg: np.ndarray, faults: int) -> SensorFrame:
        now = time.monotonic()
        newest = self._assembler.newest_imu_index
        imu_time = TickAssembler.imu_time_s(newest) if newest >= 0 else math.nan
        device_now = self._clock.device_time(now)
        time_s = max(device_now, imu_time) if math.isfinite(device_now) else imu_time
        assert self._link is not None
        silence_s = now - self._link.last_rx_s
        connected = silence_s <= self.timeout_s
        if not connected and self.link_down_after_ms is None:
            self.link_down_after_ms = silence_s * 1000.0
        return SensorFrame(
            time_s=time_s,
            imu_angle_deg=angles,
            imu_time_s=imu_time,
            emg_uv=emg,
            pressure_kpa=self._pressure if self.measures_pressure else None,
            connected=connected,
            device_faults=fault_names(faults) + self._link_faults(now),
        )
