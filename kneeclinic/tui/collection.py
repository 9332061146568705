"""PID data collection: the plan (groups per mode, duration, rests), its progress, the live group.

The plan is :class:`~kneeclinic.collection_plan.CollectionPlan` (the paper's 5 passive
and 5 active groups of 60 s by default); :class:`~kneeclinic.collection_plan.CollectionRun`
walks it in its own thread, each group through the session path. This screen shows the
steps, the whole collection's progress, the rest countdown, and the running group live.
"""

from __future__ import annotations

import dataclasses

from textual.app import ComposeResult
from textual.binding import Binding
from textual.containers import Horizontal, Vertical
from textual.screen import Screen
from textual.widgets import DataTable, Footer, Header, Input, Label, ProgressBar, Static

from kneeclinic.background import BackgroundSession
from kneeclinic.collection_plan import CollectionPlan, CollectionRun
from kneeclinic.errors import for_clinician
from kneeclinic.live import LiveBuffer
from kneeclinic.tui.base import FormInput, app_of, read_number
from kneeclinic.tui.confirm import ConfirmScreen
from kneeclinic.tui.therapy import angle_series, describe_state
from kneeclinic.safety import SafetyState
from kneeclinic.tui.widgets import PlotView, SafetyBar, limit_guides, plot_range


class CollectionScreen(Screen[None]):
    """Run the participant's PID data collection."""

    AUTO_FOCUS = "#plan-steps"
    """Not a text field: digits and letters stay the screen's keys until the user picks a field."""

    BINDINGS = [
        Binding("space", "estop", "E-STOP", id="estop", priority=True),
        Binding("g", "start", "Start", id="start", tooltip="Start the collection, or repeat a held group"),
        Binding("r", "rearm", "Re-arm", id="rearm"),
        Binding("k", "skip", "Skip", id="skip", tooltip="Skip the rest, or a held group"),
        Binding("s", "stop", "Stop", id="stop", tooltip="Stop the collection"),
        Binding("escape", "leave", "Back", id="back"),
    ]
    DEFAULT_CSS = """
    CollectionScreen #collection { padding: 0 1; }
    CollectionScreen #plan-form { height: 1; margin-bottom: 1; }
    CollectionScreen #plan-form Label { width: auto; padding: 0 1; }
    CollectionScreen #plan-form Input { width: 10; }
    CollectionScreen #middle { height: 1fr; }
    CollectionScreen #plan-steps { width: 36; }
    CollectionScreen #live-side { width: 1fr; padding-left: 1; }
    CollectionScreen #collection-plot { height: 1fr; min-height: 4; }
    CollectionScreen #overall-row { height: 1; }
    CollectionScreen #step-status { height: 1; }
    CollectionScreen #collection-status { height: 1; }
    """

    def __init__(self) -> None:
        super().__init__()
        self.run: CollectionRun | None = None
        self.plan: CollectionPlan | None = None
        self._shown_step = -1
        self._finished_shown = False

    def compose(self) -> ComposeResult:
        plan = app_of(self).collection_plan
        yield Header(show_clock=False)
        yield SafetyBar()
        with Vertical(id="collection"):
            with Horizontal(id="plan-form"):
                yield Label("groups per mode")
                yield FormInput(str(plan.groups), id="groups", type="integer")
                yield Label("seconds each")
                yield FormInput(f"{plan.duration_s:g}", id="duration", type="number")
                yield Label("rest (s)")
                yield FormInput(f"{plan.rest_s:g}", id="rest", type="number")
            yield Static("", id="collection-status", classes="message")
            with Horizontal(id="overall-row"):
                yield ProgressBar(total=1000, show_eta=False, id="overall")
            yield Static("", id="step-status")
            with Horizontal(id="middle"):
                yield DataTable(id="plan-steps", cursor_type="none", zebra_stripes=True)
                with Vertical(id="live-side"):
                    yield Static("", id="live-status")
                    yield PlotView(id="collection-plot")
        yield Footer()

    def on_mount(self) -> None:
        table = self.query_one("#plan-steps", DataTable)
        table.add_column("step", key="step")
        table.add_column("status", key="status")
        self.show_plan()
        self.set_interval(0.1, self.refresh_view)

    def read_plan(self) -> CollectionPlan:
        """The form's plan; ValueError names a bad field."""
        base = app_of(self).collection_plan
        return dataclasses.replace(
            base,
            groups=int(read_number(self.query_one("#groups", Input), "groups", minimum=1, integer=True)),
            duration_s=read_number(self.query_one("#duration", Input), "seconds each", minimum=1.0),
            rest_s=read_number(self.query_one("#rest", Input), "rest", minimum=0.0),
        )

    def show_plan(self) -> None:
        try:
            plan = self.read_plan()
        except ValueError as exc:
            self.query_one("#collection-status", Static).update(str(exc))
            return
        self.plan = plan
        table = self.query_one("#plan-steps", DataTable)
        table.clear()
        for step in plan.steps():
            table.add_row(step.label(plan.groups), "planned", key=str(step.index))
        minutes = plan.total_s / 60
        device = app_of(self).device
        pace = f" ({minutes / device.speed:.1f} min at {device.speed:g}x speed)" if device.realtime and device.speed != 1 else ""
        if not device.realtime:
            pace = " (simulated as fast as it computes)"
        dither = (f", +-{plan.excitation.amplitude:g} duty dither" if plan.excitation is not None else ", PID only")
        self.query_one("#collection-status", Static).update(
            f"{plan.n_sessions} PID sessions on {plan.protocol}{dither}, {minutes:.0f} min with rests{pace}. g starts."
        )

    def on_input_changed(self, event: Input.Changed) -> None:
        if self.run is None:
            self.show_plan()

    # ------------------------------------------------------------------ running

    def action_start(self) -> None:
        """g: start the collection, or continue a held one (repeat its interrupted group); confirmed first."""
        app = app_of(self)
        assert app.participant is not None
        run = self.run
        if run is not None and run.held:
            self._continue("repeat")
            return
        if run is not None and not run.finished.is_set():
            self.notify("The collection is running.", severity="warning")
            return
        if not app.layout.calibration_path(app.participant.id).exists():
            self.notify("Calibrate first (3): the collection records the calibration.", severity="warning")
            return
        try:
            plan = self.read_plan()
        except ValueError as exc:
            self.query_one("#collection-status", Static).update(str(exc))
            return
        low, high = app.participant.safe_range_deg
        text = (
            f"{plan.n_sessions} PID sessions of {plan.duration_s:g} s on {plan.protocol} for {app.participant.id}, "
            f"{' then '.join(plan.modes)}, with {plan.rest_s:g} s rests"
            + (f", a seeded +-{plan.excitation.amplitude:g} duty dither on the PID (informative collection)"
               if plan.excitation is not None else "") + ".\n"
            f"The exoskeleton will move the knee (safe range {low:g}-{high:g} deg). Space is the E-stop."
        )
        self.app.push_screen(
            ConfirmScreen("Start the data collection?", text, confirm_label="Start collection"),
            lambda ok: self._start(plan) if ok else None,
        )

    def _start(self, plan: CollectionPlan) -> None:
        app = app_of(self)
        assert app.participant is not None
        if self.run is not None and not self.run.finished.is_set():
            return
        self.show_plan()
        app.collection_plan = plan  # the form shows it again when the screen is entered again
        base = app.device.session_config(app.participant, app.data_dir)
        self.run = CollectionRun(plan, base, app.registry, new_live=lambda: LiveBuffer(capacity=1500))
        app.track(self.run)
        self._finished_shown = False
        self._shown_step = -1
        self.run.start()
        self.query_one("#collection-status", Static).update(
            f"collecting: {plan.n_sessions} groups on {plan.protocol}. space E-stops (the plan then holds), s stops.")
        for field in self.query(FormInput):
            field.disabled = True

    def _continue(self, decision: str) -> None:
        """A held plan goes on only after a re-arm and a confirmation naming what moves next."""
        run = self.run
        assert run is not None
        if not run.progress.rearmed:
            self.notify("The collection is held after the E-stop. Re-arm first (r).", severity="warning")
            return
        step = run.steps[run.progress.step_index]
        label = step.label(run.plan.groups)
        if step.kind == "session":
            what = f"Repeat {label} from its start" if decision == "repeat" else f"Skip {label} and go on to the next group"
        else:
            following = run.steps[step.index + 1] if step.index + 1 < len(run.steps) else None
            what = f"Go on to {following.label(run.plan.groups)}" if following is not None else "Finish the collection"
        self.app.push_screen(
            ConfirmScreen(f"{what}?", "The exoskeleton will move the knee again. Space is the E-stop.",
                          confirm_label="Continue"),
            lambda ok: run.resume(decision) if ok else None,  # type: ignore[arg-type]
        )

    def refresh_view(self) -> None:
        run = self.run
        bar = self.query_one(SafetyBar)
        if run is None:
            bar.show(None, "g starts the collection")
            return
        progress = run.progress
        self.query_one("#overall", ProgressBar).update(progress=round(run.fraction_done() * 1000))
        table = self.query_one("#plan-steps", DataTable)
        index = progress.step_index
        shown = (index, progress.status, len(progress.interrupted), len(progress.rmse_deg))
        if shown != self._shown_step or run.finished.is_set():
            for i, step in enumerate(run.steps):
                table.update_cell(str(i), "status", self._step_status(run, i), update_width=True)
            self._shown_step = shown  # type: ignore[assignment]
        session = progress.session
        step = run.steps[index] if index < len(run.steps) else None
        held = run.held
        if held:
            then = "g repeats the group, k skips it" if step is not None and step.kind == "session" else "g goes on"
            step_text = (f"HELD: {progress.held_reason}. " +
                         (f"Re-armed: {then}." if progress.rearmed else "r re-arms (nothing moves yet)."))
        elif step is not None and step.kind == "rest" and progress.status == "running":
            step_text = f"rest: {run.rest_remaining_s():4.0f} s left (k skips)"
        elif step is not None and session is not None and not run.finished.is_set():
            step_text = f"{step.label(run.plan.groups)}: {session.live.elapsed_s:4.0f} / {step.seconds:.0f} s"
        else:
            step_text = ""
        self.query_one("#step-status", Static).update(step_text)
        if held:
            bar.show(None if progress.rearmed else SafetyState.SAFE,
                     "re-armed: g continues, k skips" if progress.rearmed else "collection held")
        elif session is not None and not run.finished.is_set():
            snap = session.live.snapshot()
            running = not session.done
            note = "resting" if not running else ""
            bar.show(snap.state if (running and snap.ticks) else None, note, snap.events if running else ())
        elif run.finished.is_set():
            bar.show(None, f"collection {progress.status}")
        if session is not None:
            snap = session.live.snapshot()
            self.query_one("#live-status", Static).update(describe_state(snap))
            low, high = run.base.safety.safe_range_deg
            self.query_one("#collection-plot", PlotView).plot(angle_series(snap), plot_range(run.base.safety),
                                                              key=(snap.ticks, id(session)), guides=limit_guides(run.base.safety),
                                                              unit=f"deg: • angle · reference ╌ safe {low:g}-{high:g}")
        if run.finished.is_set() and not self._finished_shown:
            self._finished_shown = True
            app = app_of(self)
            if progress.files:
                app.last_session = progress.files[-1]
            kept = len(progress.files) - len(progress.interrupted)
            interrupted = f", {len(progress.interrupted)} interrupted (not used for training by default)" if progress.interrupted else ""
            message = {
                "completed": f"collection complete: {kept} groups recorded{interrupted}. Next: training (5).",
            }.get(progress.status, f"collection {progress.status}: {for_clinician(progress.message)} "
                                   f"({kept} groups recorded{interrupted})")
            self.query_one("#collection-status", Static).update(message)
            for field in self.query(FormInput):
                field.disabled = False

    @staticmethod
    def _step_status(run: CollectionRun, i: int) -> str:
        progress = run.progress
        if i in progress.interrupted:
            return "interrupted" if not (i == progress.step_index and run.held) else "interrupted: held"
        if i in progress.rmse_deg:
            return f"done, RMSE {progress.rmse_deg[i]:.2f}"
        if i < progress.step_index or progress.status == "completed":
            return "done"
        if i == progress.step_index:
            if run.held:
                return "held"
            if progress.status == "running":
                return "resting" if run.steps[i].kind == "rest" else "running"
            return progress.status
        return "planned"

    # ------------------------------------------------------------------ actions

    def _session(self) -> BackgroundSession | None:
        return self.run.progress.session if self.run is not None else None

    def action_estop(self) -> None:
        """Space: vent at once and hold the whole plan, in a group or in a rest."""
        run = self.run
        if run is not None and not run.finished.is_set():
            run.estop()
            self.notify("E-stop: actuator vented, the collection is held. r re-arms; then g repeats the group or k skips it.",
                        severity="error")
        else:
            self.notify("E-stop: nothing is moving.")

    def action_rearm(self) -> None:
        run = self.run
        if run is not None and run.rearm():
            self.notify("Re-armed. Nothing moves until you continue: g repeats the group, k skips it.")
        else:
            self.notify("Nothing to re-arm: the collection is not held.")

    def action_skip(self) -> None:
        """k: skip the rest; while held (and re-armed), skip the interrupted group."""
        run = self.run
        if run is None or run.finished.is_set():
            return
        if run.held:
            self._continue("skip")
        else:
            run.skip_rest()

    def action_stop(self) -> None:
        if self.run is not None:
            self.run.stop()

    def end_all(self) -> None:
        if self.run is not None:
            self.run.end()

    def action_leave(self) -> None:
        if self.run is not None and not self.run.finished.is_set():
            self.notify("Stop the collection first (s).", severity="warning")
            return
        app_of(self).go_home()
