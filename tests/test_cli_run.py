"""`kneeclinic run` end to end: the real plugins through the real runner into a real file."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from kneeclinic.cli.main import main
from kneeclinic.store import SessionFile

RUN_KEYS = {
    "participant", "mode", "controller", "model", "protocol", "rmse_deg", "duration_s",
    "safety_events", "file", "tick_ms_p50", "tick_ms_p99",
}


def run_cli(args: list[str], capsys) -> tuple[int, str, str]:
    code = main(args)
    out = capsys.readouterr()
    return code, out.out, out.err


def files_under(folder: Path) -> list[Path]:
    return sorted(p for p in folder.rglob("*") if p.is_file())


def test_run_json_writes_a_complete_session_file(data_dir: Path, capsys) -> None:
    code, out, _ = run_cli(
        ["run", "--plant", "simulated-leg", "--participant", "P1", "--controller", "pid",
         "--protocol", "sine-0.20hz-90-120", "--mode", "passive", "--duration", "6", "--json",
         "--data-dir", str(data_dir)],
        capsys,
    )
    assert code == 0
    record = json.loads(out)
    assert RUN_KEYS <= set(record)
    assert record["participant"] == "P1" and record["model"] == "none" and record["safety_events"] == 0
    assert 0 < record["rmse_deg"] < 20 and record["duration_s"] == pytest.approx(6.0)
    with SessionFile.open(record["file"]) as session:
        assert session.completed and session.n_ticks == 300
        assert session.emg_raw.shape == (300 * 40, 2) and session.imu.shape == (600,)
        meta = session.metadata
        assert meta["participant"] == "P1" and meta["protocol"]["parameters"]["frequency_hz"] == 0.2
        assert meta["controller"]["settings"]["kp"] > 0 and "imu_offset_deg" in meta["calibration"]
        assert meta["plant"]["name"] == "simulated-leg" and "+" in meta["started_at"] or "Z" in meta["started_at"]
        assert session.summary["rmse_deg"] == pytest.approx(record["rmse_deg"])
        from importlib.metadata import version

        assert meta["software"]["osqp"] == version("osqp") and meta["software"]["daqp"] == version("daqp")


def test_the_data_folder_may_be_given_before_the_command(
    tmp_path: Path, capsys, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)  # where the default folder, ./sessions, would be
    data = tmp_path / "clinic-data"
    code, out, _ = run_cli(["--data-dir", str(data), "run", "--participant", "P1", "--duration", "1", "--json"], capsys)
    assert code == 0
    assert Path(json.loads(out)["file"]).resolve().is_relative_to(data.resolve())
    assert not (tmp_path / "sessions").exists()
    # after the command's name it wins, as before
    code, out, _ = run_cli(["--data-dir", str(data), "run", "--participant", "P1", "--duration", "1", "--json",
                            "--data-dir", str(tmp_path / "other")], capsys)
    assert code == 0 and Path(json.loads(out)["file"]).resolve().is_relative_to((tmp_path / "other").resolve())


def test_run_out_dir_and_inspect(data_dir: Path, tmp_path: Path, capsys) -> None:
    out_dir = tmp_path / "out"
    code, out, _ = run_cli(["run", "--participant", "P2", "--mode", "active", "--duration", "2", "--json",
                            "--out", str(out_dir), "--data-dir", str(data_dir)], capsys)
    assert code == 0
    path = Path(json.loads(out)["file"])
    assert path.parent == out_dir
    code, out, _ = run_cli(["inspect", str(path)], capsys)
    assert code == 0 and "P2" in out and "active" in out and "rmse_deg" in out


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--controller", "pdi"], "unknown controller 'pdi' (available: "),
        (["--plant", "robot"], "unknown plant 'robot' (available: "),
        (["--protocol", "sine-9hz"], "sine-9hz"),
        (["--participant-id", "../etc"], "'../etc'"),
        (["--participant-id", "x" * 33], "x" * 33),
        (["--option", "kq=1"], "kq"),
        (["--option", "controller.kp=fast"], "'kp' must be a finite number"),
        (["--safe-range", "95-110"], "outside the participant's safe range"),
        (["--safe-range", "80-140"], "strictly inside the device's hard limits"),
        (["--option", "participant=P2"], "--participant"),
        (["--participant", "Q7"], "Q7"),
        (["--mode", "active", "--duration", "-3"], "duration"),
    ],
)
def test_bad_input_exits_non_zero_names_the_problem_and_writes_nothing(
    data_dir: Path, capsys, args: list[str], message: str
) -> None:
    code, out, err = run_cli(["run", "--participant", "P1", "--duration", "2", "--data-dir", str(data_dir), *args], capsys)
    assert code == 2
    assert message in err
    assert files_under(data_dir) == []


def test_malformed_protocol_file_names_file_and_field(data_dir: Path, tmp_path: Path, capsys) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text('[protocol]\nkind = "sine"\n[parameters]\nfrequency_hz = -1\nmin_deg = 90\nmax_deg = 120\n')
    code, _, err = run_cli(["run", "--participant", "P1", "--protocol", str(bad), "--data-dir", str(data_dir)], capsys)
    assert code == 2 and str(bad) in err and "frequency_hz" in err
    assert files_under(data_dir) == []


def test_existing_data_is_untouched_by_a_bad_run(data_dir: Path, capsys) -> None:
    code, out, _ = run_cli(["run", "--participant", "P1", "--duration", "1", "--json", "--data-dir", str(data_dir)], capsys)
    assert code == 0
    before = {p: p.read_bytes() for p in files_under(data_dir)}
    code, _, _ = run_cli(["run", "--participant", "P1", "--controller", "nope", "--data-dir", str(data_dir)], capsys)
    assert code == 2
    assert {p: p.read_bytes() for p in files_under(data_dir)} == before


def test_sigkill_mid_session_leaves_a_readable_file(data_dir: Path) -> None:
    """A real `kneeclinic run --realtime` process killed with SIGKILL: the file holds all but the last second."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "kneeclinic.cli.main", "run", "--participant", "P3", "--duration", "30",
         "--realtime", "--data-dir", str(data_dir)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    sessions = data_dir / "participants" / "P3" / "sessions"
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and not list(sessions.glob("*.h5")):
        time.sleep(0.05)
    time.sleep(3.0)  # about 3 s of the session at wall-clock pace
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(10)
    (path,) = sessions.glob("*.h5")
    with SessionFile.open(path) as session:
        assert not session.completed and session.summary is None
        ticks = session.n_ticks
        assert 50 * 1.5 <= ticks <= 50 * 3.5, ticks
        control = session.control
        assert len(control["time_s"]) == ticks and len(session.emg_raw) == ticks * 40


def test_random_participant_and_parameter_file(data_dir: Path, tmp_path: Path, capsys) -> None:
    code, out, _ = run_cli(["run", "--participant", "random:7", "--duration", "1", "--json",
                            "--data-dir", str(data_dir)], capsys)
    assert code == 0 and json.loads(out)["participant"] == "random-7"
    params = tmp_path / "tall-person.toml"
    params.write_text('base = "P2"\n[parameters]\nheight_m = 1.92\n')
    code, out, err = run_cli(["run", "--participant", str(params), "--duration", "1", "--json",
                              "--data-dir", str(data_dir)], capsys)
    assert code == 0, err
    assert json.loads(out)["participant"] == "tall-person"


def test_malformed_parameter_file_names_file_and_key(data_dir: Path, tmp_path: Path, capsys) -> None:
    params = tmp_path / "typo.toml"
    params.write_text('base = "P2"\n[parameters]\nheigth_m = 1.92\n')
    code, _, err = run_cli(["run", "--participant", str(params), "--data-dir", str(data_dir)], capsys)
    assert code == 2 and str(params) in err and "heigth_m" in err
    assert files_under(data_dir) == []
