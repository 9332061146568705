"""The TUI's first screen, demo session, E-stop and quit, driven by Textual's pilot as a user would.

The whole workflow is in ``test_tui_pilot.py``, the screens' snapshots in ``test_tui_snapshots.py``.
"""

from __future__ import annotations

import asyncio
from pathlib import Path

import pytest

from kneeclinic.safety import SafetyState
from kneeclinic.store import SessionFile
from kneeclinic.tui.app import KneeClinicApp
from kneeclinic.tui.participants import ParticipantsScreen
from kneeclinic.tui.therapy import LiveSessionScreen


async def wait_for(predicate, timeout_s: float = 30.0) -> None:
    loop = asyncio.get_running_loop()
    end = loop.time() + timeout_s
    while not predicate():
        if loop.time() > end:
            raise AssertionError("timed out waiting")
        await asyncio.sleep(0.05)


async def test_start_screen_explains_where_to_begin(data_dir: Path, registry) -> None:
    app = KneeClinicApp(data_dir=data_dir, registry=registry)
    async with app.run_test(size=(100, 30)) as pilot:
        await pilot.pause()
        assert isinstance(app.screen, ParticipantsScreen)
        text = str(app.screen.query_one("#welcome").render())
        assert "Where to begin" in text and "E-stop" in text


async def test_demo_session_estop_rearm_and_stop(data_dir: Path, registry) -> None:
    app = KneeClinicApp(data_dir=data_dir, registry=registry, demo_speed=5.0, demo_duration_s=60.0)
    async with app.run_test(size=(100, 30)) as pilot:
        await pilot.press("d")
        screen = app.screen
        assert isinstance(screen, LiveSessionScreen)
        await wait_for(lambda: screen.live.snapshot().ticks > 60)
        await pilot.press("space")
        await wait_for(lambda: screen.live.snapshot().state is SafetyState.SAFE)
        safe_at = screen.live.snapshot().ticks
        await wait_for(lambda: screen.live.snapshot().ticks > safe_at + 100)
        assert screen.live.snapshot().state is SafetyState.SAFE  # no automatic resume
        await pilot.pause()
        assert "SAFE STATE" in str(screen.query_one("#safety-bar").render())  # the bar on top says so
        # Re-arming is refused while a fault persists (the vented leg may still swing below the
        # safe range); the screen says why, and the clinician presses again, as here.
        for _ in range(40):
            await pilot.press("r")
            await asyncio.sleep(0.25)
            if screen.live.snapshot().state is SafetyState.ARMED:
                break
            assert "re-arm" in screen.message
        assert screen.live.snapshot().state is SafetyState.ARMED
        await pilot.press("s")
        await wait_for(lambda: screen.session.closed.is_set())
        assert [e.kind for e in screen.live.snapshot().events] == ["estop", "rearmed"]
    (path,) = (data_dir / "participants" / "P1" / "sessions").glob("*.h5")
    with SessionFile.open(path) as session:
        assert session.completed and session.summary["status"] == "stopped"
        assert [e.kind for e in session.events] == ["estop", "rearmed"]
        state = session.control["safety_state"]
        duty = session.control["duty_applied"]
        assert state.max() == 1 and state[-1] == 0
        assert (duty[state == 1] == 0.0).all()


async def test_quit_during_a_session_closes_the_file(data_dir: Path, registry) -> None:
    app = KneeClinicApp(data_dir=data_dir, registry=registry, demo_speed=1.0, demo_duration_s=60.0)
    async with app.run_test(size=(100, 30)) as pilot:
        await pilot.press("d")
        screen = app.screen
        await wait_for(lambda: screen.live.snapshot().ticks > 10)
        await pilot.press("ctrl+q")
    (path,) = (data_dir / "participants" / "P1" / "sessions").glob("*.h5")
    with SessionFile.open(path) as session:
        assert session.completed and session.summary["status"] == "stopped"


async def test_a_plugin_error_is_a_message_not_a_crash(data_dir: Path, registry) -> None:
    """KMPC without a model cannot be built: the live screen says why, the app keeps running."""
    from dataclasses import replace

    app = KneeClinicApp(data_dir=data_dir, registry=registry)
    async with app.run_test(size=(100, 30)) as pilot:
        config = replace(app.demo_config(), controller="kmpc", realtime=False)
        screen = LiveSessionScreen(config)
        await app.push_screen(screen)
        await wait_for(lambda: screen.session is not None and screen.session.closed.is_set())
        await pilot.pause(0.2)
        assert screen.session.error is not None and "needs a Koopman model" in screen.session.error
        assert "could not run" in screen.message and "needs a Koopman model" in screen.message
        assert app.is_running
    assert not list(data_dir.rglob("*.h5"))  # nothing was written
