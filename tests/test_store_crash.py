"""A session killed with SIGKILL leaves a readable file holding all but at most its last second.

A child process writes a session at a steady pace and reports, per tick, how many
ticks it has appended, how many are already flushed, and when (CLOCK_MONOTONIC,
which parent and child share on Linux). The test kills it mid-session and checks the
file against those reports.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from kneeclinic.store import SessionFile, summarise

pytestmark = pytest.mark.skipif(not hasattr(signal, "SIGKILL"), reason="needs SIGKILL")

CHILD = r"""
import sys, time
import numpy as np
from kneeclinic.store import SessionWriter

path, pace_s, every = sys.argv[1], float(sys.argv[2]), int(sys.argv[3])
writer = SessionWriter.create(path, {"participant": "P1", "mode": "passive", "controller": {"name": "pid"}},
                              flush_every_ticks=every, fsync_interval_s=None)
raw = np.arange(80, dtype=np.float64).reshape(40, 2)
rms = np.ones((2, 2))
i = 0
next_t = time.monotonic()
while True:
    writer.append_control(time_s=i * 0.02, angle_deg=100.0 + (i % 7), reference_deg=100.0, duty_command=0.0,
                          duty_applied=0.0, emg_features=np.array([i, -i], dtype=float), safety_state=0)
    writer.append_emg(raw + i, rms)
    writer.append_imu(np.array([i, i + 0.5]))
    if i == 10:
        writer.add_event(i * 0.02, "estop", "test stop")
    i += 1
    print(i, writer.n_flushed_ticks, repr(time.monotonic()), flush=True)
    next_t += pace_s
    delay = next_t - time.monotonic()
    if delay > 0:
        time.sleep(delay)
"""


class Child:
    """The writer process and the lines it printed, collected by a thread."""

    def __init__(self, path: Path, pace_s: float, flush_every: int) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-c", CHILD, str(path), str(pace_s), str(flush_every)],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        self.lines: list[tuple[int, int, float]] = []
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._collect, daemon=True)
        self._thread.start()

    def _collect(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            fields = line.split()
            if len(fields) != 3 or not line.endswith("\n"):
                continue  # the last line, cut off by the SIGKILL
            appended, flushed, t = fields
            with self._lock:
                self.lines.append((int(appended), int(flushed), float(t)))

    def wait_for(self, condition, timeout_s: float = 30.0) -> None:  # type: ignore[no-untyped-def]
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self._lock:
                if self.lines and condition(self.lines[-1]):
                    return
            if self.proc.poll() is not None:
                raise AssertionError(f"writer died early: {self.proc.stderr.read() if self.proc.stderr else ''}")
            time.sleep(0.005)
        raise AssertionError("writer did not get there in time")

    def kill(self) -> float:
        killed_at = time.monotonic()
        os.kill(self.proc.pid, signal.SIGKILL)
        self.proc.wait(timeout=10)
        self._thread.join(timeout=10)  # the pipe still holds what the child printed before dying
        assert self.proc.returncode == -signal.SIGKILL
        return killed_at


def check_crashed_file(path: Path, child: Child, killed_at: float, max_loss_ticks: int) -> int:
    last_appended, last_flushed, _ = child.lines[-1]
    with SessionFile.open(path) as session:
        assert not session.completed
        assert session.summary is None
        n = session.n_ticks
        # Everything the child saw flushed is there; nothing it never appended is.
        assert last_flushed <= n <= last_appended
        # At most the last second (or the last flush_every ticks) is missing.
        assert n >= last_appended - max_loss_ticks
        old_enough = [a for a, _, t in child.lines if t <= killed_at - 1.15]
        if old_enough:
            assert n >= max(old_enough), "lost more than one second of data"
        # The content is right, row for row, in every stream.
        np.testing.assert_array_equal(session.control["time_s"], np.arange(n) * 0.02)
        np.testing.assert_array_equal(session.control["emg_features"][:, 0], np.arange(n, dtype=float))
        assert (session.control["safety_state"] == 0).all()
        raw = session.emg_raw
        assert raw.shape[0] >= 40 * last_flushed
        k = raw.shape[0] // 40
        np.testing.assert_array_equal(raw[: 40 * k : 40, 0], np.arange(k, dtype=float))
        assert session.imu.shape[0] >= 2 * last_flushed
        assert [e.kind for e in session.events] == ["estop"]
        assert session.metadata["participant"] == "P1"
    facts = summarise(path)
    assert facts["completed"] is False and facts["n_ticks"] == n and facts["controller"] == "pid"
    assert facts["duration_s"] == pytest.approx(n * 0.02)
    return n


def test_killed_fast_session_loses_at_most_50_ticks(tmp_path: Path) -> None:
    """Fast simulation: the count rule (every 50 ticks) bounds the loss."""
    path = tmp_path / "crash-fast.h5"
    child = Child(path, pace_s=0.001, flush_every=50)
    try:
        child.wait_for(lambda line: line[1] >= 300)
        killed_at = child.kill()
    finally:
        if child.proc.poll() is None:
            child.proc.kill()
    n = check_crashed_file(path, child, killed_at, max_loss_ticks=50)
    assert n >= 300


def test_killed_real_time_session_loses_at_most_one_second(tmp_path: Path) -> None:
    """Real time (50 ticks per second) with the count rule off: the once-a-second rule bounds the loss."""
    path = tmp_path / "crash-realtime.h5"
    child = Child(path, pace_s=0.02, flush_every=100_000)
    try:
        child.wait_for(lambda line: line[1] > 0)  # the first time-based flush, about 1 s in
        first_flush = child.lines[-1][0]
        child.wait_for(lambda line: line[0] >= first_flush + 65)  # 1.3 s more, past a second flush
        killed_at = child.kill()
    finally:
        if child.proc.poll() is None:
            child.proc.kill()
    n = check_crashed_file(path, child, killed_at, max_loss_ticks=60)
    assert n >= first_flush + 40
