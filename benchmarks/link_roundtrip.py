"""The operating system's part of a serial round trip, without the application.

Two processes, both asking for real-time scheduling as the control loop and the
emulator do: a "device" that writes a 16-byte frame every 20 ms and waits for the
answer, and a "host" that answers each frame with one byte, at once. Over a
pseudo-terminal (the emulated serial link) or a Unix socket pair. What it measures is
what the kernel and the (virtual) machine add: waking a sleeping process, the
pseudo-terminal's delivery, an idle core's wake-up. The control loop's own work is not
in it. ``--hold-cpu-awake`` keeps the CPUs' wake-up latency request
(:class:`kneeclinic.priority.CpuWakeupRequest`) for the run, as every paced session does;
``--hogs N`` adds N busy processes at nice ``--hog-nice``.

    python benchmarks/link_roundtrip.py [--seconds 20] [--link pty|socket] [--hold-cpu-awake] [--json]

Counts the round trips over 8 ms (the device's command window) and the device's own
wake-up lateness at each 20 ms boundary. On Linux it also reads, after each round trip,
the machine's *steal* time (``/proc/stat``: time the hypervisor gave this virtual
machine's cores to others) and counts the slow round trips that had steal counted in
their own or the previous 20 ms.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import select
import socket
import time
import tty
from typing import Any

import numpy as np

from kneeclinic.priority import CpuWakeupRequest, prefer_control_loop

PERIOD_S = 0.02
WINDOW_MS = 8.0


def _steal_ticks() -> int:
    """Steal time so far, in clock ticks (0 where /proc/stat does not exist)."""
    try:
        with open("/proc/stat") as stat:
            return int(stat.readline().split()[8])
    except (OSError, IndexError, ValueError):
        return 0


def _host(fd: int) -> None:
    prefer_control_loop()
    while True:
        data = os.read(fd, 64)
        if not data:
            return
        os.write(fd, data[:1])


def _hog(nice: int) -> None:
    os.nice(nice)
    while True:
        pass


def measure(seconds: float, link: str, hold_cpu_awake: bool, hogs: int, hog_nice: int) -> dict[str, Any]:
    """Run the round trips; returns the statistics in milliseconds."""
    keep: tuple[Any, ...] = ()
    if link == "pty":
        device_fd, host_fd = os.openpty()
        tty.setraw(host_fd)
    else:
        a, b = socket.socketpair()
        keep = (a, b)
        device_fd, host_fd = a.fileno(), b.fileno()
    context = mp.get_context("fork")
    helpers = [context.Process(target=_host, args=(host_fd,), daemon=True)]
    helpers += [context.Process(target=_hog, args=(hog_nice,), daemon=True) for _ in range(hogs)]
    for helper in helpers:
        helper.start()
    request = CpuWakeupRequest() if hold_cpu_awake else None
    scheduling = prefer_control_loop()
    round_trip, wake, steal = [], [], []
    try:
        steal_before = _steal_ticks()
        start = time.monotonic() + 0.5
        for k in range(int(seconds / PERIOD_S)):
            due = start + k * PERIOD_S
            while (now := time.monotonic()) < due:
                select.select([], [], [], due - now)
            woke = time.monotonic()
            wake.append((woke - due) * 1000.0)
            os.write(device_fd, b"x" * 16)
            readable, _, _ = select.select([device_fd], [], [], 0.05)
            answered = time.monotonic()
            if readable:
                os.read(device_fd, 64)
            round_trip.append((answered - woke) * 1000.0)
            steal_now = _steal_ticks()
            steal.append(steal_now - steal_before)
            steal_before = steal_now
    finally:
        for helper in helpers:
            helper.kill()
        if request is not None:
            request.release()
        del keep
    rt, wk, st = np.asarray(round_trip), np.asarray(wake), np.asarray(steal) > 0
    slow = rt > WINDOW_MS
    near_steal = st | np.r_[False, st[:-1]]
    return {
        "link": link, "seconds": seconds, "round_trips": int(rt.size), "scheduling": scheduling,
        "cpu_awake": bool(request is not None and request.granted), "hogs": hogs, "hog_nice": hog_nice,
        "round_trip_ms": {"p50": float(np.percentile(rt, 50)), "p99": float(np.percentile(rt, 99)), "max": float(rt.max())},
        "over_window": int(slow.sum()),
        "over_window_with_steal": int((slow & near_steal).sum()),
        "steal_s": float(np.asarray(steal).sum() / os.sysconf("SC_CLK_TCK")) if hasattr(os, "sysconf") else 0.0,
        "device_wake_ms": {"p50": float(np.percentile(wk, 50)), "p99": float(np.percentile(wk, 99)), "max": float(wk.max())},
        "load_average_1min": os.getloadavg()[0],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=20.0)
    parser.add_argument("--link", choices=("pty", "socket"), default="pty")
    parser.add_argument("--hold-cpu-awake", action="store_true")
    parser.add_argument("--hogs", type=int, default=0)
    parser.add_argument("--hog-nice", type=int, default=19)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    report = measure(args.seconds, args.link, args.hold_cpu_awake, args.hogs, args.hog_nice)
    if args.json:
        print(json.dumps(report, indent=2))
        return
    rt, wk = report["round_trip_ms"], report["device_wake_ms"]
    print(f"{report['link']}, {report['round_trips']} round trips, {report['scheduling']}, "
          f"CPU awake {'held' if report['cpu_awake'] else 'not held'}, {report['hogs']} hog(s):")
    print(f"  round trip p50 {rt['p50']:.3f} / p99 {rt['p99']:.3f} / max {rt['max']:.2f} ms; "
          f"over {WINDOW_MS:g} ms: {report['over_window']} ({report['over_window_with_steal']} beside steal time; "
          f"{report['steal_s']:.2f} s stolen)")
    print(f"  device wake-up late p50 {wk['p50']:.3f} / p99 {wk['p99']:.3f} / max {wk['max']:.2f} ms")


if __name__ == "__main__":
    main()
