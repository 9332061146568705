"""The calibration wizard: each step runs a headless function of :mod:`kneeclinic.calibration_wizard`.

Steps 1-5 record with the actuator vented (nothing can move the knee); saving stores
the calibration with the participant (every later session file records it) and applies
the range-of-motion check's safe range to the participant's record; the actuator check
is a short session through the safety supervisor, with the E-stop on space.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from textual.app import ComposeResult
from textual.binding import Binding
from textual.containers import Vertical
from textual.screen import Screen
from textual.widgets import DataTable, Footer, Header, Static
from textual.worker import Worker, WorkerState

from kneeclinic.background import BackgroundSession
from kneeclinic.control_process import session_job
from kneeclinic.calibration import CalibrationError, load_calibration, save_calibration
from kneeclinic.calibration_wizard import (
    SETTLE_S,
    RomExcursion,
    SafeRangeProposal,
    compare_safe_range,
    CalibrationDraft,
    actuator_check_config,
    judge_actuator_check,
    range_of_motion,
    record_emg,
    zero_imu,
)
from kneeclinic.api import CONTROL_PERIOD_S
from kneeclinic.clock import CancellableClock, Cancelled
from kneeclinic.device import connected
from kneeclinic.errors import clinic_message, for_clinician
from kneeclinic.history import local_time
from kneeclinic.live import LiveBuffer
from kneeclinic.participants import ParticipantError, set_safe_range
from kneeclinic.session import SessionConfig
from kneeclinic.tui.base import app_of
from kneeclinic.tuning.process import tuning_job
from kneeclinic.tuning.rule import derivative_in_words
from kneeclinic.tuning.step import TuningResult, TuningRun, accept_tuning, pid_defaults
from kneeclinic.tui.confirm import ConfirmScreen
from kneeclinic.tui.widgets import PlotView, SafetyBar, Series


@dataclass(frozen=True)
class Step:
    key: str
    title: str
    instruction: str


STEPS: tuple[Step, ...] = (
    Step("imu", "IMU zero", "Leg hanging relaxed at 90 degrees; the participant keeps still."),
    Step("rom", "Range of motion (optional)", "The participant extends as far as comfortable and back, on their own "
         "(vented); it can only narrow the registered safe range."),
    Step("relax", "EMG rest", "Relax completely: the noise floor of each EMG channel."),
    Step("mvc-extension", "MVC extensor", "Hold the shank; the participant extends the knee as hard as possible."),
    Step("mvc-flexion", "MVC flexor", "Hold the shank; the participant flexes the knee as hard as possible."),
    Step("save", "Save", "Store the calibration with the participant; a narrower measured safe range is "
         "applied only if you confirm it."),
    Step("check", "Actuator check", "The PID ramps the knee to 105 deg and holds, under the supervisor (space: E-stop)."),
    Step("tune", "PID tuning (new device)", "Participant relaxed: a relay test (at most 60 s, 90-120 deg, under the "
         "supervisor) measures the actuator and proposes collection-PID gains; you accept or keep the previous ones."),
)


class CalibrationScreen(Screen[None]):
    """The calibration wizard for the open participant."""

    AUTO_FOCUS = "#steps"
    """Not a text field: digits and letters stay the screen's keys until the user picks a field."""

    BINDINGS = [
        Binding("space", "estop", "E-STOP", id="estop", priority=True),
        Binding("enter", "run_selected", "Run", id="run-step", tooltip="Run the highlighted step"),
        Binding("n", "run_next", "Next", id="next-step", tooltip="Run the next step to do"),
        Binding("w", "save", "Save", id="save", tooltip="Save the calibration"),
        Binding("r", "rearm", "Re-arm", id="rearm"),
        Binding("s", "stop", "Stop", id="stop", tooltip="Stop the actuator check, or abort a recording"),
        Binding("escape", "leave", "Back", id="back"),
    ]
    DEFAULT_CSS = """
    CalibrationScreen #wizard { padding: 0 1; }
    CalibrationScreen #steps { height: auto; max-height: 9; }
    CalibrationScreen #instruction { height: auto; max-height: 3; }
    CalibrationScreen #calibration-plot { height: 1fr; min-height: 4; }
    """

    def __init__(self) -> None:
        super().__init__()
        self.cancel = threading.Event()
        self.draft = CalibrationDraft()
        self.results: dict[str, str] = {}
        self.live = LiveBuffer(capacity=600)
        self.check: BackgroundSession | None = None
        self.tuning: TuningRun | None = None
        self.running: str | None = None
        self.saved = False
        self.proposal: SafeRangeProposal | None = None
        self.running_key: str | None = None
        self.recording_s: dict[str, float] = {}

    def compose(self) -> ComposeResult:
        yield Header(show_clock=False)
        yield SafetyBar()
        with Vertical(id="wizard"):
            yield Static("", id="calibration-title", classes="title")
            yield DataTable(id="steps", cursor_type="row", zebra_stripes=True)
            yield Static("", id="instruction")
            yield PlotView(id="calibration-plot")
        yield Footer()

    def on_mount(self) -> None:
        table = self.query_one("#steps", DataTable)
        table.add_column("#", key="n")
        table.add_column("step", key="step")
        table.add_column("result", key="result")
        for number, step in enumerate(STEPS, 1):
            table.add_row(str(number), step.title, "to do", key=step.key)
        self.show_stored()
        self._select_next_to_do()
        self.show_instruction()
        self.set_interval(0.1, self.refresh_view)

    def show_stored(self) -> None:
        """The title and, on re-entry, what the stored calibration already holds (true, not "to do")."""
        app = app_of(self)
        assert app.participant is not None
        pid = app.participant.id
        path = app.layout.calibration_path(pid)
        title = f"Calibration of {pid}: not calibrated yet."
        if path.exists():
            try:
                stored = load_calibration(path)
            except CalibrationError as exc:
                title = f"Calibration of {pid}: the stored calibration cannot be read ({exc}); measure again."
            else:
                when = local_time(str(stored.measured_at))
                title = f"Calibration of {pid}: stored {when}. Measuring a step again replaces it once saved."
                for key in ("imu", "relax", "mvc-extension", "mvc-flexion", "save"):
                    if key not in self.results:
                        self.set_result(key, f"stored {when}")
                if "rom" not in self.results:
                    lo, hi = app.participant.safe_range_deg
                    self.set_result("rom", f"safe range {lo:g}-{hi:g} deg in use")
        self.query_one("#calibration-title", Static).update(title)

    # ------------------------------------------------------------------ drawing

    def show_instruction(self) -> None:
        step = STEPS[self.query_one("#steps", DataTable).cursor_row]
        if self.running is not None and self.running_key == step.key and step.key not in ("check",):
            hint = "recording: s or space aborts it"
        else:
            hint = "enter runs it, n the next step to do"
        self.query_one("#instruction", Static).update(f"[b]{step.title}[/b]: {step.instruction}\n{hint}")

    def on_data_table_row_highlighted(self, event: DataTable.RowHighlighted) -> None:
        self.show_instruction()

    def on_data_table_row_selected(self, event: DataTable.RowSelected) -> None:
        self.action_run_selected()

    def set_result(self, key: str, text: str) -> None:
        self.results[key] = text
        self.query_one("#steps", DataTable).update_cell(key, "result", text, update_width=True)

    def refresh_view(self) -> None:
        moving = self.moving_job()
        snap = (moving.live if moving is not None else self.live).snapshot()
        armed_session = moving is not None and not moving.done
        state = snap.state if (armed_session and snap.ticks) else None
        note = f"running: {self.running}" if self.running else "vented: nothing moves except in the actuator check"
        self.query_one(SafetyBar).show(state, note, snap.events if armed_session else ())
        if self.running is not None and self.running_key in self.recording_s:
            elapsed = snap.ticks * CONTROL_PERIOD_S
            total = self.recording_s[self.running_key]
            phase = "settling" if elapsed < SETTLE_S else "recording"
            self.set_result(self.running_key, f"{phase}… {min(elapsed, total):4.1f} / {total:.1f} s (s aborts)")
        self.query_one("#calibration-plot", PlotView).plot(
            [Series(snap.reference_deg[-500:], "·", "yellow"), Series(snap.angle_deg[-500:], "•", "bold cyan")],
            (80.0, 160.0), key=(snap.ticks, id(snap)), unit="deg: • angle  · reference",
        )

    # ------------------------------------------------------------------ steps

    def action_run_selected(self) -> None:
        self.run_step(STEPS[self.query_one("#steps", DataTable).cursor_row].key)

    def action_run_next(self) -> None:
        for step in STEPS:
            if step.key not in self.results or self.results[step.key].startswith(("failed", "to do", "aborted")):
                self.run_step(step.key)
                return
        self.notify("All steps are done.")

    def run_step(self, key: str) -> None:
        if self.running is not None:
            self.notify(f"{self.running} is still running.", severity="warning")
            return
        if key == "save":
            self.action_save()
            return
        if key == "check":
            self.start_check()
            return
        if key == "tune":
            self.start_tuning()
            return
        if key == "rom" and self.draft.imu is None:
            self.notify("Zero the IMU first (step 1).", severity="warning")
            return
        self.live = LiveBuffer(capacity=600)
        self.cancel = threading.Event()
        self.running = dict((s.key, s.title) for s in STEPS)[key]
        self.running_key = key
        self._select(key)
        seconds = RomExcursion().duration_s if key == "rom" else app_of(self).recording_s
        self.recording_s[key] = SETTLE_S + seconds
        self.set_result(key, "settling…")
        self.run_worker(self._measure(key), name=key, thread=True, exclusive=True, group="calibration",
                        exit_on_error=False)  # every outcome, errors too, is handled in on_worker_state_changed

    def _select(self, key: str) -> None:
        """Put the cursor (and so the instruction line) on the step that runs."""
        table = self.query_one("#steps", DataTable)
        table.move_cursor(row=table.get_row_index(key))
        self.show_instruction()

    def _measure(self, key: str) -> Callable[[], Any]:
        """The headless step to run in a worker thread (the plant is connected for it, then closed)."""
        app = app_of(self)
        assert app.participant is not None
        pid, device, seconds, live = app.participant.id, app.device, app.recording_s, self.live
        draft, cancel = self.draft, self.cancel

        def measure() -> Any:
            with connected(app.registry, device, pid) as plant:
                clock = CancellableClock(device.clock(plant), cancel)
                if key == "imu":
                    return zero_imu(plant, seconds=seconds, clock=clock, live=live)
                if key == "rom":
                    assert draft.imu is not None
                    return range_of_motion(plant, draft.imu.offset_deg, clock=clock, live=live)
                return record_emg(plant, key, seconds=seconds, clock=clock, live=live)  # type: ignore[arg-type]

        return measure

    def on_worker_state_changed(self, event: Worker.StateChanged) -> None:
        """Every step's outcome, and every step's error, handled in this one place."""
        worker = event.worker
        if worker.group != "calibration" or event.state not in (WorkerState.SUCCESS, WorkerState.ERROR):
            return
        key = worker.name
        self.running = None
        self.running_key = None
        if event.state is WorkerState.ERROR:
            error = worker.error
            if isinstance(error, Cancelled):
                self.set_result(key, "aborted: run it again (enter)")
                self.show_instruction()
                return
            message = str(error) if isinstance(error, CalibrationError) else clinic_message(error)  # type: ignore[arg-type]
            self.set_result(key, f"failed: {message}")
            self.notify(message, severity="error", timeout=8)
            return
        value = worker.result
        self.show_instruction()
        if self.results.get("save", "").startswith(("failed", "saved", "stored")):
            self.set_result("save", "to do")  # a new measurement: the earlier save no longer says the truth
        if key == "imu":
            self.draft.imu = value
            self.set_result(key, f"offset {value.offset_deg:+.2f} deg (spread {value.spread_deg:.2f})")
        elif key == "rom":
            app = app_of(self)
            assert app.participant is not None
            try:
                proposal = compare_safe_range(value, app.participant.safe_range_deg)
            except CalibrationError as exc:
                self.set_result(key, f"failed: {exc}")
                self.notify(str(exc), severity="error", timeout=8)
                return
            self.draft.rom = value
            self.proposal = proposal
            (rlo, rhi), (lo, hi) = proposal.registered_deg, proposal.proposed_deg
            change = f"proposes {lo:g}-{hi:g} (w asks)" if proposal.narrows else f"keeps {rlo:g}-{rhi:g}"
            self.set_result(key, f"reached {value.min_deg:.0f}-{value.max_deg:.0f}; {change}")
        else:
            self.draft.emg[key] = value
            self.set_result(key, f"{value.shape[0] / 2000:.1f} s recorded")
            if key == "mvc-flexion" or all(t in self.draft.emg for t in ("relax", "mvc-extension", "mvc-flexion")):
                self._show_emg_levels()
        self._select_next_to_do()

    def _select_next_to_do(self) -> None:
        """After a step, the cursor (and the instruction line) moves to the next step still to do."""
        for step in STEPS:
            if self.results.get(step.key, "to do").startswith(("to do", "failed", "aborted")):
                self._select(step.key)
                return

    def _show_emg_levels(self) -> None:
        try:
            emg = self.draft.emg_calibration()
        except CalibrationError as exc:
            self.notify(str(exc), severity="error", timeout=8)
            return
        self.set_result("relax", f"floor {emg.rest_floor_uv[0]:.1f} / {emg.rest_floor_uv[1]:.1f} uV (ext/flex)")
        self.set_result("mvc-extension", f"MVC {emg.mvc_uv[0]:.0f} uV")
        self.set_result("mvc-flexion", f"MVC {emg.mvc_uv[1]:.0f} uV")

    def action_save(self) -> None:
        """w: store the calibration; a measured range that would narrow the registered one is shown
        side by side and applied only on confirmation (it never widens it)."""
        proposal = self.proposal
        if proposal is None or not proposal.narrows:
            self._save(apply_range=False)
            return
        (rlo, rhi), (lo, hi) = proposal.registered_deg, proposal.proposed_deg
        text = (
            f"registered safe range   {rlo:g}-{rhi:g} deg\n"
            f"measured proposes       {lo:g}-{hi:g} deg\n\n" + "\n".join(proposal.reasons) +
            "\n\nenter applies the narrower range; escape keeps the registered one (the calibration is saved either way)."
        )
        self.app.push_screen(ConfirmScreen("Apply the measured safe range?", text, confirm_label="Apply",
                                           cancel_label="Keep registered"),
                             lambda ok: self._save(apply_range=bool(ok)))

    def _save(self, *, apply_range: bool) -> None:
        app = app_of(self)
        assert app.participant is not None
        pid = app.participant.id
        try:
            calibration = self.draft.build()
            save_calibration(calibration, app.layout.calibration_path(pid))
            if apply_range and self.proposal is not None:
                app.open_participant(set_safe_range(app.layout, pid, self.proposal.proposed_deg))
        except (CalibrationError, ParticipantError, OSError) as exc:
            self.set_result("save", f"failed: {exc}")
            self.notify(str(exc), severity="error", timeout=8)
            return
        self.saved = True
        lo, hi = app.participant.safe_range_deg
        self.set_result("save", f"saved; safe range {lo:g}-{hi:g} deg")
        self.query_one("#calibration-title", Static).update(
            f"Calibration of {pid}: saved {local_time(str(calibration.measured_at))}. Next: the actuator check (7).")

    def start_check(self) -> None:
        app = app_of(self)
        assert app.participant is not None
        if not app.layout.calibration_path(app.participant.id).exists():
            self.notify("Save a calibration first (w): the check runs with it.", severity="warning")
            return
        config = actuator_check_config(app.device.session_config(app.participant, app.data_dir))
        low, high = config.safety.safe_range_deg
        text = (f"The PID ramps {app.participant.id}'s knee to 105 deg and holds it for a few seconds "
                f"(safe range {low:g}-{high:g} deg). Space is the E-stop.")
        self.app.push_screen(ConfirmScreen("Run the actuator check?", text, confirm_label="Run check"),
                             lambda ok: self._start_check(config) if ok else None)

    def _start_check(self, config: SessionConfig) -> None:
        app = app_of(self)
        self.check = session_job(config, app.registry, live=LiveBuffer(capacity=600))
        app.track(self.check)
        self.running = "actuator check"
        self.set_result("check", "running…")
        self.check.start()
        self.set_interval(0.1, self._watch_check, name="watch-check")

    def _watch_check(self) -> None:
        check = self.check
        if check is None or not check.done or self.running != "actuator check":
            return
        self.running = None
        if check.error is not None:
            self.set_result("check", f"failed: {for_clinician(check.error)}")
            self.notify(for_clinician(check.error), severity="error", timeout=8)
        elif check.prepared is not None and check.result is not None:
            passed, message, _ = judge_actuator_check(check.prepared.path)
            if check.result.status == "stopped":
                passed, message = False, "stopped before the end"
            self.set_result("check", ("passed: " if passed else "failed: ") + message)
        else:
            self.set_result("check", "failed: cancelled before it started")

    # ------------------------------------------------------------------ PID tuning

    def start_tuning(self) -> None:
        """Step 8: the relay test through the supervisor, confirmed first (it moves the knee)."""
        app = app_of(self)
        assert app.participant is not None
        if not app.layout.calibration_path(app.participant.id).exists():
            self.notify("Save a calibration first (w): the test runs with it.", severity="warning")
            return
        base = app.device.session_config(app.participant, app.data_dir)
        text = (f"The exoskeleton moves {app.participant.id}'s knee back and forth between about 90 and 120 deg "
                "for at most 60 s while the participant stays relaxed; any safety event or space stops it at once. "
                "You then see the gains it proposes and choose.")
        self.app.push_screen(ConfirmScreen("Run the PID tuning test?", text, confirm_label="Run test"),
                             lambda ok: self._start_tuning(base) if ok else None)

    def _start_tuning(self, base: SessionConfig) -> None:
        app = app_of(self)
        self.tuning = tuning_job(app.registry, base)  # its own process on a device or at wall-clock pace
        app.track(self.tuning)
        self.running = "PID tuning"
        self.set_result("tune", "running…")
        self.tuning.start()
        self.set_interval(0.1, self._watch_tuning, name="watch-tuning")

    def _watch_tuning(self) -> None:
        run = self.tuning
        if run is None or self.running != "PID tuning":
            return
        if not run.done:
            progress = run.progress()
            self.set_result("tune", f"{progress['phase']}: {progress['elapsed_s']:4.0f} / {progress['max_s']:.0f} s, "
                                    f"{progress['cycles']}/{progress['cycles_needed']} cycles (space stops)")
            return
        self.running = None
        result = run.result
        if run.error is not None or result is None:
            message = for_clinician(run.error or "the test did not run")
            self.set_result("tune", f"failed: {message}")
            self.notify(message, severity="error", timeout=8)
            return
        if not result.accepted or result.gains is None:
            self.set_result("tune", f"refused: {for_clinician(result.reason)}")
            self.notify(f"The tuning test was refused: {for_clinician(result.reason)}. The previous gains stay in use.",
                        severity="warning", timeout=10)
            return
        previous, source = (dict(result.previous.gains), "previous tuned") if result.previous is not None else (
            pid_defaults(app_of(self).registry), "default")
        new = result.gains.options()
        table = "\n".join(f"  {name}   {source:>14}: {previous.get(name, float('nan')):.4f}   tuned: {new[name]:.4f}"
                          for name in ("kp", "ki", "kd"))
        table += (f"\n  derivative{source:>9}: {derivative_in_words(previous.get('derivative_weight', 0.0))}"
                  f"   tuned: {derivative_in_words(new['derivative_weight'])}")
        estimate = result.estimate
        detail = (f"ultimate gain {estimate.ultimate_gain:.3f}/deg, period {estimate.ultimate_period_s:.2f} s, "
                  f"knee {result.knee_range_deg[0]:.0f}-{result.knee_range_deg[1]:.0f} deg in {result.duration_s:.0f} s"
                  if estimate is not None else "")
        self.set_result("tune", f"proposes kp {new['kp']:.3f} ki {new['ki']:.2f} kd {new['kd']:.3f}")
        self.app.push_screen(
            ConfirmScreen("Use the tuned collection-PID gains?", f"{table}\n\n{detail}\n\nenter stores them for this "
                          "participant and device (later PID sessions use them); escape keeps the "
                          f"{source} gains; enter on step 8 runs the test again.",
                          confirm_label="Use tuned gains", cancel_label=f"Keep {source}"),
            lambda ok: self._accept_tuning(result) if ok else self.set_result("tune", f"kept the {source} gains"))

    def _accept_tuning(self, result: TuningResult) -> None:
        try:
            accept_tuning(app_of(self).data_dir, result)
        except (ValueError, OSError) as exc:
            self.set_result("tune", f"failed: {for_clinician(str(exc))}")
            return
        assert result.gains is not None
        self.set_result("tune", f"stored: kp {result.gains.kp:.3f} ki {result.gains.ki:.2f} kd {result.gains.kd:.3f}")

    # ------------------------------------------------------------------ safety

    def moving_job(self) -> BackgroundSession | TuningRun | None:
        """The step that moves the knee now or last (the actuator check or the tuning test)."""
        if self.tuning is not None and (self.running == "PID tuning" or self.check is None):
            return self.tuning
        return self.check

    def action_estop(self) -> None:
        moving = self.moving_job()
        if moving is not None and not moving.done:
            moving.estop()
            self.notify("E-stop: actuator vented.", severity="error")
        elif self.running is not None:
            self.cancel.set()
            self.notify("Recording aborted; the actuator stays vented.", severity="warning")
        else:
            self.notify("E-stop: nothing is moving (the actuator is vented outside the actuator check).")

    def action_rearm(self) -> None:
        if self.check is not None and self.check.request_rearm():
            self.notify("re-arm requested")

    def action_stop(self) -> None:
        """s: stop the actuator check, or abort a recording."""
        moving = self.moving_job()
        if moving is not None and not moving.done:
            moving.stop()
        elif self.running is not None:
            self.cancel.set()

    def end_all(self) -> None:
        if self.check is not None:
            self.check.end()
        if self.tuning is not None:
            self.tuning.end()

    def unsaved_warning(self) -> str | None:
        """What leaving now would discard (measured steps not yet saved), or None."""
        measured = [title for key, title in (("imu", "IMU zero"), ("rom", "range of motion"), ("relax", "EMG rest"),
                                             ("mvc-extension", "MVC extensor"), ("mvc-flexion", "MVC flexor"))
                    if (key == "imu" and self.draft.imu is not None) or (key == "rom" and self.draft.rom is not None)
                    or key in self.draft.emg]
        if not measured or self.results.get("save", "").startswith("saved"):
            return None
        return f"The measured steps ({', '.join(measured)}) are not saved and will be discarded."

    def action_leave(self) -> None:
        if self.running is not None and self.running not in ("actuator check", "PID tuning"):
            self.notify(f"Wait for {self.running} to finish, or abort it (s).", severity="warning")
            return
        warning = self.unsaved_warning()
        if warning is not None:
            self.app.push_screen(ConfirmScreen("Leave without saving?", warning + " w saves them.",
                                               confirm_label="Discard and leave", cancel_label="Stay"),
                                 lambda ok: self._leave() if ok else None)
            return
        self._leave()

    def _leave(self) -> None:
        self.end_all()
        app_of(self).go_home()
