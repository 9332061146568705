"""The messages on the serial link and their byte layout (all little-endian, ``struct``).

Host to device: HELLO (version handshake), START (session configuration; starts the
streams), COMMAND (duty with a sequence number; doubles as the heartbeat the
watchdog waits for), CUE (what the participant is asked to do), STOP.
Device to host: INFO (reply to HELLO), STARTED, IMU (100 Hz knee angle with the
fault flags), EMG (2000 Hz raw samples in blocks), PRESSURE (optional, 100 Hz),
STATUS (10 Hz counters).

:func:`decode` turns a :class:`~kneeclinic.link.framing.Packet` into one of the
dataclasses below, or None when the type is unknown or the payload malformed; it
never raises. ``docs/serial-protocol.md`` is the reference for firmware writers.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from enum import IntEnum, IntFlag
from typing import ClassVar, Union

import numpy as np

from kneeclinic.link.framing import Packet, encode_packet

PROTOCOL_MAJOR = 1
PROTOCOL_MINOR = 0
EMG_UV_PER_LSB = 0.0625
"""Default EMG resolution: int16 counts of 1/16 µV, i.e. +/-2048 µV full scale (exact in float32)."""
MAX_EMG_BLOCK = 64
MAX_TEXT_BYTES = 64


class MessageType(IntEnum):
    """The type byte; host-to-device types are below 0x80, device-to-host from 0x80."""

    HELLO = 0x01
    START = 0x02
    COMMAND = 0x03
    CUE = 0x04
    STOP = 0x05
    INFO = 0x81
    STARTED = 0x82
    IMU = 0x83
    EMG = 0x84
    STATUS = 0x85
    PRESSURE = 0x86


class Fault(IntFlag):
    """Fault flags the device reports in every IMU and STATUS message."""

    NONE = 0
    WATCHDOG = 0x0001
    """No valid command for 100 ms: actuator vented; latched until a command with VENT set arrives."""
    HARD_LIMIT = 0x0002
    """Knee beyond the hard limits and the command pushed further out: vented for this tick."""
    OVERPRESSURE = 0x0004
    """Pressure above the device's limit (only with a pressure sensor): vented."""
    IMU = 0x0008
    """An IMU does not answer or reports an error; the angle is not valid."""
    INVALID_COMMAND = 0x0010
    """A command's duty was NaN or outside [-1, 1]: vented for this tick."""


FAULT_NAMES: dict[Fault, str] = {
    Fault.WATCHDOG: "watchdog",
    Fault.HARD_LIMIT: "hard-limit",
    Fault.OVERPRESSURE: "overpressure",
    Fault.IMU: "imu",
    Fault.INVALID_COMMAND: "invalid-command",
}


def fault_names(flags: int) -> tuple[str, ...]:
    """The names of the set flags (unknown bits appear as ``fault-0xNNNN``)."""
    names = [name for flag, name in FAULT_NAMES.items() if flags & flag]
    unknown = flags & ~sum(FAULT_NAMES)
    if unknown:
        names.append(f"fault-0x{unknown:04x}")
    return tuple(names)


class CommandFlag(IntFlag):
    NONE = 0
    VENT = 0x01
    """Open the valve to atmosphere, pump off, whatever the duty says."""


MODES = ("passive", "active")
TASKS = ("session", "relax", "mvc-extension", "mvc-flexion")


def _text(data: bytes) -> str | None:
    if len(data) > MAX_TEXT_BYTES:
        return None
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError:
        return None


def _encode_text(text: str) -> bytes:
    data = text.encode("utf-8")
    if len(data) > MAX_TEXT_BYTES:
        raise ValueError(f"text {text[:20]!r}... is longer than {MAX_TEXT_BYTES} bytes")
    return data


# ----------------------------------------------------------------- host to device


@dataclass(frozen=True)
class Hello:
    """Opens the link: the host's protocol version and a nonce the device echoes."""

    TYPE: ClassVar[MessageType] = MessageType.HELLO
    FORMAT: ClassVar[struct.Struct] = struct.Struct("<BBI")
    major: int
    minor: int
    nonce: int

    def payload(self) -> bytes:
        return self.FORMAT.pack(self.major, self.minor, self.nonce)

    @classmethod
    def parse(cls, data: bytes) -> Hello | None:
        if len(data) != cls.FORMAT.size:
            return None
        return cls(*cls.FORMAT.unpack(data))


@dataclass(frozen=True)
class Start:
    """Session configuration; the device resets its counters, vents, and starts streaming.

    ``token`` comes back in STARTED, so the host can tell the new session's frames
    from the old one's. ``watchdog_ms`` may only shorten the device's 100 ms watchdog.
    ``mode``, ``seed`` and ``protocol`` are hints for an emulated participant; real
    firmware may ignore them.
    """

    TYPE: ClassVar[MessageType] = MessageType.START
    FORMAT: ClassVar[struct.Struct] = struct.Struct("<HHBI")
    token: int
    watchdog_ms: int
    mode: str
    seed: int
    protocol: str = ""

    def payload(self) -> bytes:
        head = self.FORMAT.pack(self.token, self.watchdog_ms, MODES.index(self.mode), self.seed & 0xFFFFFFFF)
        return head + _encode_text(self.protocol)

    @classmethod
    def parse(cls, data: bytes) -> Start | None:
        size = cls.FORMAT.size
        if len(data) < size:
            return None
        token, watchdog_ms, mode, seed = cls.FORMAT.unpack(data[:size])
        protocol = _text(data[size:])
        if mode >= len(MODES) or protocol is None:
            return None
        return cls(token, watchdog_ms, MODES[mode], seed, protocol)


@dataclass(frozen=True)
class Command:
    """The duty for tick ``seq`` (the 20 ms period starting at device time 20 * seq ms); the heartbeat."""

    TYPE: ClassVar[MessageType] = MessageType.COMMAND
    FORMAT: ClassVar[struct.Struct] = struct.Struct("<IfB")
    seq: int
    duty: float
    vent: bool = False

    def payload(self) -> bytes:
        flags = CommandFlag.VENT if self.vent else CommandFlag.NONE
        return self.FORMAT.pack(self.seq & 0xFFFFFFFF, self.duty, int(flags))

    @classmethod
    def parse(cls, data: bytes) -> Command | None:
        if len(data) != cls.FORMAT.size:
            return None
        seq, duty, flags = cls.FORMAT.unpack(data)
        if flags & ~int(CommandFlag.VENT):
            return None
        return cls(seq, duty, bool(flags & CommandFlag.VENT))

    @property
    def valid_duty(self) -> bool:
        return math.isfinite(self.duty) and -1.0 <= self.duty <= 1.0


@dataclass(frozen=True)
class Cue:
    """What the participant is asked to do (calibration); an emulated participant obeys."""

    TYPE: ClassVar[MessageType] = MessageType.CUE
    FORMAT: ClassVar[struct.Struct] = struct.Struct("<B")
    task: str

    def payload(self) -> bytes:
        return self.FORMAT.pack(TASKS.index(self.task))

    @classmethod
    def parse(cls, data: bytes) -> Cue | None:
        if len(data) != 1 or data[0] >= len(TASKS):
            return None
        return cls(TASKS[data[0]])


@dataclass(frozen=True)
class Stop:
    """End of session: vent, stop streaming, go idle."""

    TYPE: ClassVar[MessageType] = MessageType.STOP

    def payload(self) -> bytes:
        return b""

    @classmethod
    def parse(cls, data: bytes) -> Stop | None:
        return cls() if not data else None


# ----------------------------------------------------------------- device to host


@dataclass(frozen=True)
class Info:
    """The device's answer to HELLO: its protocol version, limits and capabilities."""

    TYPE: ClassVar[MessageType] = MessageType.INFO
    FORMAT: ClassVar[struct.Struct] = struct.Struct("<BBIffHHfB")
    major: int
    minor: int
    nonce: int
    hard_low_deg: float
    hard_high_deg: float
    imu_rate_hz: int
    emg_rate_hz: int
    emg_uv_per_lsb: float
    has_pressure: bool
    firmware: str = ""

    def payload(self) -> bytes:
        head = self.FORMAT.pack(
            self.major, self.minor, self.nonce, self.hard_low_deg, self.hard_high_deg,
            self.imu_rate_hz, self.emg_rate_hz, self.emg_uv_per_lsb, int(self.has_pressure),
        )
        return head + _encode_text(self.firmware)

    @classmethod
    def parse(cls, data: bytes) -> Info | None:
        size = cls.FORMAT.size
        if len(data) < size:
            return None
        fields = list(cls.FORMAT.unpack(data[:size]))
        firmware = _text(data[size:])
        if firmware is None or fields[8] > 1:
            return None
        fields[8] = bool(fields[8])
        return cls(*fields, firmware=firmware)


@dataclass(frozen=True)
class Started:
    """The device has reset and starts streaming the session that START ``token`` configured."""

    TYPE: ClassVar[MessageType] = MessageType.STARTED
    FORMAT: ClassVar[struct.Struct] = struct.Struct("<H")
    token: int

    def payload(self) -> bytes:
        return self.FORMAT.pack(self.token)

    @classmethod
    def parse(cls, data: bytes) -> Started | None:
        if len(data) != cls.FORMAT.size:
            return None
        return cls(*cls.FORMAT.unpack(data))


@dataclass(frozen=True)
class Imu:
    """Knee angle sample ``index`` (taken at device time 10 * index ms), the faults, and the command in force."""

    TYPE: ClassVar[MessageType] = MessageType.IMU
    FORMAT: ClassVar[struct.Struct] = struct.Struct("<IfHI")
    index: int
    angle_deg: float
    faults: int
    command_seq: int
    """Sequence number of the command the device applied while taking this sample (0xFFFFFFFF: none yet)."""

    def payload(self) -> bytes:
        return self.FORMAT.pack(self.index, self.angle_deg, self.faults, self.command_seq & 0xFFFFFFFF)

    @classmethod
    def parse(cls, data: bytes) -> Imu | None:
        if len(data) != cls.FORMAT.size:
            return None
        return cls(*cls.FORMAT.unpack(data))


@dataclass(frozen=True)
class Emg:
    """Raw EMG samples ``first_index`` .. ``first_index + n - 1`` at 2000 Hz, both channels, in int16 counts."""

    TYPE: ClassVar[MessageType] = MessageType.EMG
    FORMAT: ClassVar[struct.Struct] = struct.Struct("<IB")
    first_index: int
    counts: np.ndarray
    """Shape (n, 2), int16: channel 0 rectus femoris, channel 1 biceps femoris."""

    def payload(self) -> bytes:
        counts = np.ascontiguousarray(self.counts, dtype="<i2")
        if counts.ndim != 2 or counts.shape[1] != 2 or not 0 < counts.shape[0] <= MAX_EMG_BLOCK:
            raise ValueError(f"an EMG block holds 1..{MAX_EMG_BLOCK} samples of 2 channels, got {counts.shape}")
        return self.FORMAT.pack(self.first_index, counts.shape[0]) + counts.tobytes()

    @classmethod
    def parse(cls, data: bytes) -> Emg | None:
        size = cls.FORMAT.size
        if len(data) < size:
            return None
        first, n = cls.FORMAT.unpack(data[:size])
        if not 0 < n <= MAX_EMG_BLOCK or len(data) != size + 4 * n:
            return None
        counts = np.frombuffer(data[size:], dtype="<i2").reshape(n, 2)
        return cls(first, counts)

    def __eq__(self, other: object) -> bool:
        return (
            isinstance(other, Emg)
            and self.first_index == other.first_index
            and np.array_equal(self.counts, other.counts)
        )

    __hash__ = None  # type: ignore[assignment]


@dataclass(frozen=True)
class Pressure:
    """Actuator pressure at the instant of IMU sample ``index`` (devices with a pressure sensor)."""

    TYPE: ClassVar[MessageType] = MessageType.PRESSURE
    FORMAT: ClassVar[struct.Struct] = struct.Struct("<If")
    index: int
    kpa: float

    def payload(self) -> bytes:
        return self.FORMAT.pack(self.index, self.kpa)

    @classmethod
    def parse(cls, data: bytes) -> Pressure | None:
        if len(data) != cls.FORMAT.size:
            return None
        return cls(*cls.FORMAT.unpack(data))


@dataclass(frozen=True)
class Status:
    """Sent at 10 Hz whether streaming or idle: the device's own view of the link."""

    TYPE: ClassVar[MessageType] = MessageType.STATUS
    FORMAT: ClassVar[struct.Struct] = struct.Struct("<BHIIIII")
    streaming: bool
    faults: int
    commands_ok: int
    frames_rejected: int
    last_seq: int
    watchdog_trips: int
    late_commands: int
    """Ticks that began before their command arrived (the previous command was held)."""

    def payload(self) -> bytes:
        return self.FORMAT.pack(
            int(self.streaming), self.faults, self.commands_ok, self.frames_rejected,
            self.last_seq & 0xFFFFFFFF, self.watchdog_trips, self.late_commands,
        )

    @classmethod
    def parse(cls, data: bytes) -> Status | None:
        if len(data) != cls.FORMAT.size:
            return None
        fields = list(cls.FORMAT.unpack(data))
        if fields[0] > 1:
            return None
        fields[0] = bool(fields[0])
        return cls(*fields)


Message = Union[Hello, Start, Command, Cue, Stop, Info, Started, Imu, Emg, Pressure, Status]
_PARSERS = {cls.TYPE: cls for cls in (Hello, Start, Command, Cue, Stop, Info, Started, Imu, Emg, Pressure, Status)}


def encode(message: Message) -> bytes:
    """The framed bytes of one message, ready to write."""
    return encode_packet(int(message.TYPE), message.payload())


def decode(packet: Packet) -> Message | None:
    """The message in an intact packet, or None for an unknown type or a malformed payload."""
    cls = _PARSERS.get(packet.kind)  # type: ignore[call-overload]
    if cls is None:
        return None
    try:
        return cls.parse(packet.payload)  # type: ignore[no-any-return]
    except (struct.error, ValueError):
        return None
