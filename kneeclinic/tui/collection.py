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
from kneeclinic.live import LiveBuffer
from kneeclinic.tui.base import FormInput, app_of, read_number
from kneeclinic.tui.therapy import angle_series, describe_state
from kneeclinic.tui.widgets import PlotView, SafetyBar


class CollectionScreen(Screen[None]):
    """Run the participant's PID data collection."""

    AUTO_FOCUS = "#plan-steps"
    """Not a text field: digits and letters stay the screen's keys until the user picks a field."""

    BINDINGS = [
        Binding("space", "estop", "E-STOP", id="estop", priority=True),
        Binding("g", "start", "Start collection", id="start"),
        Binding("r", "rearm", "Re-arm", id="rearm"),
        Binding("k", "skip_rest", "Skip rest", id="skip-rest"),
        Binding("s", "stop", "Stop collection", id="stop"),
        Binding("escape", "leave", "Back", id="back"),
    ]
    DEFAULT_CSS = """
    CollectionScreen #collection { padding: 0 1; }
    CollectionScreen #plan-form { height: 1; margin-bottom: 1; }
    CollectionScreen #plan-form Label { width: auto; padding: 0 1; }
    CollectionScreen #plan-form Input { width: 10; }
    CollectionScreen #middle { height: 1fr; }
    CollectionScreen #plan-steps { width: 30; }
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
        self.query_one("#collection-status", Static).update(
            f"{plan.n_sessions} PID sessions on {plan.protocol}, about {minutes:.0f} min with rests. g starts."
        )

    def on_input_changed(self, event: Input.Changed) -> None:
        if self.run is None:
            self.show_plan()

    # ------------------------------------------------------------------ running

    def action_start(self) -> None:
        app = app_of(self)
        assert app.participant is not None
        if self.run is not None and not self.run.finished.is_set():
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
        self.show_plan()
        base = app.device.session_config(app.participant, app.data_dir)
        self.run = CollectionRun(plan, base, app.registry, new_live=lambda: LiveBuffer(capacity=1500))
        app.track(self.run)
        self._finished_shown = False
        self.run.start()
        for field in self.query(FormInput):
            field.disabled = True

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
        if index != self._shown_step or run.finished.is_set():
            for i, step in enumerate(run.steps):
                if i in progress.rmse_deg:
                    status = f"RMSE {progress.rmse_deg[i]:.1f}"
                elif i < index:
                    status = "done"
                else:
                    status = "now" if i == index and progress.status == "running" else "planned"
                table.update_cell(str(i), "status", status)
            self._shown_step = index
        session = progress.session
        step = run.steps[index] if index < len(run.steps) else None
        if step is not None and step.kind == "rest" and progress.status == "running":
            step_text = f"rest: {run.rest_remaining_s():4.0f} s left (k skips)"
        elif step is not None and session is not None:
            step_text = f"{step.label(run.plan.groups)}: {session.live.snapshot().ticks * 0.02:4.0f} / {step.seconds:.0f} s"
        else:
            step_text = ""
        self.query_one("#step-status", Static).update(step_text)
        if session is not None:
            snap = session.live.snapshot()
            running = not session.done
            bar.show(snap.state if (running and snap.ticks) else None, "resting" if not running else "", snap.events if running else ())
            for said in session.drain_messages():
                self.notify(f"{said} (press r again when it is clear)", severity="warning")
            self.query_one("#live-status", Static).update(describe_state(snap))
            low, high = run.base.safety.safe_range_deg
            self.query_one("#collection-plot", PlotView).plot(angle_series(snap), (low, high), key=(snap.ticks, id(session)),
                                                              unit="deg: • angle  · reference")
        if run.finished.is_set() and not self._finished_shown:
            self._finished_shown = True
            app = app_of(self)
            if progress.files:
                app.last_session = progress.files[-1]
            message = {
                "completed": f"collection complete: {len(progress.files)} session files. Next: training (5).",
            }.get(progress.status, f"collection {progress.status}: {progress.message} ({len(progress.files)} files kept)")
            self.query_one("#collection-status", Static).update(message)
            for field in self.query(FormInput):
                field.disabled = False

    # ------------------------------------------------------------------ actions

    def _session(self) -> BackgroundSession | None:
        return self.run.progress.session if self.run is not None else None

    def action_estop(self) -> None:
        session = self._session()
        if session is not None and not session.done:
            session.estop()
            self.notify("E-stop: actuator vented. r re-arms, s stops the collection.", severity="error")
        else:
            self.notify("E-stop: nothing is moving.")

    def action_rearm(self) -> None:
        session = self._session()
        if session is not None and session.request_rearm():
            self.notify("re-arm requested")

    def action_skip_rest(self) -> None:
        if self.run is not None:
            self.run.skip_rest()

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
