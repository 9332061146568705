"""The identification and PID-tuning step (kneeclinic.tuning): relay test, refusal, E-stop, stored gains."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from kneeclinic.cli.main import main
from kneeclinic.plugins import PluginRegistry
from kneeclinic.session import SessionConfig, run_session
from kneeclinic.store.ids import DataLayout
from kneeclinic.store.reader import SessionFile
from kneeclinic.tuning.analysis import InconsistentTest, analyse_relay
from kneeclinic.tuning.rule import CLAMPS, gains_from_estimate
from kneeclinic.tuning.step import TUNING_MAX_S, TuningRun, accept_tuning, run_tuning
from kneeclinic.tuning.store import StoredGains, TunedGainsError, device_key, load_tuned, save_tuned

STRONG = Path(__file__).resolve().parents[1] / "plugins" / "simulated_leg" / "example-strong-actuator.toml"
BURSTY = {"burst_rate_per_min": 40.0, "burst_amplitude": 0.08, "burst_duration_s": 0.6}


def _strong_base(data_dir: Path, pid: str = "S1") -> SessionConfig:
    return SessionConfig(participant="P1", participant_id=pid, plant_options={"params": str(STRONG)}, data_dir=data_dir)


def _session(data_dir: Path, registry: PluginRegistry, mode: str, seed: int, **options: float):
    config = SessionConfig(
        participant="P1", participant_id="S1", plant_options={"params": str(STRONG)}, mode=mode,  # type: ignore[arg-type]
        duration_s=30.0, seed=seed, data_dir=data_dir, controller_options=options,
    )
    return run_session(config, registry)


def test_tuned_gains_track_the_strong_actuator_where_the_defaults_trip(data_dir: Path, registry: PluginRegistry) -> None:
    default_gains = {"kp": 0.08, "ki": 0.4, "kd": 0.01}
    _, tripped = _session(data_dir / "defaults", registry, "passive", 0, **default_gains)
    assert tripped.safety_trips >= 1 and tripped.events[0].kind in ("angle-out-of-range", "tracking-divergence")

    result = run_tuning(registry, _strong_base(data_dir))
    assert result.accepted, result.reason
    assert result.duration_s <= TUNING_MAX_S
    low, high = result.knee_range_deg
    assert 87.0 <= low and high <= 123.0  # the window 90-120 with the supervisor's 3 deg margin
    assert result.gains is not None
    accept_tuning(data_dir, result)
    for mode, seed in (("passive", 0), ("passive", 1), ("active", 0)):
        prepared, session = _session(data_dir, registry, mode, seed)
        assert session.safety_trips == 0, (mode, seed, session.events)
        assert session.status == "completed"
        settings = prepared.metadata["controller"]["settings"]
        assert settings["kp"] == pytest.approx(result.gains.kp)
        assert prepared.metadata["controller"]["gains_source"]["kp"] == "tuned"
        assert settings["derivative_weight"] == 1.0  # the rule puts the derivative on the error
        assert prepared.metadata["controller"]["gains_source"]["derivative_weight"] == "tuned"
        # tracking, not just survival: the passive error stays below the defaults' tripped run
        if mode == "passive":
            assert session.rmse_deg < 6.5


def test_an_option_overrides_a_tuned_gain_and_the_file_says_so(data_dir: Path, registry: PluginRegistry) -> None:
    result = run_tuning(registry, _strong_base(data_dir))
    accept_tuning(data_dir, result)
    prepared, _ = _session(data_dir, registry, "passive", 0, kp=0.05)
    with SessionFile.open(prepared.path) as session:
        controller = session.metadata["controller"]
    assert controller["settings"]["kp"] == 0.05
    assert controller["gains_source"]["kp"] == "option"
    assert controller["gains_source"]["ki"] == "tuned"
    assert controller["gains_source"]["tuned"]["device"] == result.device
    # another device (the default actuator) of the same participant has no tuned gains
    other = SessionConfig(participant="P1", participant_id="S1", duration_s=2.0, data_dir=data_dir)
    prepared, _ = run_session(other, registry)
    assert prepared.metadata["controller"]["gains_source"]["kp"] == "default"
    assert load_tuned(DataLayout(data_dir), "S1", "simulated-leg:nothing") is None


def test_a_pump_with_a_wider_deadband_is_tuned_and_the_reference_waits_for_the_relay(
    data_dir: Path, registry: PluginRegistry, tmp_path: Path
) -> None:
    # a pump that stalls below duty 0.25 (the simulator's: 0.15): the probe takes seconds longer
    params = tmp_path / "deadband.toml"
    params.write_text("[parameters]\npump_deadband = 0.25\npump_flow_exponent = 1.2\n")
    base = SessionConfig(participant="P3", participant_id="W3", plant_options={"params": str(params)}, data_dir=data_dir)
    result = run_tuning(registry, base)
    assert result.accepted, result.reason
    assert result.estimate is not None and result.estimate.breakaway_duty > 0.3
    assert result.path is not None
    with SessionFile.open(result.path) as session:
        control = session.control
    time_s, reference, angle = control["time_s"], control["reference_deg"], control["angle_deg"]
    # the notional reference holds at the window's foot until the relay starts, and only then rises
    probing = time_s < 1.0 + 10.0 * (result.estimate.breakaway_duty - 0.02)
    assert np.all(reference[probing] == reference[0])
    assert np.max(np.abs(angle - reference)[probing]) < 10.0
    assert reference.max() == pytest.approx(108.0)


def test_irregular_cycles_are_refused_and_give_no_gains(data_dir: Path, registry: PluginRegistry, tmp_path: Path) -> None:
    params = tmp_path / "bursty.toml"
    params.write_text("[parameters]\n" + "".join(f"{k} = {v}\n" for k, v in BURSTY.items()))
    base = SessionConfig(participant="P2", participant_id="B2", plant_options={"params": str(params)}, seed=2,
                         data_dir=data_dir)
    result = run_tuning(registry, base)
    assert not result.accepted
    assert result.gains is None
    assert "not repeatable" in result.reason
    with pytest.raises(ValueError):
        accept_tuning(data_dir, result)


def test_relay_analysis_refuses_inconsistent_cycles_and_measures_a_clean_one() -> None:
    t = np.arange(0.0, 20.0, 0.02)
    period, amplitude = 1.2, 6.0
    angle = 104.0 + amplitude * np.sin(2 * np.pi * t / period)
    switches = list(np.arange(0.1, 20.0, period))
    estimate = analyse_relay(t, angle, upward_switches_s=switches, breakaway_duty=0.2, relay_duty=0.36,
                             hysteresis_deg=1.0)
    assert estimate.ultimate_period_s == pytest.approx(period, rel=1e-6)
    assert estimate.amplitude_deg == pytest.approx(amplitude, rel=0.01)
    assert estimate.ultimate_gain == pytest.approx(4 * 0.36 / (np.pi * np.sqrt(amplitude**2 - 1.0)), rel=0.01)
    gains = gains_from_estimate(estimate)
    for name in ("kp", "ki", "kd"):
        assert CLAMPS[name][0] <= getattr(gains, name) <= CLAMPS[name][1]
    irregular = [0.1, 1.3, 2.5, 3.0, 5.0, 5.6, 7.9, 8.4]
    with pytest.raises(InconsistentTest, match="not repeatable"):
        analyse_relay(t, angle, upward_switches_s=irregular, breakaway_duty=0.2, relay_duty=0.36, hysteresis_deg=1.0)
    with pytest.raises(InconsistentTest, match="full relay cycle"):
        analyse_relay(t, angle, upward_switches_s=switches[:4], breakaway_duty=0.2, relay_duty=0.36,
                      hysteresis_deg=1.0)
    with pytest.raises(InconsistentTest, match="started to move"):
        analyse_relay(t, angle, upward_switches_s=switches, breakaway_duty=0.0, relay_duty=0.36, hysteresis_deg=1.0)


def test_an_estop_during_the_test_vents_at_once_and_refuses(data_dir: Path, registry: PluginRegistry) -> None:
    run = TuningRun(registry, _strong_base(data_dir))
    commands: list[tuple[float, bool]] = []
    estop_at = 250  # 5 s in: the relay is running

    def attach(runner) -> None:  # type: ignore[no-untyped-def]
        step = runner.plant.step

        def spy(duty: float, *, vent: bool = False):  # type: ignore[no-untyped-def]
            commands.append((duty, vent))
            if len(commands) == estop_at:
                run.estop()
            return step(duty, vent=vent)

        runner.plant.step = spy

    run.on_runner = attach
    result = run.run()
    assert result is not None and not result.accepted
    assert "E-stop" in result.reason
    assert any(abs(d) > 0.2 for d, _ in commands[:estop_at])  # the pump was running
    after = commands[estop_at:]
    assert after and all(vent and duty == 0.0 for duty, vent in after)  # vented from the very next command
    assert len(after) <= 3  # and the test ended there
    assert result.duration_s <= estop_at * 0.02 + 0.06


def test_tune_cli_json_and_a_refusal(data_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code = main(["tune", "--participant", "P1", "--participant-id", "S1", "--option", f"params={STRONG}",
                 "--data-dir", str(data_dir), "--json"])
    out = json.loads(capsys.readouterr().out)
    assert code == 0 and out["accepted"] is True
    assert set(out["gains"]) == {"kp", "ki", "kd", "derivative_weight"} and out["duration_s"] <= 60.0
    assert "reason" not in out
    assert Path(out["stored"]).exists()

    params = tmp_path / "bursty.toml"
    params.write_text("[parameters]\n" + "".join(f"{k} = {v}\n" for k, v in BURSTY.items()))
    code = main(["tune", "--participant", "P2", "--participant-id", "B2", "--option", f"params={params}",
                 "--seed", "2", "--data-dir", str(data_dir), "--json"])
    captured = capsys.readouterr()
    out = json.loads(captured.out)
    assert code == 1 and out["accepted"] is False and out["reason"]
    assert out["gains"] == {"kp": 0.08, "ki": 0.4, "kd": 0.01}  # nothing stored: the PID's defaults stay
    assert out["stored"] is None
    assert main(["tune", "--participant", "P1", "--participant-id", "bad id", "--data-dir", str(data_dir)]) == 2


def test_gains_stored_before_the_derivative_weight_keep_the_derivative_on_the_knee(
    data_dir: Path, registry: PluginRegistry
) -> None:
    # a file written by an earlier version: kp, ki, kd only (tuned with the derivative on the measurement)
    layout = DataLayout(data_dir)
    probe = SessionConfig(participant="P1", participant_id="O1", duration_s=1.0, data_dir=data_dir)
    prepared, _ = run_session(probe, registry)
    device = device_key("simulated-leg", prepared.plant)
    save_tuned(layout, "O1", StoredGains(device=device, gains={"kp": 0.07, "ki": 0.35, "kd": 0.02}, tuned_at="then"))
    prepared, _ = run_session(probe, registry)
    controller = prepared.metadata["controller"]
    assert controller["settings"]["kd"] == 0.02 and controller["settings"]["derivative_weight"] == 0.0
    assert controller["gains_source"]["kd"] == "tuned" and controller["gains_source"]["derivative_weight"] == "default"

    path = layout.participant_dir("O1") / "pid_gains.json"
    data = json.loads(path.read_text())
    data["devices"][device]["gains"]["derivative_weight"] = 2.0
    path.write_text(json.dumps(data))
    with pytest.raises(TunedGainsError, match=r"gains.derivative_weight' must be a number from 0 to 1, got 2.0"):
        load_tuned(layout, "O1", device)


def test_on_the_heavy_p1_the_tuned_gains_track_better_than_the_defaults_with_the_derivative_on_the_error(
    data_dir: Path, registry: PluginRegistry
) -> None:
    # P1 has the lowest ultimate gain of the presets and the defaults were hand-tuned on it:
    # the rule's derivative lead, on the measurement, braked its knee on every move of the sine
    result = run_tuning(registry, SessionConfig(participant="P1", participant_id="H1", data_dir=data_dir))
    assert result.accepted and result.gains is not None and result.gains.derivative_weight == 1.0
    accept_tuning(data_dir, result)

    def rmse(mode: str, **options: float) -> float:
        config = SessionConfig(participant="P1", participant_id="H1", mode=mode, duration_s=30.0, seed=0,  # type: ignore[arg-type]
                               data_dir=data_dir, controller_options=options)
        _, session = run_session(config, registry)
        assert session.safety_trips == 0
        return session.rmse_deg

    defaults = {"kp": 0.08, "ki": 0.4, "kd": 0.01, "derivative_weight": 0.0}  # every one given: none from the store
    # measured: passive 3.91 against 4.40 deg, active 0.96 against 1.36; seeds 0-2 spread by 0.1 deg
    for mode in ("passive", "active"):
        assert rmse(mode) < 0.95 * rmse(mode, **defaults), mode
    # the same gains with the derivative back on the measurement: 4.96 deg, worse than the defaults
    assert rmse("passive", derivative_weight=0.0) > 1.05 * rmse("passive", **defaults)
