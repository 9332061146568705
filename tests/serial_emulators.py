"""Running the device emulator for tests: in a thread of the test process, or as ``kneeclinic emulate``."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

from kneeclinic.calibration import measure_calibration, save_calibration
from kneeclinic.link.emulator import DeviceEmulator
from kneeclinic.link.faults import FaultPlan
from kneeclinic.link.pty_port import PtyPort
from kneeclinic.plugins import PluginRegistry
from kneeclinic.protocols import load_protocol
from kneeclinic.store.ids import DataLayout


@dataclass
class RunningEmulator:
    emulator: DeviceEmulator
    path: str
    thread: threading.Thread


@contextmanager
def emulator_thread(
    registry: PluginRegistry, *, participant: str = "P1", faults: FaultPlan | None = None,
    hard_limits_deg: tuple[float, float] | None = None,
) -> Iterator[RunningEmulator]:
    """An emulator on a fresh pty, served by a daemon thread until the block ends."""
    plant, _ = registry.make_plant("simulated-leg", {"participant": participant})
    emulator = DeviceEmulator(
        plant,
        faults=faults,
        resolve_reference=lambda name: load_protocol(name, registry),
        hard_limits_deg=hard_limits_deg or plant.hard_limits_deg,
    )
    port = PtyPort.open()
    stop = threading.Event()
    thread = threading.Thread(target=emulator.serve, args=(port.master_fd, stop), daemon=True)
    thread.start()
    try:
        yield RunningEmulator(emulator, port.path, thread)
    finally:
        stop.set()
        thread.join(2.0)
        port.close()


@contextmanager
def emulator_process(*args: str, participant: str = "P1") -> Iterator[tuple[subprocess.Popen[str], str]]:
    """``kneeclinic emulate`` in a subprocess; yields it and the device path from its first line."""
    process = subprocess.Popen(
        [sys.executable, "-m", "kneeclinic.cli.main", "emulate", "--participant", participant, "--quiet", *args],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    try:
        assert process.stdout is not None
        path = process.stdout.readline().strip()
        assert path.startswith("/dev/"), process.stderr.read() if process.stderr else path
        yield process, path
    finally:
        if process.poll() is None:
            os.kill(process.pid, signal.SIGTERM)
        try:
            process.wait(5)
        except subprocess.TimeoutExpired:
            os.kill(process.pid, signal.SIGKILL)
            process.wait(5)


def store_calibration(registry: PluginRegistry, data_dir: Path, participant: str = "P1") -> None:
    """Calibrate once on the simulated leg (fast) so a serial session does not spend 13 s doing it in real time."""
    plant, _ = registry.make_plant("simulated-leg", {"participant": participant})
    save_calibration(measure_calibration(plant), DataLayout(data_dir).calibration_path(participant))


def wait_for(predicate, timeout_s: float = 5.0) -> bool:  # type: ignore[no-untyped-def]
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.01)
    return False
