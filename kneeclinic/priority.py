"""Scheduling priorities: the control loop before ordinary work, background work after it.

Two cores are shared by the control process, the UI, a training job and, in emulation,
the device itself. The operating system decides who runs when all want to:

- :func:`prefer_control_loop` asks for real-time (FIFO) scheduling for the calling
  thread and the threads it starts, where the user may have it (Linux with an ``rtprio``
  limit, as audio software is set up, or root). Otherwise nothing changes and the
  loop competes as an ordinary process, which its own process already makes fair;
- :func:`yield_to_control_loop` lowers the calling thread's priority (a nice value any
  user may raise), for work that can wait: training a model;
- :func:`realtime_loop` is what every paced loop runs inside (the runner enters it when
  the wall clock or a device paces the session): FIFO for its thread, and the CPUs kept
  out of deep idle states, both undone when the loop ends.

Keeping the CPUs awake matters as much as the priority. A core that has gone idle takes
time to wake: a laptop's deep C-states take 0.1-0.2 ms, and a virtual machine's idle
virtual core must be rescheduled by its host, which took milliseconds on the 2-core VM
where this was measured. Two FIFO processes bouncing a byte over a pseudo-terminal every
20 ms, on an otherwise idle machine, missed an 8 ms round trip 25-85 times in 1000; with
the CPU wake-up latency request held, once (``docs/tui.md``). The request is Linux's PM
QoS interface, as ``cyclictest`` and real-time audio use it: writing a latency to
``/dev/cpu_dma_latency`` and keeping the file open (it is dropped when the file closes,
also when the process dies). It costs power while a session runs, never otherwise.

All of these are best-effort and never fail: a computer that refuses gives normal
scheduling and its own idle states.
"""

from __future__ import annotations

import os
import struct
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

CONTROL_FIFO_PRIORITY = 10
"""Low among real-time priorities: above every ordinary process, below the kernel's own threads."""

BACKGROUND_NICE = 10
"""A training job's nice value: it gets about a tenth of a core that the loop also wants."""

CPU_WAKEUP_LATENCY_US = 0
"""The wake-up latency a paced loop asks of the CPUs: none, so an idle core polls instead of sleeping."""

CPU_LATENCY_DEVICE = "/dev/cpu_dma_latency"
"""Linux's PM QoS request file for the CPUs' wake-up latency."""


def prefer_control_loop() -> str:
    """Real-time FIFO scheduling for this thread (and those it starts) if permitted; says which it got."""
    if hasattr(os, "sched_setscheduler") and hasattr(os, "SCHED_FIFO"):
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(CONTROL_FIFO_PRIORITY))
            return f"real-time FIFO {CONTROL_FIFO_PRIORITY}"
        except OSError:
            pass
    return "normal"


def yield_to_control_loop() -> None:
    """Lower this thread's priority (Linux: nice is per thread) so that it waits for the loop."""
    if not hasattr(os, "setpriority"):
        return
    try:
        thread_id = threading.get_native_id()
        current = os.getpriority(os.PRIO_PROCESS, thread_id)
        os.setpriority(os.PRIO_PROCESS, thread_id, max(current, BACKGROUND_NICE))
    except OSError:
        pass


class CpuWakeupRequest:
    """A held PM QoS request that keeps the CPUs' wake-up latency at ``latency_us`` until :meth:`release`."""

    def __init__(self, latency_us: int = CPU_WAKEUP_LATENCY_US, device: str = CPU_LATENCY_DEVICE) -> None:
        self._fd: int | None = None
        self.granted = ""
        try:
            fd = os.open(device, os.O_WRONLY | getattr(os, "O_CLOEXEC", 0))
        except OSError:
            return
        try:
            os.write(fd, struct.pack("=i", int(latency_us)))
        except OSError:
            os.close(fd)
            return
        self._fd = fd
        self.granted = f"CPU wake-up latency held at {int(latency_us)} us"

    @property
    def held(self) -> bool:
        return self._fd is not None

    def release(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None


@dataclass(frozen=True)
class RealtimeGrant:
    """What a paced loop got: its scheduling and whether the CPUs are kept awake."""

    scheduling: str
    cpu_wakeup: str

    def describe(self) -> str:
        return ", ".join(part for part in (self.scheduling, self.cpu_wakeup or "CPU idle states as the system sets them"))


def _current_policy() -> tuple[int, int] | None:
    if not hasattr(os, "sched_getscheduler"):
        return None
    try:
        return os.sched_getscheduler(0), os.sched_getparam(0).sched_priority
    except OSError:
        return None


@contextmanager
def realtime_loop() -> Iterator[RealtimeGrant]:
    """FIFO scheduling for this thread and the CPUs kept awake while a paced loop runs; both undone after."""
    before = _current_policy()
    scheduling = prefer_control_loop()
    wakeup = CpuWakeupRequest()
    try:
        yield RealtimeGrant(scheduling=scheduling, cpu_wakeup=wakeup.granted)
    finally:
        wakeup.release()
        if before is not None and scheduling != "normal":
            try:
                os.sched_setscheduler(0, before[0], os.sched_param(before[1]))
            except OSError:
                pass


__all__ = [
    "BACKGROUND_NICE",
    "CONTROL_FIFO_PRIORITY",
    "CPU_WAKEUP_LATENCY_US",
    "CpuWakeupRequest",
    "RealtimeGrant",
    "prefer_control_loop",
    "realtime_loop",
    "yield_to_control_loop",
]
