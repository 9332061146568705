"""``kneeclinic bench``: can this computer run the 50 Hz loop with a wide margin?

Measures, on the simulated leg:
- per controller, the control tick's compute time (controller alone, and the whole
  host-side tick: EMG features, supervisor, controller, recording) as p50/p99/max;
- simulation speed: a full session (plant, EMG synthesis and processing, safety,
  HDF5 writing) as a multiple of real time.
Figures come from real sessions written to a temporary folder, seeded.
"""

from __future__ import annotations

import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from kneeclinic.api import PluginError
from kneeclinic.plugins import PluginRegistry
from kneeclinic.session import SessionConfig, run_session


@dataclass(frozen=True)
class Percentiles:
    p50_ms: float
    p99_ms: float
    max_ms: float

    @classmethod
    def of(cls, values_ms: np.ndarray) -> Percentiles:
        if values_ms.size == 0:
            return cls(float("nan"), float("nan"), float("nan"))
        return cls(
            float(np.percentile(values_ms, 50)), float(np.percentile(values_ms, 99)), float(np.max(values_ms))
        )

    def as_dict(self) -> dict[str, float]:
        return {"p50": self.p50_ms, "p99": self.p99_ms, "max": self.max_ms}


def bench(
    registry: PluginRegistry,
    *,
    participant: str = "P1",
    duration_s: float = 60.0,
    repeats: int = 3,
    seed: int = 0,
    controllers: list[str] | None = None,
) -> dict[str, Any]:
    """Run the benchmark and return its figures (one JSON-able dict)."""
    names = controllers or registry.names("controller")
    report: dict[str, Any] = {"participant": participant, "duration_s": duration_s, "repeats": repeats, "controllers": {}}
    speed: list[float] = []
    with tempfile.TemporaryDirectory(prefix="kneeclinic-bench-") as tmp:
        for name in names:
            controller_ms: list[np.ndarray] = []
            tick_ms: list[np.ndarray] = []
            try:
                for repeat in range(repeats):
                    config = SessionConfig(
                        participant=participant,
                        controller=name,
                        duration_s=duration_s,
                        seed=seed + repeat,
                        data_dir=Path(tmp),
                    )
                    _, result = run_session(config, registry)
                    controller_ms.append(result.controller_ms)
                    tick_ms.append(result.tick_ms)
                    if name == "pid":
                        speed.append(result.duration_s / result.wall_s)
            except PluginError as exc:
                report["controllers"][name] = {"skipped": str(exc)}
                continue
            report["controllers"][name] = {
                "controller_ms": Percentiles.of(np.concatenate(controller_ms)).as_dict(),
                "tick_ms": Percentiles.of(np.concatenate(tick_ms)).as_dict(),
                "budget_ms": 20.0,
            }
    if speed:
        report["simulation"] = {
            "realtime_factor_median": float(np.median(speed)),
            "realtime_factor_min": float(np.min(speed)),
            "what": f"{duration_s:.0f} s PID sessions: simulated leg with EMG synthesis, EMG processing, "
            "safety supervisor and HDF5 writing",
        }
    return report


def format_report(report: dict[str, Any]) -> str:
    lines = [f"control tick compute time, ms (participant {report['participant']}, "
             f"{report['repeats']} x {report['duration_s']:.0f} s sessions; budget 20 ms):"]
    lines.append(f"  {'controller':<16} {'ctrl p50':>9} {'ctrl p99':>9} {'ctrl max':>9} {'tick p50':>9} {'tick p99':>9} {'tick max':>9}")
    for name, row in report["controllers"].items():
        if "skipped" in row:
            lines.append(f"  {name:<16} skipped: {row['skipped']}")
            continue
        c, t = row["controller_ms"], row["tick_ms"]
        lines.append(
            f"  {name:<16} {c['p50']:9.4f} {c['p99']:9.4f} {c['max']:9.4f} {t['p50']:9.4f} {t['p99']:9.4f} {t['max']:9.4f}"
        )
    sim = report.get("simulation")
    if sim:
        lines.append(
            f"simulation speed: {sim['realtime_factor_median']:.0f}x real time (median; slowest {sim['realtime_factor_min']:.0f}x): {sim['what']}"
        )
    return "\n".join(lines)
