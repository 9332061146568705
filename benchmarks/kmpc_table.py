"""The paper's Table II as measured here: KMPC vs PID on P1..P5, passive and active.

Trains (or loads from ``--models``) one personalized Koopman model per preset with the
``personal`` training preset (the paper's 5 passive + 5 active 60 s PID collection
groups, seeds 0..9), then runs PID and KMPC (the ``paper`` preset and the ``default``
preset) on the 0.20 Hz 90-120 protocol through the real session path, on seeds that
the collection did not use (``--first-seed``, default 100, then 101, ...). Prints a Markdown Table II (mean RMSE and
the reduction against PID), safety events, and the KMPC tick time p50/p99 per QP
solver (OSQP and DAQP solve the same QPs: same sessions, same models).

    python benchmarks/kmpc_table.py [--models /tmp/kmpc-tune] [--seeds 2] [--duration 60]
    python benchmarks/kmpc_table.py --sweep [--sweep-presets P1 P2 P3] [--seeds 2] [--duration 30]

``--sweep`` instead measures horizon x r (then rate and terminal weight at the best
pair) in passive mode, which is how the ``default`` preset was chosen (docs/kmpc.md).
Training takes ~1-2 min per participant on 2 cores; cached models are reused.
"""

from __future__ import annotations

import argparse
import itertools
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from kneeclinic.plugins import PluginRegistry, load_plugins
from kneeclinic.session import SessionConfig, run_session

PRESETS = ("P1", "P2", "P3", "P4", "P5")
PROTOCOL = "sine-0.20hz-90-120"
# The paper's Table II PID column, RMSE in degrees: (passive, active) (as in benchmarks/pid_table.py).
# The paper's KMPC column is not reproduced in this repository; issue 4 quotes its mean
# passive reduction against PID as 40%.
PAPER_PID = {"P1": (5.6402, 1.4103), "P2": (2.3799, 1.3603), "P3": (3.0815, 1.5883), "P4": (2.2538, 1.7046), "P5": (2.1305, 1.6393)}
PAPER_PASSIVE_REDUCTION = 0.40


def model_path(models: Path, participant: str, registry: PluginRegistry) -> Path:
    """The cached personalized model for ``participant``, trained on first use."""
    path = models / f"{participant}-personal.h5"
    if path.exists():
        return path
    from kneeclinic.koopman.collection import collect_paper_sessions
    from kneeclinic.koopman.model_file import save_model
    from kneeclinic.koopman.pipeline import train_from_sessions
    from kneeclinic.koopman.presets import preset

    start = time.perf_counter()
    paths = collect_paper_sessions(participant, models / f"data-{participant}", registry=registry)
    trained = train_from_sessions(paths, preset("personal"), participant=participant, threads=2)
    models.mkdir(parents=True, exist_ok=True)
    save_model(trained.model, path)
    print(f"<!-- trained {participant} in {time.perf_counter() - start:.0f} s -> {path} -->", flush=True)
    return path


def session(registry: PluginRegistry, data_dir: Path, participant: str, mode: str, seed: int, duration: float,
            controller: str = "pid", model: Path | None = None, options: dict[str, Any] | None = None) -> dict[str, Any]:
    config = SessionConfig(participant=participant, mode=mode, controller=controller,  # type: ignore[arg-type]
                           controller_options=dict(options or {}), model_path=model, protocol=PROTOCOL,
                           duration_s=duration, seed=seed, data_dir=data_dir)
    _, result = run_session(config, registry)
    ms = np.asarray(result.controller_ms, dtype=float)
    ms = ms[np.isfinite(ms) & (ms > 0)]
    return {"rmse": float(result.rmse_deg), "trips": int(result.safety_trips), "ms": ms}


def table(args: argparse.Namespace, registry: PluginRegistry, data_dir: Path) -> None:
    seeds = [args.first_seed + i for i in range(args.seeds)]
    kmpc = {"paper": {"preset": "paper"}, "default": {"preset": "default"}}
    solvers = ("osqp", "daqp")
    rows: dict[tuple[str, str, str], list[float]] = {}
    trips: dict[tuple[str, str], int] = {}
    ticks: dict[tuple[str, str], list[np.ndarray]] = {}
    for participant in args.presets:
        model = model_path(args.models, participant, registry)
        for mode in ("passive", "active"):
            for seed in seeds:
                r = session(registry, data_dir, participant, mode, seed, args.duration)
                rows.setdefault((participant, mode, "pid"), []).append(r["rmse"])
                trips[("pid", mode)] = trips.get(("pid", mode), 0) + r["trips"]
                for name, options in kmpc.items():
                    for solver in solvers:
                        r = session(registry, data_dir, participant, mode, seed, args.duration, "kmpc", model,
                                    {**options, "solver": solver})
                        ticks.setdefault((name, solver), []).append(r["ms"])
                        if solver == "osqp":  # RMSE and trips from OSQP (DAQP's agree to round-off; checked below)
                            rows.setdefault((participant, mode, name), []).append(r["rmse"])
                            trips[(name, mode)] = trips.get((name, mode), 0) + r["trips"]
                        else:
                            rows.setdefault((participant, mode, name + "-daqp"), []).append(r["rmse"])

    def mean(key: tuple[str, str, str]) -> float:
        return float(np.mean(rows[key]))

    print(f"\n### Table II as measured ({args.duration:.0f} s sessions, seeds {seeds}, {PROTOCOL}; RMSE in degrees)\n")
    print("| preset | mode | PID | KMPC paper | vs PID | KMPC default | vs PID | paper's PID |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    summary: dict[tuple[str, str], list[float]] = {}
    for mode_index, mode in enumerate(("passive", "active")):
        for participant in args.presets:
            pid, paper, default = (mean((participant, mode, c)) for c in ("pid", "paper", "default"))
            pp = PAPER_PID[participant][mode_index]
            for name, value in (("pid", pid), ("paper", paper), ("default", default), ("pub-pid", pp)):
                summary.setdefault((mode, name), []).append(value)
            print(f"| {participant} | {mode} | {pid:.2f} | {paper:.2f} | {100 * (1 - paper / pid):+.0f}% | {default:.2f} | "
                  f"{100 * (1 - default / pid):+.0f}% | {pp:.2f} |")
        s = {name: float(np.mean(summary[(mode, name)])) for name in ("pid", "paper", "default", "pub-pid")}
        print(f"| **mean** | {mode} | {s['pid']:.2f} | {s['paper']:.2f} | {100 * (1 - s['paper'] / s['pid']):+.0f}% | "
              f"{s['default']:.2f} | {100 * (1 - s['default'] / s['pid']):+.0f}% | {s['pub-pid']:.2f} |")
    print(f"\n(vs PID: RMSE reduction against PID; positive = KMPC better. The paper: mean passive "
          f"reduction {100 * PAPER_PASSIVE_REDUCTION:.0f}%.)\n")
    print("Targets (default preset): ", end="")
    passive_better = sum(mean((p, "passive", "default")) < mean((p, "passive", "pid")) for p in args.presets)
    active_better = sum(mean((p, "active", "default")) < mean((p, "active", "pid")) for p in args.presets)
    mp = 1 - np.mean([mean((p, "passive", "default")) for p in args.presets]) / np.mean(
        [mean((p, "passive", "pid")) for p in args.presets])
    print(f"passive below PID {passive_better}/{len(args.presets)}, mean passive reduction {100 * mp:.0f}% "
          f"(target >= 35%), active below PID {active_better}/{len(args.presets)} (target >= 4)\n")
    print("| controller | passive safety trips | active safety trips |")
    print("| --- | --- | --- |")
    for name in ("pid", "paper", "default"):
        print(f"| {name} | {trips.get((name, 'passive'), 0)} | {trips.get((name, 'active'), 0)} |")
    print("\nThe same sessions with DAQP instead of OSQP (mean RMSE; the closed loop amplifies round-off differences):\n")
    print("| preset | solver | passive | active |")
    print("| --- | --- | --- | --- |")
    for name, solver in itertools.product(kmpc, solvers):
        key = name if solver == "osqp" else name + "-daqp"
        cells = [float(np.mean([mean((p, m, key)) for p in args.presets])) for m in ("passive", "active")]
        print(f"| {name} | {solver} | {cells[0]:.2f} | {cells[1]:.2f} |")
    print("\n### KMPC controller time per tick (ms, all ticks of the sessions above)\n")
    print("| preset | solver | p50 | p99 | max | RMSE max abs diff vs OSQP |")
    print("| --- | --- | --- | --- | --- | --- |")
    for name, solver in itertools.product(kmpc, solvers):
        ms = np.concatenate(ticks[(name, solver)])
        if solver == "osqp":
            diff = 0.0
        else:
            diff = max(abs(a - b) for p in args.presets for m in ("passive", "active")
                       for a, b in zip(rows[(p, m, name)], rows[(p, m, name + "-daqp")]))
        print(f"| {name} | {solver} | {np.percentile(ms, 50):.3f} | {np.percentile(ms, 99):.3f} | {ms.max():.3f} | {diff:.3g} |")


def sweep(args: argparse.Namespace, registry: PluginRegistry, data_dir: Path) -> None:
    presets = args.sweep_presets
    models = {p: model_path(args.models, p, registry) for p in presets}
    seeds = [args.first_seed + i for i in range(args.seeds)]
    pid = {p: float(np.mean([session(registry, data_dir, p, "passive", seed, args.duration)["rmse"] for seed in seeds]))
           for p in presets}

    def measure(options: dict[str, Any]) -> tuple[list[float], int, float]:
        out, trips, p99 = [], 0, 0.0
        for p in presets:
            per_seed = []
            for seed in seeds:
                r = session(registry, data_dir, p, "passive", seed, args.duration, "kmpc", models[p],
                            {"solver": "daqp", **options})
                per_seed.append(r["rmse"])
                trips += r["trips"]
                p99 = max(p99, float(np.percentile(r["ms"], 99)) if r["ms"].size else 0.0)
            out.append(float(np.mean(per_seed)))
        return out, trips, p99

    header = "| horizon | r | rate | terminal | " + " | ".join(presets) + " | mean | vs PID | trips | tick p99 ms |"
    print(f"\n### Passive sweep ({args.duration:.0f} s, mean of seeds {seeds}, q = 1, DAQP)\n")
    print(header)
    print("| " + " | ".join(["---"] * (header.count("|") - 1)) + " |")
    print("| PID | | | | " + " | ".join(f"{pid[p]:.2f}" for p in presets) + f" | {np.mean(list(pid.values())):.2f} | | | |")
    pid_mean = float(np.mean(list(pid.values())))
    results: list[tuple[float, dict[str, Any]]] = []

    def row(options: dict[str, Any]) -> float:
        rmse, trips, p99 = measure(options)
        m = float(np.mean(rmse))
        print(f"| {options['horizon']} | {options['r']:g} | {options.get('rate', 0.0):g} | "
              f"{options.get('terminal_weight', 1.0):g} | " + " | ".join(f"{x:.2f}" for x in rmse)
              + f" | {m:.2f} | {100 * (1 - m / pid_mean):+.0f}% | {trips} | {p99:.3f} |", flush=True)
        results.append((m + (100.0 if trips else 0.0), options))
        return m

    for horizon, r in itertools.product(args.horizons, args.rs):
        row({"horizon": horizon, "r": r})
    best = dict(min(results, key=lambda t: t[0])[1])
    for rate, terminal in itertools.product(args.rates, args.terminals):
        if rate == 0.0 and terminal == 1.0:
            continue
        row({**best, "rate": rate, "terminal_weight": terminal})
    print(f"\nbest: {min(results, key=lambda t: t[0])[1]}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--models", type=Path, default=Path("/tmp/kmpc-tune"), help="where personalized models are cached")
    parser.add_argument("--presets", nargs="+", default=list(PRESETS))
    parser.add_argument("--seeds", type=int, default=2)
    parser.add_argument("--duration", type=float, default=60.0)
    parser.add_argument("--first-seed", type=int, default=100, help="session seeds first-seed, first-seed + 1, ...")
    parser.add_argument("--sweep", action="store_true", help="the passive horizon/weight sweep instead of Table II")
    parser.add_argument("--sweep-presets", nargs="+", default=["P1", "P2", "P3"])
    parser.add_argument("--horizons", nargs="+", type=int, default=[10, 20, 30, 40, 50])
    parser.add_argument("--rs", nargs="+", type=float, default=[0.25, 0.01, 0.001, 0.0])
    parser.add_argument("--rates", nargs="+", type=float, default=[0.0, 0.003, 0.01, 0.03, 0.1])
    parser.add_argument("--terminals", nargs="+", type=float, default=[1.0, 10.0, 30.0])
    args = parser.parse_args()
    registry = load_plugins()
    with tempfile.TemporaryDirectory() as tmp:
        (sweep if args.sweep else table)(args, registry, Path(tmp))


if __name__ == "__main__":
    main()
