"""Fault injection for the device emulator: what a bad cable, a stuck device or a pulled plug look like.

Random faults act on every outgoing frame (``drop``, ``corrupt``); timed faults act
over a window measured from the latest START (``silence@3:0.5`` = send nothing from
3.0 s to 3.5 s; no duration = until the end):

- ``silence``: the device stops answering (sends nothing, still listens);
- ``delay``: outgoing frames are held and released in one burst when the window ends;
- ``deaf``: the device ignores what it receives (so its watchdog fires);
- ``disconnect``: the device closes the port and the emulator exits.
"""

from __future__ import annotations

import random
from dataclasses import dataclass, field
from typing import Literal

TimedFaultKind = Literal["silence", "delay", "deaf", "disconnect"]
TIMED_FAULT_KINDS: tuple[TimedFaultKind, ...] = ("silence", "delay", "deaf", "disconnect")


@dataclass(frozen=True)
class TimedFault:
    """One fault window, in seconds since the latest START."""

    kind: TimedFaultKind
    at_s: float
    duration_s: float | None = None

    @classmethod
    def parse(cls, text: str) -> TimedFault:
        """``KIND@AT[:DURATION]``, for example ``delay@2:0.3`` or ``disconnect@5``."""
        kind, sep, when = text.partition("@")
        if not sep or kind not in TIMED_FAULT_KINDS:
            raise ValueError(f"fault {text!r}: expected KIND@SECONDS[:DURATION] with KIND one of {', '.join(TIMED_FAULT_KINDS)}")
        at, _, duration = when.partition(":")
        try:
            at_s = float(at)
            duration_s = float(duration) if duration else None
        except ValueError:
            raise ValueError(f"fault {text!r}: times must be numbers of seconds") from None
        if at_s < 0 or (duration_s is not None and duration_s <= 0):
            raise ValueError(f"fault {text!r}: the start must be >= 0 and the duration > 0")
        return cls(kind, at_s, duration_s)  # type: ignore[arg-type]

    def active(self, t_s: float) -> bool:
        return t_s >= self.at_s and (self.duration_s is None or t_s < self.at_s + self.duration_s)


@dataclass
class FaultPlan:
    """Everything the emulator should get wrong, reproducibly (``seed``)."""

    drop: float = 0.0
    """Probability that an outgoing frame is lost."""
    corrupt: float = 0.0
    """Probability that an outgoing frame has one byte altered."""
    timed: tuple[TimedFault, ...] = ()
    seed: int = 0
    _rng: random.Random = field(init=False, repr=False)

    def __post_init__(self) -> None:
        for name, p in (("drop", self.drop), ("corrupt", self.corrupt)):
            if not 0.0 <= p <= 1.0:
                raise ValueError(f"fault probability {name}={p} must lie in [0, 1]")
        self._rng = random.Random(self.seed)

    def active(self, kind: TimedFaultKind, t_s: float) -> bool:
        return any(f.kind == kind and f.active(t_s) for f in self.timed)

    def mangle(self, frame: bytes) -> bytes | None:
        """The frame as it leaves the wire: unchanged, None (dropped), or with one byte altered."""
        if self.drop and self._rng.random() < self.drop:
            return None
        if self.corrupt and self._rng.random() < self.corrupt:
            data = bytearray(frame)
            i = self._rng.randrange(len(data) - 1)  # never the delimiter, so the next frame survives
            data[i] ^= self._rng.randrange(1, 256)
            return bytes(data)
        return frame
