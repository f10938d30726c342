"""The chuck's ASCII line protocol: pure encoder and parser (docs/chuck_protocol.md).

A frame is one line::

    $<seq>,<VERB>[,<field>...]*<crc>\\n

``seq`` is a decimal 0..65535 chosen by the host and echoed in the reply;
``crc`` is the CRC-16/XMODEM of the bytes between ``$`` and ``*`` as four
upper-case hex digits (``binascii.crc_hqx(body, 0)``; avr-libc's
``_crc_xmodem_update`` computes the same on an Arduino). A receiver resyncs on
each newline and on each ``$`` (anything before the last ``$`` of a line is
dropped), and drops frames with a bad checksum.

Both sides share this module: the pyserial driver (host) and the pty emulator
(device).
"""
from __future__ import annotations

import binascii
import enum
import re
from dataclasses import dataclass

PROTOCOL_VERSION = 1
SEQ_MODULO = 65536
MAX_LINE_BYTES = 96  # longer lines are garbage: dropped without parsing

# host -> device
HELLO = "HELLO"
GRIP = "GRIP"
RELEASE = "RELEASE"
STATUS = "STATUS"
COMMANDS = (HELLO, GRIP, RELEASE, STATUS)

# device -> host
ACK = "ACK"
STAT = "STAT"
NAK = "NAK"

VALVE_STATES = ("NONE", "GRIP", "RELEASE")

_BODY = re.compile(r"^(\d{1,5}),([A-Z]+)((?:,[^,*$\r\n]*)*)$")
_FIELD_OK = re.compile(r"^[^,*$\r\n]*$")


class NakCode(enum.IntEnum):
    """Codes a device sends in ``NAK`` replies."""

    UNKNOWN_COMMAND = 1
    BAD_ARGUMENT = 2
    BAD_CHECKSUM = 3  # frame well-formed but its CRC is wrong (seq as received, untrusted)
    DEVICE_FAULT = 4  # e.g. supply air lost: the command is refused


@dataclass(frozen=True)
class Message:
    """One decoded frame: sequence number, verb and the fields after it."""

    seq: int
    verb: str
    fields: tuple[str, ...] = ()


@dataclass(frozen=True)
class BadFrame:
    """A line that looked like a frame but failed a check (``seq`` when it could be read)."""

    reason: str
    seq: int | None = None


@dataclass(frozen=True)
class Status:
    """A decoded ``STAT`` reply: the valve's commanded state and the vacuum in kPa."""

    valve: str
    vacuum_kpa: float


def crc16(body: bytes) -> int:
    """CRC-16/XMODEM (poly 0x1021, init 0) of ``body``; check value of b"123456789" is 0x31C3."""
    return binascii.crc_hqx(body, 0)


def encode(msg: Message) -> bytes:
    """The wire bytes of ``msg``, newline included."""
    if not 0 <= msg.seq < SEQ_MODULO:
        raise ValueError(f"seq {msg.seq} outside 0..{SEQ_MODULO - 1}")
    if not msg.verb.isalpha() or not msg.verb.isupper():
        raise ValueError(f"verb {msg.verb!r} must be upper-case letters")
    for f in msg.fields:
        if not _FIELD_OK.match(f):
            raise ValueError(f"field {f!r} contains a reserved character")
    body = ",".join((str(msg.seq), msg.verb, *msg.fields)).encode("ascii")
    frame = b"$" + body + b"*" + f"{crc16(body):04X}".encode("ascii") + b"\n"
    if len(frame) > MAX_LINE_BYTES:
        raise ValueError(f"frame of {len(frame)} bytes exceeds {MAX_LINE_BYTES}")
    return frame


def decode_line(line: bytes) -> Message | BadFrame | None:
    """Decode one line (without or with its newline).

    Returns None for a line with no frame start (noise, an empty line), a
    BadFrame for one that fails a check, else the Message. Resyncs on the last
    ``$`` so that garbage glued in front of a frame does not lose it.
    """
    line = line.rstrip(b"\r\n")
    start = line.rfind(b"$")
    if start < 0:
        return None
    frame = line[start + 1:]
    if len(frame) > MAX_LINE_BYTES:
        return BadFrame("line too long")
    star = frame.rfind(b"*")
    if star < 0:
        return BadFrame("no checksum")
    body, crc_text = frame[:star], frame[star + 1:]
    try:
        text = body.decode("ascii")
    except UnicodeDecodeError:
        return BadFrame("non-ASCII bytes")
    m = _BODY.match(text)
    seq = int(m.group(1)) if m else None
    if seq is not None and seq >= SEQ_MODULO:
        return BadFrame(f"seq {seq} out of range")
    if len(crc_text) != 4 or not all(c in b"0123456789ABCDEFabcdef" for c in crc_text):
        return BadFrame("malformed checksum", seq)
    if int(crc_text, 16) != crc16(body):
        return BadFrame("bad checksum", seq)
    if m is None:
        return BadFrame("malformed body")
    fields = tuple(m.group(3).split(",")[1:]) if m.group(3) else ()
    return Message(seq, m.group(2), fields)


class LineBuffer:
    """Accumulates received bytes and yields complete lines (newline-terminated).

    A partial line stays buffered until its newline arrives; a buffer that grows
    past ``MAX_LINE_BYTES`` without a newline is discarded (garbage flood).
    """

    def __init__(self) -> None:
        self._buf = bytearray()

    def feed(self, data: bytes) -> list[bytes]:
        self._buf += data
        lines: list[bytes] = []
        while (nl := self._buf.find(b"\n")) >= 0:
            lines.append(bytes(self._buf[:nl]))
            del self._buf[:nl + 1]
        if len(self._buf) > MAX_LINE_BYTES:
            # keep a possible frame start so a frame after a flood still parses
            start = self._buf.rfind(b"$")
            self._buf = self._buf[start:] if start >= 0 and len(self._buf) - start <= MAX_LINE_BYTES else bytearray()
        return lines

    def clear(self) -> None:
        self._buf.clear()

    @property
    def pending(self) -> int:
        """Bytes of an incomplete line held."""
        return len(self._buf)


def parse_status(msg: Message) -> Status:
    """The Status in a ``STAT`` reply; ValueError when its fields are malformed."""
    if msg.verb != STAT or len(msg.fields) != 2:
        raise ValueError(f"not a STAT reply: {msg.verb} {msg.fields}")
    valve, vac = msg.fields
    if valve not in VALVE_STATES:
        raise ValueError(f"unknown valve state {valve!r}")
    vacuum = float(vac)
    if vacuum != vacuum or abs(vacuum) > 1000.0:  # NaN or absurd
        raise ValueError(f"implausible vacuum reading {vac!r}")
    return Status(valve, vacuum)


def status_reply(seq: int, valve: str, vacuum_kpa: float) -> Message:
    """The device's ``STAT`` reply."""
    return Message(seq, STAT, (valve, f"{vacuum_kpa:.1f}"))


def next_seq(seq: int) -> int:
    return (seq + 1) % SEQ_MODULO
