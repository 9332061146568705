"""Byte framing on the serial link: COBS-encoded packets ending in a zero byte, CRC-32 checked.

A packet is ``type (1 byte) | payload | CRC-32 (4 bytes, little-endian)``, the CRC
(CRC-32/ISO-HDLC, as zlib computes it) covering type and payload. The packet is
COBS-encoded, so it holds no zero byte, and a single ``0x00`` ends it. A receiver
that joins mid-stream, or loses bytes, resynchronises at the next zero.

:class:`FrameParser` is the receiving half: it never raises on any input, delivers
every intact packet, and counts what it rejects.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass

DELIMITER = b"\x00"
CRC_BYTES = 4
MAX_PACKET_BYTES = 512
"""Largest decoded packet (type + payload + CRC) either side may send."""
MAX_ENCODED_BYTES = MAX_PACKET_BYTES + MAX_PACKET_BYTES // 254 + 2
"""COBS adds at most one byte per 254, plus one."""


class FramingError(ValueError):
    """A packet could not be built (too long); never raised by the parser."""


def cobs_encode(data: bytes) -> bytes:
    """Consistent Overhead Byte Stuffing: the same bytes with every zero removed (no delimiter added)."""
    out = bytearray()
    start = 0
    n = len(data)
    while True:
        zero = data.find(0, start, min(n, start + 254))
        if zero < 0:
            block = data[start : min(n, start + 254)]
            out.append(len(block) + 1)
            out += block
            start += len(block)
            if len(block) < 254:  # the data ended here
                break
            if start == n:  # an exactly full final block needs no trailing code
                break
        else:
            out.append(zero - start + 1)
            out += data[start:zero]
            start = zero + 1
            if start == n:  # a trailing zero: an empty final block
                out.append(1)
                break
    return bytes(out)


def cobs_decode(data: bytes) -> bytes | None:
    """Undo :func:`cobs_encode`; None when ``data`` is not a valid encoding (a zero, or a code past the end)."""
    out = bytearray()
    i = 0
    n = len(data)
    while i < n:
        code = data[i]
        if code == 0:
            return None
        end = i + code
        if end > n:
            return None
        block = data[i + 1 : end]
        if 0 in block:
            return None
        out += block
        i = end
        if code < 255 and i < n:
            out.append(0)
    return bytes(out)


def crc32(data: bytes) -> int:
    """CRC-32/ISO-HDLC (zlib's): check value 0xCBF43926 for b"123456789"."""
    return zlib.crc32(data) & 0xFFFFFFFF


def encode_packet(kind: int, payload: bytes = b"") -> bytes:
    """One frame on the wire: COBS(type | payload | CRC-32) followed by the zero delimiter."""
    if not 0 <= kind <= 255:
        raise FramingError(f"message type {kind} does not fit in a byte")
    body = bytes((kind,)) + payload
    if len(body) + CRC_BYTES > MAX_PACKET_BYTES:
        raise FramingError(f"packet of {len(body) + CRC_BYTES} bytes exceeds {MAX_PACKET_BYTES}")
    body += crc32(body).to_bytes(CRC_BYTES, "little")
    return cobs_encode(body) + DELIMITER


@dataclass(frozen=True)
class Packet:
    """One intact packet: its type byte and payload (CRC already checked and removed)."""

    kind: int
    payload: bytes


@dataclass
class ParserStats:
    """What the parser has seen: intact packets, and rejections by reason."""

    packets: int = 0
    bad_cobs: int = 0
    bad_crc: int = 0
    too_short: int = 0
    overflow: int = 0

    @property
    def rejected(self) -> int:
        return self.bad_cobs + self.bad_crc + self.too_short + self.overflow


class FrameParser:
    """Streaming receiver: feed it bytes in any chunks, get the intact packets back.

    Never raises. A frame is everything between two zero bytes; an empty one (two
    zeros in a row) is idle line, not an error. A frame that does not decode, is too
    short, fails its CRC or grows past :data:`MAX_ENCODED_BYTES` is rejected and
    counted; the parser then resumes at the next zero, so one bad frame costs
    exactly that frame.
    """

    def __init__(self, *, max_encoded: int = MAX_ENCODED_BYTES) -> None:
        self.max_encoded = max_encoded
        self.stats = ParserStats()
        self._buffer = bytearray()
        self._overflowed = False

    def reset(self) -> None:
        """Drop any partial frame (for example after reopening the port)."""
        self._buffer.clear()
        self._overflowed = False

    def feed(self, data: bytes) -> list[Packet]:
        """Consume ``data``; return the packets it completed, oldest first."""
        packets: list[Packet] = []
        start = 0
        n = len(data)
        while start < n:
            zero = data.find(0, start)
            if zero < 0:
                self._append(data[start:])
                break
            self._append(data[start:zero])
            start = zero + 1
            if self._overflowed:
                self._overflowed = False  # already counted; this zero resynchronises
            elif self._buffer:
                packet = self._decode(bytes(self._buffer))
                if packet is not None:
                    packets.append(packet)
            self._buffer.clear()
        return packets

    def _append(self, chunk: bytes) -> None:
        if self._overflowed or not chunk:
            return
        if len(self._buffer) + len(chunk) > self.max_encoded:
            self._buffer.clear()
            self._overflowed = True
            self.stats.overflow += 1
            return
        self._buffer += chunk

    def _decode(self, frame: bytes) -> Packet | None:
        body = cobs_decode(frame)
        if body is None:
            self.stats.bad_cobs += 1
            return None
        if len(body) < 1 + CRC_BYTES:
            self.stats.too_short += 1
            return None
        content, crc = body[:-CRC_BYTES], body[-CRC_BYTES:]
        if crc32(content) != int.from_bytes(crc, "little"):
            self.stats.bad_crc += 1
            return None
        self.stats.packets += 1
        return Packet(kind=content[0], payload=content[1:])
