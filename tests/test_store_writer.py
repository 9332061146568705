"""SessionWriter: round trip, flush rules, live reading (SWMR), refusing to overwrite, speed."""

from __future__ import annotations

import json
import math
import subprocess
import sys
import time
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import pytest

from kneeclinic.store import (
    DataLayout,
    InvalidParticipantId,
    SessionFile,
    SessionWriteError,
    SessionWriter,
    open_new_session,
)

STARTED = datetime(2026, 12, 12, 19, 30, 0, tzinfo=timezone.utc)

METADATA: dict[str, Any] = {
    "participant": "P1",
    "mode": "passive",
    "protocol": {"name": "sine-0.20hz-90-120", "kind": "sine",
                 "parameters": {"frequency_hz": 0.2, "low_deg": 90.0, "high_deg": 120.0}},
    "controller": {"name": "pid", "settings": {"kp": 0.05, "ki": 0.01, "kd": None}},
    "model": {"name": "personalized", "hash": "sha256:abc123", "file": Path("/tmp/model.h5")},
    "plant": {"name": "simulated-leg", "settings": {"participant": "P1", "seed": 7}},
    "calibration": {"imu_offset_deg": -1.5, "emg": {"rest_uv": [3.0, 2.5], "mvc_uv": [250.0, 180.0]}},
    "software": {"kneeclinic": "0.1.0", "plugins": {"pid": "0.1.0", "simulated-leg": "0.1.0"}},
    "started_at": STARTED,
    "tags": ["pilot", "day-1"],
    "notes": None,
}


class FakeClock:
    """A monotonic clock the test moves by hand."""

    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def tick_columns(i: int) -> dict[str, Any]:
    """Deterministic, distinct values for tick i."""
    return {
        "time_s": i * 0.02,
        "angle_deg": 90.0 + 0.1 * i,
        "reference_deg": 100.0 + 0.05 * i,
        "duty_command": math.sin(i / 10.0),
        "duty_applied": 0.5 * math.sin(i / 10.0),
        "emg_features": np.array([0.01 * i, 0.02 * i]),
        "safety_state": i % 2,
        "controller_ms": 0.1 + i * 1e-4,
        "tick_ms": 0.3 + i * 1e-4,
        "deadline_slip_ms": 0.0,
        "pressure_kpa": float("nan") if i % 3 else 10.0 + i,
    }


def emg_block(i: int) -> tuple[np.ndarray, np.ndarray]:
    raw = np.arange(80, dtype=np.float64).reshape(40, 2) + 1000.0 * i
    rms = np.array([[i, -i], [i + 0.5, -i - 0.5]], dtype=np.float64)
    return raw, rms


def write_ticks(writer: SessionWriter, start: int, stop: int) -> None:
    for i in range(start, stop):
        writer.append_control(**tick_columns(i))
        writer.append_emg(*emg_block(i))
        writer.append_imu(np.array([i, i + 0.5]))


def test_round_trip_of_every_dataset_and_the_metadata(tmp_path: Path) -> None:
    path = tmp_path / "s.h5"
    with SessionWriter.create(path, METADATA, fsync_interval_s=None) as writer:
        write_ticks(writer, 0, 137)
        writer.add_event(1.25, "estop", "user pressed E-stop")
        writer.add_event(2.5, "angle-out-of-range", "angle 161.2 deg above safe range 90-150 (\u00b0)")
        write_ticks(writer, 137, 160)
        writer.close({"rmse_deg": 2.5, "duration_s": 3.2, "safety_events": 2})
        assert writer.closed and writer.completed

    with SessionFile.open(path) as session:
        assert session.completed
        control = session.control
        assert set(control) == {
            "time_s", "angle_deg", "reference_deg", "duty_command", "duty_applied", "emg_features",
            "safety_state", "controller_ms", "tick_ms", "deadline_slip_ms", "pressure_kpa",
        }
        expected = [tick_columns(i) for i in range(160)]
        for name in control:
            want = np.array([row[name] for row in expected])
            np.testing.assert_array_equal(control[name], want, err_msg=name)
        assert control["safety_state"].dtype == np.int8
        assert control["emg_features"].shape == (160, 2)
        np.testing.assert_array_equal(session.emg_raw, np.concatenate([emg_block(i)[0] for i in range(160)]))
        np.testing.assert_array_equal(session.emg_rms, np.concatenate([emg_block(i)[1] for i in range(160)]))
        np.testing.assert_array_equal(session.imu, np.array([[i, i + 0.5] for i in range(160)]).ravel())
        assert session.events == [
            (1.25, "estop", "user pressed E-stop"),
            (2.5, "angle-out-of-range", "angle 161.2 deg above safe range 90-150 (\u00b0)"),
        ]

        meta = session.metadata
        assert meta["participant"] == "P1"
        assert meta["protocol"]["parameters"]["frequency_hz"] == 0.2
        assert meta["controller"]["settings"] == {"kp": 0.05, "ki": 0.01, "kd": None}
        assert meta["model"]["file"] == "/tmp/model.h5"
        assert meta["calibration"]["emg"]["rest_uv"] == [3.0, 2.5]
        assert meta["tags"] == ["pilot", "day-1"]
        assert meta["notes"] is None
        assert meta["started_at"] == "2026-12-12T19:30:00+00:00"

        summary = session.summary
        assert summary is not None
        assert summary["rmse_deg"] == 2.5 and summary["safety_events"] == 2
        assert summary["completed"] is True and summary["n_ticks"] == 160 and summary["n_events"] == 2
        assert datetime.fromisoformat(summary["ended_at"]).tzinfo is not None

        assert session.rate_hz("control/angle_deg") == 50.0
        assert session.rate_hz("emg/raw_uv") == 2000.0
        assert session.rate_hz("emg/rms_uv") == 100.0
        assert session.rate_hz("imu/angle_deg") == 100.0
        for name, ds in session.datasets():
            assert "description" in ds.attrs, name
            if not name.startswith(("events/kind", "events/message", "summary")):
                assert "units" in ds.attrs, name
            if ds.dtype.kind == "f" or name.startswith(("control", "emg", "imu")):
                assert ds.maxshape[0] is None and ds.chunks is not None, name

    # Metadata is also readable as plain attributes, without kneeclinic.
    with h5py.File(path, "r") as f:
        assert f.attrs["format"] == "kneeclinic-session"
        assert f["meta"].attrs["participant"] == "P1"
        assert f["meta/protocol/parameters"].attrs["high_deg"] == 120.0
        assert f["meta/controller/settings"].attrs["kp"] == 0.05
        assert "kd" not in f["meta/controller/settings"].attrs  # None is left out
        assert "notes" not in f["meta"].attrs
        assert list(f["meta/calibration/emg"].attrs["mvc_uv"]) == [250.0, 180.0]
        assert [t.decode() if isinstance(t, bytes) else t for t in f["meta"].attrs["tags"]] == ["pilot", "day-1"]
        assert json.loads(f.attrs["metadata_json"])["plant"]["settings"]["seed"] == 7
        assert f["control/angle_deg"].attrs["units"] == "deg"
        assert f["control/pressure_kpa"].attrs["units"] == "kPa"


def test_optional_and_extra_control_columns(tmp_path: Path) -> None:
    path = tmp_path / "s.h5"
    writer = SessionWriter.create(path, {}, fsync_interval_s=None,
                                  extra_control_columns={"true_angle_deg": ("deg", "Simulated true angle.")})
    required = {k: v for k, v in tick_columns(0).items()
                if k not in ("controller_ms", "tick_ms", "deadline_slip_ms", "pressure_kpa")}
    for i in range(120):
        extra = {"true_angle_deg": 1.0 * i} if i % 2 == 0 else {}
        writer.append_control(**required, **extra)
    writer.close({})
    with SessionFile.open(path) as session:
        c = session.control
        assert np.isnan(c["controller_ms"]).all() and np.isnan(c["pressure_kpa"]).all()
        assert (c["deadline_slip_ms"] == 0.0).all()
        truth = c["true_angle_deg"]
        np.testing.assert_array_equal(truth[0::2], np.arange(0, 120, 2.0))
        assert np.isnan(truth[1::2]).all()  # a tick without it keeps NaN, not the previous value
        assert session.metadata["started_at"]  # filled in when absent


def test_bad_control_rows_are_refused_and_leave_nothing_behind(tmp_path: Path) -> None:
    writer = SessionWriter.create(tmp_path / "s.h5", {}, fsync_interval_s=None)
    with pytest.raises(TypeError, match="unknown control column"):
        writer.append_control(**tick_columns(0), bogus=1.0)
    missing = tick_columns(0)
    del missing["angle_deg"]
    with pytest.raises(TypeError, match="missing control column.*angle_deg"):
        writer.append_control(**missing)
    with pytest.raises(ValueError, match="bad control value"):
        writer.append_control(**{**tick_columns(0), "emg_features": np.zeros(3)})
    with pytest.raises(ValueError, match=r"shape \(n, 2\)"):
        writer.append_emg(np.zeros((40, 3)), np.zeros((2, 2)))
    with pytest.raises(ValueError, match=r"shape \(n,\)"):
        writer.append_imu(np.zeros((2, 2)))
    assert writer.n_ticks == 0
    writer.append_control(**tick_columns(5))
    writer.append_emg(np.empty((0, 2)), [])
    writer.append_imu([])
    writer.close({})
    with SessionFile.open(tmp_path / "s.h5") as session:
        assert session.n_ticks == 1
        assert session.control["angle_deg"][0] == tick_columns(5)["angle_deg"]
        assert math.isnan(session.control["pressure_kpa"][0]) is math.isnan(tick_columns(5)["pressure_kpa"])
        assert session.emg_raw.shape == (0, 2) and session.imu.shape == (0,)


def test_metadata_is_checked_before_a_file_exists(tmp_path: Path) -> None:
    path = tmp_path / "s.h5"
    with pytest.raises(InvalidParticipantId):
        SessionWriter.create(path, {"participant": "../etc"})
    with pytest.raises(ValueError, match="time zone"):
        SessionWriter.create(path, {"started_at": "2026-12-12T19:30:00"})
    with pytest.raises(ValueError, match="time zone"):
        SessionWriter.create(path, {"started_at": datetime(2026, 12, 12)})
    assert not path.exists()


def test_flush_by_count_every_50_ticks(tmp_path: Path) -> None:
    path = tmp_path / "s.h5"
    clock = FakeClock()  # time never advances: only the count rule can flush
    writer = SessionWriter.create(path, {}, fsync_interval_s=None, clock=clock)
    write_ticks(writer, 0, 50)
    assert writer.n_flushed_ticks == 0
    write_ticks(writer, 50, 51)
    assert writer.n_flushed_ticks == 50
    with SessionFile.open(path) as live:
        assert live.n_ticks == 50
        assert live.emg_raw.shape == (50 * 40, 2)  # whole ticks: their EMG and IMU too
        assert live.imu.shape == (100,)
        assert not live.completed and live.summary is None
    write_ticks(writer, 51, 160)
    assert writer.n_flushed_ticks == 150
    writer.close({})
    assert SessionFile.open(path).n_ticks == 160


def test_flush_by_time_at_least_once_a_second(tmp_path: Path) -> None:
    path = tmp_path / "s.h5"
    clock = FakeClock()
    writer = SessionWriter.create(path, {}, fsync_interval_s=None, clock=clock, flush_every_ticks=10_000)
    write_ticks(writer, 0, 5)
    clock.now = 0.99
    write_ticks(writer, 5, 6)
    assert writer.n_flushed_ticks == 0
    clock.now = 1.0
    write_ticks(writer, 6, 7)  # the flush runs before tick 6 is buffered
    assert writer.n_flushed_ticks == 6
    with SessionFile.open(path) as live:
        assert live.n_ticks == 6
    clock.now = 1.5
    write_ticks(writer, 7, 9)
    assert writer.n_flushed_ticks == 6
    clock.now = 2.1
    writer.append_imu([1.0])  # any append checks the clock
    assert writer.n_flushed_ticks == 9
    writer.close({})


def test_events_are_flushed_immediately(tmp_path: Path) -> None:
    path = tmp_path / "s.h5"
    writer = SessionWriter.create(path, {}, fsync_interval_s=None, clock=FakeClock())
    write_ticks(writer, 0, 3)
    long_message = "\u00e9" * 2000
    writer.add_event(0.04, "controller-error-with-a-very-long-kind-name", long_message)
    with SessionFile.open(path) as live:
        assert live.n_ticks == 3
        (event,) = live.events
        assert event.kind.startswith("controller-error") and len(event.kind.encode()) <= 32
        assert event.message.endswith("\u2026") and len(event.message.encode()) <= 1024
        assert set(event.message[:-1]) == {"\u00e9"}
    writer.close(None)


READER_SCRIPT = r"""
import json, sys
from kneeclinic.store import SessionFile
with SessionFile.open(sys.argv[1]) as s:
    print(json.dumps({"ticks": s.n_ticks, "emg": int(s.emg_raw.shape[0]), "events": len(s.events),
                      "completed": s.completed, "last_time": float(s.control["time_s"][-1])}))
"""


def read_in_subprocess(path: Path) -> dict[str, Any]:
    out = subprocess.run([sys.executable, "-c", READER_SCRIPT, str(path)], capture_output=True, text=True,
                         timeout=60, check=False)
    assert out.returncode == 0, out.stderr
    result: dict[str, Any] = json.loads(out.stdout)
    return result


def test_a_separate_process_reads_the_file_while_it_is_written(tmp_path: Path) -> None:
    path = tmp_path / "live.h5"
    writer = SessionWriter.create(path, METADATA, fsync_interval_s=None)
    write_ticks(writer, 0, 60)
    writer.add_event(0.5, "estop", "stop")
    first = read_in_subprocess(path)
    assert first == {"ticks": 60, "emg": 2400, "events": 1, "completed": False, "last_time": 59 * 0.02}
    write_ticks(writer, 60, 130)
    writer.flush()
    second = read_in_subprocess(path)
    assert second["ticks"] == 130 and second["emg"] == 130 * 40 and not second["completed"]
    # An in-process reader sees it too, and the writer keeps going while it is open.
    with SessionFile.open(path) as live:
        assert live.n_ticks == 130
        write_ticks(writer, 130, 140)
        writer.close({"rmse_deg": 1.0})
    assert read_in_subprocess(path)["completed"] is True


def test_refuses_to_overwrite_an_existing_file(tmp_path: Path) -> None:
    path = tmp_path / "s.h5"
    with SessionWriter.create(path, METADATA, fsync_interval_s=None) as writer:
        write_ticks(writer, 0, 10)
        writer.close({})
    before = path.read_bytes()
    with pytest.raises(FileExistsError, match="never overwritten"):
        SessionWriter.create(path, {"participant": "P2"})
    assert path.read_bytes() == before
    other = tmp_path / "notes.h5"
    other.write_bytes(b"precious data")
    with pytest.raises(FileExistsError):
        SessionWriter.create(other, {})
    assert other.read_bytes() == b"precious data"


def test_open_new_session_picks_a_free_name(tmp_path: Path) -> None:
    layout = DataLayout(tmp_path)
    first = open_new_session(layout, "P1", "passive", "pid", STARTED, {"controller": {"name": "pid"}},
                             fsync_interval_s=None)
    second = open_new_session(layout, "P1", "passive", "pid", STARTED, {}, fsync_interval_s=None)
    assert first.path.name == "20261212T193000Z_passive_pid.h5"
    assert second.path.name == "20261212T193000Z_passive_pid-2.h5"
    first.close({})
    second.close({})
    with SessionFile.open(first.path) as session:
        assert session.metadata["participant"] == "P1"
        assert session.metadata["mode"] == "passive"
        assert session.metadata["started_at"] == STARTED.isoformat()
    with pytest.raises(InvalidParticipantId):
        open_new_session(layout, "P1/..", "passive", "pid", STARTED, {})


def test_close_is_idempotent_and_appends_after_close_fail(tmp_path: Path) -> None:
    path = tmp_path / "s.h5"
    writer = SessionWriter.create(path, {}, fsync_interval_s=None)
    write_ticks(writer, 0, 3)
    writer.close({"rmse_deg": 1.0})
    writer.close({"rmse_deg": 99.0})
    writer.close()
    writer.flush()
    with pytest.raises(SessionWriteError, match="closed"):
        writer.append_control(**tick_columns(3))
    with pytest.raises(SessionWriteError):
        writer.add_event(0.0, "estop", "late")
    with SessionFile.open(path) as session:
        assert session.summary is not None and session.summary["rmse_deg"] == 1.0


def test_leaving_the_context_without_close_is_not_completed(tmp_path: Path) -> None:
    path = tmp_path / "s.h5"
    with pytest.raises(RuntimeError):
        with SessionWriter.create(path, {}, fsync_interval_s=None) as writer:
            write_ticks(writer, 0, 7)
            raise RuntimeError("plant exploded")
    with SessionFile.open(path) as session:
        assert session.n_ticks == 7  # buffered rows are still saved
        assert not session.completed and session.summary is None


def test_a_cleanly_stopped_session_can_say_not_completed(tmp_path: Path) -> None:
    path = tmp_path / "s.h5"
    writer = SessionWriter.create(path, {}, fsync_interval_s=None)
    writer.close({"completed": False, "reason": "stopped by clinician"})
    with SessionFile.open(path) as session:
        summary = session.summary
        assert summary is not None
        assert summary["completed"] is False and summary["reason"] == "stopped by clinician"
        assert not session.completed


def test_a_full_60_s_session_is_written_in_one_second_blocks(tmp_path: Path) -> None:
    """A 60 s session (3000 ticks, 40x2 EMG and 2 IMU samples each); its speed is in `kneeclinic bench`."""
    rng = np.random.default_rng(0)
    raw = rng.normal(size=(40, 2))
    rms = rng.normal(size=(2, 2))
    imu = np.array([100.0, 100.1])
    features = np.zeros(2)
    for attempt in range(2):
        path = tmp_path / f"full{attempt}.h5"
        writer = SessionWriter.create(path, METADATA)
        for i in range(3000):
            writer.append_control(time_s=i * 0.02, angle_deg=100.0, reference_deg=101.0, duty_command=0.1,
                                  duty_applied=0.1, emg_features=features, safety_state=0, controller_ms=0.1,
                                  tick_ms=0.2, deadline_slip_ms=0.0, pressure_kpa=math.nan)
            writer.append_emg(raw, rms)
            writer.append_imu(imu)
        writer.close({"rmse_deg": 1.0})
        assert writer.n_flushes >= 3000 // 50
        with SessionFile.open(path) as session:
            assert session.n_ticks == 3000 and session.emg_raw.shape == (120000, 2) and session.completed


def test_fsync_runs_off_the_writing_thread_and_once_more_at_close(tmp_path: Path, monkeypatch) -> None:
    """The loop's thread only asks for an fsync; the background thread performs it."""
    import os
    import threading

    from kneeclinic.store import session_file

    calls: list[str] = []
    real_fsync = os.fsync

    def recording_fsync(fd: int) -> None:
        calls.append(threading.current_thread().name)
        real_fsync(fd)

    monkeypatch.setattr(session_file.os, "fsync", recording_fsync)
    monkeypatch.setattr("kneeclinic.store.background_sync.os.fsync", recording_fsync)
    now = [0.0]
    writer = SessionWriter.create(tmp_path / "sync.h5", METADATA, flush_every_ticks=10**6, flush_interval_s=0.5,
                                  fsync_interval_s=1.0, clock=lambda: now[0])
    for i in range(5):
        now[0] = 1.1 * (i + 1)
        writer.append_control(time_s=i * 0.02, angle_deg=100.0, reference_deg=101.0, duty_command=0.1,
                              duty_applied=0.1, emg_features=np.zeros(2), safety_state=0)
    deadline = time.monotonic() + 10
    while writer._syncer.completed < 1 and time.monotonic() < deadline:
        time.sleep(0.01)
    writer.close({"rmse_deg": 1.0})
    main = threading.current_thread().name
    assert calls and calls[-1] == main  # the final fsync at close, on the closing thread
    assert all(name == "kneeclinic-fsync" for name in calls[:-1])
    assert len(calls) >= 2
