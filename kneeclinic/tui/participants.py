"""The first screen: where to begin, the participants, and the open participant's progress.

Lists the participant records of the data folder (:func:`kneeclinic.participants.list_participants`),
creates one in a form (pseudonymous ID, leg side, safe range of motion, notes), and opens
one: the app's later screens then work on that participant. The right-hand panel shows
what has been done (:func:`kneeclinic.history.overview`) and the next step.
"""

from __future__ import annotations

from textual.app import ComposeResult
from textual.binding import Binding
from textual.containers import Horizontal, Vertical
from textual.screen import ModalScreen, Screen
from textual.widgets import Button, DataTable, Footer, Header, Input, Label, Select, Static

from kneeclinic.history import overview
from kneeclinic.participants import (
    DEFAULT_SAFE_RANGE_DEG,
    LEG_SIDES,
    Participant,
    ParticipantError,
    create_participant,
    list_participants,
    load_participant,
)
from kneeclinic.tui.base import FormInput, app_of

WELCOME = (
    "[b]kneeclinic[/b] guides one participant through calibration, PID data collection, personalized "
    "Koopman model training and KMPC therapy on the soft knee exoskeleton.\n"
    "[b]Where to begin:[/b] press [b]n[/b] to register a participant and [b]enter[/b] to open one, then follow "
    "the steps: [b]2[/b] device, [b]3[/b] calibration, [b]4[/b] collection, [b]5[/b] training, [b]6[/b] therapy, "
    "[b]7[/b] results. [b]d[/b] runs a 30 s demo session on simulated participant P1.\n"
    "[b]space[/b] is the E-stop on every screen that moves the knee. [b]F1[/b] help, [b]ctrl+p[/b] commands, "
    "[b]ctrl+q[/b] quits."
)


class ParticipantsScreen(Screen[None]):
    """Participants: list, create, open; the open participant's progress and next step."""

    BINDINGS = [
        Binding("n", "new", "New participant", id="new"),
        Binding("enter", "open", "Open", id="open", show=True),
        Binding("d", "demo", "Demo session", id="demo"),
        Binding("2", "app.goto('device')", "Device", id="device"),
        Binding("3", "app.goto('calibration')", "Calibrate", id="calibrate"),
        Binding("6", "app.goto('therapy')", "Therapy", id="therapy"),
    ]
    DEFAULT_CSS = """
    ParticipantsScreen #welcome { height: auto; padding: 0 1; }
    ParticipantsScreen #lists { height: 1fr; }
    ParticipantsScreen #participants { width: 1fr; min-width: 36; }
    ParticipantsScreen #detail { width: 1fr; padding: 0 1; border-left: solid $panel; }
    """

    def compose(self) -> ComposeResult:
        yield Header(show_clock=False)
        yield Static(WELCOME, id="welcome")
        with Horizontal(id="lists"):
            yield DataTable(id="participants", cursor_type="row", zebra_stripes=True)
            yield Static("", id="detail")
        yield Footer()

    def on_mount(self) -> None:
        table = self.query_one("#participants", DataTable)
        table.add_columns("ID", "leg", "safe range", "sessions", "models")
        self.refresh_participants()

    def refresh_participants(self) -> None:
        """Re-read the data folder (after creating one, or coming back from a workflow screen)."""
        app = app_of(self)
        records, problems = list_participants(app.layout)
        table = self.query_one("#participants", DataTable)
        table.clear()
        for record in records:
            info = overview(app.layout, record.id)
            lo, hi = record.safe_range_deg
            table.add_row(record.id, record.leg_side, f"{lo:.0f}-{hi:.0f}", str(len(info.sessions)), str(len(info.models)),
                          key=record.id)
        for problem in problems:
            self.notify(problem, severity="warning")
        if app.participant is not None and app.participant.id in {r.id for r in records}:
            table.move_cursor(row=table.get_row_index(app.participant.id))
        self.show_detail()

    def show_detail(self) -> None:
        app = app_of(self)
        record = app.participant
        detail = self.query_one("#detail", Static)
        if record is None:
            if self.query_one("#participants", DataTable).row_count == 0:
                detail.update("No participants yet.\n\nPress [b]n[/b] to register the first one.")
            else:
                detail.update("No participant open.\n\nChoose one and press [b]enter[/b], or [b]n[/b] for a new one.")
            return
        info = overview(app.layout, record.id)
        lo, hi = record.safe_range_deg
        lines = [
            f"[b]{record.id}[/b]  {record.leg_side} leg",
            f"safe range  {lo:.0f}-{hi:.0f} deg",
            f"calibrated  {info.calibrated_at or 'not yet'}",
            f"collection  {info.n_collection} session(s)",
            f"therapy     {info.n_therapy} session(s)",
            f"models      {len(info.models)}",
            f"notes       {record.notes or '-'}",
            "",
            f"next step: [b]{info.next_step()}[/b]",
            f"device: {app.device.describe()}",
        ]
        detail.update("\n".join(lines))

    def action_new(self) -> None:
        def created(record: Participant | None) -> None:
            if record is not None:
                app_of(self).open_participant(record)
                self.refresh_participants()

        self.app.push_screen(NewParticipantScreen(), created)

    def action_open(self) -> None:
        table = self.query_one("#participants", DataTable)
        if table.row_count == 0:
            self.notify("No participants yet: press n to register one.", severity="warning")
            return
        pid = str(table.coordinate_to_cell_key(table.cursor_coordinate).row_key.value)
        app = app_of(self)
        try:
            record = load_participant(app.layout, pid)
        except ParticipantError as exc:
            self.notify(str(exc), severity="error")
            return
        app.open_participant(record)
        self.show_detail()

    def on_data_table_row_selected(self, event: DataTable.RowSelected) -> None:
        self.action_open()

    def action_demo(self) -> None:
        from kneeclinic.tui.therapy import LiveSessionScreen

        app = app_of(self)
        if app.busy():
            self.notify("Something is running already.", severity="warning")
            return
        self.app.push_screen(LiveSessionScreen(app.demo_config(), title="Demo session: PID on simulated P1"))


class NewParticipantScreen(ModalScreen[Participant | None]):
    """The registration form: pseudonymous ID, leg side, safe range of motion, notes."""

    BINDINGS = [Binding("escape", "cancel", "Cancel", id="cancel")]
    DEFAULT_CSS = """
    NewParticipantScreen { align: center middle; }
    NewParticipantScreen #form { width: 72; height: auto; border: thick $accent; padding: 0 1; background: $surface; }
    """

    def compose(self) -> ComposeResult:
        lo, hi = DEFAULT_SAFE_RANGE_DEG
        with Vertical(id="form"):
            yield Label("New participant (pseudonymous: no names)", classes="title")
            with Horizontal(classes="form-row"):
                yield Label("ID")
                yield FormInput(placeholder="A-Z a-z 0-9 _ -, up to 32", id="pid")
            with Horizontal(classes="form-row"):
                yield Label("treated leg")
                yield Select([(side, side) for side in LEG_SIDES], value="right", allow_blank=False, compact=True, id="leg")
            with Horizontal(classes="form-row"):
                yield Label("safe range (deg)")
                yield FormInput(f"{lo:.0f}", id="safe-low", type="number")
                yield FormInput(f"{hi:.0f}", id="safe-high", type="number")
            with Horizontal(classes="form-row"):
                yield Label("notes")
                yield FormInput(placeholder="optional", id="notes")
            yield Static("The calibration's range-of-motion check will refine the safe range.", classes="muted")
            yield Static("", id="form-error", classes="message")
            with Horizontal(classes="buttons"):
                yield Button("Create", compact=True, id="create", variant="primary")
                yield Button("Cancel", compact=True, id="cancel")

    def on_button_pressed(self, event: Button.Pressed) -> None:
        if event.button.id == "create":
            self.create()
        else:
            self.dismiss(None)

    def on_input_submitted(self, event: Input.Submitted) -> None:
        self.create()

    def create(self) -> None:
        app = app_of(self)
        error = self.query_one("#form-error", Static)
        try:
            low = float(self.query_one("#safe-low", Input).value)
            high = float(self.query_one("#safe-high", Input).value)
        except ValueError:
            error.update("The safe range needs two numbers (degrees).")
            return
        try:
            record = create_participant(
                app.layout,
                self.query_one("#pid", Input).value.strip(),
                leg_side=str(self.query_one("#leg", Select).value),
                safe_range_deg=(low, high),
                notes=self.query_one("#notes", Input).value.strip(),
            )
        except (ParticipantError, OSError) as exc:
            error.update(str(exc))
            return
        self.dismiss(record)

    def action_cancel(self) -> None:
        self.dismiss(None)
