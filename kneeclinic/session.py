"""Assembling one session from its configuration, and running it into a session file.

The same path serves ``kneeclinic run``, ``batch`` and the TUI:
:func:`prepare_session` checks everything (participant ID, plugin names and options,
protocol, safety limits) before anything is written, then measures or loads the
calibration; :func:`run_prepared` creates the session file and runs the loop.
"""

from __future__ import annotations

import platform
import re
import sys
from collections.abc import Mapping
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np

import kneeclinic
from kneeclinic.api import MODES, Controller, ControllerContext, Mode, Plant, PluginError, Reference
from kneeclinic.calibration import Calibration, load_calibration, measure_calibration, save_calibration
from kneeclinic.device_limits import check_device_limits
from kneeclinic.emg_notch import PowerlineNotch, clinic_notch, emg_sos
from kneeclinic.clock import FastClock, LoopClock, WallClock
from kneeclinic.excitation import Excitation, ExcitedController, describe_excitation
from kneeclinic.koopman.model_file import load_model
from kneeclinic.live import LiveBuffer
from kneeclinic.plugins import PluginRegistry
from kneeclinic.protocols import load_protocol
from kneeclinic.runner import SessionResult, SessionRunner
from kneeclinic.safety import SafetyLimits, SafetySupervisor
from kneeclinic.store.ids import DataLayout, validate_participant_id
from kneeclinic.store.session_file import SessionWriter
from kneeclinic.tuning.store import PID_CONTROLLER, TunedGainsError, device_key, load_tuned, resolve_pid_gains


class SessionSetupError(ValueError):
    """The session cannot start as configured; the message says which setting and why."""


@dataclass(frozen=True)
class SessionConfig:
    """Everything that defines one session; defaults are the paper's."""

    participant: str
    """Who is in the exoskeleton: a simulated preset (``P1``), ``random:SEED``, a parameter file, or an ID."""
    mode: Mode = "passive"
    plant: str = "simulated-leg"
    plant_options: Mapping[str, Any] = field(default_factory=dict)
    controller: str = "pid"
    controller_options: Mapping[str, Any] = field(default_factory=dict)
    options: Mapping[str, Any] = field(default_factory=dict)
    """Options offered to both plant and controller (``--option key=value``); each must be known to one."""
    protocol: str = "sine-0.20hz-90-120"
    duration_s: float = 60.0
    realtime: bool = False
    speed: float = 1.0
    seed: int = 0
    data_dir: Path = Path("sessions")
    out_dir: Path | None = None
    participant_id: str | None = None
    safety: SafetyLimits = field(default_factory=SafetyLimits)
    stop_after_fault_s: float | None = 1.0
    model_path: Path | None = None
    """A Koopman model file for model-based controllers (``kneeclinic train`` writes them)."""
    powerline: PowerlineNotch | None = None
    """The EMG powerline notch for this session; None: the clinic's setting (``<data dir>/clinic.json``), else off."""
    excitation: Excitation | None = None
    """Informative collection: a seeded dither added to the controller's duty before the
    supervisor (:mod:`kneeclinic.excitation`); recorded in the session file either way."""


def describe_model(model: Any | None, path: Path | None, participant_id: str) -> dict[str, Any]:
    """The model identity recorded in a session file; ``label`` is what summaries report."""
    if model is None:
        return {"label": "none", "identity": "none"}
    described = dict(model.describe())
    own = described.get("participant") == participant_id
    return {**described, "label": "personalized" if own else "non-personalized", "file": str(path)}


def derive_participant_id(participant: str) -> str:
    """The pseudonymous storage ID for a participant spec: ``random:7`` -> ``random-7``,
    ``random:clinical:7`` -> ``random-clinical-7``, a file -> its stem."""
    if participant.startswith("random:"):
        return "random-" + participant.split(":", 1)[1].replace(":", "-")
    if participant.endswith(".toml") or "/" in participant:
        return re.sub(r"[^A-Za-z0-9_-]", "-", Path(participant).stem)[:32]
    return participant


@dataclass
class PreparedSession:
    """A checked, calibrated session, ready to run."""

    config: SessionConfig
    participant_id: str
    plant: Plant
    controller: Controller
    reference: Reference
    supervisor: SafetySupervisor
    calibration: Calibration
    calibration_source: str
    path: Path
    metadata: dict[str, Any]
    emg_sos: np.ndarray | None = None
    """The live EMG filter's sections when a powerline notch is on (None: the band-pass alone)."""


def _check_config(config: SessionConfig) -> None:
    if config.mode not in MODES:
        raise SessionSetupError(f"mode '{config.mode}' is not one of {', '.join(MODES)}")
    if not (config.duration_s > 0 and np.isfinite(config.duration_s)):
        raise SessionSetupError(f"duration {config.duration_s} s must be positive")
    if not config.speed > 0:
        raise SessionSetupError(f"speed {config.speed} must be positive")


def _close_quietly(plant: Plant) -> None:
    """Release a plant that will not run (a refused session); its own failure changes nothing."""
    try:
        plant.close()
    except Exception:
        pass


def prepare_session(
    config: SessionConfig,
    registry: PluginRegistry,
    *,
    controller_override: Controller | None = None,
    reference_override: Reference | None = None,
) -> PreparedSession:
    """Check the whole configuration and calibrate; raises a clear error before writing anything.

    ``controller_override``: a core controller to run instead of a plugin (the tuning
    step's relay test, :mod:`kneeclinic.tuning`); ``config.controller`` then only names it.
    ``reference_override``: a reference to use instead of loading ``config.protocol``.
    """
    _check_config(config)
    try:
        participant_id = validate_participant_id(config.participant_id or derive_participant_id(config.participant))
    except ValueError as exc:
        raise SessionSetupError(str(exc)) from None
    layout = DataLayout(config.data_dir)
    if reference_override is not None:
        reference = reference_override
    else:
        reference = load_protocol(config.protocol, registry, search_dirs=[config.data_dir / "protocols"])

    if "participant" in config.options or "participant" in config.plant_options:
        raise SessionSetupError("option 'participant': give the participant with --participant, not as a plugin option")
    plant_options = {**config.plant_options, "participant": config.participant}
    plant, plant_used = registry.make_plant(config.plant, plant_options, shared=config.options)
    limits = config.safety
    try:
        check_device_limits(plant.device_limits(), limits)
        limits.validate(plant.hard_limits_deg)
    except ValueError as exc:
        _close_quietly(plant)
        raise SessionSetupError(f"plant '{config.plant}': {exc}") from None
    ref_lo, ref_hi = reference.bounds_deg()
    safe_lo, safe_hi = limits.safe_range_deg
    if ref_lo < safe_lo or ref_hi > safe_hi:
        raise SessionSetupError(
            f"protocol '{config.protocol}' spans {ref_lo:.0f}-{ref_hi:.0f} deg, outside the participant's "
            f"safe range {safe_lo:.0f}-{safe_hi:.0f} deg"
        )
    model = load_model(config.model_path) if config.model_path is not None else None
    context = ControllerContext(
        safe_range_deg=limits.safe_range_deg, model=model, deadline=config.realtime or plant.paced_by_device
    )
    controller_options = dict(config.controller_options)
    gains_source: dict[str, Any] | None = None
    if controller_override is not None:
        controller, controller_used = controller_override, set()
    else:
        if config.controller == PID_CONTROLLER:
            try:
                stored = load_tuned(layout, participant_id, device_key(config.plant, plant))
            except TunedGainsError as exc:
                raise SessionSetupError(str(exc)) from None
            added, gains_source = resolve_pid_gains(stored, controller_options, config.options)
            controller_options = {**added, **controller_options}
        controller, controller_used = registry.make_controller(
            config.controller, controller_options, context, shared=config.options
        )
        if config.excitation is not None:
            controller = ExcitedController(controller, config.excitation, context.dt_s)
    unknown = sorted(set(config.options) - plant_used - controller_used)
    if unknown:
        raise SessionSetupError(
            f"--option {', '.join(unknown)}: known to neither plant '{config.plant}' nor controller "
            f"'{config.controller}' (prefix with plant. or controller. to address one)"
        )

    try:
        notch = config.powerline if config.powerline is not None else clinic_notch(config.data_dir)
    except ValueError as exc:
        _close_quietly(plant)
        raise SessionSetupError(str(exc)) from None
    filter_sos = emg_sos(notch)

    calibration_path = layout.calibration_path(participant_id)
    if calibration_path.exists():
        calibration = load_calibration(calibration_path)
        calibration_source = str(calibration_path)
    else:
        calibration = measure_calibration(plant, seed=config.seed, emg_sos=filter_sos)
        save_calibration(calibration, calibration_path)
        calibration_source = "measured before this session"

    started = datetime.now(timezone.utc).astimezone()
    out_dir = config.out_dir if config.out_dir is not None else layout.sessions_dir(participant_id)
    path = layout.new_session_path(participant_id, config.mode, config.controller, started, directory=out_dir)
    supervisor = SafetySupervisor(
        limits, hard_limits_deg=plant.hard_limits_deg, measures_pressure=plant.measures_pressure
    )
    metadata = _metadata(
        config, registry, participant_id, reference, plant, controller, calibration, calibration_source, started, model
    )
    if gains_source is not None:
        metadata["controller"]["gains_source"] = gains_source
    metadata["emg"] = {"powerline_notch": notch.to_dict() if notch is not None else "off"}
    return PreparedSession(
        config=config,
        participant_id=participant_id,
        plant=plant,
        controller=controller,
        reference=reference,
        supervisor=supervisor,
        calibration=calibration,
        calibration_source=calibration_source,
        path=path,
        metadata=metadata,
        emg_sos=filter_sos,
    )


def _metadata(
    config: SessionConfig,
    registry: PluginRegistry,
    participant_id: str,
    reference: Reference,
    plant: Plant,
    controller: Controller,
    calibration: Calibration,
    calibration_source: str,
    started: datetime,
    model: Any | None,
) -> dict[str, Any]:
    limits = config.safety
    return {
        "participant": participant_id,
        "mode": config.mode,
        "started_at": started.isoformat(timespec="milliseconds"),
        "duration_s_planned": config.duration_s,
        "seed": config.seed,
        "realtime": config.realtime,
        "protocol": {"name": reference.name or config.protocol, "kind": reference.kind, "parameters": dict(reference.params)},
        "controller": {"name": config.controller, "settings": controller.describe()},
        "model": describe_model(model, config.model_path, participant_id),
        "excitation": describe_excitation(config.excitation),
        "plant": {"name": config.plant, "participant": config.participant, "settings": plant.describe()},
        "calibration": {**calibration.to_dict(), "source": calibration_source},
        "safety": {
            "safe_range_deg": list(limits.safe_range_deg),
            "margin_deg": limits.margin_deg,
            "hard_limits_deg": list(plant.hard_limits_deg),
            "max_slew_per_tick": limits.max_slew_per_tick,
            "controller_budget_ms": limits.controller_budget_ms,
        },
        "software": {
            "kneeclinic": kneeclinic.__version__,
            "python": sys.version.split()[0],
            "platform": platform.platform(),
            "numpy": np.__version__,
            **installed_versions(RECORDED_PACKAGES),
        },
        "plugins": {f"{reg.kind}:{reg.name}": f"{reg.version} ({reg.source})" for reg in registry.all()},
    }


FAST_FLUSH_EVERY_TICKS = 250
"""Ticks between session-file flushes when a simulation runs on the fast clock (5 s of simulated
data, a few hundredths of a second of wall-clock time at 150-300x): such a session is still
flushed at least once a wall-clock second, and a crash loses at most that second (SPEC section 5).
A real-time session (or a device-paced one) keeps the writer's 50 ticks, one second of data.
Why: each flush writes and flushes the 14 datasets of the file, about 0.5 ms, which at every 50
ticks was 10 us of a 60 us simulated tick (issue 13)."""

RECORDED_PACKAGES = ("scipy", "osqp", "daqp", "h5py", "torch", "pyserial", "pluggy")
"""Third-party packages whose version a session file records (the ones in or near the control
path, docs/soup.md), read from the installed distributions without importing them."""


def installed_versions(names: tuple[str, ...]) -> dict[str, str]:
    """``{name: version}`` of each installed distribution (``"not installed"`` otherwise)."""
    from importlib.metadata import PackageNotFoundError, version

    found: dict[str, str] = {}
    for name in names:
        try:
            found[name] = version(name)
        except PackageNotFoundError:
            found[name] = "not installed"
    return found


def run_prepared(
    prepared: PreparedSession,
    *,
    live: LiveBuffer | None = None,
    clock: LoopClock | None = None,
    on_runner: Any = None,
) -> SessionResult:
    """Create the session file, run the loop into it, and write the summary."""
    config = prepared.config
    if clock is None:
        clock = WallClock(config.speed) if config.realtime else FastClock()
    prepared.path.parent.mkdir(parents=True, exist_ok=True)
    writer_options: dict[str, Any] = {}
    if isinstance(clock, FastClock) and not prepared.plant.paced_by_device:
        writer_options["flush_every_ticks"] = FAST_FLUSH_EVERY_TICKS
    with SessionWriter.create(prepared.path, prepared.metadata, **writer_options) as writer:
        runner = SessionRunner(
            plant=prepared.plant,
            controller=prepared.controller,
            reference=prepared.reference,
            mode=config.mode,
            duration_s=config.duration_s,
            supervisor=prepared.supervisor,
            calibration=prepared.calibration,
            recorder=writer,
            clock=clock,
            live=live,
            stop_after_fault_s=config.stop_after_fault_s,
            seed=config.seed,
            emg_sos=prepared.emg_sos,
        )
        if on_runner is not None:
            on_runner(runner)
        result = runner.run()
        writer.close(summary_of(result))
    return result


def summary_of(result: SessionResult) -> dict[str, Any]:
    """The figures stored in the file's summary and printed by ``run --json``."""
    return {
        "status": result.status,
        "rmse_deg": result.rmse_deg,
        "duration_s": result.duration_s,
        "ticks": result.ticks,
        "safety_events": result.safety_trips,
        "tick_ms_p50": result.tick_ms_p50,
        "tick_ms_p99": result.tick_ms_p99,
        "wall_s": result.wall_s,
        "error": result.error or "",
        "realtime": result.realtime,
    }


def run_session(config: SessionConfig, registry: PluginRegistry, *, live: LiveBuffer | None = None) -> tuple[PreparedSession, SessionResult]:
    """Prepare and run one session (the headless ``kneeclinic run``)."""
    prepared = prepare_session(config, registry)
    return prepared, run_prepared(prepared, live=live)


def check_controller(config: SessionConfig, registry: PluginRegistry) -> None:
    """Build the configured controller once, without a plant or a file: a setup screen calls this
    so that a controller that cannot run (KMPC without a model, a bad option) is refused when
    the clinician chooses it, not when the session starts. Raises what building raises."""
    model = load_model(config.model_path) if config.model_path is not None else None
    context = ControllerContext(safe_range_deg=config.safety.safe_range_deg, model=model, deadline=config.realtime)
    registry.make_controller(config.controller, config.controller_options, context, shared={})


__all__ = [
    "check_controller",
    "PluginError",
    "PreparedSession",
    "SessionConfig",
    "SessionSetupError",
    "derive_participant_id",
    "prepare_session",
    "run_prepared",
    "run_session",
    "summary_of",
]
