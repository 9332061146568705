"""The session loop: ticks, recording, faults from controllers and plants, E-stop and re-arm."""

from __future__ import annotations

import math
import threading
import time

import numpy as np
import pytest

from kneeclinic.api import Controller, Observation, Reference
from kneeclinic.calibration import Calibration
from kneeclinic.divergence import DivergenceLimits
from kneeclinic.emg import EmgCalibration
from kneeclinic.live import LiveBuffer
from kneeclinic.runner import SessionRunner
from kneeclinic.safety import SIMULATION_BUDGET_TICKS, SafetyLimits, SafetyState, SafetySupervisor
from tests.plants import LagKnee


class Ramp(Reference):
    name = "ramp"
    kind = "test"

    def angle_deg(self, time_s):
        return 95.0 + 2.0 * np.minimum(np.asarray(time_s, dtype=float), 5.0)


class Proportional(Controller):
    def __init__(self, fail_at: int | None = None, value: float | None = None) -> None:
        self.fail_at = fail_at
        self.value = value
        self.resets = 0
        self.seen: list[Observation] = []

    def reset(self) -> None:
        self.resets += 1

    def compute(self, observation: Observation) -> float:
        self.seen.append(observation)
        if self.fail_at is not None and observation.tick >= self.fail_at:
            raise ZeroDivisionError("gain / 0")
        if self.value is not None:
            return self.value
        return max(-1.0, min(1.0, 0.1 * (observation.reference_deg[0] - observation.angle_deg) + 0.15))


class Recorder:
    def __init__(self) -> None:
        self.control: list[dict] = []
        self.events: list[tuple[float, str, str]] = []
        self.emg = 0
        self.imu = 0

    def append_control(self, **columns) -> None:
        self.control.append(columns)

    def append_emg(self, raw_uv, rms_uv) -> None:
        self.emg += len(raw_uv)

    def append_imu(self, angle_deg) -> None:
        self.imu += len(angle_deg)

    def add_event(self, time_s, kind, message) -> None:
        self.events.append((time_s, kind, message))


CAL = Calibration(imu_offset_deg=0.0, emg=EmgCalibration([1.0, 1.0], [20.0, 20.0]), measured_at="2026-12-12T00:00:00+00:00")


def make(plant=None, controller=None, duration=2.0, **kw):
    plant = plant or LagKnee()
    controller = controller or Proportional()
    recorder = Recorder()
    runner = SessionRunner(
        plant=plant, controller=controller, reference=Ramp(), mode="passive", duration_s=duration,
        supervisor=SafetySupervisor(kw.pop("limits", None)), calibration=CAL, recorder=recorder, **kw,
    )
    return runner, plant, controller, recorder


def test_a_clean_session_records_every_tick_and_tracks() -> None:
    runner, plant, controller, rec = make(duration=3.0)
    result = runner.run()
    assert result.status == "completed" and result.ticks == 150 and result.events == []
    assert len(rec.control) == 150 and rec.emg == 150 * 40 and rec.imu == 151 * 2 - 2
    assert controller.resets == 1 and plant.closed
    assert result.rmse_deg < 3.0
    # the controller saw the reference now and one second ahead
    obs = controller.seen[10]
    assert obs.reference_deg.shape == (51,) and obs.reference_deg[0] == pytest.approx(95.0 + 2.0 * 0.2)
    assert math.isfinite(result.tick_ms_p99)


def test_controller_exception_goes_to_safe_state_records_and_stops() -> None:
    runner, plant, controller, rec = make(controller=Proportional(fail_at=20), duration=5.0, stop_after_fault_s=0.5)
    result = runner.run()
    assert result.status == "faulted"
    assert [e[1] for e in rec.events] == ["controller-error"]
    assert "ZeroDivisionError" in rec.events[0][2] and "gain / 0" in rec.events[0][2]
    after = plant.commands[20:]
    assert after and all(cmd == (0.0, True) for cmd in after)
    assert result.ticks == 20 + 26  # half a second of safe-state recording after the trip
    assert rec.control[25]["safety_state"] == int(SafetyState.SAFE)
    assert math.isnan(rec.control[20]["duty_command"])


@pytest.mark.parametrize(
    ("fault", "kind"),
    [("link", "plant-disconnected"), ("stale", "stale-data"), ("raise", "plant-error"), ("unplug", "plant-disconnected")],
)
def test_plant_faults_end_in_the_safe_state_with_an_event(fault: str, kind: str) -> None:
    runner, plant, _, rec = make(plant=LagKnee(fault=fault, fault_tick=30), duration=5.0)
    result = runner.run()
    assert result.status == "faulted"
    assert rec.events[0][1] == kind
    assert plant.commands[-1] == (0.0, True) and plant.closed


def test_frozen_sensor_is_caught_in_the_loop() -> None:
    runner, _, _, rec = make(plant=LagKnee(fault="frozen", fault_tick=20), duration=5.0)
    runner.run()
    assert rec.events[0][1] == "frozen-sensor"


def test_estop_from_another_thread_then_rearm_resets_the_controller() -> None:
    live = LiveBuffer()
    controller = Proportional(value=0.5)
    # A constant duty does not track: the divergence check (tested on its own) is off here.
    no_divergence = SafetyLimits(divergence=DivergenceLimits(enabled=False))
    runner, plant, _, rec = make(controller=controller, duration=4.0, live=live, stop_after_fault_s=None,
                                 limits=no_divergence)
    gate = threading.Event()
    original = runner.plant.step

    def step(duty, *, vent=False):
        k = len(plant.commands)
        if k == 50:
            threading.Thread(target=runner.estop).start()
            gate.wait(0.1)
        if k == 100:
            runner.request_rearm()
        return original(duty, vent=vent)

    runner.plant.step = step  # type: ignore[method-assign]
    result = runner.run()
    kinds = [e[1] for e in rec.events]
    assert kinds == ["estop", "rearmed"]
    assert controller.resets == 2  # at start, and on re-arm
    states = [row["safety_state"] for row in rec.control]
    assert states[40] == 0 and states[60] == 1 and states[150] == 0
    assert result.status == "completed"
    # after re-arming the duty ramps up from zero instead of jumping back to 0.5
    rearm_tick = next(i for i in range(101, 200) if states[i] == 0)
    assert rec.control[rearm_tick]["duty_applied"] == pytest.approx(0.25)
    assert live.snapshot().events[0].kind == "estop"


def test_stop_ends_the_session_early_and_cleanly() -> None:
    runner, plant, _, _ = make(duration=60.0)
    original = runner.plant.step

    def step(duty, *, vent=False):
        if len(plant.commands) == 10:
            runner.stop()
        return original(duty, vent=vent)

    runner.plant.step = step  # type: ignore[method-assign]
    result = runner.run()
    assert result.status == "stopped" and result.ticks == 11 and plant.closed


def test_runner_in_its_own_thread_publishes_live_data() -> None:
    live = LiveBuffer()
    runner, _, _, _ = make(duration=1.0, live=live)
    runner.start()
    result = runner.join(10.0)
    assert result is not None and result.status == "completed"
    snap = live.snapshot()
    assert snap.finished and snap.ticks == 50 and snap.angle_deg.shape == (50,)
    assert snap.running_rmse_deg == pytest.approx(result.rmse_deg)


class Slow(Proportional):
    """Takes ``ms`` on ``ticks`` ticks from tick ``at`` on: spinning on the CPU, or sleeping (blocked, no CPU)."""

    def __init__(self, at: int, ms: float, *, spin: bool, ticks: int = 1) -> None:
        super().__init__()
        self.at, self.ms, self.spin, self.ticks = at, ms, spin, ticks

    def compute(self, observation: Observation) -> float:
        if self.at <= observation.tick < self.at + self.ticks:
            if self.spin:
                end = time.thread_time() + self.ms / 1000.0
                while time.thread_time() < end:
                    pass
            else:
                time.sleep(self.ms / 1000.0)
        return super().compute(observation)


def test_a_controller_over_its_cpu_budget_tick_after_tick_trips_in_a_fast_session() -> None:
    runner, _, _, rec = make(controller=Slow(at=10, ms=25.0, spin=True, ticks=100), duration=2.0)
    result = runner.run()
    assert [e[1] for e in rec.events] == ["deadline-missed"]
    # the third tick over the budget in a row: 60 ms of simulated time, however loaded the machine
    assert rec.events[0][0] == pytest.approx((10 + SIMULATION_BUDGET_TICKS - 1) * 0.02)
    assert f"on {SIMULATION_BUDGET_TICKS} ticks in a row" in rec.events[0][2]
    assert all(result.controller_ms[10 : 10 + SIMULATION_BUDGET_TICKS] >= 25.0)


def test_one_tick_over_the_budget_does_not_change_a_simulated_session() -> None:
    # what a loaded machine can do to one tick's CPU time (and, twice in a row, still not a slow controller)
    for ticks in (1, SIMULATION_BUDGET_TICKS - 1):
        runner, _, _, rec = make(controller=Slow(at=10, ms=25.0, spin=True, ticks=ticks), duration=1.0)
        result = runner.run()
        assert rec.events == [] and result.status == "completed"
        assert result.controller_ms[10] >= 25.0


def test_a_simulated_session_times_the_controller_on_cpu_time_so_load_cannot_change_it() -> None:
    # blocked (as if preempted by another process) for longer than the budget, but using no CPU
    runner, _, _, rec = make(controller=Slow(at=10, ms=30.0, spin=False), duration=1.0)
    result = runner.run()
    assert rec.events == [] and result.status == "completed"
    assert result.controller_ms[10] < 15.0


def test_a_session_on_a_real_device_times_the_controller_on_the_wall_clock() -> None:
    device = LagKnee()
    device.paced_by_device = True  # hardware: a late tick is late for the knee, whatever the CPU did
    runner, _, _, rec = make(plant=device, controller=Slow(at=5, ms=30.0, spin=False), duration=0.4)
    runner.run()
    assert [e[1] for e in rec.events] == ["deadline-missed"]
    assert rec.events[0][0] == pytest.approx(5 * 0.02)  # the one late tick: no second chance on hardware


def test_a_paced_simulation_times_the_controller_on_cpu_time() -> None:
    from kneeclinic.clock import WallClock

    runner, _, _, rec = make(controller=Slow(at=5, ms=30.0, spin=False), duration=0.4, clock=WallClock(speed=4.0))
    runner.run()
    assert rec.events == []


def test_the_cyclic_garbage_collector_is_held_off_while_the_loop_runs() -> None:
    import gc

    class Watching(Proportional):
        def compute(self, observation: Observation) -> float:
            self.gc_enabled = gc.isenabled()
            return super().compute(observation)

    controller = Watching()
    assert gc.isenabled()
    runner, _, _, _ = make(controller=controller, duration=0.5)
    runner.run()
    assert controller.gc_enabled is False
    assert gc.isenabled()  # and back on afterwards
