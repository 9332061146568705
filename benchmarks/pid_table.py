"""The simulator's difficulty for the paper's PID: RMSE per preset, passive and active.

Runs the real `kneeclinic run` path (calibration, supervisor, EMG pipeline, HDF5) on
the 0.20 Hz 90-120 protocol for 60 s per session, over several seeds, and prints a
Markdown table beside the paper's Table II PID column.

    python benchmarks/pid_table.py [--seeds 5] [--duration 60]
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np

from kneeclinic.plugins import load_plugins
from kneeclinic.session import SessionConfig, run_session

PAPER_PID = {"P1": (5.6402, 1.4103), "P2": (2.3799, 1.3603), "P3": (3.0815, 1.5883), "P4": (2.2538, 1.7046), "P5": (2.1305, 1.6393)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--duration", type=float, default=60.0)
    args = parser.parse_args()
    registry = load_plugins()
    print("| preset | passive PID (sim) | paper | active PID (sim) | paper | safety events |")
    print("| --- | --- | --- | --- | --- | --- |")
    with tempfile.TemporaryDirectory() as tmp:
        for preset in ("P1", "P2", "P3", "P4", "P5", "D0"):
            cells = []
            trips = 0
            for mode in ("passive", "active"):
                rmse = []
                for seed in range(args.seeds):
                    config = SessionConfig(participant=preset, mode=mode, duration_s=args.duration, seed=seed,
                                           data_dir=Path(tmp))
                    _, result = run_session(config, registry)
                    rmse.append(result.rmse_deg)
                    trips += result.safety_trips
                cells.append(f"{np.mean(rmse):.2f} ± {np.std(rmse):.2f}")
            paper = PAPER_PID.get(preset, (float("nan"), float("nan")))
            print(f"| {preset} | {cells[0]} | {paper[0]:.2f} | {cells[1]} | {paper[1]:.2f} | {trips} |")


if __name__ == "__main__":
    main()
