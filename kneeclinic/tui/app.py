"""The clinician's terminal application (a first version: start screen and a live session).

A thin layer over the headless core: the session is prepared and run by
:mod:`kneeclinic.session` in a worker thread, the control loop owns its own thread
and clock, and this screen only reads the :class:`~kneeclinic.live.LiveBuffer` it
publishes, redrawing at 10 Hz from a timer.
"""

from __future__ import annotations

import threading
from pathlib import Path
from typing import Any

from textual import work
from textual.app import App, ComposeResult
from textual.binding import Binding
from textual.containers import Horizontal, Vertical
from textual.screen import Screen
from textual.widgets import DataTable, Footer, Header, Sparkline, Static

from kneeclinic.live import LiveBuffer
from kneeclinic.plugins import PluginRegistry, load_plugins
from kneeclinic.protocols import list_protocols
from kneeclinic.runner import SessionRunner
from kneeclinic.safety import SafetyState
from kneeclinic.session import SessionConfig, prepare_session, run_prepared

WELCOME = """\
[b]kneeclinic[/b] guides one participant through calibration, PID data collection,
personalized Koopman model training and KMPC therapy on the soft knee exoskeleton.

[b]Where to begin:[/b] press [b]d[/b] to run a demo session: the PID controller moves
the simulated participant P1 through the paper's 0.20 Hz 90-120 degree sine, passive,
for 30 s. [b]space[/b] is the E-stop on every screen that moves the knee.

Headless, the same session is: [i]kneeclinic run --participant P1 --duration 30[/i]
"""


class StartScreen(Screen[None]):
    """What a new user sees first: where to begin, and what is installed."""

    BINDINGS = [Binding("d", "demo", "Demo session", id="demo")]

    def compose(self) -> ComposeResult:
        yield Header(show_clock=False)
        with Vertical(id="start"):
            yield Static(WELCOME, id="welcome")
            with Horizontal(id="tables"):
                yield DataTable(id="plugins", cursor_type="none", zebra_stripes=True)
                yield DataTable(id="protocols", cursor_type="none", zebra_stripes=True)
        yield Footer()

    def on_mount(self) -> None:
        app = self.app
        assert isinstance(app, KneeClinicApp)
        plugins = self.query_one("#plugins", DataTable)
        plugins.add_columns("kind", "plugin", "version")
        for reg in app.registry.all():
            plugins.add_row(reg.kind, reg.name, reg.version)
        protocols = self.query_one("#protocols", DataTable)
        protocols.add_columns("protocol", "kind")
        for info in list_protocols([app.data_dir / "protocols"]):
            protocols.add_row(info.name, info.kind)

    def action_demo(self) -> None:
        app = self.app
        assert isinstance(app, KneeClinicApp)
        app.push_screen(SessionScreen(app.demo_config()))


class SessionScreen(Screen[None]):
    """One running session: live angle and reference, duty, RMSE, safety state; E-stop always."""

    BINDINGS = [
        Binding("space", "estop", "E-STOP", id="estop", priority=True),
        Binding("r", "rearm", "Re-arm", id="rearm"),
        Binding("s", "stop", "Stop session", id="stop"),
        Binding("escape", "leave", "Back", id="back"),
    ]

    def __init__(self, config: SessionConfig) -> None:
        super().__init__()
        self.config = config
        self.live = LiveBuffer(capacity=500)
        self.runner: SessionRunner | None = None
        self.message = "calibrating…"
        self.cancelled = threading.Event()
        self.file_closed = threading.Event()
        """Set once the session file is closed (or the session never started)."""

    def compose(self) -> ComposeResult:
        yield Header(show_clock=False)
        with Vertical(id="session"):
            yield Static("", id="status")
            yield Static("knee angle (deg)", classes="label")
            yield Sparkline([], id="angle")
            yield Static("reference (deg)", classes="label")
            yield Sparkline([], id="reference")
            yield Static("duty", classes="label")
            yield Sparkline([], id="duty")
            yield Static("", id="events")
        yield Footer()

    def on_mount(self) -> None:
        self.run_session()
        self.set_interval(0.1, self.refresh_view)

    @work(thread=True, exclusive=True, group="session")
    def run_session(self) -> None:
        app = self.app
        assert isinstance(app, KneeClinicApp)
        try:
            prepared = prepare_session(self.config, app.registry)
            if self.cancelled.is_set():
                self.message = "cancelled before the session started"
                prepared.plant.close()
                return
            self.message = f"recording to {prepared.path}"
            result = run_prepared(prepared, live=self.live, on_runner=self._attach_runner)
            self.message = (
                f"{result.status}: RMSE {result.rmse_deg:.2f} deg over {result.duration_s:.0f} s; "
                f"saved {prepared.path}"
            )
        except Exception as exc:  # a plugin or setup error is shown, never a crash
            self.message = f"[red]session could not run: {exc}[/red]"
        finally:
            self.file_closed.set()

    def end_session(self, timeout_s: float = 5.0) -> None:
        """Stop the loop and wait until the session file is closed, so nothing is left half-written."""
        self.cancelled.set()
        if self.runner is not None:
            self.runner.stop()
        if self.is_mounted:
            self.file_closed.wait(timeout_s)

    def _attach_runner(self, runner: SessionRunner) -> None:
        self.runner = runner
        if self.cancelled.is_set():
            runner.stop()

    def refresh_view(self) -> None:
        self._show_runner_messages()
        snap = self.live.snapshot()
        state = "[b red]SAFE STATE[/b red]" if snap.state is SafetyState.SAFE else "[b green]armed[/b green]"
        angle = f"{snap.angle_deg[-1]:6.1f}" if snap.ticks else "   -  "
        rmse = f"{snap.running_rmse_deg:5.2f}" if snap.ticks else "  -  "
        self.query_one("#status", Static).update(
            f"{state}   t = {snap.ticks * 0.02:5.1f} s   angle {angle} deg   RMSE {rmse} deg\n{self.message}"
        )
        with self.app.batch_update():
            self.query_one("#angle", Sparkline).data = list(snap.angle_deg[-200:])
            self.query_one("#reference", Sparkline).data = list(snap.reference_deg[-200:])
            self.query_one("#duty", Sparkline).data = list(snap.duty[-200:])
            lines = [f"t={e.time_s:6.2f} s  {e.kind}: {e.message}" for e in snap.events[-4:]]
            self.query_one("#events", Static).update("\n".join(lines) or "no safety events")

    def action_estop(self) -> None:
        if self.runner is not None:
            self.runner.estop()
        self.message = "[b red]E-stop pressed: actuator vented. Press r to re-arm.[/b red]"

    def action_rearm(self) -> None:
        if self.runner is not None:
            self.runner.request_rearm()
            self.message = "re-arm requested"

    def _show_runner_messages(self) -> None:
        """Show what the loop said since the last redraw (a refused re-arm, say)."""
        runner = self.runner
        latest = None
        while runner is not None and runner.messages:
            latest = runner.messages.popleft()
        if latest is not None:
            self.message = f"[b yellow]{latest} (press r again when it is clear)[/b yellow]"

    def action_stop(self) -> None:
        if self.runner is not None:
            self.runner.stop()

    def action_leave(self) -> None:
        self.end_session()
        self.app.pop_screen()


class KneeClinicApp(App[int]):
    """The kneeclinic TUI."""

    TITLE = "kneeclinic"
    SUB_TITLE = "soft knee exoskeleton rehabilitation"
    CSS = """
    #welcome { padding: 1 2; }
    #tables { height: 1fr; }
    #tables DataTable { width: 1fr; margin: 0 1; }
    #session { padding: 0 1; }
    #status { height: 2; }
    .label { color: $text-muted; }
    Sparkline { height: 3; }
    #events { height: 5; margin-top: 1; }
    """
    BINDINGS = [Binding("ctrl+q", "quit", "Quit", id="quit", priority=True)]

    def __init__(
        self,
        *,
        data_dir: Path = Path("sessions"),
        plugins_dirs: list[Path] | None = None,
        registry: PluginRegistry | None = None,
        demo_speed: float = 1.0,
        demo_duration_s: float = 30.0,
    ) -> None:
        super().__init__()
        self.data_dir = data_dir
        self.registry = registry or load_plugins(list(plugins_dirs or []) + [data_dir / "plugins"])
        self.demo_speed = demo_speed
        self.demo_duration_s = demo_duration_s

    def demo_config(self) -> SessionConfig:
        return SessionConfig(
            participant="P1",
            mode="passive",
            duration_s=self.demo_duration_s,
            realtime=True,
            speed=self.demo_speed,
            data_dir=self.data_dir,
            stop_after_fault_s=None,  # stay in the safe state until the clinician re-arms or stops
        )

    def on_mount(self) -> None:
        self.push_screen(StartScreen())
        for error in self.registry.errors:
            self.notify(f"plugin {error.source} failed to load: {error.message}", severity="error", timeout=10)

    async def action_quit(self) -> None:
        for screen in self.screen_stack:
            if isinstance(screen, SessionScreen):
                screen.end_session()
        self.exit(0)


def run_app(*, data_dir: Path, plugins_dirs: list[Path], **kwargs: Any) -> int:
    result = KneeClinicApp(data_dir=data_dir, plugins_dirs=plugins_dirs, **kwargs).run()
    return int(result or 0)
