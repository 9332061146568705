"""The PID data-collection plan: groups per mode, rests between them, and progress through it.

The paper's protocol is the default: 5 passive then 5 active groups of 60 s of the
data-collection PID on the 0.20 Hz 90-120 degree sine, seeds ``seed, seed + 1, ...``
per group as in :func:`kneeclinic.koopman.collection.collect_paper_sessions`. A rest
follows every group but the last. The plan is pure data: the TUI walks its
:meth:`CollectionPlan.steps`, runs each session step through the session path and
counts each rest down; :meth:`CollectionPlan.progress` says how far the whole
collection has come, in planned seconds.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Literal

from kneeclinic.api import MODES, Mode
from kneeclinic.background import BackgroundSession
from kneeclinic.control_process import session_job
from kneeclinic.excitation import Excitation
from kneeclinic.plugins import PluginRegistry
from kneeclinic.session import SessionConfig

StepKind = Literal["session", "rest"]


@dataclass(frozen=True)
class CollectionStep:
    """One step of a collection: a PID session (one group) or a rest."""

    index: int
    kind: StepKind
    mode: Mode
    group: int
    """1-based group number within its mode."""
    seconds: float
    seed: int

    def label(self, groups: int) -> str:
        if self.kind == "rest":
            return f"rest {self.seconds:.0f} s"
        return f"{self.mode} group {self.group}/{groups}"


@dataclass(frozen=True)
class CollectionPlan:
    """How a participant's PID data are collected (the paper's defaults)."""

    modes: tuple[Mode, ...] = ("passive", "active")
    groups: int = 5
    duration_s: float = 60.0
    rest_s: float = 60.0
    protocol: str = "sine-0.20hz-90-120"
    controller: str = "pid"
    seed: int = 0
    excitation: Excitation | None = field(default_factory=Excitation)
    """Informative collection (:mod:`kneeclinic.excitation`): the dither added to the PID's
    duty, or None for PID only. Each group's excitation seed is ``excitation.seed`` plus the
    group's session seed, so every group has its own reproducible dither. The default
    (telegraph, +-0.15 duty, holds 0.1-0.5 s) was chosen from measurements (docs/kmpc.md)."""

    def __post_init__(self) -> None:
        if not self.modes or any(m not in MODES for m in self.modes):
            raise ValueError(f"collection modes {self.modes!r} must be some of {', '.join(MODES)}")
        if self.groups < 1:
            raise ValueError(f"collection groups {self.groups} must be at least 1")
        if not (math.isfinite(self.duration_s) and self.duration_s > 0):
            raise ValueError(f"collection group duration {self.duration_s} s must be positive")
        if not (math.isfinite(self.rest_s) and self.rest_s >= 0):
            raise ValueError(f"collection rest {self.rest_s} s must not be negative")

    def steps(self) -> list[CollectionStep]:
        """Sessions in run order, a rest after each but the last (none when ``rest_s`` is 0)."""
        steps: list[CollectionStep] = []
        n_sessions = len(self.modes) * self.groups
        session_no = 0
        for mode in self.modes:
            for group in range(1, self.groups + 1):
                steps.append(CollectionStep(len(steps), "session", mode, group, self.duration_s, self.seed + session_no))
                session_no += 1
                if session_no < n_sessions and self.rest_s > 0:
                    steps.append(CollectionStep(len(steps), "rest", mode, group, self.rest_s, self.seed + session_no))
        return steps

    @property
    def n_sessions(self) -> int:
        return len(self.modes) * self.groups

    @property
    def total_s(self) -> float:
        """Planned seconds, sessions and rests together."""
        return sum(step.seconds for step in self.steps())

    def progress(self, step_index: int, seconds_into_step: float) -> float:
        """Fraction of the whole collection done, in [0, 1], at ``seconds_into_step`` of step ``step_index``."""
        steps = self.steps()
        if step_index >= len(steps):
            return 1.0
        done = sum(step.seconds for step in steps[:step_index])
        done += min(max(seconds_into_step, 0.0), steps[step_index].seconds)
        return done / self.total_s

    def session_config(self, step: CollectionStep, base: SessionConfig) -> SessionConfig:
        """The session for one group: ``base`` (device, participant, safety) with this plan's settings."""
        if step.kind != "session":
            raise ValueError(f"step {step.index} is a rest, not a session")
        return replace(
            base,
            mode=step.mode,
            controller=self.controller,
            controller_options={},
            model_path=None,
            protocol=self.protocol,
            duration_s=self.duration_s,
            seed=step.seed,
            excitation=self.group_excitation(step),
        )

    def group_excitation(self, step: CollectionStep) -> Excitation | None:
        """The excitation of one group (its own seed), or None without one."""
        if self.excitation is None:
            return None
        return self.excitation.with_seed(self.excitation.seed + step.seed)


Decision = Literal["repeat", "skip"]


@dataclass
class CollectionProgress:
    """Where a running collection is; written by its thread, read by the UI."""

    step_index: int = 0
    step_started: float = 0.0
    """``time.monotonic()`` when the current step began (rests count down from it)."""
    session: BackgroundSession | None = None
    files: list[Path] = field(default_factory=list)
    rmse_deg: dict[int, float] = field(default_factory=dict)
    """Each finished group's tracking RMSE, by step index (a quick check of the data's quality)."""
    interrupted: dict[int, str] = field(default_factory=dict)
    """Groups that ended in the safe state (E-stop or a fault), by step index: why. Their
    files are kept (status ``faulted``) and are never chosen for training by default."""
    status: str = "ready"
    """``ready``, ``running``, ``held``, ``completed``, ``stopped`` or ``failed``."""
    message: str = ""
    held_reason: str = ""
    """While ``held``: what stopped the plan (an E-stop, a safety event)."""
    rearmed: bool = False
    """While ``held``: the clinician has re-armed; the plan still waits for continue or skip."""


class CollectionRun:
    """Walks a plan in its own thread: each group through the session path, each rest on a timer.

    An E-stop or any safety event **holds the whole plan**: the running group ends at once
    in the safe state (its file is kept, marked interrupted), a rest stops counting, and
    nothing moves again until the clinician explicitly re-arms (:meth:`rearm`) and then
    explicitly continues (:meth:`resume`: repeat the interrupted group, or skip it).
    Stopping ends the collection. Rests run at the device's pace (``rest_s / speed``)
    and can be skipped.
    """

    def __init__(
        self,
        plan: CollectionPlan,
        base: SessionConfig,
        registry: PluginRegistry,
        *,
        new_live: Callable[[], object] | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.plan = plan
        # A group ends on the tick its supervisor enters the safe state: the plan holds.
        self.base = replace(base, stop_after_fault_s=0.0)
        self.registry = registry
        self.steps = plan.steps()
        self.progress = CollectionProgress()
        self._new_live = new_live
        self._clock = clock
        self._stop = threading.Event()
        self._skip_rest = threading.Event()
        self._hold = threading.Event()
        self._wake = threading.Event()
        self._decision: Decision | None = None
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self.finished = threading.Event()

    def start(self) -> None:
        self._thread = threading.Thread(target=self.run, name="kneeclinic-collection", daemon=True)
        self._thread.start()

    def run(self) -> CollectionProgress:
        progress = self.progress
        progress.status = "running"
        index = 0
        try:
            while index < len(self.steps):
                if self._stop.is_set():
                    progress.status = "stopped"
                    break
                step = self.steps[index]
                progress.step_index = step.index
                progress.step_started = self._clock()
                if step.kind == "rest":
                    self._rest(step.seconds / (self.base.speed if self.base.realtime else 1.0))
                    outcome = "done"
                    if self._hold.is_set():
                        self._enter_hold(f"E-stop during {step.label(self.plan.groups)}")
                        outcome = "held"
                else:
                    outcome = self._run_group(step)
                if outcome in ("stopped", "failed"):
                    break
                if outcome == "held":
                    decision = self._wait_for_decision()
                    if decision is None:
                        progress.status = "stopped"
                        progress.message = f"stopped while held at {step.label(self.plan.groups)}"
                        break
                    if step.kind == "session" and decision == "repeat":
                        continue  # the same group again, as a new session file
                index += 1
            else:
                progress.status = "completed"
                progress.step_index = len(self.steps)
        finally:
            self.finished.set()
        return progress

    def _run_group(self, step: CollectionStep) -> str:
        """Run one group; ``done``, ``held`` (it ended in the safe state), ``stopped`` or ``failed``."""
        progress = self.progress
        live = self._new_live() if self._new_live is not None else None
        session = session_job(self.plan.session_config(step, self.base), self.registry, live=live)  # type: ignore[arg-type]
        with self._lock:
            progress.session = session
            held_before_start = self._hold.is_set()
        if held_before_start:
            session.estop()  # an E-stop pressed while the group was being prepared: it never moves
        result = session.run()
        if session.prepared is not None and result is not None:
            progress.files.append(session.prepared.path)
            progress.rmse_deg[step.index] = result.rmse_deg
        if session.error is not None:
            progress.status, progress.message = "failed", session.error
            return "failed"
        if self._stop.is_set() or (result is None and not self._hold.is_set()):
            progress.status = "stopped"
            progress.message = f"stopped during {step.label(self.plan.groups)}"
            return "stopped"
        if result is None or result.status == "faulted" or self._hold.is_set():
            faults = [e for e in (result.events if result is not None else []) if e.kind not in ("rearmed", "note")]
            reason = f"{faults[-1].kind} at {faults[-1].time_s:.1f} s" if faults else "E-stop"
            progress.interrupted[step.index] = reason
            progress.rmse_deg.pop(step.index, None)
            self._enter_hold(f"{step.label(self.plan.groups)} interrupted: {reason}")
            return "held"
        if result.status == "stopped":
            progress.status = "stopped"
            progress.message = f"stopped during {step.label(self.plan.groups)}"
            return "stopped"
        return "done"

    def _enter_hold(self, reason: str) -> None:
        self._hold.set()
        self.progress.held_reason = reason
        self.progress.rearmed = False
        self.progress.status = "held"

    def _wait_for_decision(self) -> Decision | None:
        """Block until the clinician re-arms and continues (the decision) or stops (None)."""
        while not self._stop.is_set():
            self._wake.wait(0.05)
            self._wake.clear()
            with self._lock:
                decision = self._decision
                if decision is not None and self.progress.rearmed:
                    self._decision = None
                    self._hold.clear()
                    self.progress.status = "running"
                    self.progress.held_reason = ""
                    self.progress.rearmed = False
                    self.progress.session = None
                    return decision
        return None

    def _rest(self, seconds: float) -> None:
        self._skip_rest.clear()
        end = self._clock() + seconds
        while not self._stop.is_set() and not self._skip_rest.is_set() and not self._hold.is_set():
            remaining = end - self._clock()
            if remaining <= 0:
                return
            self._skip_rest.wait(min(0.05, remaining))

    def rest_remaining_s(self) -> float:
        """Seconds left in the current rest, in the device's own seconds (0 when not resting)."""
        index = self.progress.step_index
        if index >= len(self.steps) or self.steps[index].kind != "rest" or self.progress.status != "running":
            return 0.0
        pace = self.base.speed if self.base.realtime else 1.0
        return max(0.0, self.steps[index].seconds - (self._clock() - self.progress.step_started) * pace)

    def fraction_done(self) -> float:
        """The whole collection's progress in [0, 1], in planned seconds."""
        index = self.progress.step_index
        if self.progress.status == "completed" or index >= len(self.steps):
            return 1.0
        step = self.steps[index]
        if step.kind == "rest":
            into = step.seconds - self.rest_remaining_s()
        else:
            session = self.progress.session
            into = session.live.elapsed_s if session is not None else 0.0
        return self.plan.progress(index, into)

    # ------------------------------------------------------------ the clinician's actions

    @property
    def held(self) -> bool:
        """True from an E-stop or a safety event until the clinician re-arms and continues."""
        return self._hold.is_set() and not self.finished.is_set()

    def estop(self) -> None:
        """E-stop: vent at once and hold the whole plan (also during a rest, or between steps)."""
        with self._lock:
            self._hold.set()
            session = self.progress.session
        if session is not None:
            session.estop()  # a running group ends on this tick; the collection thread then holds the plan
        self._wake.set()

    def rearm(self) -> bool:
        """The clinician's re-arm while held (nothing moves yet); False when not held."""
        if not self.held:
            return False
        with self._lock:
            self.progress.rearmed = True
        self._wake.set()
        return True

    def resume(self, decision: Decision) -> bool:
        """Continue a held plan: ``repeat`` the interrupted group or ``skip`` it; needs a re-arm first.

        After a hold in a rest, both go on to the next group. False (nothing happens)
        when the plan is not held or not re-armed.
        """
        if decision not in ("repeat", "skip"):
            raise ValueError(f"unknown decision {decision!r}: repeat or skip")
        with self._lock:
            if not (self.held and self.progress.rearmed):
                return False
            self._decision = decision
        self._wake.set()
        return True

    def skip_rest(self) -> None:
        self._skip_rest.set()

    def stop(self) -> None:
        """Stop the collection: the running group ends (file closed as stopped), no further step starts."""
        self._stop.set()
        self._skip_rest.set()
        self._wake.set()
        session = self.progress.session
        if session is not None:
            session.stop()

    @property
    def done(self) -> bool:
        """True before it starts and after it has finished."""
        return self._thread is None or self.finished.is_set()

    def end(self, timeout_s: float = 10.0) -> bool:
        """Stop and wait until the current group's file is closed."""
        self.stop()
        if self._thread is None:
            return True
        return self.finished.wait(timeout_s)


__all__ = ["CollectionPlan", "CollectionProgress", "CollectionRun", "CollectionStep", "Decision"]
