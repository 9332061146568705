"""PID, KMPC and the preview LQR side by side on the presets (60 s sessions, 0.20 Hz 90-120).

Uses the personalized models that `benchmarks/kmpc_table.py` trains and caches
(`<models>/<preset>-personal.h5`); prints a Markdown table of mean RMSE (degrees) over
the seeds, safety trips, and the LQR's worst controller tick p99.

    python benchmarks/kmpc_table.py --seeds 2          # trains and caches the models first
    python benchmarks/controller_comparison.py [--models /tmp/kmpc-tune] [--seeds 200 201]
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np

from kneeclinic.plugins import load_plugins
from kneeclinic.session import SessionConfig, run_session

CONTROLLERS = ("pid", "kmpc", "klqr")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--models", type=Path, default=Path("/tmp/kmpc-tune"))
    parser.add_argument("--seeds", type=int, nargs="+", default=[200, 201])
    args = parser.parse_args()
    registry = load_plugins()
    print("| preset | mode | PID | KMPC (default) | preview LQR | LQR tick p99 ms |")
    print("| --- | --- | --- | --- | --- | --- |")
    with tempfile.TemporaryDirectory() as tmp:
        for preset in ("P1", "P2", "P3", "P4", "P5"):
            model = args.models / f"{preset}-personal.h5"
            for mode in ("passive", "active"):
                cells = []
                for controller in CONTROLLERS:
                    rmse, trips, p99 = [], 0, []
                    for seed in args.seeds:
                        config = SessionConfig(participant=preset, mode=mode, controller=controller, duration_s=60.0,
                                               seed=seed, data_dir=Path(tmp),
                                               model_path=None if controller == "pid" else model)
                        _, result = run_session(config, registry)
                        rmse.append(result.rmse_deg)
                        trips += result.safety_trips
                        p99.append(result.tick_ms_p99)
                    cells.append((float(np.mean(rmse)), trips, max(p99)))
                shown = " | ".join(f"{m:.2f}" + (f" ({t} trips)" if t else "") for m, t, _ in cells)
                print(f"| {preset} | {mode} | {shown} | {cells[-1][2]:.3f} |", flush=True)


if __name__ == "__main__":
    main()
