"""The calibration screen's PID-tuning step, driven through the real TUI: run, review, accept; E-stop."""

from __future__ import annotations

import json
from pathlib import Path

from kneeclinic.device import DeviceSettings
from kneeclinic.tui.app import KneeClinicApp
from kneeclinic.tui.calibration import CalibrationScreen
from kneeclinic.tui.confirm import ConfirmScreen
from kneeclinic.tuning.process import ProcessTuningRun
from tests.clinic_data import calibrate, participant, wait_for


async def open_tuning(pilot, app: KneeClinicApp) -> CalibrationScreen:  # type: ignore[no-untyped-def]
    await pilot.press("enter", "3")
    screen = app.screen
    assert isinstance(screen, CalibrationScreen)
    table = screen.query_one("#steps")
    table.move_cursor(row=table.get_row_index("tune"))
    await pilot.pause()
    assert "relay test" in str(screen.query_one("#instruction").render())
    await pilot.press("enter")
    await pilot.pause()
    assert isinstance(app.screen, ConfirmScreen)  # it moves the knee: asked first
    await pilot.press("enter")
    return screen


async def test_the_tuning_step_proposes_gains_and_stores_them_on_confirmation(data_dir: Path, registry) -> None:  # type: ignore[no-untyped-def]
    participant(data_dir, "T1")
    calibrate(registry, data_dir, "T1")
    app = KneeClinicApp(data_dir=data_dir, registry=registry, device=DeviceSettings(realtime=False),
                        port_lister=lambda: [], cursor_blink=False)
    async with app.run_test(size=(80, 24)) as pilot:
        screen = await open_tuning(pilot, app)
        await wait_for(lambda: isinstance(app.screen, ConfirmScreen) or screen.results["tune"].startswith(("refused", "failed")),
                       timeout_s=120)
        assert screen.results["tune"].startswith("proposes"), screen.results["tune"]
        await pilot.pause(0.2)  # the dialog is on the stack: let it compose
        text = str(app.screen.query_one("#confirm-text").render())
        assert "default" in text and "tuned" in text and "kp" in text
        assert "derivative" in text and "on the knee angle" in text and "tuned: on the error" in text
        await pilot.press("enter")
        await pilot.pause()
        assert screen.results["tune"].startswith("stored")
    stored = json.loads((data_dir / "participants" / "T1" / "pid_gains.json").read_text())
    gains = next(iter(stored["devices"].values()))["gains"]
    assert set(gains) == {"kp", "ki", "kd", "derivative_weight"} and gains["derivative_weight"] == 1.0


async def test_an_estop_during_the_tuning_test_vents_and_refuses_it(data_dir: Path, registry) -> None:  # type: ignore[no-untyped-def]
    participant(data_dir, "T2")
    calibrate(registry, data_dir, "T2")
    app = KneeClinicApp(data_dir=data_dir, registry=registry, device=DeviceSettings(speed=1.0),
                        port_lister=lambda: [], cursor_blink=False)
    async with app.run_test(size=(80, 24)) as pilot:
        screen = await open_tuning(pilot, app)
        await wait_for(lambda: screen.tuning is not None and screen.tuning.live.snapshot().ticks > 60)
        assert isinstance(screen.tuning, ProcessTuningRun)  # at wall-clock pace: in its own control process
        await pilot.press("space")
        await wait_for(lambda: screen.running is None, timeout_s=20)
        await pilot.pause(0.2)
        assert screen.results["tune"].startswith("refused") and "E-stop" in screen.results["tune"]
        assert not isinstance(app.screen, ConfirmScreen)
    assert not (data_dir / "participants" / "T2" / "pid_gains.json").exists()
