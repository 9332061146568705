"""``[collection] tune = true``: batch tunes each participant before collection and reports the gains."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from kneeclinic.cli.main import main
from kneeclinic.store.reader import SessionFile
from kneeclinic.study.spec import StudyError, parse_study

STRONG = Path(__file__).resolve().parents[1] / "plugins" / "simulated_leg" / "example-strong-actuator.toml"

STUDY = """
[study]
name = "tuned"
seed = 3

[[participants]]
id = "S1"
plant = { name = "simulated-leg", params = "S1.toml" }

[collection]
groups = 1
modes = ["passive"]
duration_s = 10
tune = true

[training]
emg = []

[[evaluations]]
controller = "pid"
modes = ["passive"]
duration_s = 10
repeats = 1
"""


def _participant_file(folder: Path) -> None:
    """P1 on the strong, laggy actuator (where the default gains trip), as a participant file."""
    strong = STRONG.read_text().rsplit("[parameters]", 1)[1]
    (folder / "S1.toml").write_text('base = "P1"\nname = "P1-strong"\n\n[parameters]' + strong)


def test_batch_tunes_before_collection_and_lists_the_gains(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    study = tmp_path / "tuned.toml"
    study.write_text(STUDY)
    _participant_file(tmp_path)
    out = tmp_path / "out"
    assert main(["batch", str(study), "--out", str(out), "--json"]) == 0
    capsys.readouterr()
    summary = json.loads((out / "summary.json").read_text())
    (entry,) = summary["tuning"]
    assert entry["participant"] == "S1" and entry["accepted"] is True and entry["gains_source"] == "tuned"
    assert set(entry["gains"]) == {"kp", "ki", "kd", "derivative_weight"}
    collection = out / "participants" / "S1" / "sessions" / "collection" / "passive-g01.h5"
    with SessionFile.open(collection) as session:
        controller = session.metadata["controller"]
    assert controller["gains_source"]["kp"] == "tuned"
    assert controller["settings"]["kp"] == pytest.approx(entry["gains"]["kp"])
    assert controller["settings"]["derivative_weight"] == entry["gains"]["derivative_weight"] == 1.0
    assert all(r["safety_events"] == 0 for r in summary["collection"] + summary["runs"])  # defaults trip here
    report = (out / "report.md").read_text()
    assert "Collection-PID tuning" in report and f"{entry['gains']['kp']:.4f}" in report
    assert "| derivative weight |" in report
    # a rerun keeps the tuning record (resume) and gives the same summary entry
    assert main(["batch", str(study), "--out", str(out), "--json"]) == 0
    assert json.loads((out / "summary.json").read_text())["tuning"] == [entry]


def test_tune_needs_the_pid_collection(tmp_path: Path) -> None:
    _participant_file(tmp_path)
    text = STUDY.replace("tune = true", 'tune = true\ncontroller = "kmpc"')
    with pytest.raises(StudyError, match="tune"):
        parse_study(text, tmp_path / "bad.toml")
    with pytest.raises(StudyError, match="tune"):
        parse_study(STUDY.replace("tune = true", 'tune = "yes"'), tmp_path / "bad.toml")
