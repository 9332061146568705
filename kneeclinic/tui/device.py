"""The device screen: choose the plant, connect a vented live view of angle and EMG.

The choice (:class:`~kneeclinic.device.DeviceSettings`) is kept by the app and used by
every later session, collection group and calibration step. Connecting starts a
:class:`~kneeclinic.device.SensorMonitor`: the plant receives only the safe command, so
nothing moves; it is disconnected before anything else uses the device.
"""

from __future__ import annotations

import math

from textual.app import ComposeResult
from textual.binding import Binding
from textual.containers import Horizontal, Vertical
from textual.screen import Screen
from textual.widgets import Button, Footer, Header, Input, Label, Select, Static

from kneeclinic.calibration import CalibrationError, load_calibration
from kneeclinic.device import DeviceSettings, SensorMonitor
from kneeclinic.errors import for_clinician
from kneeclinic.live import LiveBuffer
from kneeclinic.tui.base import FormInput, app_of, read_number
from kneeclinic.tui.widgets import PlotView, Series, level_bar

MANUAL_PORT = "__manual__"


class DeviceScreen(Screen[None]):
    """Plant plugin, its settings, connect/disconnect, live sensors, a status line."""

    AUTO_FOCUS = "#plant"
    """Not a text field: digits and letters stay the screen's keys until the user picks a field."""

    BINDINGS = [
        Binding("a", "apply", "Apply", id="apply", tooltip="Apply the settings"),
        Binding("c", "connect", "Connect", id="connect", tooltip="Connect or disconnect (a vented live view)"),
        Binding("escape", "leave", "Back", id="back"),
    ]
    DEFAULT_CSS = """
    DeviceScreen #device { padding: 0 1; height: auto; }
    DeviceScreen #speed { width: 8; }
    DeviceScreen #device-status { height: auto; max-height: 3; background: $panel; padding: 0 1; }
    DeviceScreen #sensors { height: 2; padding: 0 1; }
    DeviceScreen #angle-plot { height: 1fr; min-height: 4; padding: 0 1; }
    """

    def __init__(self) -> None:
        super().__init__()
        self.monitor: SensorMonitor | None = None

    def compose(self) -> ComposeResult:
        app = app_of(self)
        dev = app.device
        plants = app.registry.names("plant")
        ports = app.port_lister()
        port_options = [(f"{path}  {desc}", path) for path, desc in ports] + [("typed path", MANUAL_PORT)]
        yield Header(show_clock=False)
        with Vertical(id="device"):
            with Horizontal(classes="form-row"):
                yield Label("plant")
                yield Select([(p, p) for p in plants], value=dev.plant if dev.plant in plants else plants[0],
                             allow_blank=False, compact=True, id="plant")
            with Horizontal(classes="form-row"):
                yield Label("simulated leg")
                yield FormInput(dev.simulated, placeholder="P1..P5, D0, stroke-mild, oa, post-tka, frail, random:SEED, file.toml", id="simulated")
                yield Label("speed x", classes="short")
                yield FormInput(f"{dev.speed:g}", placeholder="1", id="speed", type="number")
            with Horizontal(classes="form-row"):
                yield Label("serial port")
                yield Select(port_options, value=dev.port if dev.port in {p for p, _ in ports} else MANUAL_PORT,
                             allow_blank=False, compact=True, id="port")
                yield FormInput(dev.port, placeholder="/dev/ttyACM0, emulator pty", id="port-path")
                yield FormInput(str(dev.baud), placeholder="baud", id="baud", type="integer")
            yield Static("", id="device-message", classes="message")
            with Horizontal(classes="buttons"):
                yield Button("Apply (a)", compact=True, id="apply-button")
                yield Button("Connect (c)", compact=True, id="connect-button", variant="primary")
        yield Static("", id="device-status")
        yield Static("", id="sensors")
        yield PlotView(id="angle-plot")
        yield Footer()

    def on_mount(self) -> None:
        self.set_interval(0.1, self.refresh_view)
        self.refresh_view()

    def settings(self) -> DeviceSettings:
        """The form's device; ValueError names a bad field."""
        app = app_of(self)
        plant = str(self.query_one("#plant", Select).value)
        port = str(self.query_one("#port", Select).value)
        if port == MANUAL_PORT:
            port = self.query_one("#port-path", Input).value.strip()
        settings = DeviceSettings(
            plant=plant,
            simulated=self.query_one("#simulated", Input).value.strip(),
            port=port,
            baud=int(read_number(self.query_one("#baud", Input), "baud", minimum=1, integer=True)),
            speed=read_number(self.query_one("#speed", Input), "speed", minimum=0.01),
            realtime=app.device.realtime,
        )
        settings.check_with(app.registry)
        return settings

    def action_apply(self) -> bool:
        app = app_of(self)
        try:
            app.device = self.settings()
        except ValueError as exc:
            self.query_one("#device-message", Static).update(str(exc))
            return False
        self.query_one("#device-message", Static).update(f"using {app.device.describe()}")
        return True

    def on_button_pressed(self, event: Button.Pressed) -> None:
        if event.button.id == "apply-button":
            self.action_apply()
        elif event.button.id == "connect-button":
            self.action_connect()

    def action_connect(self) -> None:
        if self.monitor is not None and self.monitor.running:
            self.end_all()
            self.query_one("#device-message", Static).update("disconnected (actuator vented)")
            return
        if not self.action_apply():
            return
        app = app_of(self)
        pid = app.participant.id if app.participant is not None else "monitor"
        calibration = None
        if app.participant is not None and app.layout.calibration_path(pid).exists():
            try:
                calibration = load_calibration(app.layout.calibration_path(pid))
            except CalibrationError as exc:
                self.notify(str(exc), severity="warning")
        self.monitor = SensorMonitor(app.registry, app.device, pid, calibration=calibration, live=LiveBuffer(capacity=500))
        self.monitor.start()

    def refresh_view(self) -> None:
        app = app_of(self)
        monitor = self.monitor
        status = self.query_one("#device-status", Static)
        if monitor is None:
            status.update(f"{app.device.describe()} — not connected (c connects; nothing moves: the actuator stays vented)")
            return
        if monitor.error is not None:
            status.update(f"[red]connection failed: {for_clinician(monitor.error)}[/red]")
            return
        snap = monitor.live.snapshot()
        if not monitor.running:
            status.update(f"{app.device.describe()} — disconnected")
            return
        if not snap.ticks:
            status.update(f"{app.device.describe()} — connecting…")
            return
        status.update(f"[green]connected[/green] {app.device.describe()} — vented, {snap.elapsed_s:.0f} s of data")
        angle = float(snap.angle_deg[-1])
        ext, flex = (float(v) for v in snap.emg[-1])
        full = 1.0 if monitor.emg_unit == "of MVC" else 50.0
        self.query_one("#sensors", Static).update(
            f"angle {angle:6.1f} deg" + ("" if monitor.calibration is not None else " (uncalibrated)") + "\n"
            f"EMG extensor {level_bar(ext, 12, full=full)} {ext:6.2f}  flexor {level_bar(flex, 12, full=full)} "
            f"{flex:6.2f} {monitor.emg_unit}"
        )
        finite = snap.angle_deg[-250:]
        finite = finite[[math.isfinite(v) for v in finite]]
        centre = float(finite.mean()) if finite.size else 90.0
        self.query_one("#angle-plot", PlotView).plot(
            [Series(snap.angle_deg[-250:], "•", "bold cyan")], (centre - 10, centre + 10), key=snap.ticks,
            unit="deg, last 5 s",
        )

    def end_all(self) -> None:
        """Disconnect (the monitor vents and closes the plant)."""
        if self.monitor is not None:
            self.monitor.stop()

    def action_leave(self) -> None:
        """Back to the participants screen, keeping the form's settings (refused while they are invalid)."""
        if not self.action_apply():
            return
        self.end_all()
        app_of(self).go_home()

    def on_unmount(self) -> None:
        self.end_all()
