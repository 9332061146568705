"""The report's figures (matplotlib, written as PNG without a display).

Each function takes the numbers it draws and a path, and writes one figure: the report
(:mod:`kneeclinic.study.report`) gathers the numbers from ``summary.json`` and the files.
Colours and line styles stay the same across figures: the model-based controller and the
EMG model in blue, the baseline and the no-EMG model in orange.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from numpy.typing import NDArray  # noqa: E402

from kneeclinic.study.analysis import Ablation, PairedTest  # noqa: E402

BLUE, ORANGE, GREY = "#1f77b4", "#ff7f0e", "#7f7f7f"
DPI = 110


def _save(fig: plt.Figure, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=DPI, metadata={"Software": None})
    plt.close(fig)
    return path


def _grid(n: int, width: float = 3.2, height: float = 2.6) -> tuple[plt.Figure, list[plt.Axes]]:
    cols = min(n, 3)
    rows = math.ceil(n / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(width * cols, height * rows), squeeze=False, layout="constrained")
    flat = list(axes.ravel())
    for ax in flat[n:]:
        ax.set_visible(False)
    return fig, flat[:n]


def prediction_error(ablations: Sequence[Ablation], path: Path) -> Path:
    """Held-out open-loop RMSE by prediction step, EMG vs no-EMG (and EDMDc), per participant."""
    fig, axes = _grid(len(ablations))
    for ax, a in zip(axes, ablations):
        steps = np.arange(1, len(a.emg) + 1)
        ax.plot(steps, a.emg, color=BLUE, marker="o", ms=3, label="EMG")
        ax.plot(steps, a.no_emg, color=ORANGE, marker="s", ms=3, ls="--", label="no EMG")
        if a.edmdc:  # the baseline is far worse at long horizons: show it without letting it set the scale
            top = 1.25 * max(max(a.emg), max(a.no_emg))
            ax.plot(steps, a.edmdc, color=GREY, ls=":", label="EDMDc (EMG)")
            ax.set_ylim(0, top)
        ax.set_title(a.participant)
        ax.set_xlabel("prediction step")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("RMSE (deg)")
    axes[0].legend(fontsize=8)
    fig.suptitle("Open-loop prediction error on held-out sessions")
    return _save(fig, path)


def prediction_examples(examples: Mapping[str, Sequence[Mapping[str, Sequence[float]]]], path: Path) -> Path:
    """Measured vs predicted angle over the horizon: a few held-out windows per participant."""
    people = [p for p in examples if examples[p]]
    fig, axes = _grid(len(people))
    for ax, person in zip(axes, people):
        for i, ex in enumerate(examples[person]):
            measured = np.asarray(ex["measured_deg"])
            predicted = np.concatenate([[measured[0]], np.asarray(ex["predicted_deg"])])
            t = np.arange(measured.size) * 0.02 + i * (measured.size + 4) * 0.02
            ax.plot(t, measured, color="black", lw=1.2, label="measured" if i == 0 else None)
            ax.plot(t, predicted, color=BLUE, lw=1.2, ls="--", label="predicted" if i == 0 else None)
        ax.set_title(person)
        ax.set_xlabel("time (s), windows side by side")
        ax.grid(alpha=0.3)
    if people:
        axes[0].set_ylabel("knee angle (deg)")
        axes[0].legend(fontsize=8)
    fig.suptitle("Predicted vs measured knee angle from the first sample (EMG model)")
    return _save(fig, path)


def _bars(
    ax: plt.Axes, people: Sequence[str], a: Sequence[float], b: Sequence[float],
    a_err: Sequence[float], b_err: Sequence[float], labels: tuple[str, str], stars: Sequence[str],
) -> None:
    x = np.arange(len(people))
    w = 0.38
    ax.bar(x - w / 2, a, w, yerr=np.nan_to_num(a_err), color=BLUE, label=labels[0], capsize=3)
    ax.bar(x + w / 2, b, w, yerr=np.nan_to_num(b_err), color=ORANGE, label=labels[1], capsize=3)
    top = np.nanmax(np.concatenate([np.asarray(a) + np.nan_to_num(a_err), np.asarray(b) + np.nan_to_num(b_err)])) if people else 1
    for xi, star in zip(x, stars):
        if star:
            ax.text(xi, top * 1.04, star, ha="center", fontsize=12)
    ax.set_xticks(x, people)
    ax.set_ylim(0, top * 1.15 if np.isfinite(top) else 1)
    ax.grid(axis="y", alpha=0.3)


def personalization_bars(
    cells: Mapping[str, Mapping[str, tuple[float, float, float, float]]],
    tests: Mapping[str, Mapping[str, PairedTest]],
    path: Path,
) -> Path:
    """Mean tracking RMSE with personalized vs non-personalized models, per mode (stars: paired p)."""
    modes = list(cells)
    fig, axes = plt.subplots(1, len(modes), figsize=(5.2 * len(modes), 3.4), squeeze=False, layout="constrained")
    for ax, mode in zip(axes[0], modes):
        people = list(cells[mode])
        values = [cells[mode][p] for p in people]
        _bars(
            ax, people, [v[0] for v in values], [v[2] for v in values], [v[1] for v in values], [v[3] for v in values],
            ("personalized", "non-personalized"), [tests.get(mode, {}).get(p, PairedTest(0, 0, 0, None, None)).stars for p in people],
        )
        ax.set_title(f"{mode} mode")
        ax.set_ylabel("tracking RMSE (deg)")
    axes[0][0].legend(fontsize=8)
    fig.suptitle("KMPC with personalized vs non-personalized models (* p < 0.05, ** p < 0.01, paired t-test)")
    return _save(fig, path)


def generalisation_bars(table: Mapping[str, Mapping[str, Mapping[str, tuple[float, float]]]], path: Path) -> Path:
    """Table I as bars: one panel per protocol, personalized vs non-personalized per participant."""
    protocols = [p for p in table if {"personalized", "non-personalized"} <= set(table[p])]
    fig, axes = _grid(len(protocols), width=3.6, height=2.8)
    for ax, protocol in zip(axes, protocols):
        people = list(table[protocol]["personalized"])
        pers = [table[protocol]["personalized"][p] for p in people]
        non = [table[protocol]["non-personalized"][p] for p in people]
        _bars(ax, people, [v[0] for v in pers], [v[0] for v in non], [v[1] for v in pers], [v[1] for v in non],
              ("personalized", "non-personalized"), [""] * len(people))
        ax.set_title(protocol, fontsize=9)
    if protocols:
        axes[0].set_ylabel("tracking RMSE (deg)")
        axes[0].legend(fontsize=7)
    fig.suptitle("Passive mode, generalisation to other protocols")
    return _save(fig, path)


def error_histograms(errors: Mapping[str, Mapping[str, NDArray[np.float64]]], path: Path) -> Path:
    """Pooled tracking-error histograms per mode: the model-based controller vs the baseline."""
    modes = list(errors)
    fig, axes = plt.subplots(1, len(modes), figsize=(5.2 * len(modes), 3.2), squeeze=False, layout="constrained")
    bins = np.linspace(-10, 10, 81)
    for ax, mode in zip(axes[0], modes):
        for (name, values), color in zip(errors[mode].items(), (BLUE, ORANGE, GREY)):
            ax.hist(np.clip(values, bins[0], bins[-1]), bins=bins, density=True, alpha=0.55, color=color,
                    label=f"{name} (RMSE {np.sqrt(np.mean(values ** 2)):.2f} deg)")
        ax.set_title(f"{mode} mode, all participants pooled")
        ax.set_xlabel("tracking error: angle - reference (deg)")
        ax.set_ylabel("density")
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
    return _save(fig, path)


def compute_times(samples: Mapping[str, NDArray[np.float64]], budget_ms: float, path: Path) -> Path:
    """Per-tick controller compute time by controller, against the tick and the safety budget."""
    names = list(samples)
    fig, ax = plt.subplots(figsize=(6.4, 0.9 + 0.55 * max(1, len(names))), layout="constrained")
    data = [samples[n][samples[n] > 0] for n in names]
    ax.boxplot(data, orientation="horizontal", whis=(1, 99), showfliers=False, tick_labels=names)
    ax.set_xscale("log")
    ax.axvline(budget_ms, color="red", ls="--", lw=1, label=f"safety budget {budget_ms:g} ms")
    ax.axvline(20.0, color="black", ls=":", lw=1, label="tick 20 ms")
    ax.set_xlabel("controller compute per tick (ms, log; whiskers p1-p99)")
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    ax.grid(axis="x", alpha=0.3)
    return _save(fig, path)


__all__ = [
    "compute_times",
    "error_histograms",
    "generalisation_bars",
    "personalization_bars",
    "prediction_error",
    "prediction_examples",
]
