"""The paced control loop in a process of its own, out of the UI's way.

In one interpreter the 50 Hz loop shares the GIL with the TUI's drawing, its garbage
collector and a training job: a redraw or a collection delays the loop's wake-up and,
over a serial link, its command (the device then holds the previous duty). So every
session the TUI runs at wall-clock pace or on a device runs in a child process
(:class:`ProcessSession`), which holds only the plant, the controller, the supervisor
and the session file:

- the child rebuilds the plugin registry from its :class:`~kneeclinic.plugins.LoadRecipe`
  and runs the ordinary :class:`~kneeclinic.background.BackgroundSession` there, so the
  loop, the supervisor and the file are exactly those of every other session;
- ticks reach the UI through a ring in shared memory (:meth:`LiveBuffer.share`), which
  the loop writes without waiting for anyone;
- the user's actions (E-stop, re-arm, stop) go down a pipe; the child's main thread
  blocks on it and hands an E-stop to the supervisor the moment it arrives (the safe
  state from the next tick, as in a thread);
- events, messages, the prepared session's facts and the result come back up the same
  pipe, sent by the child's main thread every :data:`FORWARD_PERIOD_S`, never by the loop;
- if the UI's process dies, the child sees the pipe close and E-stops, then closes the
  file; if the child dies, the UI reports it and the file is left for recovery
  (``kneeclinic recover``) while a real device's watchdog vents.

The fast simulation (``realtime`` off on the simulated leg: tests, batch) has no
deadline to protect and stays in a thread (:func:`session_job`). The tuning step's relay
test runs in a child the same way (:mod:`kneeclinic.tuning.process`), sharing
:class:`ChildLink` (the UI's side), :class:`Forwarder` and :func:`obey` (the child's).
"""

from __future__ import annotations

import importlib.metadata
import multiprocessing
import os
import signal
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

from kneeclinic.api import Reference
from kneeclinic.background import BackgroundSession
from kneeclinic.device import SIMULATED_PLANT
from kneeclinic.errors import describe_exception
from kneeclinic.live import LiveBuffer
from kneeclinic.priority import prefer_control_loop
from kneeclinic.plugins import ENTRY_POINT_GROUP, LoadRecipe, PluginRegistry
from kneeclinic.protocols import load_protocol
from kneeclinic.rejoin import RejoinReference
from kneeclinic.runner import SessionResult
from kneeclinic.session import SessionConfig

FORWARD_PERIOD_S = 0.05
"""How often the child sends events and messages up (the UI draws at 10-20 Hz)."""

CONTROL_SWITCH_INTERVAL_S = 0.0005
"""The child's GIL switch interval: its pipe listener gets an E-stop to the loop within this."""

LOST_PROCESS_MESSAGE = (
    "the control loop stopped unexpectedly. The session file was not closed: recover it from the "
    "results screen (c). Check the participant; a device's own watchdog switches its pump off"
)

_context: Any = None


def control_context() -> Any:
    """The multiprocessing context control processes start from (made once).

    A fork server where the platform has one: started once, it imports the session
    code, and each session's process is then a fork of it (milliseconds, and no copy
    of the UI's threads or heap). Elsewhere (Windows, macOS) a fresh interpreter.
    """
    global _context
    if _context is None:
        if "forkserver" in multiprocessing.get_all_start_methods():
            context = multiprocessing.get_context("forkserver")
            plugins = sorted({ep.module for ep in importlib.metadata.entry_points(group=ENTRY_POINT_GROUP)})
            context.set_forkserver_preload([__name__, "kneeclinic.tuning.process", *plugins])
        else:
            context = multiprocessing.get_context("spawn")
        _context = context
    return _context


@contextmanager
def _real_stderr() -> Iterator[None]:
    """The interpreter's own stderr while helper processes start.

    multiprocessing hands its helper processes ``sys.stderr``'s file descriptor; a UI
    that captures printing (Textual does) has replaced it with an object without one.
    """
    captured = sys.stderr
    if sys.__stderr__ is not None:
        sys.stderr = sys.__stderr__
    try:
        yield
    finally:
        sys.stderr = captured


def warm_up() -> None:
    """Start the fork server now (it imports the session code in its own process for a second or
    two), so that the first session starts at once."""
    if control_context().get_start_method() == "forkserver":
        from multiprocessing import forkserver

        with _real_stderr():
            forkserver.ensure_running()


CONTROL_LOOP_ENV = "KNEECLINIC_CONTROL_LOOP"
"""``process`` or ``thread`` forces where the TUI runs its sessions' loops (benchmarks, debugging a
plugin in one process); unset or ``auto``: :func:`wants_own_process` decides."""

CONTROL_LOOP_CHOICES = ("auto", "process", "thread")


def control_loop_choice() -> str:
    """The :data:`CONTROL_LOOP_ENV` setting, checked."""
    choice = os.environ.get(CONTROL_LOOP_ENV, "auto").strip().lower() or "auto"
    if choice not in CONTROL_LOOP_CHOICES:
        raise ValueError(f"{CONTROL_LOOP_ENV}={choice!r}: choose one of {', '.join(CONTROL_LOOP_CHOICES)}")
    return choice


def wants_own_process(config: SessionConfig) -> bool:
    """Whether a session has a deadline worth protecting: paced by the wall clock or by a device."""
    choice = control_loop_choice()
    if choice != "auto":
        return choice == "process"
    return config.realtime or config.plant != SIMULATED_PLANT


def session_job(config: SessionConfig, registry: PluginRegistry, *, live: LiveBuffer | None = None) -> BackgroundSession:
    """The job a UI starts for one session: in a process of its own where it has a deadline.

    Falls back to a thread when the registry cannot be rebuilt in another process
    (plugins handed in as objects from a module no other process can import).
    """
    if wants_own_process(config) and registry.recipe is not None:
        return ProcessSession(config, registry, live=live)
    return BackgroundSession(config, registry, live=live)


class ChildLink:
    """A control process and the pipe to it, seen from the UI's side (one per job).

    :meth:`start` forks the process with the child's end of a pipe as its last argument
    and starts a thread here that hands each message to ``on_message`` (which returns
    True for the last one). When the pipe ends, ``on_closed(ended)`` is called once from
    that thread: ``ended`` is False when the child vanished without its last message.
    """

    def __init__(self, on_message: Callable[[tuple[Any, ...]], bool], on_closed: Callable[[bool], None]) -> None:
        self.on_message, self.on_closed = on_message, on_closed
        self.conn: Connection | None = None
        self.process: Any = None
        self.thread: threading.Thread | None = None
        self._send_lock = threading.Lock()

    def start(self, target: Callable[..., None], args: tuple[Any, ...], *, name: str) -> str | None:
        """Start the process and the receiving thread; a message for the clinician when it could not start."""
        context = control_context()
        parent_conn, child_conn = context.Pipe()
        process = context.Process(target=target, args=(*args, child_conn), name=name, daemon=True)
        try:
            with _real_stderr():
                process.start()
        except Exception as exc:
            parent_conn.close()
            return f"the control loop could not be started: {describe_exception(exc)}"
        finally:
            child_conn.close()
        self.process, self.conn = process, parent_conn
        self.thread = threading.Thread(target=self._receive, name=f"{name}-link", daemon=True)
        self.thread.start()
        return None

    def _receive(self) -> None:
        assert self.conn is not None
        ended = False
        try:
            while True:
                try:
                    message = self.conn.recv()
                except (EOFError, OSError):
                    break
                if self.on_message(message):
                    ended = True
                    break
        finally:
            self.process.join(timeout=10.0)
            self.on_closed(ended)

    def send(self, command: str) -> None:
        with self._send_lock:
            if self.conn is None or self.conn.closed:
                return
            try:
                self.conn.send(command)
            except (OSError, ValueError):
                pass  # the process has gone; the receiving thread reports it

    def close(self) -> None:
        with self._send_lock:
            if self.conn is not None:
                self.conn.close()

    @property
    def started(self) -> bool:
        return self.conn is not None

    @property
    def pid(self) -> int | None:
        """The control process's id (None before it started)."""
        return self.process.pid if self.process is not None else None


@dataclass(frozen=True)
class PreparedView:
    """What the UI needs of a session prepared in the control process (the rest stays there)."""

    config: SessionConfig
    participant_id: str
    path: Path
    reference: Reference | None
    calibration_source: str
    metadata: dict[str, Any]


class ProcessSession(BackgroundSession):
    """A :class:`BackgroundSession` whose loop runs in a child process; the same interface."""

    def __init__(self, config: SessionConfig, registry: PluginRegistry, *, live: LiveBuffer | None = None) -> None:
        if registry.recipe is None:
            raise ValueError("these plugins cannot be loaded in another process (no load recipe)")
        super().__init__(config, registry, live=live)
        self._link = ChildLink(self._handle, self._closed)
        self._messages: deque[str] = deque(maxlen=100)
        self._reference: Reference | None = None

    # ------------------------------------------------------------------ running

    def start(self) -> None:
        """Start the control process, and a thread here that receives what it sends."""
        if self._cancel.is_set():  # E-stopped or stopped before it started: it never will, as in a thread
            self.phase = "cancelled"
            self.closed.set()
            return
        ring = self.live.share(control_context())
        self.phase = "preparing"
        error = self._link.start(
            serve, (self.config, self.registry.recipe, ring, self.live.capacity), name="kneeclinic-control"
        )
        if error is not None:
            self._fail(error)
            self._release()
            return
        if self._cancel.is_set():  # stopped or E-stopped while the process was being started
            self._send("stop")
        self._thread = self._link.thread

    def run(self) -> SessionResult | None:
        """Run in the control process and wait for it; the result, or None on error or cancel."""
        self.start()
        self.closed.wait()
        return self.result if self.phase == "finished" else None

    def _closed(self, ended: bool) -> None:
        if not ended:
            self._fail(LOST_PROCESS_MESSAGE)
        elif self.result is not None:
            self.live.finish(self.result.status)
        elif self.phase == "failed":
            self.live.finish("error")
        self._release()

    def _fail(self, error: str) -> None:
        """End as failed, saying why (the child could not start, or it vanished)."""
        self.error = error
        self.phase = "failed"
        self.live.finish("error")

    def _release(self) -> None:
        """The last step however it ended: the ring back in this process, the pipe closed, the job done."""
        self.live.unshare()
        self._link.close()
        self.closed.set()

    def _handle(self, message: tuple[Any, ...]) -> bool:
        """Apply one message from the child; True for its last."""
        kind = message[0]
        if kind == "phase":
            self.phase = message[1]
        elif kind == "prepared":
            self.prepared = self._view(message[1])  # type: ignore[assignment]
        elif kind == "events":
            self.live.add_events(message[1])
        elif kind == "messages":
            self._messages.extend(message[1])
        elif kind == "rejoin":
            base = self.current_reference()
            if base is not None:
                self._reference = RejoinReference(base, start_s=message[1], angle_deg=message[2])
        elif kind == "end":
            _, phase, result, error = message
            self.result, self.error, self.phase = result, error, phase
            return True
        return False

    def _view(self, facts: dict[str, Any]) -> PreparedView:
        config: SessionConfig = facts["config"]
        try:  # the child loaded it already; here it only draws what comes next
            reference: Reference | None = load_protocol(
                config.protocol, self.registry, search_dirs=[config.data_dir / "protocols"]
            )
        except Exception:
            reference = None
        return PreparedView(
            config=config,
            participant_id=facts["participant_id"],
            path=facts["path"],
            reference=reference,
            calibration_source=facts["calibration_source"],
            metadata=facts["metadata"],
        )

    # ------------------------------------------------------------- user actions

    @property
    def control_pid(self) -> int | None:
        """The id of the process the loop runs in (None before it started)."""
        return self._link.pid

    def _send(self, command: str) -> None:
        self._link.send(command)

    def estop(self) -> None:
        """E-stop: handed to the control process's supervisor at once (the safe state from its next tick)."""
        if not self._link.started:
            self._cancel.set()  # not started yet: it never will
        self._send("estop")

    def request_rearm(self) -> bool:
        if not self._link.started or self.closed.is_set():
            return False
        self._send("rearm")
        return True

    def stop(self) -> None:
        self._cancel.set()
        self._send("stop")

    def drain_messages(self) -> list[str]:
        out: list[str] = []
        while self._messages:
            out.append(self._messages.popleft())
        return out

    def current_reference(self) -> Reference | None:
        if self._reference is not None:
            return self._reference
        return self.prepared.reference if self.prepared is not None else None


# ---------------------------------------------------------------------- the child


class Forwarder:
    """Sends the UI messages from a child's main thread, and notices when the UI has gone."""

    def __init__(self, conn: Connection) -> None:
        self.conn = conn
        self.parent_gone = False

    def send(self, message: tuple[Any, ...]) -> None:
        if self.parent_gone:
            return
        try:
            self.conn.send(message)
        except (OSError, ValueError):
            self.parent_gone = True

    def forward(self) -> None:
        """Send what changed since the last call (every :data:`FORWARD_PERIOD_S`)."""


class _Forwarder(Forwarder):
    """Sends the UI what changed in the child's session since the last call."""

    def __init__(self, session: BackgroundSession, conn: Connection) -> None:
        super().__init__(conn)
        self.session = session
        self.phase = ""
        self.prepared_sent = False
        self.events_sent = 0
        self.reference: Reference | None = None

    def forward(self) -> None:
        session = self.session
        prepared = session.prepared
        if prepared is not None and not self.prepared_sent:
            self.prepared_sent = True
            self.reference = prepared.reference
            self.send(("prepared", {
                "config": prepared.config,
                "participant_id": prepared.participant_id,
                "path": prepared.path,
                "calibration_source": prepared.calibration_source,
                "metadata": prepared.metadata,
            }))
        if session.phase != self.phase and session.phase in ("preparing", "running"):
            self.phase = session.phase
            self.send(("phase", self.phase))
        events = session.live.events_since(self.events_sent)
        if events:
            self.events_sent += len(events)
            self.send(("events", events))
        messages = session.drain_messages()
        if messages:
            self.send(("messages", messages))
        runner = session.runner
        if runner is not None and self.reference is not None and runner.reference is not self.reference:
            self.reference = runner.reference
            if isinstance(self.reference, RejoinReference):  # re-armed: the UI draws the same blend
                self.send(("rejoin", self.reference.start_s, self.reference.from_deg))


def enter_child(recipe: LoadRecipe, ring: Any, capacity: int, conn: Connection, what: str,
                failed: Callable[[str], tuple[Any, ...]]) -> tuple[PluginRegistry, LiveBuffer] | None:
    """A control process's first steps: real-time scheduling, the plugins, the shared ring.

    None when the plugins cannot be loaded; the UI has then been sent ``failed(message)``.
    """
    sys.setswitchinterval(CONTROL_SWITCH_INTERVAL_S)
    prefer_control_loop()
    try:
        return recipe.load(), LiveBuffer.over(ring, capacity)
    except Exception as exc:
        conn.send(failed(f"the plugins could not be loaded for {what}: {describe_exception(exc)}"))
        return None


def stop_on_sigterm(estop: Callable[[], object], stop: Callable[[], object]) -> None:
    """The UI's interpreter exiting terminates its children: E-stop and stop, so the file is closed first."""

    def on_terminate(signum: int, frame: Any) -> None:
        estop()
        stop()

    signal.signal(signal.SIGTERM, on_terminate)


def serve(config: SessionConfig, recipe: LoadRecipe, ring: Any, capacity: int, conn: Connection) -> None:
    """The control process: run one session, obey the UI's commands, report back, exit."""
    entered = enter_child(recipe, ring, capacity, conn, "the session", lambda message: ("end", "failed", None, message))
    if entered is None:
        return
    registry, live = entered
    session = BackgroundSession(config, registry, live=live)
    stop_on_sigterm(session.estop, session.stop)
    forwarder = _Forwarder(session, conn)
    session.start()
    thread = session._thread
    assert thread is not None
    obey(conn, thread.is_alive, {"estop": session.estop, "rearm": session.request_rearm, "stop": session.stop},
         forwarder)
    forwarder.send(("end", session.phase, session.result, session.error))


def obey(conn: Connection, alive: Callable[[], bool], commands: Mapping[str, Callable[[], object]],
         forwarder: Forwarder) -> None:
    """A child's main thread until its job ends: each command from the UI to the job the moment it arrives,
    and what changed sent up every :data:`FORWARD_PERIOD_S`. ``commands`` has ``estop`` and ``stop`` at
    least: a UI that has gone (its pipe closed) gets both, since nobody watches the knee."""
    while alive():
        if not forwarder.parent_gone and conn.poll(FORWARD_PERIOD_S):
            try:
                command = conn.recv()
            except (EOFError, OSError):
                forwarder.parent_gone = True
                commands["estop"]()
                commands["stop"]()
                continue
            action = commands.get(command)
            if action is not None:
                action()
        elif forwarder.parent_gone:
            time.sleep(FORWARD_PERIOD_S)
        forwarder.forward()
    forwarder.forward()


__all__ = [
    "CONTROL_LOOP_CHOICES",
    "CONTROL_LOOP_ENV",
    "CONTROL_SWITCH_INTERVAL_S",
    "FORWARD_PERIOD_S",
    "ChildLink",
    "Forwarder",
    "PreparedView",
    "ProcessSession",
    "control_context",
    "control_loop_choice",
    "enter_child",
    "obey",
    "serve",
    "session_job",
    "stop_on_sigterm",
    "wants_own_process",
    "warm_up",
]
