"""Default vs tuned collection-PID gains on the simulated population (``docs/pid-tuning.md``).

For every preset (P1..P5, D0), ``--draws`` random:SEED participants and the strong, laggy
actuator of ``plugins/simulated_leg/example-strong-actuator.toml`` on P1 and P3: the
tuning step (``kneeclinic tune``: relay test through the supervisor), then 60 s sessions
of the 0.20 Hz 90-120 degree sine, passive and active, over ``--seeds`` seeds, with the
default gains and with the tuned ones, through the real session path. Prints a Markdown
table: RMSE mean over seeds (degrees), sessions with a safety event, the test's duration
and knee range, and the tuned gains.

``--participants A,B,...`` adds participants of any kind on the simulator's own actuator
(a clinical preset, ``random:clinical:SEED``, a participant file), summarised on their own.

``--hardware`` adds devices the rule was never chosen on: each actuator of :data:`HARDWARE`
(pumps, motors, tubing and straps built differently from the simulator's) on each of the
``--hardware-draws`` random participants (by default random:10-13, draws that the rule's
choice did not see either).

    python benchmarks/tuning_table.py [--seeds 3] [--draws 5] [--duration 60] [--participants A,B] [--hardware [--hardware-draws 10:14]]
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np

from kneeclinic.plugins import PluginRegistry, load_plugins
from kneeclinic.session import SessionConfig, run_session
from kneeclinic.tuning.step import pid_defaults, run_tuning

STRONG = Path(__file__).resolve().parents[1] / "plugins" / "simulated_leg" / "example-strong-actuator.toml"
HARDWARE: dict[str, dict[str, float]] = {
    "strong": {"pump_fill_flow_lps": 1.2, "pump_vacuum_flow_lps": 1.05, "pump_spinup_s": 0.15,
               "pump_spindown_s": 0.12, "dead_volume_l": 0.8},  # example-strong-actuator.toml
    "weak pump": {"pump_fill_flow_lps": 0.25, "pump_vacuum_flow_lps": 0.22, "dead_volume_l": 0.15},
    "long tubing": {"dead_volume_l": 0.6, "pump_spinup_s": 0.10, "pump_spindown_s": 0.08},
    "fast pump": {"pump_fill_flow_lps": 1.0, "pump_vacuum_flow_lps": 0.9},
    "wide deadband": {"pump_deadband": 0.25, "pump_flow_exponent": 1.2},
    "slow motor": {"pump_spinup_s": 0.12, "pump_spindown_s": 0.10},
    "soft strap": {"strap_stiffness_nm_per_rad": 50.0, "dead_volume_l": 0.4},
}
"""Actuators built differently from the simulator's (every key: ``docs/simulated-participant.md``)."""


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--draws", type=int, default=5)
    parser.add_argument("--duration", type=float, default=60.0)
    parser.add_argument("--participants", default="", help="more participants, comma-separated (summarised apart)")
    parser.add_argument("--hardware", action="store_true", help="add every actuator of HARDWARE on other draws")
    parser.add_argument("--hardware-draws", default="10:14", help="random draws START:STOP for --hardware")
    args = parser.parse_args()
    registry = load_plugins()
    defaults = pid_defaults(registry)
    with tempfile.TemporaryDirectory() as tmp:
        actuators = Path(tmp) / "actuators"
        actuators.mkdir()
        plants, groups = plant_list(args, actuators)
        run_table(registry, defaults, plants, groups, args.seeds, args.duration, Path(tmp))


Plant = tuple[str, str, dict[str, str]]
"""A row's label, the participant, and the simulated leg's options."""


def plant_list(args: argparse.Namespace, folder: Path) -> tuple[list[Plant], dict[str, list[str]]]:
    """Every plant of the run, and the labels of each group the summary reports apart.

    Groups: ``population`` (the presets and draws), ``extra`` (``--participants``) and
    ``hardware`` (the strong presets and, with ``--hardware``, every actuator of
    :data:`HARDWARE`, whose parameter files are written into ``folder``).
    """
    population: list[Plant] = [(p, p, {}) for p in ("P1", "P2", "P3", "P4", "P5", "D0")]
    population += [(f"random:{s}", f"random:{s}", {}) for s in range(args.draws)]
    extra: list[Plant] = [(p.strip(), p.strip(), {}) for p in args.participants.split(",") if p.strip()]
    hardware: list[Plant] = [(f"{p} strong", p, {"params": str(STRONG)}) for p in ("P1", "P3")]
    if args.hardware:
        start, stop = (int(x) for x in args.hardware_draws.split(":"))
        for name, parameters in HARDWARE.items():
            params = folder / f"{name.replace(' ', '-')}.toml"
            params.write_text("[parameters]\n" + "".join(f"{k} = {v}\n" for k, v in parameters.items()))
            hardware += [(f"random:{s} {name}", f"random:{s}", {"params": str(params)}) for s in range(start, stop)]
    groups = {name: [label for label, _, _ in rows] for name, rows in
              (("population", population), ("extra", extra), ("hardware", hardware))}
    return population + extra + hardware, groups


def run_table(
    registry: PluginRegistry, defaults: dict[str, float], plants: list[Plant], groups: dict[str, list[str]],
    seeds: int, duration_s: float, tmp: Path,
) -> None:
    """Tune each plant, run its sessions with both gain sets, print the rows, then the summary."""
    print("| participant | gains | kp | ki | kd | passive RMSE | active RMSE | sessions tripped | test s | knee range deg |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    results: dict[str, dict[str, tuple[float, float, int]]] = {}
    """label -> gains name -> (passive RMSE, active RMSE, sessions tripped)"""
    for label, participant, options in plants:
        pid = label.replace(":", "-").replace(" ", "-")
        base = SessionConfig(participant=participant, participant_id=pid, plant_options=options, data_dir=tmp)
        tuning = run_tuning(registry, base)
        rows = [("default", defaults)]
        if tuning.accepted and tuning.gains is not None:
            rows.append(("tuned", tuning.gains.options()))
        for name, gains in rows:
            rmse: dict[str, list[float]] = {"passive": [], "active": []}
            tripped = 0
            for mode in ("passive", "active"):
                for seed in range(seeds):
                    config = SessionConfig(
                        participant=participant, participant_id=pid, plant_options=options, mode=mode,  # type: ignore[arg-type]
                        duration_s=duration_s, seed=seed, data_dir=tmp, controller_options=gains,
                    )
                    _, result = run_session(config, registry)
                    rmse[mode].append(result.rmse_deg)
                    tripped += result.safety_trips > 0
            results.setdefault(label, {})[name] = (float(np.mean(rmse["passive"])), float(np.mean(rmse["active"])), tripped)
            test = (f"{tuning.duration_s:.1f}", f"{tuning.knee_range_deg[0]:.1f}-{tuning.knee_range_deg[1]:.1f}")
            if name == "default":
                test = ("", "")
            status = name if name == "default" or tuning.accepted else f"refused: {tuning.reason}"
            print(f"| {label} | {status} | {gains['kp']:.4f} | {gains['ki']:.3f} | {gains['kd']:.4f} | "
                  f"{np.mean(rmse['passive']):.2f} | {np.mean(rmse['active']):.2f} | "
                  f"{tripped} of {2 * seeds} | {test[0]} | {test[1]} |", flush=True)
        if not tuning.accepted:
            print(f"| {label} | refused: {tuning.reason} | | | | | | | {tuning.duration_s:.1f} | |", flush=True)
    print_summary(results, groups)


def print_summary(results: dict[str, dict[str, tuple[float, float, int]]], groups: dict[str, list[str]]) -> None:
    """The population means, participants more than 10 % worse than the defaults, and trips on other hardware."""
    tuned = {label: r for label, r in results.items() if "tuned" in r}
    population, extra = groups["population"], groups["extra"]
    means = [("simulated population (presets and draws)", population)]
    if extra:
        means.append(("more participants (--participants)", extra))
    for title, labels in means:
        own = {label: tuned[label] for label in labels if label in tuned}
        if not own:
            continue
        for i, mode in enumerate(("passive", "active")):
            d = float(np.mean([r["default"][i] for r in own.values()]))
            t = float(np.mean([r["tuned"][i] for r in own.values()]))
            print(f"\n{title}, {mode}: default {d:.2f} deg, tuned {t:.2f} deg ({100 * (t / d - 1):+.0f}%)")
    refused_own = [label for label in population + extra if label in results and "tuned" not in results[label]]
    if refused_own:
        print(f"tests refused on the simulator's actuator: {len(refused_own)} {refused_own}")
    comparable = {label: r for label, r in tuned.items() if r["default"][2] == 0}
    worse = [f"{label} ({100 * (max(r['tuned'][0] / r['default'][0], r['tuned'][1] / r['default'][1]) - 1):+.0f}%)"
             for label, r in comparable.items()
             if r["tuned"][0] > 1.1 * r["default"][0] or r["tuned"][1] > 1.1 * r["default"][1]]
    print(f"\nmore than 10% worse than the default gains, of the {len(comparable)} plants where those never trip: "
          f"{len(worse)}{': ' + ', '.join(worse) if worse else ''}")
    trips_where_defaults_do_not = [label for label, r in comparable.items() if r["tuned"][2] > 0]
    print(f"tuned gains tripping where the default gains do not: {len(trips_where_defaults_do_not)} "
          f"{trips_where_defaults_do_not or ''}")
    other = {label: results[label] for label in groups["hardware"] if label in results}
    if other:
        refused = [label for label in other if "tuned" not in other[label]]
        print(f"other hardware ({len(other)} plants): default gains tripped on {sum(r['default'][2] > 0 for r in other.values())}, "
              f"tuned on {sum(r['tuned'][2] > 0 for r in other.values() if 'tuned' in r)}, tests refused {len(refused)}")

if __name__ == "__main__":
    main()
