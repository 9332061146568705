"""COBS + CRC-32 framing and the streaming parser: round trips, and properties over hostile byte streams."""

from __future__ import annotations

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from kneeclinic.link.framing import (
    MAX_ENCODED_BYTES,
    FrameParser,
    FramingError,
    Packet,
    cobs_decode,
    cobs_encode,
    crc32,
    encode_packet,
)

SETTINGS = settings(derandomize=True, max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])

packets = st.builds(Packet, kind=st.integers(0, 255), payload=st.binary(max_size=200))


def test_crc32_check_value() -> None:
    assert crc32(b"123456789") == 0xCBF43926


@pytest.mark.parametrize(
    "data, encoded",
    [
        (b"", b"\x01"),
        (b"\x00", b"\x01\x01"),
        (b"\x00\x00", b"\x01\x01\x01"),
        (b"\x11\x22\x00\x33", b"\x03\x11\x22\x02\x33"),
        (b"\x11\x00\x00\x00", b"\x02\x11\x01\x01\x01"),
        (bytes(range(1, 255)), b"\xff" + bytes(range(1, 255))),
        (bytes(range(1, 256)), b"\xff" + bytes(range(1, 255)) + b"\x02\xff"),
    ],
)
def test_cobs_matches_the_reference_vectors(data: bytes, encoded: bytes) -> None:
    assert cobs_encode(data) == encoded
    assert cobs_decode(encoded) == data


@SETTINGS
@given(st.binary(max_size=1200))
def test_cobs_round_trips_and_never_emits_zero(data: bytes) -> None:
    encoded = cobs_encode(data)
    assert 0 not in encoded
    assert len(encoded) <= len(data) + len(data) // 254 + 1
    assert cobs_decode(encoded) == data


def test_oversized_packet_is_refused_when_built() -> None:
    with pytest.raises(FramingError):
        encode_packet(1, bytes(600))


def test_parser_delivers_packets_split_anywhere() -> None:
    stream = encode_packet(0x83, b"\x00\x01\x02") + encode_packet(0x84, b"") + encode_packet(0x85, bytes(300))
    for cut in range(len(stream)):
        parser = FrameParser()
        got = parser.feed(stream[:cut]) + parser.feed(stream[cut:])
        assert [p.kind for p in got] == [0x83, 0x84, 0x85]
        assert parser.stats.rejected == 0


def test_parser_rejects_an_endless_frame_once_and_resynchronises() -> None:
    parser = FrameParser()
    assert parser.feed(b"\x55" * (3 * MAX_ENCODED_BYTES)) == []
    got = parser.feed(b"\x55" * 10 + b"\x00" + encode_packet(7, b"ok"))
    assert got == [Packet(7, b"ok")]
    assert parser.stats.overflow == 1 and parser.stats.rejected == 1


@SETTINGS
@given(st.binary(max_size=4000), st.lists(st.integers(1, 64), max_size=40))
def test_parser_never_raises_on_random_bytes(data: bytes, chunks: list[int]) -> None:
    parser = FrameParser()
    position = 0
    for size in chunks:
        parser.feed(data[position : position + size])
        position += size
    parser.feed(data[position:])
    for packet in parser.feed(b"\x00"):
        assert 0 <= packet.kind <= 255


# A corruption of one frame's content that keeps its delimiters (no zero byte is
# introduced or removed), so the frame is still exactly one frame and must be rejected.
mutation = st.one_of(
    st.tuples(st.just("flip"), st.integers(0, 10_000), st.integers(1, 255)),
    st.tuples(st.just("insert"), st.integers(0, 10_000), st.integers(1, 255)),
    st.tuples(st.just("delete"), st.integers(0, 10_000), st.just(0)),
    st.tuples(st.just("truncate"), st.integers(0, 10_000), st.just(0)),
)


def _mutate(encoded: bytes, op: tuple[str, int, int]) -> bytes:
    kind, where, value = op
    data = bytearray(encoded)
    i = where % len(data)
    if kind == "flip":
        data[i] ^= value
        if data[i] == 0:  # keep the frame a single frame
            data[i] = encoded[i] ^ 0xFF if encoded[i] != 0xFF else 0x01
    elif kind == "insert":
        data.insert(i, value)
    elif kind == "delete":
        del data[i]
    else:
        del data[max(1, i) :]
    return bytes(data)


@SETTINGS
@given(
    st.lists(st.tuples(packets, st.one_of(st.none(), mutation)), min_size=1, max_size=12),
    st.binary(max_size=40),
    st.integers(1, 97),
)
def test_every_corrupt_frame_rejected_every_intact_frame_delivered(
    frames: list[tuple[Packet, tuple[str, int, int] | None]], garbage: bytes, chunk: int
) -> None:
    stream = bytearray(garbage + b"\x00")  # a receiver joining mid-stream: junk, then a boundary
    intact: list[Packet] = []
    corrupted = 0
    for packet, op in frames:
        encoded = encode_packet(packet.kind, packet.payload)[:-1]
        if op is None:
            stream += encoded + b"\x00"
            intact.append(packet)
        else:
            mutated = _mutate(encoded, op)
            assert 0 not in mutated
            stream += mutated + b"\x00"
            corrupted += mutated != encoded
    parser = FrameParser()
    garbage_frames = parser.feed(bytes(stream[: len(garbage) + 1]))
    rejected_before = parser.stats.rejected
    got: list[Packet] = []
    body = bytes(stream[len(garbage) + 1 :])
    for start in range(0, len(body), chunk):
        got += parser.feed(body[start : start + chunk])
    assert got == intact
    assert parser.stats.rejected - rejected_before == corrupted
    assert all(isinstance(p, Packet) for p in garbage_frames)


@SETTINGS
@given(st.lists(packets, min_size=1, max_size=8), st.lists(st.tuples(st.integers(0, 10_000), st.integers(0, 255)), max_size=6))
def test_arbitrary_damage_resynchronises_on_the_next_boundary(frames: list[Packet], damage: list[tuple[int, int]]) -> None:
    """Any byte may become anything (zeros included): no exception, nothing invented, and the tail survives."""
    head = bytearray(b"".join(encode_packet(p.kind, p.payload) for p in frames))
    for where, value in damage:
        head[where % len(head)] = value
    tail = Packet(0x42, b"after the damage")
    parser = FrameParser()
    got = parser.feed(bytes(head) + b"\x00" + encode_packet(tail.kind, tail.payload))
    assert got[-1] == tail
    assert all(p in frames for p in got[:-1])
