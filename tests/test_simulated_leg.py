"""The simulated participant (plant ``simulated-leg``): physics, sensors, behaviour, speed, reproducibility.

Each physical requirement of SPEC section 6 has a test here: the pendulum test, the
actuator's 17 N m at 30 kPa and 20 deg, pump limits and lags, EMG that follows the
excitation and leads the muscle torque, an active participant who tracks the sine
alone without oscillating, calibration tasks, bit-for-bit reproducibility and speed.
Participants, parameter files and the plugin options are in
``test_simulated_leg_participants.py``.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import signal

from kneeclinic.api import PlantContext, PluginError, Reference, SensorFrame
from kneeclinic.calibration import measure_calibration
from kneeclinic_plugins.simulated_leg.actuator import P_ATM_KPA, Actuator
from kneeclinic_plugins.simulated_leg.emg_synthesis import EmgSynthesizer
from kneeclinic_plugins.simulated_leg.leg import DEG, knee_deg_to_q
from kneeclinic_plugins.simulated_leg.parameters import ParticipantParameters
from kneeclinic_plugins.simulated_leg.plant import HARD_LIMIT_FAULT, SimulatedLeg
from kneeclinic_plugins.simulated_leg.presets import preset

DT = 0.02


class Sine(Reference):
    """The paper's reference: 0.2 Hz between 90 and 120 deg, starting at 90."""

    name = "test-sine"
    kind = "sine"

    def angle_deg(self, time_s):  # type: ignore[no-untyped-def]
        return 105.0 - 15.0 * np.cos(2.0 * np.pi * 0.2 * np.asarray(time_s, dtype=float))


class Pid:
    """A small data-collection PID (derivative on the measurement, back-calculation anti-windup)."""

    def __init__(self, kp: float = 0.08, ki: float = 0.4, kd: float = 0.01, tf: float = 0.03) -> None:
        self.kp, self.ki, self.kd, self.alpha = kp, ki, kd, DT / (tf + DT)
        self.integral = 0.0
        self.rate = 0.0
        self.last: float | None = None

    def __call__(self, reference: float, angle: float) -> float:
        if self.last is not None:
            self.rate += self.alpha * ((angle - self.last) / DT - self.rate)
        self.last = angle
        error = reference - angle
        raw = self.kp * error + self.integral - self.kd * self.rate
        duty = min(1.0, max(-1.0, raw))
        self.integral += self.ki * error * DT + (duty - raw) * DT / 0.5
        return duty


def run_session(
    plant: SimulatedLeg,
    mode: str = "passive",
    seconds: float = 30.0,
    *,
    controller: Pid | None = None,
    vent: bool = True,
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray, list[SensorFrame]]:
    """Run a session; returns (times, reference at each frame, frames). No controller: duty 0 (vented or sealed)."""
    reference = Sine()
    frame = plant.start(PlantContext(mode=mode, reference=reference, seed=seed))  # type: ignore[arg-type]
    offset = 90.0 - frame.latest_angle_deg  # the leg starts relaxed: a one-frame IMU zero
    frames = []
    for k in range(round(seconds / DT)):
        t = k * DT
        if controller is not None:
            duty = controller(float(reference.angle_deg(t)), frame.latest_angle_deg + offset)
            frame = plant.step(duty)
        else:
            frame = plant.step(0.0, vent=vent)
        frames.append(frame)
    times = np.array([f.time_s for f in frames])
    return times, np.asarray(reference.angle_deg(times)), frames


def truth(frames: list[SensorFrame], key: str) -> np.ndarray:
    return np.array([f.truth[key] for f in frames])


def rmse(reference: np.ndarray, frames: list[SensorFrame], skip_s: float = 5.0) -> float:
    k = round(skip_s / DT)
    return float(np.sqrt(np.mean((reference[k:] - truth(frames, "angle_deg")[k:]) ** 2)))


def tick_rms(frames: list[SensorFrame]) -> np.ndarray:
    """Per-tick RMS of the 20-450 Hz band-passed raw EMG (the paper's pre-processing), shape (ticks, 2)."""
    raw = np.concatenate([f.emg_uv for f in frames])
    b, a = signal.butter(2, [20.0, 450.0], btype="bandpass", fs=2000.0)
    filtered = signal.lfilter(b, a, raw, axis=0)
    return np.sqrt(np.mean(filtered.reshape(-1, 40, 2) ** 2, axis=1))


@pytest.fixture(scope="module")
def d0() -> ParticipantParameters:
    return preset("D0")


# --------------------------------------------------------------------------- contract


def test_frames_follow_the_plant_contract(d0: ParticipantParameters) -> None:
    plant = SimulatedLeg(d0, participant="D0")
    assert plant.measures_pressure is False and plant.paced_by_device is False
    assert plant.hard_limits_deg == (80.0, 160.0)
    first = plant.start(PlantContext(mode="passive", reference=Sine()))
    assert first.time_s == 0.0 and first.pressure_kpa is None and first.connected
    frames = [plant.step(0.3) for _ in range(10)]
    for k, frame in enumerate(frames, start=1):
        assert frame.time_s == pytest.approx(k * DT) and frame.imu_time_s == frame.time_s
        assert frame.imu_angle_deg.shape == (2,) and frame.emg_uv.shape == (40, 2)
        assert frame.pressure_kpa is None and frame.device_faults == ()
        for key in (
            "angle_deg", "velocity_deg_s", "pressure_kpa", "actuator_torque_nm", "muscle_torque_ext_nm",
            "muscle_torque_flex_nm", "activation_ext", "activation_flex", "excitation_ext", "excitation_flex",
        ):
            assert math.isfinite(frame.truth[key]), key
    # the raw IMU angle is the true angle plus a session bias plus noise of a few tenths of a degree
    errors = np.array([f.latest_angle_deg - f.truth["angle_deg"] for f in frames]) - plant.imu.bias_deg
    assert np.all(np.abs(errors) < 2.0)
    plant.close()
    with pytest.raises(PluginError):
        plant.step(0.0)


def test_bad_commands_and_lifecycle_are_refused(d0: ParticipantParameters) -> None:
    plant = SimulatedLeg(d0)
    with pytest.raises(PluginError, match="before start"):
        plant.step(0.0)
    plant.start(PlantContext(mode="passive", reference=Sine()))
    with pytest.raises(PluginError, match="finite"):
        plant.step(float("nan"))
    with pytest.raises(PluginError, match="unknown task"):
        plant.instruct("dance")  # type: ignore[arg-type]
    assert plant.step(7.0).truth["pump_speed"] >= 0.0  # out-of-range duty is clipped, not refused


def test_seeded_runs_are_reproducible_bit_for_bit_and_seeds_differ(d0: ParticipantParameters) -> None:
    def record(seed: int, session_seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        plant = SimulatedLeg(d0, seed=seed)
        _, _, frames = run_session(plant, "active", 6.0, controller=Pid(), seed=session_seed)
        return (
            np.array([f.imu_angle_deg for f in frames]),
            np.concatenate([f.emg_uv for f in frames]),
            np.array([list(f.truth.values()) for f in frames]),
        )

    a, b = record(3, 1), record(3, 1)
    for x, y in zip(a, b):
        assert np.array_equal(x, y)
    for other in (record(4, 1), record(3, 2)):
        assert not np.array_equal(a[0], other[0])
        assert not np.array_equal(a[1], other[1])


# --------------------------------------------------------------------------- actuator


def test_torque_coefficient_is_17nm_at_30kpa_and_20deg_and_falls_steeply(d0: ParticipantParameters) -> None:
    actuator = Actuator(d0, 0.002)
    assert actuator.coefficient_at_actuator_angle(20.0) * 30.0 == pytest.approx(17.0, abs=1e-9)
    angles = np.arange(15.0, 121.0, 5.0)
    coefficients = np.array([actuator.coefficient_at_actuator_angle(a) for a in angles])
    assert np.all(np.diff(coefficients) < 0)
    assert actuator.coefficient_at_actuator_angle(100.0) < 0.3 * actuator.coefficient_at_actuator_angle(20.0)


def test_actuator_delivers_17nm_at_30kpa_with_the_knee_at_160deg(d0: ParticipantParameters) -> None:
    """A sealed actuator at 30 kPa, knee held at 160 deg (actuator angle 20 deg): the strap passes ~17 N m."""
    actuator = Actuator(d0.replace(leak_conductance=0.0, origami_friction_nm=0.0, origami_friction_per_kpa=0.0), 0.002)
    q = knee_deg_to_q(160.0)
    actuator.reset(q)
    actuator.command(0.0, False)
    torque = 0.0
    for _ in range(200):
        # keep 30 kPa in the chamber at whatever angle the actuator side settles
        actuator.m_air = (30.0 + P_ATM_KPA) * actuator.volume(actuator.qa) / P_ATM_KPA
        torque = actuator.advance(q)
    frame_spring = d0.origami_stiffness_nm_per_rad * (actuator.qa - (90.0 - d0.origami_neutral_deg) * DEG)
    assert actuator.pressure_kpa == pytest.approx(30.0, abs=0.5)
    assert torque + frame_spring == pytest.approx(actuator.coefficient(actuator.qa) * 30.0, rel=0.01)
    assert torque == pytest.approx(17.0, abs=1.5)  # the strap stretches a little, the frame takes a little
    assert 160.0 - (90.0 + actuator.qa / DEG) < 0.0  # the actuator side leads the knee (strap stretched)


def test_pump_deadband_limits_and_fill_vs_vent(d0: ParticipantParameters) -> None:
    """The pneumatics alone, with the knee held at 110 deg."""
    actuator = Actuator(d0, 0.002)
    q = knee_deg_to_q(110.0)
    actuator.reset(q)

    def hold(duty: float, vent: bool, seconds: float) -> np.ndarray:
        actuator.command(duty, vent)
        pressures = []
        for _ in range(round(seconds / 0.002)):
            actuator.advance(q)
            pressures.append(actuator.pressure_kpa)
        return np.array(pressures)

    stalled = hold(0.1, False, 1.0)  # below the deadband the motor stalls
    assert np.max(np.abs(stalled)) < 0.01 and actuator.motor == 0.0
    slow, fast = hold(0.3, False, 0.5)[-1], None
    actuator.reset(q)
    fast = hold(0.6, False, 0.5)[-1]
    assert 0.0 < slow < 0.75 * fast  # duty -> flow is monotone and nonlinear above the deadband

    actuator.reset(q)
    filling = hold(1.0, False, 15.0)
    assert 70.0 < filling.max() <= d0.relief_pressure_kpa  # the +80 kPa pump limit holds
    t_fill = np.argmax(filling > 25.0) * 0.002
    venting = hold(0.0, True, 1.0)
    t_vent = np.argmax(venting < 5.0) * 0.002
    assert 0.0 < t_vent < 0.2 * t_fill  # venting (an orifice) is much faster than filling (the pump)

    evacuating = hold(-1.0, False, 15.0)
    assert -d0.relief_pressure_kpa <= evacuating.min() < -70.0
    # sealed after evacuating, the stopped pump holds the vacuum; after inflating, it holds pressure
    held = hold(0.0, False, 2.0)
    assert held[-1] < -65.0
    actuator.reset(q)
    hold(1.0, False, 3.0)
    assert hold(0.0, False, 2.0)[-1] > 0.9 * actuator.pressure_kpa > 20.0


def test_pneumatic_lag_makes_the_knee_respond_late(d0: ParticipantParameters) -> None:
    """A duty step moves the knee only after a pneumatic lag of a few tenths of a second."""
    plant = SimulatedLeg(d0)
    start = plant.start(PlantContext(mode="passive", reference=Sine())).truth["angle_deg"]
    angles = [plant.step(0.6).truth["angle_deg"] - start for _ in range(100)]
    t_move = next(k for k, a in enumerate(angles) if a > 1.0) * DT
    assert 0.15 <= t_move <= 0.6
    assert angles[-1] > 10.0


def test_firmware_vents_beyond_the_hard_limits(d0: ParticipantParameters) -> None:
    plant = SimulatedLeg(d0)
    plant.start(PlantContext(mode="passive", reference=Sine()))
    plant.leg.q = knee_deg_to_q(162.0)
    plant.actuator.reset(plant.leg.q)
    frame = plant.step(1.0)
    assert frame.device_faults == (HARD_LIMIT_FAULT,)
    assert frame.truth["pump_speed"] == 0.0


# --------------------------------------------------------------------------- leg


def test_pendulum_test_with_the_vented_actuator_attached(d0: ParticipantParameters) -> None:
    """Released relaxed near full extension: period 1.0-1.3 s, decaying over several swings, settling near 90."""
    plant = SimulatedLeg(d0)
    plant.start(PlantContext(mode="passive", reference=Sine()))
    plant.instruct("relax")
    plant.leg.q, plant.leg.w = knee_deg_to_q(175.0), 0.0
    plant.actuator.reset(plant.leg.q)
    angles = np.array([plant.step(0.0, vent=True).truth["angle_deg"] for _ in range(750)])
    rest = float(np.mean(angles[-100:]))
    assert abs(rest - 90.0) < 3.0
    minima = signal.argrelmin(angles, order=5)[0]
    depths = (rest - angles[minima]) * DEG  # flexion peaks below rest, rad
    swings = minima[depths > 0.01]
    assert len(swings) >= 3
    periods = np.diff(swings) * DT
    assert np.all((periods > 1.0) & (periods < 1.3)), periods
    assert np.all(np.diff(depths[: len(swings)]) < 0)  # each swing smaller than the last
    assert depths[0] < (175.0 - rest) * DEG  # the first swing already lost energy


# --------------------------------------------------------------------------- EMG


def test_emg_amplitude_follows_excitation_over_a_rest_floor(d0: ParticipantParameters) -> None:
    synthesizer = EmgSynthesizer(d0.replace(powerline_uv=0.0, motion_artefact_uv_per_rad_s2=0.0), np.random.default_rng(1))
    levels = {}
    for excitation in (0.0, 0.1, 0.2, 0.4):
        synthesizer.reset(excitation, 0.0)
        raw = np.concatenate([synthesizer.tick(excitation, 0.0, 0.0) for _ in range(200)])
        levels[excitation] = np.sqrt(np.mean(raw**2, axis=0))
    assert 1.0 < levels[0.0][0] < 6.0  # a rest floor of a few microvolts
    signal_rms = {e: np.sqrt(levels[e][0] ** 2 - levels[0.0][0] ** 2) for e in (0.1, 0.2, 0.4)}
    assert signal_rms[0.2] / signal_rms[0.1] == pytest.approx(2.0, rel=0.1)
    assert signal_rms[0.4] / signal_rms[0.2] == pytest.approx(2.0, rel=0.1)
    assert signal_rms[0.4] == pytest.approx(0.4 * d0.emg_mvc_ext_uv, rel=0.1)
    # crosstalk: the idle flexor electrode picks up a little of the extensor
    assert levels[0.4][1] == pytest.approx(np.hypot(levels[0.0][1], d0.crosstalk * signal_rms[0.4]), rel=0.15)


def test_rest_emg_has_a_few_microvolts_and_powerline(d0: ParticipantParameters) -> None:
    plant = SimulatedLeg(d0.replace(powerline_uv=5.0))
    plant.start(PlantContext(mode="passive", reference=Sine()))
    plant.instruct("relax")
    frames = [plant.step(0.0, vent=True) for _ in range(250)]
    rms = tick_rms(frames)
    assert np.all((rms.mean(axis=0) > 1.0) & (rms.mean(axis=0) < 8.0))
    raw = np.concatenate([f.emg_uv for f in frames])[:, 0]
    freqs, power = signal.welch(raw, fs=2000.0, nperseg=2000)
    at_50 = power[np.argmin(np.abs(freqs - 50.0))]
    around = np.median(power[(freqs > 30.0) & (freqs < 70.0)])
    assert at_50 > 20.0 * around


def test_mvc_tasks_hold_the_shank_and_release_it_gently(d0: ParticipantParameters) -> None:
    plant = SimulatedLeg(d0)
    start = plant.start(PlantContext(mode="passive", reference=Sine())).truth["angle_deg"]
    plant.instruct("mvc-extension")
    frames = [plant.step(0.0, vent=True) for _ in range(150)]
    angles = truth(frames, "angle_deg")
    assert np.max(np.abs(angles - start)) < 8.0  # isometric-ish against the hold
    assert np.max(truth(frames, "muscle_torque_ext_nm")) > 2.0 * d0.body_mass_kg  # ~2-3.5 N m/kg
    mvc_rms = tick_rms(frames)[50:, 0].mean()
    plant.instruct("relax")
    after = [plant.step(0.0, vent=True) for _ in range(150)]
    assert np.max(np.abs(truth(after, "angle_deg") - start)) < 10.0  # no fling when the hold lets go
    rest_rms = tick_rms(after)[75:, 0].mean()
    assert mvc_rms > 30.0 * rest_rms
    plant.instruct("mvc-flexion")
    flex = [plant.step(0.0, vent=True) for _ in range(150)]
    assert np.max(truth(flex, "muscle_torque_flex_nm")) > 0.35 * d0.flexion_strength_nm_per_kg * d0.body_mass_kg


def test_core_calibration_procedure_runs_on_the_simulated_leg(d0: ParticipantParameters) -> None:
    plant = SimulatedLeg(d0)
    calibration = measure_calibration(plant, seed=3)
    rest = plant.resting_angle_q() / DEG + 90.0
    # the calibrated angle of the relaxed leg reads 90: offset = 90 - (rest + bias)
    assert calibration.imu_offset_deg == pytest.approx(90.0 - rest - plant.imu.bias_deg, abs=0.3)
    floors = np.asarray(calibration.emg.rest_floor_uv)
    mvcs = np.asarray(calibration.emg.mvc_uv)
    assert np.all((floors > 1.0) & (floors < 8.0))
    assert np.all(mvcs > 20.0 * floors)


def test_emg_leads_muscle_torque_by_100_to_200_ms(d0: ParticipantParameters) -> None:
    """Cross-correlation of the extensor's EMG envelope with its torque in an active session."""
    plant = SimulatedLeg(d0)
    _, _, frames = run_session(plant, "active", 60.0, vent=True)
    skip = 250
    envelope = tick_rms(frames)[:, 0]
    torque = truth(frames, "muscle_torque_ext_nm")
    # band 0.4-4 Hz: remove the slow task waveform (whose shape the force-velocity compensation
    # distorts) and the tick-to-tick EMG variance, keep the voluntary fluctuations
    b, a = signal.butter(2, [0.4, 4.0], btype="bandpass", fs=50.0)
    x = signal.filtfilt(b, a, envelope)[skip:]
    y = signal.filtfilt(b, a, torque)[skip:]
    lags = np.arange(-10, 26)
    corr = np.array([np.corrcoef(x[: len(x) - lag], y[lag:])[0, 1] if lag >= 0 else np.corrcoef(x[-lag:], y[:lag])[0, 1] for lag in lags])
    i = int(np.argmax(corr))
    # sub-tick peak by parabolic interpolation
    offset = 0.5 * (corr[i - 1] - corr[i + 1]) / (corr[i - 1] - 2 * corr[i] + corr[i + 1])
    lead_s = (lags[i] + offset) * DT
    assert corr[i] > 0.15
    assert 0.08 <= lead_s <= 0.2, lead_s


# --------------------------------------------------------------------------- behaviour


def high_frequency_error_rms(reference: np.ndarray, frames: list[SensorFrame]) -> float:
    """RMS of the tracking error above 0.7 Hz: near zero for smooth tracking, large for an oscillating human."""
    error = (reference - truth(frames, "angle_deg"))[250:]
    b, a = signal.butter(2, 0.7, btype="highpass", fs=50.0)
    return float(np.sqrt(np.mean(signal.filtfilt(b, a, error) ** 2)))


def test_active_participant_tracks_alone_and_error_grows_as_effort_falls(d0: ParticipantParameters) -> None:
    errors = []
    for effort in (1.0, 0.8, 0.6):
        plant = SimulatedLeg(d0.replace(effort=effort))
        _, reference, frames = run_session(plant, "active", 40.0, vent=True)
        errors.append(rmse(reference, frames))
        assert high_frequency_error_rms(reference, frames) < 1.0  # stable, not oscillating
    assert 0.5 < errors[0] < 3.0
    assert errors[0] < errors[1] < errors[2] < 8.0


def test_a_delayed_high_gain_human_oscillates(d0: ParticipantParameters) -> None:
    """The reason the feedback gains are modest: with the visuomotor delay, high gain is unstable."""
    plant = SimulatedLeg(d0.replace(feedback_gain=3.0))
    _, reference, frames = run_session(plant, "active", 30.0, vent=True)
    assert high_frequency_error_rms(reference, frames) > 3.0


def test_passive_participant_is_relaxed_with_occasional_bursts() -> None:
    parameters = preset("P1")
    plant = SimulatedLeg(parameters, seed=1)  # (bursts are random: seed 0 happens to have none in its first minute)
    _, _, frames = run_session(plant, "passive", 60.0, vent=True)
    excitation = np.maximum(truth(frames, "excitation_ext"), truth(frames, "excitation_flex"))
    assert np.median(excitation) == pytest.approx(parameters.resting_tone)
    assert np.mean(excitation > 2.0 * parameters.resting_tone) < 0.2  # mostly relaxed
    assert excitation.max() > 3.0 * parameters.resting_tone  # but with involuntary bursts
    plant.start(PlantContext(mode="passive", reference=Sine()))
    plant.instruct("relax")
    relaxed = [plant.step(0.0, vent=True) for _ in range(1500)]
    assert np.all(truth(relaxed, "excitation_ext") == parameters.resting_tone)


def test_stretch_reflex_responds_to_fast_stretch_only(d0: ParticipantParameters) -> None:
    def drop(parameters: ParticipantParameters) -> float:
        plant = SimulatedLeg(parameters)
        plant.start(PlantContext(mode="passive", reference=Sine()))
        plant.instruct("relax")
        plant.leg.q = knee_deg_to_q(170.0)
        plant.actuator.reset(plant.leg.q)
        return float(max(plant.step(0.0, vent=True).truth["excitation_ext"] for _ in range(100)))

    assert drop(d0) == pytest.approx(d0.resting_tone)
    assert drop(d0.replace(stretch_reflex_gain=0.1)) > d0.resting_tone + 0.05


def test_passive_pid_tracking_is_about_as_hard_as_in_the_paper() -> None:
    """PID on the 0.2 Hz 90-120 sine: a few degrees passive (heavy P1 hardest), lower in active mode."""
    results = {}
    for name in ("P1", "P5"):
        for mode in ("passive", "active"):
            plant = SimulatedLeg(preset(name))
            _, reference, frames = run_session(plant, mode, 40.0, controller=Pid())
            results[name, mode] = rmse(reference, frames, skip_s=0.0)
    assert 1.5 < results["P5", "passive"] < 3.5
    assert 3.0 < results["P1", "passive"] < 7.0
    assert results["P1", "passive"] > 1.5 * results["P5", "passive"]
    for name in ("P1", "P5"):
        assert 1.0 < results[name, "active"] < results[name, "passive"]


# --------------------------------------------------------------------------- speed


