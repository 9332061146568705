"""The tuning test in a control process of its own, as the TUI's sessions run (``kneeclinic.control_process``).

On a device (or the simulated leg at wall-clock pace) the relay test is a paced loop
like any session, and in the UI's interpreter it would share the GIL with the drawing
and a training job. :func:`tuning_job` gives the TUI a :class:`ProcessTuningRun` there:
the same interface as :class:`~kneeclinic.tuning.step.TuningRun` (``start``,
``progress``, ``estop``, ``stop``, ``end``, ``result``, ``error``, ``done``), with the test
running in the child through the ordinary ``TuningRun``. Ticks come through the shared
ring, progress and events up the pipe, E-stop and stop down it; the child E-stops if the
UI goes away, and the UI says so if the child does.
"""

from __future__ import annotations

from multiprocessing.connection import Connection
from typing import Any

from kneeclinic.control_process import (
    LOST_PROCESS_MESSAGE,
    ChildLink,
    Forwarder,
    control_context,
    enter_child,
    obey,
    stop_on_sigterm,
    wants_own_process,
)
from kneeclinic.live import LiveBuffer
from kneeclinic.plugins import LoadRecipe, PluginRegistry
from kneeclinic.session import SessionConfig
from kneeclinic.tuning.step import TuningRun


def tuning_job(registry: PluginRegistry, base: SessionConfig) -> TuningRun:
    """The tuning test a UI starts: in its own process where it has a deadline, as :func:`~kneeclinic.control_process.session_job`."""
    if wants_own_process(base) and registry.recipe is not None:
        return ProcessTuningRun(registry, base)
    return TuningRun(registry, base)


class ProcessTuningRun(TuningRun):
    """A :class:`TuningRun` whose test runs in a child process; the same interface."""

    def __init__(self, registry: PluginRegistry, base: SessionConfig, *, live: LiveBuffer | None = None) -> None:
        if registry.recipe is None:
            raise ValueError("these plugins cannot be loaded in another process (no load recipe)")
        super().__init__(registry, base, live=live)
        self.base = base
        self._link = ChildLink(self._handle, self._closed)
        self._progress: dict[str, Any] = {**super().progress(), "phase": "starting"}

    def start(self) -> None:
        if self._cancel.is_set():  # E-stopped or stopped before it started: it never will, as in a thread
            self.error = "cancelled before the test started"
            self.finished.set()
            return
        ring = self.live.share(control_context())
        error = self._link.start(
            serve_tuning, (self.base, self.registry.recipe, ring, self.live.capacity), name="kneeclinic-tuning"
        )
        if error is not None:
            self.error = error
            self._release()
            return
        if self._cancel.is_set():  # stopped or E-stopped while the process was being started
            self._link.send("stop")

    def run(self) -> Any:
        """Run the test in the child and wait; the result, or None with ``error``."""
        self.start()
        self.finished.wait()
        return self.result

    def _handle(self, message: tuple[Any, ...]) -> bool:
        kind = message[0]
        if kind == "progress":
            self._progress = message[1]
        elif kind == "events":
            self.live.add_events(message[1])
        elif kind == "end":
            _, self.result, self.error = message
            return True
        return False

    def _closed(self, ended: bool) -> None:
        if not ended:
            self.error = LOST_PROCESS_MESSAGE
        self._release()

    def _release(self) -> None:
        self.live.unshare()
        self._link.close()
        self.finished.set()

    def estop(self) -> None:
        """E-stop: handed to the child's supervisor at once; before the child runs, the test never starts."""
        if not self._link.started:
            self._cancel.set()
        self._link.send("estop")

    def stop(self) -> None:
        self._cancel.set()
        self._link.send("stop")

    def progress(self) -> dict[str, Any]:
        out = dict(self._progress)
        out["elapsed_s"] = self.live.elapsed_s
        out["finished"] = self.finished.is_set()
        return out

    def end(self, timeout_s: float = 10.0) -> bool:
        self.stop()
        if not self._link.started:
            return True
        return self.finished.wait(timeout_s)


class _TuningForwarder(Forwarder):
    """Sends the UI the test's progress when it changes, and its events."""

    def __init__(self, run: TuningRun, conn: Connection) -> None:
        super().__init__(conn)
        self.run = run
        self.last: dict[str, Any] = {}
        self.events_sent = 0

    def forward(self) -> None:
        progress = {k: v for k, v in self.run.progress().items() if k != "elapsed_s"}
        if progress != self.last:
            self.last = progress
            self.send(("progress", progress))
        events = self.run.live.events_since(self.events_sent)
        if events:
            self.events_sent += len(events)
            self.send(("events", events))


def serve_tuning(base: SessionConfig, recipe: LoadRecipe, ring: Any, capacity: int, conn: Connection) -> None:
    """The tuning test's control process: run the test, obey the UI's E-stop and stop, report back, exit."""
    entered = enter_child(recipe, ring, capacity, conn, "the tuning test", lambda message: ("end", None, message))
    if entered is None:
        return
    registry, live = entered
    run = TuningRun(registry, base, live=live)
    stop_on_sigterm(run.estop, run.stop)
    forwarder = _TuningForwarder(run, conn)
    run.start()
    obey(conn, lambda: not run.finished.is_set(), {"estop": run.estop, "stop": run.stop}, forwarder)
    forwarder.send(("end", run.result, run.error))


__all__ = ["ProcessTuningRun", "serve_tuning", "tuning_job"]
