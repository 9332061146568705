"""SessionFile errors for bad files, summarise() and format_inspection()."""

from __future__ import annotations

import math
import time
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import pytest

from kneeclinic.store import SessionFile, SessionFileError, SessionWriter, format_inspection, summarise

STARTED = datetime(2026, 12, 12, 19, 30, 0, tzinfo=timezone.utc)
META = {
    "participant": "P3",
    "mode": "active",
    "protocol": {"name": "sine-0.20hz-90-120", "kind": "sine", "parameters": {"frequency_hz": 0.2}},
    "controller": {"name": "kmpc", "settings": {"horizon": 10}},
    "model": {"name": "personalized", "hash": "sha256:feed"},
    "plant": {"name": "simulated-leg", "settings": {"participant": "P3"}},
    "started_at": STARTED,
}


def write_session(path: Path, ticks: int = 200, *, summary: dict[str, Any] | None = None, close: bool = True,
                  events: int = 2) -> SessionWriter:
    """A session whose error is 2 degrees on armed ticks and 10 on the safe-state ones."""
    writer = SessionWriter.create(path, META, fsync_interval_s=None)
    for i in range(ticks):
        safe = 100 <= i < 110
        writer.append_control(time_s=i * 0.02, angle_deg=102.0 + (8.0 if safe else 0.0), reference_deg=100.0,
                              duty_command=0.1, duty_applied=0.0 if safe else 0.1, emg_features=np.zeros(2),
                              safety_state=int(safe), controller_ms=1.0 + (i % 10) * 0.1, tick_ms=2.0)
        writer.append_emg(np.zeros((40, 2)), np.zeros((2, 2)))
        writer.append_imu(np.zeros(2))
        if i == 100 and events:
            writer.add_event(i * 0.02, "stale-data", "IMU sample older than 100 ms")
        if i == 110 and events > 1:
            writer.add_event(i * 0.02, "rearmed", "re-armed by the clinician")
    if close:
        writer.close(summary if summary is not None else {})
    else:
        writer.flush()
    return writer


def test_missing_file(tmp_path: Path) -> None:
    path = tmp_path / "nope.h5"
    with pytest.raises(SessionFileError) as info:
        SessionFile.open(path)
    assert str(path) in str(info.value) and "no such file" in str(info.value)
    assert info.value.path == path


def test_a_folder(tmp_path: Path) -> None:
    with pytest.raises(SessionFileError, match="folder"):
        SessionFile.open(tmp_path)


@pytest.mark.parametrize("content", [b"", b"hello, this is not HDF5\n" * 100, b"\x89HDF\r\n\x1a"])
def test_not_hdf5(tmp_path: Path, content: bytes) -> None:
    path = tmp_path / "junk.h5"
    path.write_bytes(content)
    with pytest.raises(SessionFileError) as info:
        SessionFile.open(path)
    assert str(path) in str(info.value)
    assert "not an HDF5 file" in str(info.value) or "not a readable HDF5 file" in str(info.value)


@pytest.mark.parametrize("fraction", [0.9, 0.5, 0.05])
@pytest.mark.parametrize("closed", [True, False])
def test_truncated_files_are_refused_quickly(tmp_path: Path, fraction: float, closed: bool) -> None:
    """Both a finished file and one left open by its writer (SWMR flags set) are checked."""
    source = tmp_path / "whole.h5"
    writer = write_session(source, ticks=300, close=closed)
    data = source.read_bytes()  # when still open: the bytes a crash would leave, "open for write" flags set
    writer.close()
    path = tmp_path / "cut.h5"
    path.write_bytes(data[: int(len(data) * fraction)])
    start = time.monotonic()
    with pytest.raises(SessionFileError, match="truncated") as info:
        with SessionFile.open(path) as session:
            _ = session.emg_raw, session.events
    assert str(path) in str(info.value)
    assert time.monotonic() - start < 5.0  # HDF5's own SWMR retries would hang here for hours


def test_garbled_data_is_detected_by_checksums(tmp_path: Path) -> None:
    path = tmp_path / "s.h5"
    write_session(path, ticks=300)
    with h5py.File(path, "r") as f:
        offset = f["emg/raw_uv"].id.get_chunk_info(0).byte_offset
    data = bytearray(path.read_bytes())
    data[offset + 100 : offset + 200] = bytes(range(100))
    path.write_bytes(bytes(data))
    with SessionFile.open(path) as session:
        assert session.n_ticks == 300  # the rest of the file is fine
        with pytest.raises(SessionFileError, match="emg/raw_uv") as info_:
            _ = session.emg_raw
    assert str(path) in str(info_.value)


def test_hdf5_but_not_a_session_file(tmp_path: Path) -> None:
    path = tmp_path / "other.h5"
    with h5py.File(path, "w") as f:
        f["x"] = [1, 2, 3]
    with pytest.raises(SessionFileError, match="not a kneeclinic session file.*'format' is missing") as info:
        SessionFile.open(path)
    assert str(path) in str(info.value)
    with h5py.File(path, "a") as f:
        f.attrs["format"] = "kneeclinic-model"
    with pytest.raises(SessionFileError, match="'kneeclinic-model'"):
        SessionFile.open(path)


def test_future_format_version_and_missing_groups(tmp_path: Path) -> None:
    path = tmp_path / "s.h5"
    write_session(path)
    with h5py.File(path, "a") as f:
        f.attrs["format_version"] = 99
    with pytest.raises(SessionFileError, match="version 99"):
        SessionFile.open(path)
    with h5py.File(path, "a") as f:
        f.attrs["format_version"] = 1
        del f["events"]
    with pytest.raises(SessionFileError, match="'/events' is missing"):
        SessionFile.open(path)


def test_summarise_a_completed_session_uses_its_summary(tmp_path: Path) -> None:
    path = tmp_path / "s.h5"
    write_session(path, summary={"rmse_deg": 1.75, "duration_s": 4.0, "tick_ms_p99": float("nan")})
    facts = summarise(path)
    assert facts == {
        "file": str(path),
        "participant": "P3",
        "mode": "active",
        "controller": "kmpc",
        "model": "personalized",
        "protocol": "sine-0.20hz-90-120",
        "plant": "simulated-leg",
        "started_at": STARTED.isoformat(),
        "duration_s": 4.0,
        "rmse_deg": 1.75,
        "n_ticks": 200,
        "events": 2,
        "safety_events": 1,
        "completed": True,
        "tick_ms_p50": pytest.approx(1.45),  # from the data: the summary lacks it
        "tick_ms_p99": None,  # the summary's NaN
    }


def test_summarise_an_unfinished_session_computes_from_the_data(tmp_path: Path) -> None:
    path = tmp_path / "s.h5"
    writer = write_session(path, close=False)
    facts = summarise(path)  # read while the writer is still open
    assert facts["completed"] is False
    assert facts["n_ticks"] == 200
    assert facts["duration_s"] == pytest.approx(4.0)
    assert facts["rmse_deg"] == pytest.approx(2.0)  # armed ticks only
    writer.close()
    assert summarise(path)["completed"] is False  # closed without a summary


def test_summarise_an_empty_session(tmp_path: Path) -> None:
    path = tmp_path / "s.h5"
    SessionWriter.create(path, {}, fsync_interval_s=None).close()
    facts = summarise(path)
    assert facts["n_ticks"] == 0 and facts["duration_s"] == 0.0 and facts["rmse_deg"] is None
    assert facts["participant"] is None and facts["tick_ms_p50"] is None


def test_format_inspection(tmp_path: Path) -> None:
    path = tmp_path / "s.h5"
    write_session(path, summary={"rmse_deg": 1.75})
    text = format_inspection(path)
    assert str(path) in text
    assert "status: completed" in text
    for needle in ("participant: P3", "controller: kmpc", "protocol: sine-0.20hz-90-120", "rmse_deg: 1.75",
                   "/control/angle_deg", "[deg] @ 50 Hz", "/emg/raw_uv", "@ 2000 Hz", "stale-data",
                   "IMU sample older than 100 ms", "horizon: 10", "Events (2)"):
        assert needle in text, needle

    live = tmp_path / "live.h5"
    writer = write_session(live, close=False, events=0)
    text = format_inspection(live)
    assert "INCOMPLETE" in text and "computed from the data" in text and "Events (0)" in text
    writer.close()


def test_format_inspection_of_a_bad_file_raises(tmp_path: Path) -> None:
    path = tmp_path / "junk.h5"
    path.write_text("nope")
    with pytest.raises(SessionFileError, match="junk.h5"):
        format_inspection(path)


def test_reader_cuts_rows_allocated_but_never_written(tmp_path: Path) -> None:
    """A writer killed mid-flush can leave columns of unequal length or NaN-filled rows."""
    path = tmp_path / "s.h5"
    write_session(path, ticks=20, events=0)
    with h5py.File(path, "a") as f:
        f["control/time_s"].resize((25,))  # five rows allocated, never written (NaN fill)
        f["control/angle_deg"].resize((23,))
    with SessionFile.open(path) as session:
        assert session.n_ticks == 20
        assert all(len(v) == 20 for v in session.control.values())
        assert not any(math.isnan(t) for t in session.control["time_s"])


def test_superblock_length_check_sees_a_short_file(tmp_path: Path) -> None:
    """The reader's own check (HDF5 skips it in SWMR reading, where it reads zeros past the end)."""
    from kneeclinic.store.reader import _check_not_truncated, _superblock_eof

    path = tmp_path / "s.h5"
    write_session(path, ticks=50)
    data = path.read_bytes()
    assert _superblock_eof(data[:64]) == len(data)
    _check_not_truncated(path)
    path.write_bytes(data[:-10])
    with pytest.raises(SessionFileError, match=f"has {len(data) - 10} bytes, its superblock says {len(data)}"):
        _check_not_truncated(path)
    assert _superblock_eof(b"not hdf5") is None


def test_cached_arrays_survive_close_and_unread_ones_say_why(tmp_path: Path) -> None:
    path = tmp_path / "s.h5"
    write_session(path, ticks=10, events=0)
    session = SessionFile.open(path)
    control = session.control
    session.close()
    session.close()
    assert session.control is control and session.n_ticks == 10
    with pytest.raises(SessionFileError, match="closed"):
        _ = session.emg_raw
