"""The study report: ``report.md`` with tables, paired statistics, the paper's findings, and figures.

The tables and findings come from ``summary.json`` (:mod:`kneeclinic.study.analysis`);
the figures that need more than the summary read the study's own files: per-tick
tracking errors and compute times from the session files, and predicted-vs-measured
examples from each EMG model on its held-out collection sessions.
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from kneeclinic.koopman.dataset import DatasetError, load_sessions, make_windows
from kneeclinic.koopman.evaluation import example_trajectories
from kneeclinic.koopman.model_file import ModelFileError, load_model
from kneeclinic.safety import SafetyLimits
from kneeclinic.store.reader import SessionFile, SessionFileError
from kneeclinic.study import analysis, cohort_tables, figures
from kneeclinic.study.plan import ModelKey, StudyPlan

FIGURES = "figures"
FIGURE_PARTICIPANTS = 6
"""How many participants a per-participant figure shows for a large cohort (:mod:`kneeclinic.study.cohort_tables`)."""


def _f(value: Any, digits: int = 2) -> str:
    return f"{value:.{digits}f}" if isinstance(value, (int, float)) and math.isfinite(value) else "n/a"


def _p(value: float | None) -> str:
    if value is None:
        return "n/a"
    return "< 0.001" if value < 0.001 else f"{value:.3f}"


def _table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> list[str]:
    lines = ["| " + " | ".join(header) + " |", "| " + " | ".join("---" for _ in header) + " |"]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return lines + [""]


def _session_columns(out: Path, runs: Sequence[Mapping[str, Any]]) -> list[tuple[Mapping[str, Any], NDArray[np.float64], NDArray[np.float64]]]:
    """For each readable run: the run, its tracking errors over armed ticks, and its controller compute times."""
    columns = []
    for run in runs:
        try:
            with SessionFile.open(out / run["file"]) as session:
                control = session.control
        except (SessionFileError, OSError):
            continue
        error = control["angle_deg"] - control["reference_deg"]
        keep = np.isfinite(error) & (control["safety_state"] == 0)
        ms = control.get("controller_ms", np.empty(0))
        columns.append((run, error[keep], ms[np.isfinite(ms)]))
    return columns


def _examples(summary: Mapping[str, Any], plan: StudyPlan, out: Path, only: set[str]) -> dict[str, list[dict[str, Any]]]:
    """Four held-out windows per participant's EMG model (for the participants in ``only``), measured vs predicted."""
    examples: dict[str, list[dict[str, Any]]] = {}
    for entry in summary["models"]:
        if not entry["emg"] or entry["role"] != "personalized" or not entry["val_sessions"]:
            continue
        if entry["participant"] not in only:
            continue
        trained_on = plan.model_job(ModelKey(entry["participant"], True)).sessions
        held_out = [out / f for f in trained_on if f.name in set(entry["val_sessions"])]
        try:
            model = load_model(out / entry["file"])
            sessions = load_sessions(held_out, spec=model.spec)
        except (ModelFileError, DatasetError, OSError):
            continue
        windows = make_windows(sessions, model.spec)
        examples[entry["participant"]] = [e.to_dict() for e in example_trajectories(model, windows)]
    return examples


def _runs_line(runs: Sequence[Mapping[str, Any]]) -> str:
    """How the folder came to be: the first run's wall time, and any resumed runs."""
    if not runs:
        return "no run log"
    first = runs[0]
    workers = f"on Dask ({first['dask']}, {first['jobs']} workers)" if first.get("dask") else f"with {first['jobs']} job(s)"
    line = f"first run {first['started_at']}, {_f(first['wall_s'], 0)} s {workers}"
    if len(runs) > 1:
        line += f"; {len(runs) - 1} later run(s) resumed it ({_f(sum(r['wall_s'] for r in runs[1:]), 0)} s in all)"
    return line


def _collection_safety_line(collection: Sequence[Mapping[str, Any]]) -> str:
    """Whether the collection controller ran safely on every participant: events and unfinished sessions, by participant."""
    events = sum(int(r.get("safety_events") or 0) for r in collection)
    line = f"- Safety events in collection sessions: {events} (sessions with any: {sum(1 for r in collection if r.get('safety_events'))})"
    by_participant: dict[str, list[int]] = defaultdict(lambda: [0, 0, 0])
    for r in collection:
        counts = by_participant[str(r.get("participant"))]
        counts[0] += 1
        counts[1] += 1 if r.get("safety_events") else 0
        counts[2] += 1 if r.get("status") != "completed" else 0
    troubled = [f"{pid}: {n_events} of {n} with events, {n_unfinished} not completed"
                for pid, (n, n_events, n_unfinished) in by_participant.items() if n_events or n_unfinished]
    return line + (f"; {'; '.join(troubled)}" if troubled else "")


def write_report(summary: Mapping[str, Any], plan: StudyPlan, out: Path) -> Path:
    """Write ``report.md`` and ``figures/*.png`` into ``out``; returns the report's path."""
    fig_dir = out / FIGURES
    lines: list[str] = []
    study = summary["study"]
    people = analysis.participants_of(summary)
    controller = analysis.model_controller(summary) or "kmpc"
    baseline = analysis.baseline_controller(summary) or "pid"
    protocol = analysis.reference_protocol(summary)

    wide = cohort_tables.is_wide(len(people))
    # in a large cohort, the per-participant figures show the first few participants only
    shown = set(people[:FIGURE_PARTICIPANTS]) if wide else set(people)
    figure_note = (
        [f"(Per-participant figures show the first {FIGURE_PARTICIPANTS} of the {len(people)} participants; every "
         "participant's numbers are in the tables' CSV files.)", ""] if wide else []
    )

    def table(header: Sequence[str], rows: Sequence[Sequence[str]], name: str, key_columns: int = 1) -> list[str]:
        """Every row for a small cohort; for a large one a summary, the rows in ``tables/<name>.csv``."""
        if wide:
            return cohort_tables.summarised_table(header, rows, name, out, key_columns=key_columns)
        return _table(header, rows)

    lines += [f"# Study report: {study['name']}", ""]
    if study.get("description"):
        lines += [study["description"], ""]
    lines += [
        f"- Participants: {cohort_tables.participants_line(people)}; non-personalized model from: {study.get('non_personalized') or 'none'}",
        f"- Training preset: `{study['training_preset']}`; study seed {study['seed']}; study file sha256 `{study['sha256'][:12]}`",
        f"- Evaluation sessions: {len(summary['runs'])} of {summary['planned']['runs']} planned; "
        f"models: {len(summary['models'])} of {summary['planned']['models']}; collection sessions: {len(summary['collection'])}",
        f"- Safety events in evaluation sessions: {sum(int(r['safety_events'] or 0) for r in summary['runs'])}"
        f" (sessions with any: {sum(1 for r in summary['runs'] if r['safety_events'])})",
        _collection_safety_line(summary.get("collection", [])),
        f"- Generated by kneeclinic {summary['software']['kneeclinic']}; {_runs_line(summary.get('batch_runs', []))}",
        "",
    ]
    if not summary.get("complete", False):
        lines += ["**This study is incomplete**: the tables below cover what finished.", ""]
        for failure in summary.get("failures", []):
            lines.append(f"- failed: `{failure['job']}`: {failure['error']}")
        for skip in summary.get("skipped", []):
            lines.append(f"- skipped: `{skip['job']}`: {skip['reason']}")
        lines.append("")

    if summary.get("tuning"):
        lines += ["## Collection-PID tuning (relay test before each collection)", ""]
        rows = []
        for entry in summary["tuning"]:
            gains = entry.get("gains") or {}
            low, high = entry.get("knee_range_deg") or (None, None)
            rows.append([
                entry["participant"],
                "accepted" if entry.get("accepted") else "refused: " + str(entry.get("reason", "")),
                _f(gains.get("kp"), 4), _f(gains.get("ki"), 3), _f(gains.get("kd"), 4),
                _f(gains.get("derivative_weight", 0.0), 1), str(entry.get("gains_source", "")), _f(entry.get("duration_s"), 1), f"{_f(low, 1)}-{_f(high, 1)}",
            ])
        lines += _table(["participant", "test", "kp", "ki", "kd", "derivative weight", "gains used", "test s", "knee range deg"], rows)
        lines.append("")

    lines += ["## The paper's findings on this cohort", ""]
    for finding in analysis.findings(summary):
        verdict = {True: "holds", False: "**does not hold**", None: "not tested"}[finding.holds]
        evidence = finding.evidence
        if wide and ". " in evidence:  # the counts, without a clause per participant (those are in the tables)
            evidence = evidence[: evidence.index(". ") + 1] + " Per participant: the tables' CSV files."
        lines += [f"- {finding.claim}: {verdict}. {evidence}", ""]

    ablations = analysis.ablations(summary)
    if ablations:
        lines += ["## Prediction error: EMG vs no-EMG (held-out sessions)", ""]
        rows = []
        for a in ablations:
            last = len(a.emg)
            rows.append(
                [a.participant]
                + [_f(a.emg[k - 1]) + " / " + _f(a.no_emg[k - 1]) + (" / " + _f(a.edmdc[k - 1]) if a.edmdc else "") for k in (1, min(8, last), last)]
                + [f"{100 * a.gain_last:.0f}%", "yes" if a.better_at_every_step else "no (" + ", ".join(map(str, a.steps_not_better)) + ")"]
            )
        last = len(ablations[0].emg)
        if wide:  # one number per cell, so that each column can be summarised
            header = ["participant"]
            for k in (1, min(8, last), last):
                header += [f"step {k} EMG", f"step {k} no-EMG"] + ([f"step {k} EDMDc"] if ablations[0].edmdc else [])
            header += ["EMG gain at last step", "EMG better at every step"]
            rows = [
                [a.participant]
                + [cell for k in (1, min(8, last), last)
                   for cell in [_f(a.emg[k - 1]), _f(a.no_emg[k - 1])] + ([_f(a.edmdc[k - 1])] if a.edmdc else [])]
                + [f"{100 * a.gain_last:.0f}%", "yes" if a.better_at_every_step else "no"]
                for a in ablations
            ]
            lines += table(header, rows, "prediction-error")
        else:
            lines += _table(
                ["participant", "step 1 (EMG / no-EMG / EDMDc)", f"step {min(8, last)}", f"step {last}", "EMG gain at last step", "EMG better at every step"],
                rows,
            )
        figures.prediction_error([a for a in ablations if a.participant in shown], fig_dir / "prediction-error.png")
        lines += ["![Prediction error by step](figures/prediction-error.png)", ""] + figure_note
        lines += table(
            ["model", "epochs (best)", "EMG delay (ticks)", "train s"],
            [[f"{m['participant']} {'EMG' if m['emg'] else 'no-EMG'}", f"{m['epochs']} ({m['best_epoch']})", str(m["delta"]), _f(m["train_seconds"], 1)] for m in summary["models"]],
            "models",
        )
        examples = _examples(summary, plan, out, shown)
        if examples:
            figures.prediction_examples(examples, fig_dir / "prediction-examples.png")
            lines += ["![Predicted vs measured](figures/prediction-examples.png)", ""]

    accepted = [m for m in summary["models"] if m.get("acceptance")]
    if accepted:
        lines += ["## Acceptance check before therapy (short KMPC trial vs the collection PID, RMSE in degrees)", ""]
        rows = []
        for m in accepted:
            a = m["acceptance"]
            by_mode = a.get("by_mode", {})
            detail = "; ".join(
                f"{mode} {_f(v['rmse_deg'])} vs {_f(v['pid_rmse_deg'])}" + (" (safety stop)" if v.get("safety_events") else "")
                for mode, v in by_mode.items()
            )
            rows.append([f"{m['participant']} {'EMG' if m['emg'] else 'no-EMG'}", _f(a["rmse_deg"]), _f(a["pid_rmse_deg"]),
                         "accepted" if a["accepted"] else "**rejected**", detail])
        lines += _table(["model", "trial RMSE", "collection PID RMSE", "verdict", "by mode (trial vs PID)"], rows)
        rejected = sum(1 for m in accepted if not m["acceptance"]["accepted"])
        lines += [f"{rejected} of {len(accepted)} personalized models rejected.", ""]

    table1 = analysis.table_personalization(summary, "passive")
    if any({"personalized", "non-personalized"} <= set(row) for row in table1.values()):
        lines += [f"## Table I: personalized vs non-personalized models, passive ({controller}, RMSE in degrees, mean over repeats)", ""]
        if wide:  # participants as rows, not as a hundred columns
            columns = [(proto, label) for proto, row in table1.items() for label in row]
            lines += table(
                ["participant"] + [f"{proto} {label}" for proto, label in columns],
                [[p] + [_f(table1[proto][label][p].mean) for proto, label in columns] for p in people],
                "table-1",
            )
        else:
            rows = []
            for proto, row in table1.items():
                for label, cells in row.items():
                    best = {p: min(r[p].mean for r in row.values()) for p in people}
                    rows.append([proto, label] + [("**" + _f(cells[p].mean) + "**") if cells[p].mean == best[p] and len(row) > 1 else _f(cells[p].mean) for p in people])
            lines += _table(["protocol", "model"] + people, rows)
        general = analysis.generalisation_tests(summary)
        if general:
            lines += ["Paired over every protocol and repeat (personalized minus non-personalized, two-sided paired t-test):", ""]
            lines += table(
                ["participant", "personalized", "non-personalized", "pairs", "p"],
                [[p, _f(t.a_mean), _f(t.b_mean), str(t.n), _p(t.p)] for p, t in general.items()],
                "table-1-tests",
            )
        figures.generalisation_bars(
            {proto: {label: {p: (c.mean, c.sd) for p, c in cells.items() if p in shown} for label, cells in row.items()} for proto, row in table1.items()},
            fig_dir / "generalisation.png",
        )
        lines += ["![Generalisation](figures/generalisation.png)", ""] + figure_note

    tests = analysis.personalization_tests(summary)
    if tests:
        lines += [f"## Personalization on `{protocol}`, passive and active", ""]
        header = ["mode", "participant", "personalized", "non-personalized", "reduction", "pairs", "p"]
        if wide:
            for mode, row in tests.items():
                lines += [f"{mode} mode:", ""]
                lines += table(header, [[mode, p, _f(t.a_mean), _f(t.b_mean), f"{100 * t.reduction:.0f}%", str(t.n), _p(t.p) + t.stars]
                                        for p, t in row.items()], f"personalization-{mode}", key_columns=2)
        else:
            rows = [[mode, p, _f(t.a_mean), _f(t.b_mean), f"{100 * t.reduction:.0f}%", str(t.n), _p(t.p) + t.stars] for mode, row in tests.items() for p, t in row.items()]
            lines += _table(header, rows)
        cells = {}
        for mode, row in tests.items():
            cells[mode] = {}
            for p in row:
                if p not in shown:
                    continue
                pers = analysis.Cell.of(analysis.select(summary["runs"], controller=controller, model="personalized", mode=mode, protocol=protocol, participant=p))
                non = analysis.Cell.of(analysis.select(summary["runs"], controller=controller, model="non-personalized", mode=mode, protocol=protocol, participant=p))
                cells[mode][p] = (pers.mean, pers.sd, non.mean, non.sd)
        figures.personalization_bars(cells, tests, fig_dir / "personalization.png")
        lines += ["![Personalized vs non-personalized](figures/personalization.png)", ""] + figure_note

    ctests = analysis.controller_tests(summary)
    if ctests:
        lines += [f"## Table II: {controller} (personalized) vs {baseline} on `{protocol}` (RMSE in degrees)", ""]
        header = ["participant"]
        for mode in ctests:
            header += [f"{mode} {controller}", f"{mode} {baseline}", "reduction", "p"]
        verdicts = {m["participant"]: m["acceptance"]["accepted"] for m in summary["models"]
                    if m.get("emg") and m.get("role") == "personalized" and m.get("acceptance")}
        if verdicts:
            header.append("EMG model accepted")
        rows = []
        for p in people:
            row = [p]
            for mode, by_person in ctests.items():
                t = by_person.get(p)
                if t is None:
                    row += ["n/a"] * 4
                    continue
                a, b = _f(t.a_mean), _f(t.b_mean)
                row += [f"**{a}**" if t.a_mean < t.b_mean else a, f"**{b}**" if t.b_mean < t.a_mean else b,
                        f"{100 * t.reduction:.0f}%", _p(t.p) + t.stars]
            if verdicts:
                row.append({True: "yes", False: "**no**", None: "n/a"}[verdicts.get(p)])
            rows.append(row)
        mean_row = ["mean"]
        for mode, by_person in ctests.items():
            values = list(by_person.values())
            mean_row += [_f(float(np.mean([t.a_mean for t in values]))), _f(float(np.mean([t.b_mean for t in values]))),
                         f"{100 * float(np.mean([t.reduction for t in values])):.0f}%", ""]
        if verdicts:
            mean_row.append(f"{sum(verdicts.values())} of {len(verdicts)}")
        lines += table(header, rows, "table-2") if wide else _table(header, rows + [mean_row])

    columns = _session_columns(out, summary["runs"])
    pooled: dict[str, dict[str, NDArray[np.float64]]] = {}
    for mode in ("passive", "active"):
        by_label: dict[str, list[NDArray[np.float64]]] = defaultdict(list)
        for run, error, _ in columns:
            if run["mode"] == mode and run["protocol"] == protocol and run["model"] in ("personalized", "none"):
                by_label[run["controller"] if run["model"] == "none" else f"{run['controller']} ({run['model']})"].append(error)
        if by_label:
            pooled[mode] = {label: np.concatenate(chunks) for label, chunks in sorted(by_label.items(), key=lambda kv: kv[0] == baseline)}
    compute: dict[str, list[NDArray[np.float64]]] = defaultdict(list)
    for run, _, ms in columns:
        if ms.size:
            compute[run["controller"]].append(ms)
    if pooled:
        figures.error_histograms(pooled, fig_dir / "error-histograms.png")
        lines += [f"## Tracking-error distributions on `{protocol}`", "", "![Tracking-error histograms](figures/error-histograms.png)", ""]
        rows = []
        for mode, by_label in pooled.items():
            for label, values in by_label.items():
                share = float(np.mean(np.abs(values) > 2.0)) if values.size else math.nan
                rows.append([mode, label, _f(float(np.sqrt(np.mean(values**2)))), f"{100 * share:.1f}%", str(values.size)])
        lines += _table(["mode", "controller", "pooled RMSE", "ticks with |error| > 2 deg", "ticks"], rows)
    if compute:
        samples = {name: np.concatenate(chunks) for name, chunks in compute.items()}
        budget = SafetyLimits().controller_budget_ms
        figures.compute_times(samples, budget, fig_dir / "compute.png")
        lines += ["## Per-tick controller compute time (this computer; CPU time of the loop thread, as the supervisor checks it)", ""]
        lines += _table(
            ["controller", "p50 ms", "p99 ms", "max ms", "ticks"],
            [[n, _f(float(np.percentile(v, 50)), 3), _f(float(np.percentile(v, 99)), 3), _f(float(v.max()), 3), str(v.size)] for n, v in samples.items()],
        )
        lines += ["![Compute time](figures/compute.png)", ""]

    lines += [
        "## How this was made",
        "",
        f"`kneeclinic batch {Path(study['file']).name} --out <folder>`; every number above is read back from the session and",
        "model files in this folder (`summary.json` holds them all). Sessions that compare controllers or models share",
        "their seeds (the same participant noise and EMG draws), so the tests are paired.",
        "",
    ]
    path = out / "report.md"
    tmp = path.with_name(".report.md.tmp")
    tmp.write_text("\n".join(lines), encoding="utf-8")
    tmp.replace(path)
    return path


__all__ = ["write_report"]
