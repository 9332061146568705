"""Scheduling priorities and CPU wake-up: background work yields to the loop, and asking for real-time never fails."""

from __future__ import annotations

import os
import struct
import sys
import threading
from pathlib import Path

import pytest

from kneeclinic.plugins import load_plugins
from kneeclinic.priority import (
    BACKGROUND_NICE,
    CPU_LATENCY_DEVICE,
    CPU_WAKEUP_LATENCY_US,
    CpuWakeupRequest,
    RealtimeGrant,
    prefer_control_loop,
    realtime_loop,
    yield_to_control_loop,
)
from kneeclinic.session import SessionConfig, run_session
from kneeclinic.store.reader import SessionFile

linux_only = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="per-thread nice values are Linux's")


@linux_only
def test_a_training_thread_lowers_only_its_own_priority() -> None:
    seen: dict[str, int] = {}

    def background() -> None:
        yield_to_control_loop()
        seen["thread"] = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())

    before = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
    worker = threading.Thread(target=background)
    worker.start()
    worker.join()
    assert seen["thread"] >= BACKGROUND_NICE
    assert os.getpriority(os.PRIO_PROCESS, threading.get_native_id()) == before  # the caller keeps its own


@linux_only
def test_the_loop_gets_real_time_scheduling_where_permitted_and_normal_otherwise() -> None:
    result: dict[str, object] = {}

    def loop() -> None:  # in a thread of its own: the policy is per thread, and this one ends here
        result["said"] = prefer_control_loop()
        result["policy"] = os.sched_getscheduler(0)

    worker = threading.Thread(target=loop)
    worker.start()
    worker.join()
    if result["said"] == "normal":
        assert result["policy"] == os.SCHED_OTHER
    else:
        assert result["said"].startswith("real-time FIFO") and result["policy"] == os.SCHED_FIFO  # type: ignore[union-attr]


def _effective_cpu_latency_us() -> int:
    fd = os.open(CPU_LATENCY_DEVICE, os.O_RDONLY)
    try:
        return int(struct.unpack("=i", os.read(fd, 4))[0])
    finally:
        os.close(fd)


def test_a_cpu_wakeup_request_writes_the_latency_and_lets_go(tmp_path: Path) -> None:
    target = tmp_path / "cpu_dma_latency"
    target.write_bytes(b"")
    request = CpuWakeupRequest(latency_us=25, device=str(target))
    assert request.held and "25 us" in request.granted
    request.release()
    request.release()  # twice is harmless
    assert not request.held
    assert struct.unpack("=i", target.read_bytes()) == (25,)  # PM QoS reads a native 32-bit integer


def test_a_refused_cpu_wakeup_request_never_fails(tmp_path: Path) -> None:
    request = CpuWakeupRequest(device=str(tmp_path / "missing" / "cpu_dma_latency"))
    assert not request.held and request.granted == ""
    request.release()


@linux_only
def test_a_realtime_loop_holds_what_it_got_and_undoes_it_after() -> None:
    result: dict[str, object] = {}

    def loop() -> None:
        policy_before = os.sched_getscheduler(0)
        with realtime_loop() as grant:
            result["grant"] = grant
            result["policy"] = os.sched_getscheduler(0)
            if grant.cpu_wakeup:
                result["latency_inside"] = _effective_cpu_latency_us()
        result["policy_after"] = os.sched_getscheduler(0)
        result["policy_before"] = policy_before

    worker = threading.Thread(target=loop)
    worker.start()
    worker.join()
    grant = result["grant"]
    assert isinstance(grant, RealtimeGrant)
    assert result["policy_after"] == result["policy_before"]
    if grant.scheduling != "normal":
        assert result["policy"] == os.SCHED_FIFO
    if grant.cpu_wakeup:  # permitted here (root, or a udev rule for the device): the system's value is 0 meanwhile
        assert result["latency_inside"] == CPU_WAKEUP_LATENCY_US
    else:
        assert "as the system sets them" in grant.describe()


def test_only_a_paced_session_asks_for_real_time_and_its_file_says_what_it_got(tmp_path: Path) -> None:
    registry = load_plugins()
    fast = SessionConfig(participant="P2", duration_s=0.2, data_dir=tmp_path / "fast")
    paced = SessionConfig(participant="P2", duration_s=0.2, realtime=True, speed=20.0, data_dir=tmp_path / "paced")
    got: dict[str, str] = {}
    for name, config in (("fast", fast), ("paced", paced)):
        prepared, result = run_session(config, registry)
        with SessionFile.open(prepared.path) as stored:
            assert stored.summary["realtime"] == result.realtime
        got[name] = result.realtime
    assert got["fast"] == ""
    assert got["paced"].startswith(("real-time FIFO", "normal"))
    assert "CPU" in got["paced"]
