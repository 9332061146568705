"""The control loop's deadline slip while the TUI redraws its live plots (a benchmark, not a test).

Runs the real application headless (Textual's ``App.run_test``), starts a session at
wall-clock speed on the simulated leg from the live session screen, switches to the
patient view halfway and back, and reports the loop's deadline slip (how late each
tick's wake-up was: ``SessionResult.deadline_slip_ms``), the controller's compute time
and how often the screen actually redrew. The target is a p99 slip under 2 ms.

    python benchmarks/tui_deadline.py [--seconds 30] [--controller pid] [--model FILE]
        [--size 120x40] [--switch-interval-ms 0.5] [--json]

``--switch-interval-ms`` sets the interpreter's GIL switch interval for the run (the
application's default is :data:`kneeclinic.tui.app.GIL_SWITCH_INTERVAL_S`); pass 5 to
measure Python's own default.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from kneeclinic.session import SessionConfig
from kneeclinic.tui.app import KneeClinicApp
from kneeclinic.tui.patient_view import PatientViewScreen
from kneeclinic.tui.therapy import LiveSessionScreen


def _stats(values: np.ndarray) -> dict[str, float]:
    if values.size == 0:
        return {"p50": float("nan"), "p99": float("nan"), "max": float("nan")}
    return {
        "p50": float(np.percentile(values, 50)),
        "p99": float(np.percentile(values, 99)),
        "max": float(values.max()),
    }


async def measure(args: argparse.Namespace, data_dir: Path) -> dict[str, object]:
    width, height = (int(v) for v in args.size.lower().split("x"))
    app = KneeClinicApp(data_dir=data_dir, gil_switch_interval_s=args.switch_interval_ms / 1000.0)
    config = SessionConfig(
        participant=args.participant,
        controller=args.controller,
        model_path=Path(args.model) if args.model else None,
        duration_s=args.seconds,
        realtime=True,
        speed=1.0,
        data_dir=data_dir,
        stop_after_fault_s=None,
    )
    redraws = 0
    async with app.run_test(size=(width, height)) as pilot:
        screen = LiveSessionScreen(config, title="benchmark")
        original = screen.refresh_view

        def counted() -> None:
            nonlocal redraws
            redraws += 1
            original()

        screen.refresh_view = counted  # type: ignore[method-assign]
        await app.push_screen(screen)
        started = time.monotonic()
        ui_cpu_start = time.thread_time()  # this is the UI's thread: Textual's event loop runs here
        switched = False
        while screen.session is None or not screen.session.done:
            await asyncio.sleep(0.05)
            elapsed = time.monotonic() - started
            if not switched and elapsed > args.seconds / 3:
                await pilot.press("v")  # the patient view redraws the whole terminal
                switched = True
            if switched and isinstance(app.screen, PatientViewScreen) and elapsed > 2 * args.seconds / 3:
                await pilot.press("v")
            if elapsed > args.seconds + 30:
                raise RuntimeError("the session did not end")
        wall = time.monotonic() - started
        ui_cpu = time.thread_time() - ui_cpu_start
        session = screen.session
        await pilot.pause()
    if session.result is None:
        raise RuntimeError(f"the session failed: {session.error}")
    result = session.result
    slip = result.deadline_slip_ms[1:]  # tick 0 is the clock's start
    return {
        "controller": args.controller,
        "seconds": args.seconds,
        "terminal": args.size,
        "gil_switch_interval_ms": args.switch_interval_ms,
        "ticks": result.ticks,
        "status": result.status,
        "deadline_slip_ms": _stats(slip),
        "late_ticks_over_2ms": int((slip > 2.0).sum()),
        "controller_ms": _stats(result.controller_ms),
        "tick_ms": _stats(result.tick_ms),
        "clinician_view_redraws_per_s": redraws / max(wall, 1e-9),
        "ui_thread_cpu_percent": 100.0 * ui_cpu / max(wall, 1e-9),
        "cpus": os.cpu_count(),
        "load_average_1min": os.getloadavg()[0],
        "safety_events": [e.kind for e in result.events],
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=30.0)
    parser.add_argument("--controller", default="pid")
    parser.add_argument("--model", default="")
    parser.add_argument("--participant", default="P1")
    parser.add_argument("--size", default="120x40")
    parser.add_argument("--switch-interval-ms", type=float, default=0.5)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        report = asyncio.run(measure(args, Path(tmp)))
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        s = report["deadline_slip_ms"]
        c = report["controller_ms"]
        print(f"{report['controller']} for {report['seconds']:g} s at {report['terminal']}, "
              f"GIL switch interval {report['gil_switch_interval_ms']:g} ms: {report['ticks']} ticks, {report['status']}")
        print(f"  deadline slip ms: p50 {s['p50']:.3f}  p99 {s['p99']:.3f}  max {s['max']:.3f}  "
              f"(ticks over 2 ms: {report['late_ticks_over_2ms']})")
        print(f"  controller ms:    p50 {c['p50']:.3f}  p99 {c['p99']:.3f}  max {c['max']:.3f}")
        print(f"  clinician view redraws: {report['clinician_view_redraws_per_s']:.1f} per s; UI thread CPU "
              f"{report['ui_thread_cpu_percent']:.0f}%; safety events: {report['safety_events'] or 'none'}")
        print(f"  this computer: {report['cpus']} CPUs, load average {report['load_average_1min']:.1f} at the end")
    return 0


if __name__ == "__main__":
    sys.exit(main())
