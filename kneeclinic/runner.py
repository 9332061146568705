"""The 50 Hz session loop: plant -> EMG features -> supervisor -> controller -> supervisor -> plant.

:class:`SessionRunner` owns its thread and its clock. Each tick it
1. takes the sensor frame the plant delivered for the last period,
2. turns the raw EMG into features and lets the supervisor judge the sensors,
3. asks the controller for a duty (only while armed; a raising controller is a fault),
4. lets the supervisor turn that into the command the plant may receive,
5. records the tick (session file and live buffer) and steps the plant.

Nothing here raises out of :meth:`SessionRunner.run`: a plugin failure or a lost link
ends in the safe state with a recorded event, and the result says what happened.
"""

from __future__ import annotations

import math
import threading
from collections import deque
from contextlib import nullcontext
import time
from dataclasses import dataclass, field
from typing import Literal, Protocol

import numpy as np

from kneeclinic.api import (
    CONTROL_PERIOD_S,
    Controller,
    Mode,
    Observation,
    Plant,
    PlantContext,
    PlantDisconnected,
    Reference,
    SensorFrame,
)
from kneeclinic.calibration import Calibration
from kneeclinic.clock import FastClock, LoopClock
from kneeclinic.emg import EmgPipeline
from kneeclinic.errors import describe_exception
from kneeclinic.gc_pause import GC_PAUSE
from kneeclinic.live import LiveBuffer
from kneeclinic.priority import realtime_loop
from kneeclinic.rejoin import RejoinReference
from kneeclinic.safety import SAFE_COMMAND, SIMULATION_BUDGET_TICKS, SafetyEvent, SafetyState, SafetySupervisor, RearmRefused

SessionStatus = Literal["completed", "stopped", "faulted"]


class SessionRecorder(Protocol):
    """Where ticks go: the HDF5 session writer, or nothing (benchmarks)."""

    def append_control(self, **columns: float | np.ndarray) -> None: ...
    def append_emg(self, raw_uv: np.ndarray, rms_uv: np.ndarray) -> None: ...
    def append_imu(self, angle_deg: np.ndarray) -> None: ...
    def add_event(self, time_s: float, kind: str, message: str) -> None: ...
    # Optional: ``append_tick(time_s, angle_deg, reference_deg, duty_command, duty_applied, emg_features,
    # safety_state, controller_ms, tick_ms, deadline_slip_ms, pressure_kpa, raw_uv, rms_uv, imu_deg)``,
    # one whole tick at once (see SessionWriter.append_tick); the runner uses it when present.


@dataclass
class SessionResult:
    """How a session ended, with the figures every summary reports."""

    status: SessionStatus
    ticks: int
    duration_s: float
    rmse_deg: float
    events: list[SafetyEvent]
    controller_ms: np.ndarray = field(repr=False)
    tick_ms: np.ndarray = field(repr=False)
    deadline_slip_ms: np.ndarray = field(repr=False)
    wall_s: float = 0.0
    error: str | None = None
    armed_s: float = 0.0
    """Seconds the supervisor let the controller act (the RMSE is over these)."""
    realtime: str = ""
    """What a paced loop got from the computer (``kneeclinic.priority.RealtimeGrant``); empty when not paced."""

    @property
    def safety_trips(self) -> int:
        return sum(1 for e in self.events if e.kind != "rearmed")

    def percentile_ms(self, values: np.ndarray, q: float) -> float:
        return float(np.percentile(values, q)) if values.size else float("nan")

    @property
    def tick_ms_p50(self) -> float:
        return self.percentile_ms(self.controller_ms, 50)

    @property
    def tick_ms_p99(self) -> float:
        return self.percentile_ms(self.controller_ms, 99)


class SessionRunner:
    """One session's control loop; :meth:`run` blocks, :meth:`start` runs it in its own thread."""

    def __init__(
        self,
        *,
        plant: Plant,
        controller: Controller,
        reference: Reference,
        mode: Mode,
        duration_s: float,
        supervisor: SafetySupervisor,
        calibration: Calibration,
        recorder: SessionRecorder | None = None,
        clock: LoopClock | None = None,
        live: LiveBuffer | None = None,
        preview_steps: int = 50,
        stop_after_fault_s: float | None = 1.0,
        seed: int = 0,
        dt_s: float = CONTROL_PERIOD_S,
        emg_sos: np.ndarray | None = None,
    ) -> None:
        if not (math.isfinite(duration_s) and duration_s > 0):
            raise ValueError(f"session duration must be positive, got {duration_s}")
        self.plant = plant
        self.controller = controller
        self.reference = reference
        self.mode = mode
        self.duration_s = duration_s
        self.supervisor = supervisor
        self.calibration = calibration
        self.recorder = recorder
        # A recorder may take a whole tick in one call (SessionWriter.append_tick: the same rows
        # as append_control, append_emg and append_imu, for a fraction of the cost).
        self._append_tick = getattr(recorder, "append_tick", None)
        self.clock = clock or FastClock()
        self.realtime = ""
        """What a paced loop got from the computer (scheduling, CPU wake-up); empty until it runs, or when not paced."""
        # The controller's budget: wall-clock time against a real device, where a late tick
        # is late for the knee; CPU time against a simulation, where preemption by other
        # work must not change a seeded session's outcome (see docs/safety.md).
        self._compute_time = time.perf_counter if plant.paced_by_device else time.thread_time
        # ... and over the budget on one tick against a device, on several in a row against a simulation
        self._budget_ticks = 1 if plant.paced_by_device else SIMULATION_BUDGET_TICKS
        self.live = live
        self.preview_steps = preview_steps
        self.stop_after_fault_s = stop_after_fault_s
        self.seed = seed
        self.dt_s = dt_s
        self.n_ticks = round(duration_s / dt_s)
        self.emg = EmgPipeline(calibration.emg, sos=emg_sos)  # emg_sos: the band-pass and any powerline notch
        self._stop = threading.Event()
        self._rearm = threading.Event()
        self._thread: threading.Thread | None = None
        self._done = threading.Event()
        self.result: SessionResult | None = None
        self.messages: deque[str] = deque(maxlen=100)
        """What the loop tells the user (a refused re-arm, say); appended by the loop, read by the UI."""

    # ---------------------------------------------------------------- user actions

    def start(self) -> threading.Thread:
        """Run the session in its own thread (the UI's way)."""
        self._thread = threading.Thread(target=self.run, name="kneeclinic-control", daemon=True)
        self._thread.start()
        return self._thread

    def join(self, timeout: float | None = None) -> SessionResult | None:
        """Wait for the session to end (whichever thread runs it); None if it has not yet."""
        self._done.wait(timeout)
        return self.result

    def stop(self) -> None:
        """End the session at the next tick (thread-safe)."""
        self._stop.set()

    def estop(self) -> None:
        """E-stop: the safe state from the next tick on (thread-safe)."""
        self.supervisor.estop()

    def request_rearm(self) -> None:
        """Ask to leave the safe state at the next tick; refused while a fault persists."""
        self._rearm.set()

    # ---------------------------------------------------------------------- loop

    def run(self) -> SessionResult:
        """Run the session in the calling thread and return its result.

        Python's cyclic garbage collector is held off meanwhile (:mod:`kneeclinic.gc_pause`):
        a collection inside a controller's compute would cost it tens of milliseconds and
        trip the supervisor, at moments that depend on what the process did before. A loop
        paced by the wall clock or a device also runs with real-time scheduling and the CPUs
        kept awake where the computer permits (:func:`kneeclinic.priority.realtime_loop`);
        ``realtime`` then says what it got.
        """
        paced = self.plant.paced_by_device or getattr(self.clock, "paced", True)
        with GC_PAUSE.held(), (realtime_loop() if paced else nullcontext()) as grant:
            self.realtime = grant.describe() if grant is not None else ""
            return self._run()

    def _run(self) -> SessionResult:
        dt = self.dt_s
        preview_offsets = dt * np.arange(self.preview_steps + 1)
        controller_ms = np.full(self.n_ticks, np.nan)
        tick_ms = np.full(self.n_ticks, np.nan)
        slip_ms = np.zeros(self.n_ticks)
        sq_error = 0.0
        armed_ticks = 0
        status: SessionStatus = "completed"
        error: str | None = None
        events_seen = 0
        tripped_at_tick: int | None = None
        last_angle = math.nan
        previous_duty = 0.0
        ticks_done = 0
        wall_start = time.perf_counter()
        sup = self.supervisor

        try:
            frame = self.plant.start(PlantContext(mode=self.mode, reference=self.reference, seed=self.seed))
            self.controller.reset()
        except Exception as exc:
            error = f"the plant failed to start: {describe_exception(exc)}"
            sup.trip(0.0, "plant-error", error)
            self._record_events(sup.events_since(0))
            self._close_plant()
            return self._finish("faulted", 0, controller_ms, tick_ms, slip_ms, 0.0, 0, error, wall_start)

        self.clock.start()
        for k in range(self.n_ticks):
            if self._stop.is_set():
                status = "stopped"
                break
            if not self.plant.paced_by_device:
                slip_ms[k] = self.clock.wait_for_tick(k, dt)
            t_tick = time.perf_counter()
            t = k * dt

            if frame.imu_angle_deg.size:
                last_angle = frame.latest_angle_deg + self.calibration.imu_offset_deg
            features = self.emg.process_tick(frame.emg_uv)
            sup.check_sensors(t, frame, last_angle)
            if self._rearm.is_set():
                self._rearm.clear()
                self._try_rearm(t, last_angle)

            reference = self.reference.angle_deg(t + preview_offsets)
            reference_now = float(reference[0])
            duty: float | None = 0.0  # what the supervisor judges; 0 while in the safe state
            duty_command = math.nan  # what the controller said; NaN when it was not asked or raised
            controller_error: str | None = None
            c_ms = 0.0
            if sup.state is SafetyState.ARMED:
                observation = Observation(
                    tick=k,
                    time_s=t,
                    angle_deg=last_angle,
                    reference_deg=reference,
                    emg=features.features,
                    previous_duty=previous_duty,
                    dt_s=dt,
                )
                c0 = self._compute_time()
                try:
                    duty = float(self.controller.compute(observation))
                    duty_command = duty
                    for kind, message in self.controller.drain_events():
                        sup.note(t, str(kind), str(message))
                except Exception as exc:
                    duty = None
                    controller_error = describe_exception(exc)
                c_ms = (self._compute_time() - c0) * 1000.0
                controller_ms[k] = c_ms
            command = sup.command(
                t,
                duty,
                angle_deg=last_angle,
                reference_deg=reference_now,
                controller_error=controller_error,
                controller_ms=c_ms,
                budget_ticks=self._budget_ticks,
            )
            previous_duty = command.duty
            state = sup.state
            if state is SafetyState.ARMED:
                sq_error += (last_angle - reference_now) ** 2
                armed_ticks += 1
                tripped_at_tick = None  # re-armed: a later trip starts its own countdown
            elif tripped_at_tick is None:
                tripped_at_tick = k
            tick_ms[k] = (time.perf_counter() - t_tick) * 1000.0

            self._record_tick(t, last_angle, reference_now, duty_command, command.duty, features, state, c_ms, tick_ms[k],
                              slip_ms[k], frame)
            new_events = sup.events_since(events_seen)
            if new_events:
                events_seen += len(new_events)
                self._record_events(new_events)
            ticks_done = k + 1

            if (
                self.stop_after_fault_s is not None
                and tripped_at_tick is not None
                and state is SafetyState.SAFE
                and (k - tripped_at_tick) * dt >= self.stop_after_fault_s
            ):
                status = "faulted"
                break
            try:
                frame = self.plant.step(command.duty, vent=command.vent)
            except PlantDisconnected as exc:
                error = f"the plant lost its link: {exc}"
                sup.trip(t + dt, "plant-disconnected", error)
                status = "faulted"
                break
            except Exception as exc:
                error = f"the plant failed: {describe_exception(exc)}"
                sup.trip(t + dt, "plant-error", error)
                status = "faulted"
                break
        else:
            if tripped_at_tick is not None and self.stop_after_fault_s is not None:
                status = "faulted"

        self._record_events(sup.events_since(events_seen))
        self._close_plant()
        rmse = math.sqrt(sq_error / armed_ticks) if armed_ticks else float("nan")
        return self._finish(status, ticks_done, controller_ms, tick_ms, slip_ms, rmse, armed_ticks, error, wall_start)

    # ------------------------------------------------------------------- helpers

    def _try_rearm(self, t: float, angle_deg: float) -> None:
        """Leave the safe state bumplessly: the controller starts afresh and the reference
        rejoins the protocol from the knee's angle (:mod:`kneeclinic.rejoin`)."""
        try:
            self.supervisor.rearm(t)
        except RearmRefused as exc:
            self.messages.append(str(exc))
            return
        self.controller.reset()
        if math.isfinite(angle_deg):
            self.reference = RejoinReference(self.reference, start_s=t, angle_deg=angle_deg)

    def _record_tick(
        self,
        t: float,
        angle: float,
        reference: float,
        duty_command: float,
        duty_applied: float,
        features: object,
        state: SafetyState,
        c_ms: float,
        t_ms: float,
        slip: float,
        frame: SensorFrame,
    ) -> None:
        emg_features = features.features  # type: ignore[attr-defined]
        if self._append_tick is not None:
            self._append_tick(
                t, angle, reference, duty_command, duty_applied, emg_features, int(state), c_ms, t_ms, slip,
                math.nan if frame.pressure_kpa is None else frame.pressure_kpa,
                frame.emg_uv, features.rms_100hz_uv, frame.imu_angle_deg,  # type: ignore[attr-defined]
            )
        elif self.recorder is not None:
            self.recorder.append_control(
                time_s=t,
                angle_deg=angle,
                reference_deg=reference,
                duty_command=duty_command,
                duty_applied=duty_applied,
                emg_features=emg_features,
                safety_state=int(state),
                controller_ms=c_ms,
                tick_ms=t_ms,
                deadline_slip_ms=slip,
                pressure_kpa=math.nan if frame.pressure_kpa is None else frame.pressure_kpa,
            )
            self.recorder.append_emg(frame.emg_uv, features.rms_100hz_uv)  # type: ignore[attr-defined]
            self.recorder.append_imu(frame.imu_angle_deg)
        if self.live is not None:
            self.live.push(t, angle, reference, duty_applied, emg_features, state)

    def _record_events(self, events: list[SafetyEvent]) -> None:
        for event in events:
            if self.recorder is not None:
                self.recorder.add_event(event.time_s, event.kind, event.message)
        if self.live is not None and events:
            self.live.add_events(events)

    def _close_plant(self) -> None:
        try:
            self.plant.step(SAFE_COMMAND.duty, vent=True)
        except Exception:
            pass  # the link may be gone; close() below vents if it can
        try:
            self.plant.close()
        except Exception as exc:
            self.messages.append(f"closing the plant failed: {describe_exception(exc)}")

    def _finish(
        self,
        status: SessionStatus,
        ticks: int,
        controller_ms: np.ndarray,
        tick_ms: np.ndarray,
        slip_ms: np.ndarray,
        rmse: float,
        armed_ticks: int,
        error: str | None,
        wall_start: float,
    ) -> SessionResult:
        c = controller_ms[:ticks]
        result = SessionResult(
            status=status,
            ticks=ticks,
            duration_s=ticks * self.dt_s,
            rmse_deg=rmse,
            events=list(self.supervisor.events),
            controller_ms=c[np.isfinite(c)],
            tick_ms=tick_ms[:ticks],
            deadline_slip_ms=slip_ms[:ticks],
            wall_s=time.perf_counter() - wall_start,
            error=error,
            armed_s=armed_ticks * self.dt_s,
            realtime=self.realtime,
        )
        self.result = result
        if self.live is not None:
            self.live.finish(status)
        self._done.set()
        return result
