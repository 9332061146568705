"""The safety supervisor: one test per trigger, slew limiting, E-stop and re-arm."""

from __future__ import annotations

import math
import threading

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from kneeclinic.api import SensorFrame
from kneeclinic.safety import (
    SAFE_COMMAND,
    RearmRefused,
    SafetyConfigError,
    SafetyLimits,
    SafetyState,
    SafetySupervisor,
)

DT = 0.02


def frame(t: float, angle: float, *, imu_age_s: float = 0.0, connected: bool = True,
          pressure: float | None = None, faults: tuple[str, ...] = ()) -> SensorFrame:
    return SensorFrame(
        time_s=t,
        imu_angle_deg=np.array([angle, angle]),
        imu_time_s=t - imu_age_s,
        emg_uv=np.zeros((40, 2)),
        pressure_kpa=pressure,
        connected=connected,
        device_faults=faults,
    )


def tick(
    sup: SafetySupervisor,
    k: int,
    angle: float,
    duty: float | None,
    *,
    reference: float = 100.0,
    controller_error: str | None = None,
    controller_ms: float = 0.1,
    budget_ticks: int = 1,
    **frame_faults,
):
    """One control tick through the supervisor: sensors first, then the command."""
    t = k * DT
    sup.check_sensors(t, frame(t, angle, **frame_faults), angle)
    return sup.command(
        t, duty, angle_deg=angle, reference_deg=reference,
        controller_error=controller_error, controller_ms=controller_ms, budget_ticks=budget_ticks,
    )


def kinds(sup: SafetySupervisor) -> list[str]:
    return [e.kind for e in sup.events]


def test_normal_ticks_pass_commands_through_with_slew_limit() -> None:
    sup = SafetySupervisor()
    duties = [tick(sup, k, 100.0 + 0.1 * k, 0.1).duty for k in range(5)]
    assert duties == pytest.approx([0.1] * 5)
    assert sup.state is SafetyState.ARMED and sup.events == []


def test_slew_limit_bounds_the_change_per_tick() -> None:
    sup = SafetySupervisor(SafetyLimits(max_slew_per_tick=0.2))
    out = [tick(sup, k, 100.0 + 0.3 * k, 1.0).duty for k in range(6)]
    assert out == pytest.approx([0.2, 0.4, 0.6, 0.8, 1.0, 1.0])


def test_estop_from_another_thread_forces_safe_state_and_records() -> None:
    sup = SafetySupervisor()
    tick(sup, 0, 100.0, 0.2)
    threading.Thread(target=sup.estop).start()
    import time

    time.sleep(0.01)
    command = tick(sup, 1, 100.1, 0.2)
    assert command == SAFE_COMMAND
    assert sup.state is SafetyState.SAFE and kinds(sup) == ["estop"]


@pytest.mark.parametrize("angle", [80.0, 144.5])
def test_angle_outside_safe_range_plus_margin_trips(angle: float) -> None:
    sup = SafetySupervisor(SafetyLimits(safe_range_deg=(85.0, 140.0), margin_deg=3.0))
    assert tick(sup, 0, angle, 0.1) == SAFE_COMMAND
    assert kinds(sup) == ["angle-out-of-range"]
    assert f"{angle:.1f}" in sup.events[0].message


def test_angle_inside_margin_does_not_trip() -> None:
    sup = SafetySupervisor(SafetyLimits(safe_range_deg=(85.0, 140.0), margin_deg=3.0))
    # references near each end, so that only the range check is tried (a jump from 82.5 to
    # 142.5 about one reference would be a tracking divergence)
    tick(sup, 0, 82.5, 0.1, reference=85.0)
    tick(sup, 1, 142.5, 0.1, reference=140.0)
    assert sup.state is SafetyState.ARMED


def test_stale_sensor_data_trips() -> None:
    sup = SafetySupervisor()
    tick(sup, 0, 100.0, 0.1, imu_age_s=0.05)
    assert sup.state is SafetyState.ARMED
    assert tick(sup, 1, 100.0, 0.1, imu_age_s=0.15) == SAFE_COMMAND
    assert kinds(sup) == ["stale-data"]


def test_frozen_angle_while_reference_moves_trips() -> None:
    sup = SafetySupervisor(SafetyLimits(frozen_after_ticks=10))
    for k in range(12):
        tick(sup, k, 100.0, 0.0, reference=100.0 + k)
    assert kinds(sup) == ["frozen-sensor"]


def test_still_leg_with_still_reference_is_not_frozen() -> None:
    sup = SafetySupervisor(SafetyLimits(frozen_after_ticks=10))
    for k in range(30):
        tick(sup, k, 100.0, 0.0, reference=100.0)
    assert sup.state is SafetyState.ARMED


def test_large_duty_with_no_motion_is_implausible() -> None:
    sup = SafetySupervisor(SafetyLimits(implausible_after_s=0.5, implausible_duty=0.6))
    rng = np.random.default_rng(0)
    for k in range(60):
        tick(sup, k, 100.0 + 0.1 * rng.standard_normal(), 1.0)
    assert kinds(sup) == ["actuator-implausible"]


def test_large_duty_with_motion_is_plausible() -> None:
    sup = SafetySupervisor(SafetyLimits(implausible_after_s=0.5))
    for k in range(60):
        tick(sup, k, 95.0 + 0.5 * k, 1.0)
    assert sup.state is SafetyState.ARMED


def test_pressure_limit_trips_only_where_pressure_is_measured() -> None:
    sup = SafetySupervisor(measures_pressure=True)
    tick(sup, 0, 100.0, 0.1, pressure=79.0)
    assert kinds(sup) == ["pressure-limit"]
    blind = SafetySupervisor(measures_pressure=False)
    tick(blind, 0, 100.0, 0.1, pressure=79.0)
    assert blind.state is SafetyState.ARMED


@pytest.mark.parametrize("duty", [math.nan, math.inf, 1.5, -1.01, None])
def test_invalid_command_trips(duty: float | None) -> None:
    sup = SafetySupervisor()
    assert tick(sup, 0, 100.0, duty) == SAFE_COMMAND
    assert kinds(sup) == ["invalid-command"]


def test_controller_exception_trips_with_its_message() -> None:
    sup = SafetySupervisor()
    assert tick(sup, 0, 100.0, None, controller_error="ZeroDivisionError: boom") == SAFE_COMMAND
    assert kinds(sup) == ["controller-error"] and "boom" in sup.events[0].message


def test_missed_deadline_budget_trips() -> None:
    sup = SafetySupervisor(SafetyLimits(controller_budget_ms=5.0))
    tick(sup, 0, 100.0, 0.1, controller_ms=4.0)
    assert sup.state is SafetyState.ARMED
    tick(sup, 1, 100.0, 0.1, controller_ms=6.0)
    assert kinds(sup) == ["deadline-missed"]


def test_a_budget_of_several_ticks_trips_only_on_that_many_overruns_in_a_row() -> None:
    sup = SafetySupervisor(SafetyLimits(controller_budget_ms=5.0))
    for k, ms in enumerate([6.0, 6.0, 1.0, 6.0, 6.0, 1.0]):  # never three in a row
        tick(sup, k, 100.0, 0.1, controller_ms=ms, budget_ticks=3)
    assert sup.state is SafetyState.ARMED and sup.events == []
    for k in range(6, 9):
        tick(sup, k, 100.0, 0.1, controller_ms=7.5, budget_ticks=3)
    assert kinds(sup) == ["deadline-missed"] and sup.events[0].time_s == pytest.approx(8 * DT)
    assert "on 3 ticks in a row (the last 7.5 ms)" in sup.events[0].message
    sup.rearm(9 * DT)  # the count starts again: two more overruns are not three
    for k in range(10, 12):
        tick(sup, k, 100.0, 0.1, controller_ms=7.5, budget_ticks=3)
    assert sup.state is SafetyState.ARMED


def test_plant_disconnection_and_device_faults_trip() -> None:
    sup = SafetySupervisor()
    tick(sup, 0, 100.0, 0.1, connected=False)
    assert kinds(sup) == ["plant-disconnected"]
    sup2 = SafetySupervisor()
    tick(sup2, 0, 100.0, 0.1, faults=("watchdog",))
    assert kinds(sup2) == ["device-fault"] and "watchdog" in sup2.events[0].message


def test_no_automatic_resume_and_rearm_is_explicit() -> None:
    sup = SafetySupervisor()
    tick(sup, 0, 100.0, 0.5)
    sup.estop()
    tick(sup, 1, 100.0, 0.5)
    for k in range(2, 50):  # conditions are fine again, but it stays safe
        assert tick(sup, k, 100.0 + 0.01 * k, 0.5) == SAFE_COMMAND
    sup.rearm(1.0)
    assert sup.state is SafetyState.ARMED
    # after re-arming the duty starts from 0 again, slew-limited: nothing jumps
    assert tick(sup, 51, 100.6, 0.5).duty == pytest.approx(0.25)
    assert kinds(sup) == ["estop", "rearmed"]


def test_rearm_refused_while_the_fault_persists() -> None:
    sup = SafetySupervisor()
    tick(sup, 0, 150.0, 0.1)
    with pytest.raises(RearmRefused, match="outside the safe range"):
        sup.rearm(0.02)
    assert sup.state is SafetyState.SAFE


def test_safe_range_must_lie_strictly_inside_hard_limits() -> None:
    with pytest.raises(SafetyConfigError, match="strictly inside"):
        SafetySupervisor(SafetyLimits(safe_range_deg=(80.0, 140.0)))
    with pytest.raises(SafetyConfigError, match="below"):
        SafetySupervisor(SafetyLimits(safe_range_deg=(120.0, 100.0)))


@given(st.lists(st.floats(allow_nan=True, allow_infinity=True, width=64), min_size=1, max_size=60))
def test_whatever_a_controller_returns_the_plant_gets_a_bounded_slew_limited_command(duties: list[float]) -> None:
    sup = SafetySupervisor()
    last = 0.0
    for k, duty in enumerate(duties):
        command = tick(sup, k, 100.0 + 0.7 * (k % 5), duty)
        assert -1.0 <= command.duty <= 1.0
        assert abs(command.duty - last) <= 0.25 + 1e-12 or command == SAFE_COMMAND
        if sup.state is SafetyState.SAFE:
            assert command == SAFE_COMMAND
        last = command.duty
