"""The identification and tuning step: the relay test as a passive session, then gains or a refusal.

The calibration wizard's step after the actuator check, headless (the TUI, ``kneeclinic
tune`` and ``batch`` call it). The test runs through the one session path
(:func:`~kneeclinic.session.prepare_session` / :func:`~kneeclinic.session.run_prepared`:
safety supervisor, E-stop, a session file under ``<pid>/checks/``) with

- the participant relaxed (passive mode);
- a supervisor whose safe range is the test's window (90-120 degrees, narrowed to the
  participant's own safe range where that is narrower), so the knee can never leave it
  by more than the supervisor's margin;
- at most :data:`TUNING_MAX_S` seconds, ending as soon as the test has its cycles;
- no waiting in the safe state: any event (a trip, an E-stop) ends the test at once,
  vented, and the test is refused.

:class:`TuningRun` is what a UI drives: ``start()`` (its own thread), ``progress()``,
``estop()``, ``stop()``, ``result``; :func:`accept_tuning` stores the gains the clinician
accepts. Nothing is stored until then (``kneeclinic tune`` accepts a consistent test).
"""

from __future__ import annotations

import dataclasses
import math
import threading
from collections.abc import Callable
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np

from kneeclinic.api import ControllerContext, Reference
from kneeclinic.errors import describe_exception
from kneeclinic.live import LiveBuffer
from kneeclinic.plugins import PluginRegistry
from kneeclinic.runner import SessionRunner
from kneeclinic.session import (
    PreparedSession,
    SessionConfig,
    SessionSetupError,
    derive_participant_id,
    prepare_session,
    run_prepared,
)
from kneeclinic.store.ids import DataLayout
from kneeclinic.store.reader import SessionFile
from kneeclinic.tuning.analysis import InconsistentTest, Plausible, RelayEstimate, analyse_relay
from kneeclinic.tuning.relay import RelaySettings, RelayTestController
from kneeclinic.tuning.rule import TunedGains, gains_from_estimate
from kneeclinic.tuning.store import PID_CONTROLLER, StoredGains, device_key, load_tuned, save_tuned

TUNING_WINDOW_DEG: tuple[float, float] = (90.0, 120.0)
TUNING_MAX_S = 60.0
TUNING_CONTROLLER = "relay-test"
MIN_WINDOW_DEG = 20.0
CHECKS_FOLDER = "checks"


class RelayTestReference(Reference):
    """The test's notional reference: the hanging angle until the relay starts, then a smooth rise to the setpoint.

    The relay does not track it; it is what the screen shows and what the supervisor's
    tracking-divergence check compares with, so a knee that is where the test expects
    it is never far from it. The rise waits for the relay (``relay_started_s``, read from
    the test's controller each tick), however long the deadband probe takes: a pump with a
    larger deadband than the simulator's needs a longer probe, and a rise on a fixed clock
    ran 16 deg ahead of the knee still probing and tripped the test (measured: a deadband of
    0.25 instead of 0.15, the test refused at 4.5 s on every participant tried).
    """

    kind = "relay-test"

    def __init__(
        self, start_deg: float, setpoint_deg: float, relay_started_s: Callable[[], float], rise_s: float = 4.0
    ) -> None:
        self.start_deg, self.setpoint_deg = float(start_deg), float(setpoint_deg)
        self.rise_s = float(rise_s)
        self._relay_started_s = relay_started_s
        self.name = f"relay-test-{self.setpoint_deg:g}"
        self.params = {"start_deg": self.start_deg, "setpoint_deg": self.setpoint_deg, "rise_s": self.rise_s,
                       "rise_starts": "with the relay"}

    def angle_deg(self, time_s: Any) -> np.ndarray:
        times = np.asarray(time_s, dtype=float)
        started = self._relay_started_s()
        if not math.isfinite(started):
            return np.full(times.shape, self.start_deg)
        x = np.clip((times - started) / self.rise_s, 0.0, 1.0)
        return self.start_deg + (self.setpoint_deg - self.start_deg) * x * x * (3.0 - 2.0 * x)

    def bounds_deg(self) -> tuple[float, float]:
        return (min(self.start_deg, self.setpoint_deg), max(self.start_deg, self.setpoint_deg))


@dataclass(frozen=True)
class TuningResult:
    """What the step found: gains from a consistent test, or the reason it was refused."""

    accepted: bool
    """True when the test was consistent and gave gains (still to be stored: :func:`accept_tuning`)."""
    gains: TunedGains | None
    estimate: RelayEstimate | None
    reason: str
    duration_s: float
    knee_range_deg: tuple[float, float]
    window_deg: tuple[float, float]
    status: str
    device: str
    participant_id: str
    path: Path | None
    previous: StoredGains | None
    trace: dict[str, np.ndarray] | None = None
    """The test's trace (``time_s``, ``angle_deg``, ``duty_applied``) for the screen's plot."""

    def to_dict(self) -> dict[str, Any]:
        """The JSON of ``kneeclinic tune --json`` (without ``gains``: the caller adds those in use)."""
        out: dict[str, Any] = {
            "accepted": self.accepted,
            "duration_s": self.duration_s,
            "participant": self.participant_id,
            "device": self.device,
            "knee_range_deg": list(self.knee_range_deg),
            "window_deg": list(self.window_deg),
            "status": self.status,
            "file": str(self.path) if self.path is not None else None,
            "estimate": self.estimate.to_dict() if self.estimate is not None else None,
            "rule": self.gains.rule if self.gains is not None else None,
            "clamped": list(self.gains.clamped) if self.gains is not None else [],
        }
        if not self.accepted:
            out["reason"] = self.reason
        return out


def tuning_window(safe_range_deg: tuple[float, float]) -> tuple[float, float]:
    """The test's window: 90-120 degrees inside the participant's safe range; refused if too narrow."""
    low = max(TUNING_WINDOW_DEG[0], safe_range_deg[0])
    high = min(TUNING_WINDOW_DEG[1], safe_range_deg[1])
    if high - low < MIN_WINDOW_DEG:
        raise SessionSetupError(
            f"the participant's safe range {safe_range_deg[0]:.0f}-{safe_range_deg[1]:.0f} deg leaves only "
            f"{max(0.0, high - low):.0f} deg of the tuning window {TUNING_WINDOW_DEG[0]:.0f}-"
            f"{TUNING_WINDOW_DEG[1]:.0f} deg (at least {MIN_WINDOW_DEG:.0f} needed)"
        )
    return (low, high)


def tuning_config(base: SessionConfig) -> tuple[SessionConfig, RelaySettings]:
    """The test's session from ``base`` (device, participant, safety) and its relay settings."""
    window = tuning_window(base.safety.safe_range_deg)
    pid = base.participant_id or derive_participant_id(base.participant)
    out_dir = base.out_dir if base.out_dir is not None else DataLayout(base.data_dir).participant_dir(pid) / CHECKS_FOLDER
    config = dataclasses.replace(
        base,
        controller=TUNING_CONTROLLER,
        controller_options={},
        model_path=None,
        mode="passive",
        protocol=TUNING_CONTROLLER,
        duration_s=TUNING_MAX_S,
        out_dir=out_dir,
        stop_after_fault_s=0.0,
        safety=dataclasses.replace(base.safety, safe_range_deg=window),
    )
    settings = RelaySettings(setpoint_deg=window[0] + 0.6 * (window[1] - window[0]))
    return config, settings


class TuningRun:
    """One identification test, for a UI: start, watch, E-stop, read the result.

    ``progress()`` and ``result`` are safe to read from any thread; ``estop()`` vents
    from the next control tick on (the test is then refused: ``reason`` says E-stop).
    """

    def __init__(
        self,
        registry: PluginRegistry,
        base: SessionConfig,
        *,
        live: LiveBuffer | None = None,
        settings: RelaySettings | None = None,
        plausible: Plausible | None = None,
    ) -> None:
        self.registry = registry
        self.config, default_settings = tuning_config(base)
        self.settings = settings or default_settings
        self.plausible = plausible
        self.live = live or LiveBuffer(capacity=round(TUNING_MAX_S / 0.02) + 50)
        self.controller = RelayTestController(self.settings)
        self.prepared: PreparedSession | None = None
        self.runner: SessionRunner | None = None
        self.result: TuningResult | None = None
        self.error: str | None = None
        self.finished = threading.Event()
        self._lock = threading.Lock()
        self._cancel = threading.Event()
        self._thread: threading.Thread | None = None
        self.on_runner: Any = None
        """Optional callback given the runner as the loop starts (tests, benchmarks)."""

    # ------------------------------------------------------------------ running
    def start(self) -> None:
        self._thread = threading.Thread(target=self.run, name="kneeclinic-tuning", daemon=True)
        self._thread.start()

    def run(self) -> TuningResult | None:
        """Prepare, run the test and judge it, in the calling thread; None with ``error`` on bad setup."""
        try:
            prepared = prepare_session(
                self.config, self.registry, controller_override=self.controller,
                reference_override=RelayTestReference(
                    self.config.safety.safe_range_deg[0], self.settings.setpoint_deg,
                    lambda: self.controller.log.relay_started_s,
                ),
            )
            self.prepared = prepared
            device = device_key(self.config.plant, prepared.plant)
            previous = load_tuned(DataLayout(self.config.data_dir), prepared.participant_id, device)
            if self._cancel.is_set():
                prepared.plant.close()
                self.error = "cancelled before the test started"
                return None
            session = run_prepared(prepared, live=self.live, on_runner=self._attach)
            self.result = self._judge(prepared, session.status, session.duration_s, session.events, device, previous)
            return self.result
        except SessionSetupError as exc:
            self.error = str(exc)
        except Exception as exc:  # a plugin failing while being built: a message, never a crash
            self.error = describe_exception(exc)
        finally:
            self.finished.set()
        return None

    def _attach(self, runner: SessionRunner) -> None:
        with self._lock:
            self.runner = runner
            self.controller.on_finished = runner.stop
            if self._cancel.is_set():
                runner.stop()
        if self.on_runner is not None:
            self.on_runner(runner)

    def _judge(
        self, prepared: PreparedSession, status: str, duration_s: float, events: list[Any], device: str,
        previous: StoredGains | None,
    ) -> TuningResult:
        with SessionFile.open(prepared.path) as session:
            control = session.control
            trace = {k: np.asarray(control[k]) for k in ("time_s", "angle_deg", "duty_applied")}
        angles = trace["angle_deg"][np.isfinite(trace["angle_deg"])]
        knee_range = (float(angles.min()), float(angles.max())) if angles.size else (math.nan, math.nan)
        log = self.controller.log
        common = dict(
            duration_s=duration_s, knee_range_deg=knee_range, window_deg=self.config.safety.safe_range_deg,
            status=status, device=device, participant_id=prepared.participant_id, path=prepared.path,
            previous=previous, trace=trace,
        )
        trips = [e for e in events if e.kind != "rearmed"]
        reason = ""
        if trips:
            first = trips[0]
            reason = f"the supervisor stopped the test at {first.time_s:.1f} s: {first.message} ({first.kind})"
        elif log.probe_failed:
            reason = (f"the knee did not move with duties up to {self.settings.probe_max_duty:.2f} "
                      "(tube disconnected, pump or strap?)")
        elif status == "stopped" and not self.controller.finished:
            reason = "stopped before the test ended"
        if reason:
            return TuningResult(accepted=False, gains=None, estimate=None, reason=reason, **common)  # type: ignore[arg-type]
        try:
            estimate = analyse_relay(
                trace["time_s"], trace["angle_deg"], upward_switches_s=log.upward_switches_s,
                breakaway_duty=log.breakaway_duty, relay_duty=log.relay_duty,
                hysteresis_deg=self.settings.hysteresis_deg, plausible=self.plausible,
            )
        except InconsistentTest as exc:
            return TuningResult(accepted=False, gains=None, estimate=None, reason=str(exc), **common)  # type: ignore[arg-type]
        gains = gains_from_estimate(estimate)
        return TuningResult(accepted=True, gains=gains, estimate=estimate, reason="", **common)  # type: ignore[arg-type]

    # ------------------------------------------------------------- user actions
    def estop(self) -> None:
        """E-stop: vent from the next tick; before the loop runs, the test never starts."""
        with self._lock:
            runner = self.runner
            if runner is None:
                self._cancel.set()
        if runner is not None:
            runner.estop()

    def stop(self) -> None:
        """End the test at the next tick (it is then refused as stopped)."""
        with self._lock:
            self._cancel.set()
            runner = self.runner
        if runner is not None:
            runner.stop()

    def progress(self) -> dict[str, Any]:
        """Where the test is: ``phase`` (settle/probe/relay/done), ``elapsed_s``, ``cycles`` of those needed."""
        return {
            "phase": self.controller.phase,
            "elapsed_s": self.live.elapsed_s,
            "max_s": TUNING_MAX_S,
            "cycles": max(0, len(self.controller.log.upward_switches_s) - 1),
            "cycles_needed": self.settings.cycles,
            "finished": self.finished.is_set(),
        }

    @property
    def done(self) -> bool:
        return self.finished.is_set()

    def end(self, timeout_s: float = 10.0) -> bool:
        """Stop and wait until the test's file is closed."""
        self.stop()
        if self._thread is None:
            return True
        return self.finished.wait(timeout_s)


def accept_tuning(data_dir: Path, result: TuningResult, *, now: datetime | None = None) -> Path:
    """Store a consistent test's gains with the participant, for its device; returns the file."""
    if not result.accepted or result.gains is None or result.estimate is None:
        raise ValueError(f"a refused test gives no gains to store ({result.reason})")
    stored = StoredGains(
        device=result.device,
        gains=result.gains.options(),
        tuned_at=(now or datetime.now(timezone.utc)).astimezone().isoformat(timespec="seconds"),
        rule=result.gains.rule,
        test_file=str(result.path) if result.path is not None else "",
        estimate=result.estimate.to_dict(),
    )
    return save_tuned(DataLayout(data_dir), result.participant_id, stored)


def run_tuning(registry: PluginRegistry, base: SessionConfig, **kwargs: Any) -> TuningResult:
    """The step in the calling thread (``kneeclinic tune``, ``batch``); a bad setup raises SessionSetupError."""
    run = TuningRun(registry, base, **kwargs)
    result = run.run()
    if result is None:
        raise SessionSetupError(run.error or "the tuning test did not run")
    return result


def pid_defaults(registry: PluginRegistry) -> dict[str, float]:
    """The collection PID's own default gains (what a session uses when nothing was tuned)."""
    controller, _ = registry.make_controller(PID_CONTROLLER, {}, ControllerContext())
    described = controller.describe()
    return {k: float(described[k]) for k in ("kp", "ki", "kd") if k in described}


def gains_in_use(result: TuningResult, registry: PluginRegistry) -> tuple[dict[str, float], str]:
    """The gains later sessions use after this test, and where they come from."""
    if result.accepted and result.gains is not None:
        return result.gains.options(), "tuned"
    if result.previous is not None:
        return dict(result.previous.gains), "previous"
    return pid_defaults(registry), "default"
