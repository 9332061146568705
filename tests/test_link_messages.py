"""Message layouts: every type round-trips, malformed payloads decode to None, never raise."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from kneeclinic.link import messages as m
from kneeclinic.link.framing import FrameParser, Packet

EXAMPLES = [
    m.Hello(1, 0, 0xDEADBEEF),
    m.Start(7, 100, "active", 42, "sine-0.20hz-90-120"),
    m.Command(12, -0.5, False),
    m.Command(13, 0.0, True),
    m.Cue("mvc-flexion"),
    m.Stop(),
    m.Info(1, 0, 5, 80.0, 160.0, 100, 2000, 0.0625, False, "fw 1.2"),
    m.Started(7),
    m.Imu(3, 91.5, int(m.Fault.WATCHDOG), 2),
    m.Emg(40, np.arange(40, dtype="<i2").reshape(20, 2)),
    m.Pressure(3, 12.5),
    m.Status(True, 0, 10, 1, 9, 0, 2),
]


@pytest.mark.parametrize("message", EXAMPLES, ids=lambda x: type(x).__name__)
def test_round_trip_through_the_wire(message: m.Message) -> None:
    packets = FrameParser().feed(m.encode(message))
    assert len(packets) == 1
    assert m.decode(packets[0]) == message


def test_fault_names() -> None:
    assert m.fault_names(0) == ()
    assert m.fault_names(int(m.Fault.WATCHDOG | m.Fault.HARD_LIMIT)) == ("watchdog", "hard-limit")
    assert m.fault_names(0x8000) == ("fault-0x8000",)


def test_wrong_lengths_and_values_are_rejected() -> None:
    assert m.decode(Packet(int(m.MessageType.COMMAND), b"\x00" * 8)) is None
    assert m.decode(Packet(int(m.MessageType.CUE), b"\x09")) is None
    assert m.decode(Packet(int(m.MessageType.EMG), b"\x00\x00\x00\x00\x02" + b"\x00" * 4)) is None
    assert m.decode(Packet(int(m.MessageType.START), b"\x01\x00\x64\x00\x05\x00\x00\x00\x00")) is None  # mode 5
    assert m.decode(Packet(0x7F, b"")) is None


@settings(derandomize=True, max_examples=400, deadline=None)
@given(st.integers(0, 255), st.binary(max_size=300))
def test_decode_never_raises(kind: int, payload: bytes) -> None:
    message = m.decode(Packet(kind, payload))
    if message is not None:
        assert m.decode(FrameParser().feed(m.encode(message))[0]) == message or isinstance(message, m.Command)


def test_nan_duty_is_carried_but_not_valid() -> None:
    command = m.decode(FrameParser().feed(m.encode(m.Command(1, float("nan"))))[0])
    assert isinstance(command, m.Command) and not command.valid_duty
