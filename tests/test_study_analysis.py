"""The study's tables, paired tests and findings, on summaries built by hand."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import stats

from kneeclinic.study import analysis

PEOPLE = ["P1", "P2", "P3"]
PROTOCOL = "sine-0.20hz-90-120"


def run(person: str, mode: str, controller: str, model: str, rmse: float, repeat: int = 1, protocol: str = PROTOCOL) -> dict[str, Any]:
    return {"participant": person, "mode": mode, "controller": controller, "model": model, "protocol": protocol,
            "rmse_deg": rmse, "repeat": repeat}


def summary(runs: list[dict[str, Any]], models: list[dict[str, Any]] | None = None) -> dict[str, Any]:
    return {"study": {"participants": PEOPLE}, "runs": runs, "models": models or []}


def test_pairs_are_matched_on_participant_mode_protocol_and_repeat() -> None:
    a = [run("P1", "passive", "kmpc", "personalized", v, repeat=r) for r, v in ((1, 1.0), (2, 1.5), (3, 1.2))]
    b = [run("P1", "passive", "pid", "none", v, repeat=r) for r, v in ((3, 2.0), (1, 2.2), (2, 2.1))]
    test = analysis.paired(a, b)
    expected = stats.ttest_rel([1.0, 1.5, 1.2], [2.2, 2.1, 2.0])
    assert test.n == 3 and test.p == pytest.approx(expected.pvalue) and test.t == pytest.approx(expected.statistic)
    assert test.reduction == pytest.approx(1 - np.mean([1.0, 1.5, 1.2]) / np.mean([2.2, 2.1, 2.0]))
    # an unmatched or missing run is left out, never paired with the wrong session
    b_missing = b[:2] + [run("P1", "passive", "pid", "none", None, repeat=2)]  # type: ignore[arg-type]
    assert analysis.paired(a, b_missing).n == 2
    assert analysis.paired(a, []).n == 0 and analysis.paired(a, []).p is None


@settings(max_examples=50, deadline=None)
@given(st.lists(st.tuples(st.floats(0.1, 10), st.floats(0.1, 10)), min_size=2, max_size=12))
def test_paired_test_agrees_with_scipy_and_stars_follow_p(pairs: list[tuple[float, float]]) -> None:
    a = [run("P1", "passive", "kmpc", "personalized", x, repeat=i) for i, (x, _) in enumerate(pairs)]
    b = [run("P1", "passive", "pid", "none", y, repeat=i) for i, (_, y) in enumerate(pairs)]
    test = analysis.paired(a, b)
    assert test.n == len(pairs)
    xa, xb = np.array([p[0] for p in pairs]), np.array([p[1] for p in pairs])
    diff = xa - xb
    if np.allclose(diff, diff[0], rtol=1e-9, atol=1e-12):
        assert test.p is None
    else:
        expected = stats.ttest_rel(xa, xb).pvalue
        if np.isnan(expected):
            assert test.p is None or np.isnan(test.p)
        else:
            assert test.p == pytest.approx(expected)
            assert test.stars == ("**" if expected < 0.01 else "*" if expected < 0.05 else "")


def _cohort(kmpc_passive: list[float], pid_passive: list[float], kmpc_active: list[float], pid_active: list[float]) -> list[dict[str, Any]]:
    runs = []
    for person, kp, pp, ka, pa in zip(PEOPLE, kmpc_passive, pid_passive, kmpc_active, pid_active):
        for r, jitter in enumerate((-0.05, 0.0, 0.05), start=1):
            runs += [
                run(person, "passive", "kmpc", "personalized", kp + jitter, r),
                run(person, "passive", "kmpc", "non-personalized", kp + 0.5 + jitter, r),
                run(person, "passive", "pid", "none", pp + jitter, r),
                run(person, "active", "kmpc", "personalized", ka + jitter, r),
                run(person, "active", "pid", "none", pa + jitter, r),
            ]
    return runs


def _finding(findings: list[analysis.Finding], start: str) -> analysis.Finding:
    return next(f for f in findings if f.claim.startswith(start))


def test_findings_hold_when_the_numbers_say_so() -> None:
    models = []
    for person in PEOPLE:
        models += [
            {"participant": person, "emg": True, "val_rmse_deg_by_step": [0.4, 0.6, 0.9]},
            {"participant": person, "emg": False, "val_rmse_deg_by_step": [0.5, 0.8, 1.2]},
        ]
    found = analysis.findings(summary(_cohort([1.0, 1.2, 1.1], [2.0, 2.0, 2.0], [1.0, 1.0, 2.0], [1.5, 1.5, 1.5]), models))
    assert _finding(found, "The EMG model").holds is True
    assert _finding(found, "The personalized model").holds is True
    passive = _finding(found, "KMPC beats PID in passive")
    assert passive.holds is True and "mean reduction 45%" in passive.evidence
    assert _finding(found, "KMPC beats PID in active").holds is True  # 2 of 3


def test_findings_say_when_they_do_not_hold_with_the_numbers() -> None:
    models = [
        {"participant": "P1", "emg": True, "val_rmse_deg_by_step": [0.5, 0.6, 0.9]},
        {"participant": "P1", "emg": False, "val_rmse_deg_by_step": [0.5, 0.8, 1.2]},
    ]
    # KMPC better for everyone, but only by 30% on average; worse in active mode for two of three
    found = analysis.findings(summary(_cohort([1.4, 1.4, 1.4], [2.0, 2.0, 2.0], [2.0, 2.0, 1.0], [1.5, 1.5, 1.5]), models))
    emg = _finding(found, "The EMG model")
    assert emg.holds is False and "not lower at step(s) 1" in emg.evidence
    passive = _finding(found, "KMPC beats PID in passive")
    assert passive.holds is False and "lower for 3 of 3; mean reduction 30%" in passive.evidence
    active = _finding(found, "KMPC beats PID in active")
    assert active.holds is False and "lower for 1 of 3" in active.evidence


def test_without_data_a_finding_is_not_tested() -> None:
    found = analysis.findings(summary([run("P1", "passive", "pid", "none", 2.0)]))
    assert _finding(found, "The EMG model").holds is None


def test_table_one_groups_by_protocol_and_model() -> None:
    runs = [run("P1", "passive", "kmpc", label, v, r, protocol=proto)
            for proto in ("sine-a", "sine-b") for label, v in (("personalized", 1.0), ("non-personalized", 2.0)) for r in (1, 2)]
    table = analysis.table_personalization(summary(runs))
    assert list(table) == ["sine-a", "sine-b"]
    assert table["sine-a"]["personalized"]["P1"].mean == 1.0 and table["sine-a"]["personalized"]["P1"].n == 2
    assert table["sine-b"]["non-personalized"]["P2"].n == 0
    assert analysis.generalisation_tests(summary(runs))["P1"].n == 4
