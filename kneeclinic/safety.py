"""The safety supervisor: the one gate between every controller and every plant.

It is not a plugin and a plugin cannot bypass it: the runner hands each controller
command to :meth:`SafetySupervisor.command`, and only what that returns reaches the
plant. On any fault it forces the safe state (duty 0, valve venting), records an
event with its reason, and stays there until a user re-arms it explicitly. Re-arming
is refused while the fault persists (an angle still out of range, a dead link).

This is the software channel. The other channel is the microcontroller's own
watchdog and hard limits (``docs/safety.md``); neither relies on the other.
"""

from __future__ import annotations

import math
import threading
from collections import deque
from dataclasses import dataclass, field
from enum import IntEnum

from kneeclinic.api import DEVICE_RANGE_DEG, SensorFrame
from kneeclinic.divergence import DivergenceLimits, DivergenceMonitor


class SafetyState(IntEnum):
    """Stored as int8 in session files: 0 = armed (commands pass), 1 = safe state."""

    ARMED = 0
    SAFE = 1


class SafetyConfigError(ValueError):
    """The safety limits are inconsistent (for example a safe range outside the device's)."""


class RearmRefused(RuntimeError):
    """Re-arming was asked for while a fault condition still holds."""


MIN_SAFE_RANGE_WIDTH_DEG = 10.0
"""The narrowest safe range a participant may have: below it no protocol fits and the
supervisor would trip on the participant's own tremor."""


@dataclass(frozen=True)
class SafetyLimits:
    """The clinician's and the device's limits, with the paper rig's defaults."""

    safe_range_deg: tuple[float, float] = (84.0, 140.0)
    margin_deg: float = 3.0
    """The angle may leave the safe range by this much before the supervisor trips."""
    stale_after_s: float = 0.100
    frozen_after_ticks: int = 25
    """An angle bit-for-bit unchanged for this many ticks (0.5 s) while things move is a frozen sensor."""
    implausible_duty: float = 0.6
    implausible_after_s: float = 2.0
    implausible_motion_deg: float = 1.0
    """Sustained |duty| >= implausible_duty with less motion than this is an implausible actuator."""
    max_pressure_kpa: float = 75.0
    max_slew_per_tick: float = 0.25
    """Largest duty change allowed from one tick to the next (going to the safe state is exempt)."""
    controller_budget_ms: float = 15.0
    """A controller compute time above this misses the 20 ms tick's deadline budget."""
    divergence: DivergenceLimits = field(default_factory=DivergenceLimits)
    """When the tracking error counts as a diverging loop (:mod:`kneeclinic.divergence`)."""

    def validate(self, hard_limits_deg: tuple[float, float] = DEVICE_RANGE_DEG) -> None:
        lo, hi = self.safe_range_deg
        hard_lo, hard_hi = hard_limits_deg
        if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
            raise SafetyConfigError(f"safe range {lo}-{hi} deg: the lower bound must be below the upper")
        if not (hard_lo < lo - self.margin_deg and hi + self.margin_deg < hard_hi):
            raise SafetyConfigError(
                f"safe range {lo}-{hi} deg with margin {self.margin_deg} deg must lie strictly inside "
                f"the device's hard limits {hard_lo}-{hard_hi} deg"
            )
        positive = {
            "margin_deg": self.margin_deg,
            "stale_after_s": self.stale_after_s,
            "implausible_after_s": self.implausible_after_s,
            "max_pressure_kpa": self.max_pressure_kpa,
            "max_slew_per_tick": self.max_slew_per_tick,
            "controller_budget_ms": self.controller_budget_ms,
        }
        for name, value in positive.items():
            if not (math.isfinite(value) and value > 0):
                raise SafetyConfigError(f"safety limit {name} must be positive, got {value}")
        if self.frozen_after_ticks < 2:
            raise SafetyConfigError("safety limit frozen_after_ticks must be at least 2")
        try:
            self.divergence.validate()
        except ValueError as exc:
            raise SafetyConfigError(str(exc)) from None


@dataclass(frozen=True)
class SafetyEvent:
    """One recorded event: a trip (with its reason), an E-stop or a re-arm."""

    time_s: float
    kind: str
    message: str


@dataclass(frozen=True)
class ActuatorCommand:
    """What the plant receives: a duty in [-1, 1], and whether to vent."""

    duty: float
    vent: bool


SAFE_COMMAND = ActuatorCommand(duty=0.0, vent=True)

SIMULATION_BUDGET_TICKS = 3
"""Against a simulation, the controller trips its budget only when over it on this many ticks in a row.

Nothing physical waits for a simulated tick, so the budget there asks whether the controller
is too slow, and a slow controller is slow on every tick. One tick's CPU time can be inflated
by the machine, and a seeded session's outcome must not depend on that: on a loaded shared
virtual machine, 3 seeded KMPC sessions of a CI run (ticks under 1 ms; the longest controller
tick in the 1050 session files of a full test run here was 1.9 ms) ended faulted, and no rerun reproduced it; the budget
is the only check of a simulated session that depends on the machine."""


@dataclass
class _Motion:
    """Recent history for the frozen-sensor and implausibility checks."""

    last_angle: float = math.nan
    unchanged_ticks: int = 0
    large_duty_window: deque[float] = field(default_factory=deque)


class SafetySupervisor:
    """Checks every tick's sensors and command; trips to the safe state on any fault.

    Thread-safety: :meth:`estop` may be called from any thread (the UI); the tick
    methods are called by the control loop's thread only. An E-stop takes effect on
    the very next command, at most one control period later.
    """

    def __init__(
        self,
        limits: SafetyLimits | None = None,
        *,
        hard_limits_deg: tuple[float, float] = DEVICE_RANGE_DEG,
        measures_pressure: bool = False,
        control_period_s: float = 0.02,
    ) -> None:
        self.limits = limits or SafetyLimits()
        self.limits.validate(hard_limits_deg)
        self.hard_limits_deg = hard_limits_deg
        self.measures_pressure = measures_pressure
        self.control_period_s = control_period_s
        self.state = SafetyState.ARMED
        self.trip_reason: str | None = None
        self.events: list[SafetyEvent] = []
        self._estop_requested = threading.Event()
        self._last_duty = 0.0
        self._motion = _Motion()
        self._divergence = DivergenceMonitor(self.limits.divergence, control_period_s)
        self._reference_moved = False
        self._last_reference = math.nan
        self._last_frame_ok = True
        self._last_fault: tuple[str, str] | None = None
        self._ticks_over_budget = 0

    # ------------------------------------------------------------------ user actions

    def estop(self) -> None:
        """The user's E-stop: safe state from the next command on. Safe from any thread."""
        self._estop_requested.set()

    def rearm(self, time_s: float) -> None:
        """Leave the safe state (an explicit user action); refused while a fault persists.

        The caller must reset the controller's state, so that nothing jumps.
        """
        if self.state is SafetyState.ARMED:
            return
        if self._estop_requested.is_set():
            self._estop_requested.clear()
        if self._last_fault is not None:
            kind, message = self._last_fault
            raise RearmRefused(f"cannot re-arm: {message}")
        self.state = SafetyState.ARMED
        self.trip_reason = None
        self._last_duty = 0.0
        self._motion = _Motion()
        self._divergence.reset()
        self._ticks_over_budget = 0
        self.events.append(SafetyEvent(time_s, "rearmed", "re-armed by the user"))

    # --------------------------------------------------------------------- per tick

    def trip(self, time_s: float, kind: str, message: str) -> None:
        """Force the safe state and record why (only the first reason while already safe)."""
        if self.state is SafetyState.SAFE:
            return
        self.state = SafetyState.SAFE
        self.trip_reason = message
        self._last_duty = 0.0
        self.events.append(SafetyEvent(time_s, kind, message))

    def note(self, time_s: float, kind: str, message: str) -> None:
        """Record an event that needs no safe state (a controller's solver fallback, say)."""
        self.events.append(SafetyEvent(time_s, kind, message))

    def check_sensors(self, time_s: float, frame: SensorFrame, angle_deg: float) -> None:
        """Judge one tick's sensor frame (``angle_deg`` is the calibrated latest angle)."""
        fault = self._sensor_fault(frame, angle_deg)
        self._last_fault = fault
        if fault is not None:
            self.trip(time_s, *fault)

    def _sensor_fault(self, frame: SensorFrame, angle_deg: float) -> tuple[str, str] | None:
        if not frame.connected:
            return "plant-disconnected", "the plant reports its link lost"
        if frame.device_faults:
            return "device-fault", f"the device reports: {', '.join(frame.device_faults)}"
        age_s = frame.time_s - frame.imu_time_s
        if not math.isfinite(age_s) or age_s > self.limits.stale_after_s:
            return "stale-data", f"angle data is {age_s * 1000:.0f} ms old (limit {self.limits.stale_after_s * 1000:.0f} ms)"
        if not math.isfinite(angle_deg):
            return "stale-data", "no valid angle sample"
        lo, hi = self.limits.safe_range_deg
        margin = self.limits.margin_deg
        if angle_deg < lo - margin or angle_deg > hi + margin:
            return (
                "angle-out-of-range",
                f"knee angle {angle_deg:.1f} deg is outside the safe range {lo:.0f}-{hi:.0f} deg (margin {margin:.0f})",
            )
        if self.measures_pressure and frame.pressure_kpa is not None:
            if not math.isfinite(frame.pressure_kpa) or abs(frame.pressure_kpa) > self.limits.max_pressure_kpa:
                return (
                    "pressure-limit",
                    f"pressure {frame.pressure_kpa:.1f} kPa exceeds the limit of {self.limits.max_pressure_kpa:.0f} kPa",
                )
        motion = self._motion
        if angle_deg == motion.last_angle:
            motion.unchanged_ticks += 1
        else:
            motion.unchanged_ticks = 0
        motion.last_angle = angle_deg
        if motion.unchanged_ticks >= self.limits.frozen_after_ticks and (
            self._reference_moved or abs(self._last_duty) > 0.05
        ):
            return (
                "frozen-sensor",
                f"the angle has not changed at all for {motion.unchanged_ticks} ticks while the command or reference moves",
            )
        return None

    def command(
        self,
        time_s: float,
        duty: float | None,
        *,
        angle_deg: float,
        reference_deg: float,
        controller_error: str | None = None,
        controller_ms: float = 0.0,
        budget_ticks: int = 1,
    ) -> ActuatorCommand:
        """Turn the controller's duty into what the plant may receive this tick.

        ``duty`` is None when the controller raised; ``controller_error`` then says what.
        ``controller_ms`` is the controller's compute time this tick; the session trips when
        it exceeds the budget on ``budget_ticks`` ticks in a row (1 against a real device:
        any late tick is late for the knee; see :data:`SIMULATION_BUDGET_TICKS`).
        """
        if self._estop_requested.is_set() and self.state is SafetyState.ARMED:
            self._estop_requested.clear()
            self.trip(time_s, "estop", "E-stop pressed by the user")
        self._reference_moved = math.isfinite(self._last_reference) and reference_deg != self._last_reference
        self._last_reference = reference_deg

        if controller_error is not None:
            self.trip(time_s, "controller-error", f"the controller failed: {controller_error}")
        elif duty is None or not math.isfinite(duty) or abs(duty) > 1.0 + 1e-9:
            self.trip(time_s, "invalid-command", f"the controller returned an invalid duty {duty!r} (must be in [-1, 1])")
        elif self._over_budget(controller_ms, budget_ticks):
            budget = self.limits.controller_budget_ms
            self.trip(
                time_s,
                "deadline-missed",
                f"the controller took {controller_ms:.1f} ms (budget {budget:.0f} ms)"
                if budget_ticks == 1
                else f"the controller took longer than its budget of {budget:.0f} ms on {budget_ticks} ticks in a row "
                f"(the last {controller_ms:.1f} ms)",
            )
        if self.state is SafetyState.ARMED:
            diverged = self._divergence.update(angle_deg - reference_deg)
            if diverged is not None:
                self.trip(time_s, "tracking-divergence", diverged)
        if self.state is SafetyState.SAFE:
            self._last_duty = 0.0
            return SAFE_COMMAND

        assert duty is not None
        slew = self.limits.max_slew_per_tick
        limited = min(self._last_duty + slew, max(self._last_duty - slew, duty))
        self._check_implausible(time_s, limited, angle_deg)
        if self.state is SafetyState.SAFE:
            return SAFE_COMMAND
        self._last_duty = limited
        return ActuatorCommand(duty=limited, vent=False)

    def _over_budget(self, controller_ms: float, budget_ticks: int) -> bool:
        if controller_ms > self.limits.controller_budget_ms:
            self._ticks_over_budget += 1
        else:
            self._ticks_over_budget = 0
        return self._ticks_over_budget >= budget_ticks

    def _check_implausible(self, time_s: float, duty: float, angle_deg: float) -> None:
        """Sustained large commands with no motion in response: a disconnected tube, a jam."""
        window = self._motion.large_duty_window
        if abs(duty) < self.limits.implausible_duty:
            window.clear()
            return
        window.append(angle_deg)
        needed = round(self.limits.implausible_after_s / self.control_period_s)
        if len(window) > needed:
            window.popleft()
        if len(window) >= needed and max(window) - min(window) < self.limits.implausible_motion_deg:
            self.trip(
                time_s,
                "actuator-implausible",
                f"duty above {self.limits.implausible_duty:.1f} for {self.limits.implausible_after_s:.1f} s "
                f"moved the knee less than {self.limits.implausible_motion_deg:.1f} deg (tube disconnected?)",
            )

    def events_since(self, start: int) -> list[SafetyEvent]:
        """Events recorded since index ``start`` (the runner keeps its own cursor)."""
        return self.events[start:]
