"""Therapy: choose controller, model, mode, protocol and duration; then the live session screen.

:class:`TherapySetupScreen` builds a :class:`~kneeclinic.session.SessionConfig` on the
chosen device for the open participant (their safe range goes to the supervisor) and
hands it to :class:`LiveSessionScreen`, which runs it through
:class:`~kneeclinic.background.BackgroundSession` — the one session path — and shows,
from a 10 Hz timer, the angle and reference, duty, EMG levels, running RMSE, and the
supervisor's state and events. The demo session of the first screen uses the same
live screen.
"""

from __future__ import annotations

import math
from pathlib import Path

from textual.app import ComposeResult
from textual.binding import Binding
from textual.containers import Horizontal, Vertical
from textual.screen import Screen
from textual.widgets import Button, Footer, Header, Input, Label, Select, Static

from kneeclinic.acceptance_trial import load_verdict
from kneeclinic.api import MODES
from kneeclinic.background import BackgroundSession
from kneeclinic.control_process import session_job
from kneeclinic.history import COLLECTION_CONTROLLER, list_all_models
from kneeclinic.live import LiveBuffer, LiveSnapshot
from kneeclinic.protocols import list_protocols
from kneeclinic.errors import for_clinician
from kneeclinic.session import SessionConfig, check_controller
from kneeclinic.tui.base import FormInput, app_of, read_number
from kneeclinic.tui.confirm import ConfirmScreen
from kneeclinic.safety import SafetyState
from kneeclinic.tui.widgets import LiveText, PlotView, SafetyBar, Series, event_words, level_bar, limit_guides, plot_range

REFRESH_S = 0.1
"""The live screens redraw at 10 Hz, never at the 50 Hz control rate."""
WINDOW_TICKS = 500
"""The clinician's plot shows the last 10 s."""
NO_MODEL = "none"


class TherapySetupScreen(Screen[None]):
    """Choose the session: controller (any registered plugin), model, mode, protocol, duration."""

    AUTO_FOCUS = "#controller"
    """Not a text field: digits and letters stay the screen's keys until the user picks a field."""

    BINDINGS = [
        Binding("g", "start", "Start", id="start", tooltip="Start the session (asks first)"),
        Binding("a", "acceptance", "Check model", id="acceptance",
                tooltip="The acceptance check: a short KMPC trial per mode against this participant's PID"),
        Binding("escape", "app.goto('participants')", "Back", id="back"),
    ]
    DEFAULT_CSS = """
    TherapySetupScreen #setup { padding: 0 1; height: 1fr; }
    """

    def compose(self) -> ComposeResult:
        app = app_of(self)
        assert app.participant is not None
        pid = app.participant.id
        controllers = app.registry.names("controller")
        models = list_all_models(app.layout)
        own = [m for m in models if m.owner == pid]
        others = [m for m in models if m.owner != pid]
        model_options = [("none (no model)", NO_MODEL)]
        model_options += [(f"own: {m.name}", str(m.path)) for m in reversed(own)]
        model_options += [(f"{m.owner}: {m.name}", str(m.path)) for m in others]
        default_controller = "kmpc" if own and "kmpc" in controllers else "pid"
        protocols = [info.name for info in list_protocols([app.data_dir / "protocols"]) if not info.error]
        yield Header(show_clock=False)
        with Vertical(id="setup"):
            yield Label(f"Therapy session for {pid}  (device: {app.device.describe()})", classes="title")
            with Horizontal(classes="form-row"):
                yield Label("controller")
                yield Select([(c, c) for c in controllers], value=default_controller, allow_blank=False, compact=True, id="controller")
            with Horizontal(classes="form-row"):
                yield Label("model")
                yield Select(model_options, value=model_options[1][1] if own else NO_MODEL, allow_blank=False, compact=True, id="model")
            with Horizontal(classes="form-row"):
                yield Label("mode")
                yield Select([(m, m) for m in MODES], value="passive", allow_blank=False, compact=True, id="mode")
            with Horizontal(classes="form-row"):
                yield Label("protocol")
                yield Select([(p, p) for p in protocols], value="sine-0.20hz-90-120", allow_blank=False, compact=True, id="protocol")
            with Horizontal(classes="form-row"):
                yield Label("duration (s)")
                yield FormInput("60", id="duration", type="number")
            yield Static("", id="setup-message", classes="message")
            with Horizontal(classes="buttons"):
                yield Button("Start session (g)", compact=True, id="start-button", variant="primary")
        yield Footer()

    def on_button_pressed(self, event: Button.Pressed) -> None:
        if event.button.id == "start-button":
            self.action_start()

    def on_input_submitted(self, event: Input.Submitted) -> None:
        self.action_start()

    def config(self) -> SessionConfig:
        """The chosen session; ValueError names a bad field."""
        app = app_of(self)
        assert app.participant is not None
        model = str(self.query_one("#model", Select).value)
        return app.device.session_config(
            app.participant,
            app.data_dir,
            controller=str(self.query_one("#controller", Select).value),
            model_path=None if model == NO_MODEL else Path(model),
            mode=str(self.query_one("#mode", Select).value),
            protocol=str(self.query_one("#protocol", Select).value),
            duration_s=read_number(self.query_one("#duration", Input), "duration", minimum=1.0),
            stop_after_fault_s=None,  # the safe state holds until the clinician re-arms or stops
        )

    def checked_config(self) -> SessionConfig | None:
        """The form's session, or None after saying (on the screen) which field is wrong."""
        try:
            return self.config()
        except ValueError as exc:
            self.query_one("#setup-message", Static).update(str(exc))
            return None

    def action_start(self) -> None:
        """g (or the button): confirm what will move, then open the live session screen."""
        message = self.query_one("#setup-message", Static)
        config = self.checked_config()
        if config is None:
            return
        verdict_note = self.verdict_note(config)
        try:
            check_controller(config, app_of(self).registry)
        except Exception as exc:  # any plugin's refusal, in clinic words, before anything moves
            text = for_clinician(str(exc))
            if config.model_path is None and "model" in text.lower():
                text = f"{config.controller} needs a trained model: choose one under model (train one on screen 5)."
            message.update(f"[b red]{text}[/b red]")
            return
        message.update("")
        title = f"{config.controller} · {config.mode} · {config.protocol} · {config.duration_s:g} s"
        low, high = config.safety.safe_range_deg
        model = "no model" if config.model_path is None else f"model {config.model_path.name}"
        text = (
            f"{config.controller} ({model}), {config.mode} mode, {config.protocol}, {config.duration_s:g} s "
            f"for {config.participant_id or config.participant}.\n"
            f"The exoskeleton will move the knee (safe range {low:g}-{high:g} deg). Space is the E-stop."
            + (f"\n\n{verdict_note}" if verdict_note else "")
        )

        def start(ok: bool | None) -> None:
            if ok:
                self.app.push_screen(LiveSessionScreen(config, title=title))

        rejected = verdict_note.startswith("Not accepted")
        self.app.push_screen(ConfirmScreen("KMPC was worse than PID for this participant: start anyway?" if rejected
                                           else "Start the therapy session?", text,
                                           confirm_label="Start anyway" if rejected else "Start session"), start)

    def verdict_note(self, config: SessionConfig) -> str:
        """What the acceptance check said of this model for this participant (empty without a model)."""
        app = app_of(self)
        if config.model_path is None or app.participant is None or config.controller == COLLECTION_CONTROLLER:
            return ""
        verdict = load_verdict(app.layout, app.participant.id, config.model_path)
        if verdict is None:
            return "This model has no acceptance check for this participant yet (a runs it: a short KMPC trial)."
        rmse, pid = verdict.get("rmse_deg", float("nan")), verdict.get("pid_rmse_deg", float("nan"))
        if verdict.get("accepted"):
            return f"Accepted: KMPC {rmse:.2f} deg against the participant's PID {pid:.2f} deg."
        return (f"Not accepted: KMPC {rmse:.2f} deg against the participant's PID {pid:.2f} deg. "
                "PID therapy (choose pid) or retraining (5) is advised.")

    def action_acceptance(self) -> None:
        """a: the acceptance check of the chosen model (it moves the knee: confirmed first)."""
        from kneeclinic.tui.acceptance import AcceptanceScreen

        config = self.checked_config()
        if config is None:
            return
        if config.model_path is None:
            self.query_one("#setup-message", Static).update("Choose a model first: the check runs KMPC on it.")
            return
        low, high = config.safety.safe_range_deg
        text = (f"KMPC on {config.model_path.name}: one 30 s trial per collection mode for "
                f"{config.participant_id or config.participant}, compared with the participant's own collection PID.\n"
                f"The exoskeleton will move the knee (safe range {low:g}-{high:g} deg). Space is the E-stop.")

        def run(ok: bool | None) -> None:
            if ok:
                self.app.push_screen(AcceptanceScreen(config, config.model_path), lambda _: self.show_verdict())  # type: ignore[arg-type]

        self.app.push_screen(ConfirmScreen("Run the acceptance check?", text, confirm_label="Run check"), run)

    def show_verdict(self) -> None:
        config = self.checked_config()
        if config is None:
            return
        note = self.verdict_note(config)
        self.query_one("#setup-message", Static).update(f"[b red]{note}[/b red]" if note.startswith("Not") else note)

    def on_select_changed(self, event: Select.Changed) -> None:
        if event.select.id in ("model", "controller"):
            self.show_verdict()


def describe_state(snap: LiveSnapshot) -> str:
    """The status line under the safety bar: time, angle, reference, RMSE, duty."""
    if not snap.ticks:
        return "t =   0.0 s   waiting for the first tick"
    angle, ref, duty = snap.angle_deg[-1], snap.reference_deg[-1], snap.duty[-1]
    rmse = f"{snap.running_rmse_deg:5.2f}" if math.isfinite(snap.running_rmse_deg) else "  -  "
    return (  # fits 80 columns with its padding: the duty is never cut off
        f"t {snap.elapsed_s:5.1f} s  angle {angle:5.1f}  reference {ref:5.1f}  RMSE {rmse} deg  duty {duty:+.2f}"
    )


def describe_levels(snap: LiveSnapshot) -> str:
    """Duty and EMG levels as bars (EMG normalised: 1 = the calibrated maximal contraction)."""
    if not snap.ticks:
        return ""
    duty = float(snap.duty[-1])
    ext, flex = (float(v) for v in snap.emg[-1])
    if snap.state is SafetyState.SAFE:
        valve = "pump off, venting"
    else:
        valve = "inflate" if duty > 0 else ("evacuate" if duty < 0 else "pump off")
    return (
        f"duty  {level_bar(abs(duty), 16)} {duty:+.2f} {valve}\n"
        f"EMG extensor {level_bar(ext, 16)} {ext:4.2f}   flexor {level_bar(flex, 16)} {flex:4.2f}  (1 = MVC)"
    )


def angle_series(snap: LiveSnapshot, window: int = WINDOW_TICKS) -> list[Series]:
    """Reference (dotted) under the measured angle, the last ``window`` ticks."""
    return [
        Series(snap.reference_deg[-window:], "·", "yellow", "reference"),
        Series(snap.angle_deg[-window:], "•", "bold cyan", "angle"),
    ]


class LiveSessionScreen(Screen[None]):
    """One running session: live angle and reference, duty, EMG, RMSE, safety; E-stop always."""

    BINDINGS = [
        Binding("space", "estop", "E-STOP", id="estop", priority=True),
        Binding("r", "rearm", "Re-arm", id="rearm"),
        Binding("s", "stop", "Stop", id="stop", tooltip="Stop the session"),
        Binding("v", "patient_view", "Patient", id="patient-view", tooltip="The participant's full-screen view"),
        Binding("enter", "results", "Results", id="results"),
        Binding("escape", "leave", "Back", id="back"),
    ]
    DEFAULT_CSS = """
    LiveSessionScreen #live { padding: 0 1; }
    LiveSessionScreen #session-title { height: 1; }
    LiveSessionScreen #status { height: 1; }
    LiveSessionScreen #message { height: 2; }
    LiveSessionScreen #plot { height: 1fr; min-height: 5; }
    LiveSessionScreen #levels { height: 2; }
    LiveSessionScreen #events { height: 3; color: $text-muted; }
    """

    def __init__(self, config: SessionConfig, *, title: str = "", autostart: bool = True, demo: bool = False) -> None:
        super().__init__()
        self.config = config
        self.demo = demo
        """The start screen's demo: its file is not the open participant's latest session."""
        self.title_text = title
        self.autostart = autostart
        self.live = LiveBuffer(capacity=1500)
        self.session: BackgroundSession | None = None
        self.message = "preparing the session…"
        self._finished_shown = False

    def compose(self) -> ComposeResult:
        yield Header(show_clock=False)
        yield SafetyBar()
        with Vertical(id="live"):
            yield LiveText(self.title_text, id="session-title", classes="title")
            yield LiveText("", id="status")
            yield LiveText("", id="message")
            yield PlotView(id="plot")
            yield LiveText("", id="levels")
            yield LiveText("", id="events")
        yield Footer()

    def on_mount(self) -> None:
        app = app_of(self)
        if self.demo:
            self._sub_title = app.sub_title
            app.sub_title = "demo: simulated participant P1"
        self.session = session_job(self.config, app.registry, live=self.live)
        app.track(self.session)
        if self.autostart:
            self.session.start()
        self.set_interval(REFRESH_S, self.refresh_view)
        self.refresh_view()

    # ------------------------------------------------------------------ drawing

    def refresh_view(self) -> None:
        """Redraw from the live buffer (the 10 Hz timer); cheap when nothing changed."""
        session = self.session
        if session is None:
            return
        for said in session.drain_messages():
            self.message = f"[b yellow]{said} (press r again when it is clear)[/b yellow]"
        if session.done and not self._finished_shown:
            self._finished_shown = True
            self._show_end(session)
        elif session.phase == "running" and self.message.startswith("preparing"):
            self.message = f"recording to {app_of(self).rel(session.prepared.path if session.prepared else None)}"
        if not self.is_current:
            return  # the patient view (or help) is on top: drawing here would only cost the loop GIL time
        snap = self.live.snapshot()
        with self.app.batch_update():
            running = session.phase == "running" and not session.done
            state = snap.state if (snap.ticks and running) else None
            note = "" if running else ("session ended: the actuator is vented" if session.done else "preparing")
            self.query_one(SafetyBar).show(state, note, snap.events if running else ())
            self.query_one("#status", LiveText).set(describe_state(snap))
            self.query_one("#message", LiveText).set(self.message)
            low, high = self.config.safety.safe_range_deg
            self.query_one("#plot", PlotView).plot(
                angle_series(snap), plot_range(self.config.safety), key=snap.ticks, guides=limit_guides(self.config.safety),
                unit=f"deg: • angle · reference ╌ safe {low:g}-{high:g} (last 10 s)",
            )
            self.query_one("#levels", LiveText).set(describe_levels(snap))
            lines = [f"t={e.time_s:6.2f} s  {event_words(e.kind)}: {for_clinician(e.message)}" for e in snap.events[-3:]]
            self.query_one("#events", LiveText).set("\n".join(lines) or "no safety events")

    def _show_end(self, session: BackgroundSession) -> None:
        app = app_of(self)
        if session.error is not None:
            self.message = f"[b red]the session could not run: {for_clinician(session.error)}[/b red]"
            self.notify(for_clinician(session.error), severity="error", timeout=10)
            return
        if session.result is None or session.prepared is None:
            self.message = "cancelled before the session started"
            return
        result = session.result
        if not self.demo:
            app.last_session = session.prepared.path
        ended = {"completed": "ran to its end", "stopped": "stopped", "faulted": "ended by a safety event"}.get(
            result.status, result.status)
        vented = "" if result.armed_s >= result.duration_s - 0.01 else f" ({result.duration_s - result.armed_s:.0f} s vented)"
        rmse = f"{result.rmse_deg:.2f} deg" if math.isfinite(result.rmse_deg) else "-"
        self.message = (
            f"{ended}: RMSE {rmse} over {result.armed_s:.0f} s armed of {result.duration_s:.0f} s{vented}. "
            f"enter: results. Saved {app.rel(session.prepared.path)}"
        )

    # ------------------------------------------------------------------ actions

    def action_estop(self) -> None:
        if self.session is not None:
            self.session.estop()
        self.message = "[b red]E-stop pressed: actuator vented. Press r to re-arm.[/b red]"

    def action_rearm(self) -> None:
        if self.session is not None and self.session.request_rearm():
            self.message = "re-arm requested"

    def action_stop(self) -> None:
        if self.session is not None:
            self.session.stop()

    def action_patient_view(self) -> None:
        from kneeclinic.tui.patient_view import PatientViewScreen

        if self.session is not None and self.session.prepared is not None:
            self.app.push_screen(PatientViewScreen(self.session))
        else:
            self.notify("The patient view opens once the session runs.", severity="warning")

    def action_results(self) -> None:
        from kneeclinic.tui.results import ResultsScreen

        session = self.session
        if session is None or not session.done or session.result is None or session.prepared is None:
            self.notify("Results are shown once the session has ended (s stops it).", severity="warning")
            return
        self.app.push_screen(ResultsScreen(session.prepared.path, any_participant=self.demo))

    def end_all(self) -> None:
        """Stop the loop and wait until the session file is closed (quitting, leaving)."""
        if self.session is not None:
            self.session.end()

    def on_screen_suspend(self) -> None:
        self._restore_header()

    def on_unmount(self) -> None:
        self._restore_header()

    def on_screen_resume(self) -> None:
        if self.demo:
            app_of(self).sub_title = "demo: simulated participant P1"

    def _restore_header(self) -> None:
        if self.demo and hasattr(self, "_sub_title"):
            self.app.sub_title = self._sub_title

    def action_leave(self) -> None:
        """Escape: back; while the session moves the knee, only after a confirmation (it stops the session)."""
        session = self.session
        if session is not None and not session.done:
            def leave(ok: bool | None) -> None:
                if ok:
                    self.end_all()
                    self.app.pop_screen()

            self.app.push_screen(ConfirmScreen("Stop the session and leave?",
                                               "The session ends now and its file is closed as stopped.",
                                               confirm_label="Stop and leave", cancel_label="Stay"), leave)
            return
        self.end_all()
        self.app.pop_screen()
