"""Personalized Koopman models on P1..P5: held-out prediction errors, EMG ablation, timings.

For each participant: the paper's collection (5 passive + 5 active PID groups of 60 s on
sine-0.20hz-90-120, seeds 0-9) trains the models (validation split by session inside);
four more sessions (2 passive, 2 active, seeds 100-103) that no model ever saw are the
held-out test set. For each preset, an EMG and a no-EMG model are trained and evaluated
on the test sessions (all, passive only, active only), beside EDMDc fitted on the same
training sessions with the same encoder input. Also: the paper preset's training time on
this machine, and the numpy lift's time per sample.

    python benchmarks/koopman_report.py [--participants P1 P2 ...] [--presets paper personal]
                                        [--threads 2] [--json OUT.json]

Prints Markdown tables (the ones in docs/koopman.md).
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
import timeit
from pathlib import Path
from typing import Any

import numpy as np
import torch

from kneeclinic.koopman.collection import collect_paper_sessions
from kneeclinic.koopman.dataset import load_sessions, make_windows
from kneeclinic.koopman.evaluation import rmse_by_step
from kneeclinic.koopman.pipeline import fit_edmdc_on, train_from_sessions
from kneeclinic.koopman.presets import DEFAULT_PRESET, preset
from kneeclinic.plugins import load_plugins

STEPS = (1, 8, 16)


def _steps(by_step: np.ndarray) -> list[float]:
    return [float(by_step[k - 1]) for k in STEPS]


def evaluate_participant(participant: str, presets: list[str], root: Path, threads: int, registry: Any) -> dict[str, Any]:
    train_paths = collect_paper_sessions(participant, root / "train", registry=registry, seed=0)
    test_paths = collect_paper_sessions(participant, root / "test", registry=registry, groups=2, seed=100)
    out: dict[str, Any] = {"participant": participant, "presets": {}}
    for name in presets:
        entry: dict[str, Any] = {}
        no_emg_model = None
        for emg in (False, True):  # no-EMG first: a nested preset starts the EMG model from it
            config = preset(name).replace(emg=emg)
            init = no_emg_model if emg and config.nested else None
            trained = train_from_sessions(train_paths, config, participant=participant, threads=threads, init=init)
            if not emg:
                no_emg_model = trained.model
            spec = trained.model.spec
            test = load_sessions(test_paths, participant=participant)
            modes = {"all": None, "passive": "passive", "active": "active"}
            edmd = fit_edmdc_on(
                load_sessions(train_paths, participant=participant), spec,
                [i for i, p in enumerate(train_paths) if p.name in {s.path.name for s in trained.train_sessions}],
            )
            result: dict[str, Any] = {
                "train_seconds": trained.train_seconds,
                "epochs": trained.epochs_run,
                "best_epoch": trained.best_epoch,
                "delta": trained.delta,
                "val_rmse_deg_by_step": trained.val_rmse_deg_by_step,
            }
            for label, mode in modes.items():
                idx = [i for i, s in enumerate(test) if mode is None or s.mode == mode]
                windows = make_windows(test, spec, indices=idx)
                result[f"test_{label}"] = [float(v) for v in rmse_by_step(trained.model, windows)]
                result[f"edmdc_test_{label}"] = [float(v) for v in rmse_by_step(edmd, windows)]
            state = trained.model.encoder_input(np.full(spec.angle_history, 100.0), np.zeros(spec.duty_history))
            trained.model.lift(state)
            n = 20000
            result["lift_us"] = 1e6 * min(timeit.repeat(lambda: trained.model.lift(state), number=n, repeat=3)) / n
            entry["emg" if emg else "no_emg"] = result
            print(f"  {participant} {name} emg={emg}: test16 {result['test_all'][-1]:.3f} deg, "
                  f"{trained.epochs_run} epochs, {trained.train_seconds:.1f} s", flush=True)
        out["presets"][name] = entry
    return out


def markdown(results: list[dict[str, Any]], presets: list[str]) -> str:
    lines: list[str] = []
    for name in presets:
        lines.append(f"\n### Preset `{name}`: held-out test RMSE (deg) at steps 1 / 8 / 16\n")
        lines.append("| participant | EMG (all) | no EMG (all) | EDMDc EMG (all) | EMG (active) | no EMG (active) | active gain at 16 | EMG (passive) | no EMG (passive) | EMG < no-EMG at every step |")
        lines.append("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
        for r in results:
            e, n = r["presets"][name]["emg"], r["presets"][name]["no_emg"]
            fmt = lambda v: " / ".join(f"{x:.2f}" for x in _steps(np.asarray(v)))  # noqa: E731
            gain = 100 * (1 - e["test_active"][-1] / n["test_active"][-1])
            every = all(a < b for a, b in zip(e["test_all"], n["test_all"]))
            lines.append(
                f"| {r['participant']} | {fmt(e['test_all'])} | {fmt(n['test_all'])} | {fmt(e['edmdc_test_all'])} | "
                f"{fmt(e['test_active'])} | {fmt(n['test_active'])} | {gain:.0f}% | {fmt(e['test_passive'])} | "
                f"{fmt(n['test_passive'])} | {'yes' if every else 'no'} |"
            )
        lines.append("\n| participant | EMG: epochs (best) / train s / delta | no EMG: epochs (best) / train s | lift us |")
        lines.append("| --- | --- | --- | --- |")
        for r in results:
            e, n = r["presets"][name]["emg"], r["presets"][name]["no_emg"]
            lines.append(
                f"| {r['participant']} | {e['epochs']} ({e['best_epoch']}) / {e['train_seconds']:.1f} / {e['delta']} | "
                f"{n['epochs']} ({n['best_epoch']}) / {n['train_seconds']:.1f} | {e['lift_us']:.1f} |"
            )
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--participants", nargs="+", default=["P1", "P2", "P3", "P4", "P5"])
    parser.add_argument("--presets", nargs="+", default=["paper", DEFAULT_PRESET])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--json", type=Path, help="also write every figure to this JSON file")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    registry = load_plugins()
    started = time.perf_counter()
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        for participant in args.participants:
            results.append(evaluate_participant(participant, args.presets, Path(tmp) / participant, args.threads, registry))
    print(markdown(results, args.presets))
    print(f"\n(total {time.perf_counter() - started:.0f} s, torch threads {args.threads})")
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
