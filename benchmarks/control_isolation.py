"""The paced loop under the worst a clinic laptop does: the TUI drawing and a training job at once.

Runs the real application headless (Textual's ``App.run_test``, 120x40), trains a Koopman
model in the application's own process meanwhile (a :class:`~kneeclinic.training_job.TrainingJob`
on one torch thread: the other core), and runs one live session from the live session
screen, switching to the patient view (a full-terminal redraw) and back every 20 s:

- ``--plant serial``: over the emulated serial link (``kneeclinic emulate`` on a
  pseudo-terminal, the device pacing the loop). Reports the commands the device got late
  (after its 8 ms window; it then holds the previous duty), from the emulator's own count,
  and the host's wait for each tick's frames;
- ``--plant simulated``: the simulated leg paced by the wall clock. Reports the loop's
  deadline slip (how late each tick woke).

``--isolation process|thread`` chooses where the loop runs (``KNEECLINIC_CONTROL_LOOP``;
the application's default for these sessions is its own process). The targets (issue 12):
0 late commands and a p99 slip under 1 ms over 10 minutes.

    python benchmarks/control_isolation.py [--minutes 10] [--plant serial|simulated]
        [--isolation process|thread] [--no-training] [--json]
    python benchmarks/control_isolation.py --estop-trials 20   # E-stop -> safe state shown, in ms
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import re
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np


def _stats(values: np.ndarray) -> dict[str, float]:
    if values.size == 0:
        return {"n": 0}
    return {"n": int(values.size), "p50": float(np.percentile(values, 50)), "p99": float(np.percentile(values, 99)),
            "max": float(values.max())}


def _steal_s() -> float:
    """CPU time the hypervisor took from this virtual machine so far (Linux ``/proc/stat``; 0 elsewhere)."""
    try:
        fields = Path("/proc/stat").read_text().splitlines()[0].split()
        return int(fields[8]) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return 0.0


def _start_emulator(participant: str) -> tuple[subprocess.Popen[str], str]:
    process = subprocess.Popen(  # the device: it asks for real-time scheduling itself, as the loop does
        [sys.executable, "-m", "kneeclinic.cli.main", "emulate", "--participant", participant],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    assert process.stdout is not None
    return process, process.stdout.readline().strip()


def _stop_emulator(process: subprocess.Popen[str]) -> dict[str, Any]:
    """SIGTERM the emulator and read its closing line: '... N commands, M late, ...'."""
    if process.poll() is None:
        os.kill(process.pid, signal.SIGTERM)
    _, err = process.communicate(timeout=10)
    summary = [line for line in err.splitlines() if " late, " in line]
    if not summary:
        raise RuntimeError(f"the emulator printed no summary: {err[-500:]}")
    counts: dict[str, Any] = {key: int(value) for value, key in re.findall(r"(\d+) (ticks|commands|late)", summary[-1])}
    late_at = re.search(r"late at device ticks \[([\d, ]*)\]", summary[-1])
    counts["late_at_ticks"] = [int(v) for v in late_at.group(1).split(",")] if late_at else []
    return counts


def _training_job(registry: Any, folder: Path, participant: str) -> Any:
    """A training job that runs until cancelled, on data collected here first (fast simulation)."""
    from kneeclinic.koopman.collection import collect_paper_sessions
    from kneeclinic.koopman.presets import preset
    from kneeclinic.training_job import TrainingJob

    paths = collect_paper_sessions(participant, folder / "collection", registry=registry, groups=2, duration_s=30.0,
                                   seed=0)
    config = replace(preset("paper"), max_epochs=100_000, patience=100_000, seed=0)
    job = TrainingJob(paths, [config], participant=participant, threads=1)
    job.start()
    return job


async def measure(args: argparse.Namespace, data_dir: Path) -> dict[str, Any]:
    from kneeclinic.calibration import measure_calibration, save_calibration
    from kneeclinic.plugins import load_plugins
    from kneeclinic.session import SessionConfig
    from kneeclinic.store.ids import DataLayout
    from kneeclinic.tui.app import KneeClinicApp
    from kneeclinic.tui.patient_view import PatientViewScreen
    from kneeclinic.tui.therapy import LiveSessionScreen

    registry = load_plugins()
    leg, _ = registry.make_plant("simulated-leg", {"participant": args.participant})
    save_calibration(measure_calibration(leg), DataLayout(data_dir).calibration_path(args.participant))
    seconds = args.minutes * 60.0
    training = None if args.no_training else _training_job(registry, data_dir, args.participant)
    emulator: subprocess.Popen[str] | None = None
    if args.plant == "serial":
        emulator, port = _start_emulator(args.participant)
        config = SessionConfig(participant=args.participant, plant="serial", plant_options={"port": port},
                               duration_s=seconds, data_dir=data_dir, stop_after_fault_s=None)
    else:
        config = SessionConfig(participant=args.participant, duration_s=seconds, realtime=True, speed=1.0,
                               data_dir=data_dir, stop_after_fault_s=None)
    app = KneeClinicApp(data_dir=data_dir, registry=registry)
    switches = 0
    try:
        async with app.run_test(size=(120, 40)) as pilot:
            screen = LiveSessionScreen(config, title="benchmark")
            await app.push_screen(screen)
            started = time.monotonic()
            steal_before = _steal_s()
            next_switch = started + 20.0
            while screen.session is None or not screen.session.done:
                await asyncio.sleep(0.05)
                now = time.monotonic()
                if now >= next_switch:
                    await pilot.press("v")  # patient view and back: the heaviest redraws
                    switches += 1
                    next_switch = now + 20.0
                if now - started > seconds + 60:
                    raise RuntimeError("the session did not end")
            if isinstance(app.screen, PatientViewScreen):
                await pilot.press("v")
            session = screen.session
            steal = _steal_s() - steal_before
            await pilot.pause()
    finally:
        device = _stop_emulator(emulator) if emulator is not None else None
        epochs = 0
        if training is not None:
            training.cancel()
            training.finished.wait(30)
            epochs = len(training.history[0])
    if session.result is None:
        raise RuntimeError(f"the session failed: {session.error}")
    result = session.result
    report: dict[str, Any] = {
        "plant": args.plant,
        "isolation": type(session).__name__,
        "minutes": args.minutes,
        "ticks": result.ticks,
        "status": result.status,
        "safety_events": [e.kind for e in result.events],
        "training_epochs_meanwhile": epochs,
        "view_switches": switches,
        "host_tick_ms": _stats(result.tick_ms),
        "controller_ms": _stats(result.controller_ms),
        "cpus": os.cpu_count(),
        "steal_s": round(steal, 2),
        "realtime": result.realtime,
        "load_average_1min": os.getloadavg()[0],
    }
    if device is not None:
        report["device"] = device
        report["late_commands"] = device.get("late", -1)
    else:
        slip = result.deadline_slip_ms[1:]  # tick 0 starts the clock
        report["deadline_slip_ms"] = _stats(slip)
        report["ticks_slipping_over_1ms"] = int((slip > 1.0).sum())
    return report


def estop_latency(trials: int, data_dir: Path) -> dict[str, Any]:
    """E-stop (the UI's call) until the UI's ring shows the safe state, ``trials`` times, re-arming between.

    What it measures is the whole path a key press takes: the pipe, the control process's
    listener, the supervisor, the next tick, the shared ring; at most one tick (20 ms) by design.
    """
    from kneeclinic.control_process import ProcessSession
    from kneeclinic.live import LiveBuffer
    from kneeclinic.plugins import load_plugins
    from kneeclinic.safety import SafetyState
    from kneeclinic.session import SessionConfig

    config = SessionConfig(participant="P1", duration_s=600.0, realtime=True, data_dir=data_dir, stop_after_fault_s=None)
    job = ProcessSession(config, load_plugins(), live=LiveBuffer(capacity=600))
    job.start()
    latencies: list[float] = []
    try:
        while job.live.snapshot().ticks < 100:
            time.sleep(0.01)
        for _ in range(trials):
            while job.live.snapshot().state is not SafetyState.ARMED:
                job.request_rearm()
                time.sleep(0.2)
            time.sleep(0.5)
            pressed = time.perf_counter()
            job.estop()
            while job.live.snapshot().state is not SafetyState.SAFE:
                time.sleep(0.0002)
            latencies.append((time.perf_counter() - pressed) * 1000.0)
    finally:
        job.end()
    return _stats(np.asarray(latencies))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--minutes", type=float, default=10.0)
    parser.add_argument("--plant", choices=("serial", "simulated"), default="serial")
    parser.add_argument("--isolation", choices=("process", "thread"), default="process")
    parser.add_argument("--participant", default="P1")
    parser.add_argument("--no-training", action="store_true")
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--keep", default="", help="write the data folder (session files) here and keep it")
    parser.add_argument("--estop-trials", type=int, default=0,
                        help="instead: E-stop a paced session N times and time each until the UI shows the safe state")
    args = parser.parse_args(argv)
    from kneeclinic.control_process import CONTROL_LOOP_ENV

    os.environ[CONTROL_LOOP_ENV] = args.isolation
    with tempfile.TemporaryDirectory(prefix="kneeclinic-isolation-") as tmp:
        if args.keep:
            tmp = str(Path(args.keep).absolute())
            Path(tmp).mkdir(parents=True, exist_ok=True)
        if args.estop_trials:
            report = {"estop_to_safe_in_ui_ms": estop_latency(args.estop_trials, Path(tmp))}
            print(json.dumps(report, indent=2))
            return 0
        report = asyncio.run(measure(args, Path(tmp)))
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        print(f"{report['plant']} for {report['minutes']:g} min, loop in {report['isolation']}: {report['ticks']} ticks, "
              f"{report['status']}, events: {report['safety_events'] or 'none'}")
        if "late_commands" in report:
            print(f"  device: {report['device']}  -> late commands: {report['late_commands']}")
        else:
            s = report["deadline_slip_ms"]
            print(f"  deadline slip ms: p50 {s['p50']:.3f}  p99 {s['p99']:.3f}  max {s['max']:.3f}  "
                  f"(ticks over 1 ms: {report['ticks_slipping_over_1ms']})")
        t = report["host_tick_ms"]
        print(f"  host tick ms: p50 {t['p50']:.3f}  p99 {t['p99']:.3f}  max {t['max']:.3f}")
        print(f"  meanwhile: {report['training_epochs_meanwhile']} training epochs, {report['view_switches']} view "
              f"switches; {report['cpus']} CPUs, load average {report['load_average_1min']:.1f} at the end")
    return 0


if __name__ == "__main__":
    sys.exit(main())
