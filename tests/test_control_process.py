"""The paced loop in its own process: the same session, the same controls, and nothing lost when a side dies.

Real processes throughout: the fork server, the control process, the session file it
writes. What crosses between them (the shared ring, the pipe) is checked from both ends.
"""

from __future__ import annotations

import dataclasses
import math
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from kneeclinic.background import BackgroundSession
from kneeclinic.control_process import (
    CONTROL_LOOP_ENV,
    LOST_PROCESS_MESSAGE,
    ProcessSession,
    control_context,
    control_loop_choice,
    session_job,
)
from kneeclinic.live import LiveBuffer
from kneeclinic.plugins import PluginRegistry
from kneeclinic.rejoin import RejoinReference
from kneeclinic.safety import SafetyState
from kneeclinic.session import SessionConfig
from kneeclinic.store import SessionFile
from kneeclinic.tui.app import KneeClinicApp
from kneeclinic.tui.therapy import LiveSessionScreen
from tests.clinic_data import wait_for


def paced(data_dir: Path, *, seconds: float = 30.0, speed: float = 5.0) -> SessionConfig:
    return SessionConfig(participant="P1", data_dir=data_dir, duration_s=seconds, realtime=True, speed=speed,
                         stop_after_fault_s=None)


def wait(predicate, timeout_s: float = 30.0) -> None:  # type: ignore[no-untyped-def]
    end = time.monotonic() + timeout_s
    while not predicate():
        assert time.monotonic() < end, "timed out waiting"
        time.sleep(0.01)


# ------------------------------------------------------------------ the shared ring


def test_a_shared_ring_shows_what_the_other_side_wrote() -> None:
    ui = LiveBuffer(capacity=4)
    raw = ui.share(control_context())
    loop = LiveBuffer.over(raw, 4)  # the control process's writer over the same memory
    for k in range(6):
        state = SafetyState.SAFE if k == 5 else SafetyState.ARMED
        loop.push(k * 0.02, 100.0 + k, 100.0, 0.1 * k, np.array([k, -k], dtype=float), state)
    snap = ui.snapshot()
    assert snap.ticks == 6 and snap.status == "running" and snap.state is SafetyState.SAFE
    np.testing.assert_array_equal(snap.angle_deg, [102.0, 103.0, 104.0, 105.0])  # the last four, oldest first
    np.testing.assert_array_equal(snap.emg[:, 1], [-2.0, -3.0, -4.0, -5.0])
    # armed ticks 0..4, errors 0..4 deg: squares and their sum are exact, 30 / 5 = 6 exactly; only the
    # square root's last bit may differ between numpy's pow and math.sqrt
    assert snap.running_rmse_deg == pytest.approx(math.sqrt(6.0), rel=1e-15)
    ui.unshare()  # the ring copied back: still readable once the other side is gone
    assert ui.snapshot().ticks == 6


def test_a_ring_of_the_wrong_size_is_refused() -> None:
    raw = LiveBuffer(capacity=4).share(control_context())
    with pytest.raises(ValueError, match="not a ring of 5 ticks"):
        LiveBuffer.over(raw, 5)


# ------------------------------------------------------------------ choosing where the loop runs


def test_paced_sessions_get_their_own_process_and_the_fast_simulation_a_thread(data_dir: Path, registry,
                                                                               monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv(CONTROL_LOOP_ENV, raising=False)
    assert type(session_job(paced(data_dir), registry)) is ProcessSession
    serial = SessionConfig(participant="P1", plant="serial", plant_options={"port": "loop://"}, data_dir=data_dir)
    assert type(session_job(serial, registry)) is ProcessSession  # a device paces it
    fast = SessionConfig(participant="P1", data_dir=data_dir)
    assert type(session_job(fast, registry)) is BackgroundSession
    unrebuildable = PluginRegistry(registrations=registry.registrations)  # plugins handed in as objects
    assert type(session_job(paced(data_dir), unrebuildable)) is BackgroundSession
    monkeypatch.setenv(CONTROL_LOOP_ENV, "thread")
    assert type(session_job(paced(data_dir), registry)) is BackgroundSession
    monkeypatch.setenv(CONTROL_LOOP_ENV, "fork")
    with pytest.raises(ValueError, match="KNEECLINIC_CONTROL_LOOP='fork': choose one of auto, process, thread"):
        control_loop_choice()


# ------------------------------------------------------------------ one session, end to end


def test_estop_rearm_and_stop_reach_the_loop_in_its_process(data_dir: Path, registry) -> None:
    job = ProcessSession(paced(data_dir), registry, live=LiveBuffer(capacity=600))
    job.start()
    wait(lambda: job.live.snapshot().ticks > 25)
    assert job.phase == "running" and job.prepared is not None and job.runner is None  # the runner is over there
    assert job.prepared.path.parent == data_dir / "participants" / "P1" / "sessions"
    job.estop()
    wait(lambda: job.live.snapshot().state is SafetyState.SAFE)
    wait(lambda: [e.kind for e in job.live.snapshot().events][:1] == ["estop"])
    refusals: list[str] = []
    for _ in range(100):  # refused while the vented leg swings outside the safe range; the loop says why
        assert job.request_rearm()
        wait(lambda: job.live.snapshot().state is SafetyState.ARMED or refusals.extend(job.drain_messages())
             or bool(refusals), timeout_s=5)
        if job.live.snapshot().state is SafetyState.ARMED:
            break
        assert all("re-arm" in message for message in refusals), refusals
        refusals.clear()
    assert job.live.snapshot().state is SafetyState.ARMED
    wait(lambda: isinstance(job.current_reference(), RejoinReference))  # the UI draws the loop's blend
    assert job.end(timeout_s=20)
    assert job.phase == "finished" and job.error is None
    assert job.result is not None and job.result.status == "stopped"
    snap = job.live.snapshot()
    assert snap.finished and snap.status == "stopped" and snap.ticks == job.result.ticks
    with SessionFile.open(job.prepared.path) as session:
        assert session.completed and session.summary["status"] == "stopped"
        kinds = [e.kind for e in session.events]
        assert kinds[0] == "estop" and kinds[-1] == "rearmed"
        assert [e.kind for e in snap.events] == kinds  # every event reached the UI, in order
        assert session.control["time_s"].size == job.result.ticks


def test_an_estop_before_the_process_starts_means_it_never_moves(data_dir: Path, registry) -> None:
    job = ProcessSession(paced(data_dir), registry)
    job.estop()
    job.start()
    assert job.closed.wait(30)
    assert job.phase == "cancelled" and job.result is None and job.error is None
    assert not list((data_dir / "participants" / "P1" / "sessions").glob("*.h5"))


def test_a_bad_setting_comes_back_as_a_message(data_dir: Path, registry) -> None:
    config = SessionConfig(participant="P1", data_dir=data_dir, protocol="no-such-protocol", realtime=True)
    job = ProcessSession(config, registry)
    assert job.run() is None
    assert job.phase == "failed" and job.error is not None and "no-such-protocol" in job.error
    assert job.live.snapshot().finished


def test_a_control_process_that_dies_is_reported_and_its_file_left_for_recovery(data_dir: Path, registry) -> None:
    job = ProcessSession(paced(data_dir, speed=1.0), registry)
    job.start()
    wait(lambda: job.live.snapshot().ticks > 10)
    os.kill(job.control_pid, signal.SIGKILL)
    assert job.closed.wait(20)
    assert job.phase == "failed" and job.error == LOST_PROCESS_MESSAGE
    assert job.live.snapshot().finished and job.live.snapshot().status == "error"
    assert job.prepared is not None and job.prepared.path.exists()  # recovery's job (tests/test_recovery.py)
    assert not job.request_rearm()


def test_the_loop_vents_and_closes_its_file_when_the_ui_dies(data_dir: Path) -> None:
    """The UI's process SIGKILLed mid-session: its control process E-stops and closes the file."""
    script = textwrap.dedent(f"""
        import os, signal, sys, time
        from pathlib import Path
        from kneeclinic.control_process import ProcessSession
        from kneeclinic.plugins import load_plugins
        from kneeclinic.session import SessionConfig

        if __name__ == "__main__":
            config = SessionConfig(participant="P1", data_dir=Path({str(data_dir)!r}), duration_s=60.0,
                                   realtime=True, speed=1.0, stop_after_fault_s=None)
            job = ProcessSession(config, load_plugins())
            job.start()
            while job.live.snapshot().ticks < 25:
                time.sleep(0.01)
            print(job.control_pid, flush=True)
            os.kill(os.getpid(), signal.SIGKILL)
    """)
    ui = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60)
    assert ui.returncode == -signal.SIGKILL, ui.stderr
    control_pid = int(ui.stdout.strip())
    (path,) = (data_dir / "participants" / "P1" / "sessions").glob("*.h5")
    wait(lambda: not _alive(control_pid), timeout_s=20)
    with SessionFile.open(path) as session:
        assert session.completed and session.summary["status"] == "stopped"
        assert [e.kind for e in session.events] == ["estop"]
        assert session.control["duty_applied"][-1] == 0.0
        assert session.control["time_s"][-1] < 30.0  # it stopped at once, long before its 60 s


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # a zombie left for its (dead) parent counts as gone
        with open(f"/proc/{pid}/stat") as stat:
            return stat.read().split()[2] != "Z"
    except OSError:
        return False


# ------------------------------------------------------------------ through the TUI


async def test_the_tui_runs_a_paced_session_in_its_own_process_and_space_stops_it(data_dir: Path, registry) -> None:
    app = KneeClinicApp(data_dir=data_dir, registry=registry, demo_speed=5.0, demo_duration_s=60.0)
    async with app.run_test(size=(100, 30)) as pilot:
        await pilot.press("d")
        screen = app.screen
        assert isinstance(screen, LiveSessionScreen)
        await wait_for(lambda: screen.live.snapshot().ticks > 30)
        assert isinstance(screen.session, ProcessSession)
        await pilot.press("space")
        await wait_for(lambda: screen.live.snapshot().state is SafetyState.SAFE)
        await wait_for(lambda: any(e.kind == "estop" for e in screen.live.snapshot().events))
        await pilot.press("s")
        await wait_for(lambda: screen.session.closed.is_set())
    (path,) = (data_dir / "demo" / "participants" / "P1" / "sessions").glob("*.h5")
    with SessionFile.open(path) as session:
        assert session.summary["status"] == "stopped"
        assert [e.kind for e in session.events] == ["estop"]


def test_the_tuning_test_runs_in_its_own_process_and_an_estop_there_refuses_it(data_dir: Path, registry) -> None:  # type: ignore[no-untyped-def]
    from kneeclinic.tuning.process import ProcessTuningRun, tuning_job

    base = SessionConfig(participant="P2", participant_id="T2", data_dir=data_dir, realtime=True, speed=10.0)
    run = tuning_job(registry, base)
    assert isinstance(run, ProcessTuningRun)
    run.start()
    wait(lambda: run.progress()["phase"] == "relay" or run.done, timeout_s=30)
    assert run.progress()["elapsed_s"] > 0  # ticks arrive through the shared ring
    run.estop()
    assert run.finished.wait(20)
    assert run.error is None and run.result is not None
    assert not run.result.accepted and "estop" in run.result.reason
    assert run.result.path is not None and run.result.path.exists()


def test_the_tuning_test_in_its_own_process_gives_the_same_gains_as_in_a_thread(data_dir: Path, registry) -> None:  # type: ignore[no-untyped-def]
    from kneeclinic.tuning.process import ProcessTuningRun
    from kneeclinic.tuning.step import TuningRun

    paced = SessionConfig(participant="P2", participant_id="T3", data_dir=data_dir, realtime=True, speed=20.0)
    in_process = ProcessTuningRun(registry, paced)
    result = in_process.run()
    assert result is not None and result.accepted, (in_process.error, result and result.reason)
    here = TuningRun(registry, dataclasses.replace(paced, realtime=False, participant_id="T4")).run()
    assert here is not None and here.accepted
    assert result.estimate is not None and here.estimate is not None
    # the same seeded participant and the same test: the relay switches at the same ticks
    assert result.estimate.cycles == here.estimate.cycles
    assert result.gains is not None and here.gains is not None
    assert result.gains.kp == pytest.approx(here.gains.kp, rel=1e-9)


def test_an_estop_before_the_tuning_process_starts_means_it_never_moves(data_dir: Path, registry) -> None:  # type: ignore[no-untyped-def]
    from kneeclinic.tuning.process import ProcessTuningRun

    run = ProcessTuningRun(registry, SessionConfig(participant="P2", participant_id="T5", data_dir=data_dir,
                                                   realtime=True, speed=10.0))
    run.estop()
    run.start()
    assert run.finished.wait(5) and run.done
    assert run.result is None and run.error == "cancelled before the test started"
    assert not list((data_dir / "participants" / "T5").rglob("*.h5"))
