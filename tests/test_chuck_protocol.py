"""The chuck line protocol's encoder and parser (pure, no port)."""
import pytest
from hypothesis import given
from hypothesis import strategies as st

from drivers import chuck_protocol as proto


def test_crc_is_crc16_xmodem():
    assert proto.crc16(b"123456789") == 0x31C3


def test_encode_known_frame():
    frame = proto.encode(proto.Message(7, "GRIP"))
    assert frame == b"$7,GRIP*" + f"{proto.crc16(b'7,GRIP'):04X}".encode() + b"\n"


fields = st.lists(st.text(alphabet=st.characters(min_codepoint=32, max_codepoint=126,
                                                 blacklist_characters=",*$"), max_size=8), max_size=3)


@given(seq=st.integers(0, 65535), verb=st.sampled_from(["ACK", "STAT", "NAK", "GRIP", "HELLO"]), fields=fields)
def test_roundtrip(seq, verb, fields):
    msg = proto.Message(seq, verb, tuple(fields))
    assert proto.decode_line(proto.encode(msg)) == msg


def test_garbage_before_frame_is_skipped():
    frame = proto.encode(proto.Message(12, "ACK", ("GRIP",)))
    assert proto.decode_line(b"\x00\xff$3,AC junk" + frame) == proto.Message(12, "ACK", ("GRIP",))


def test_bad_checksum_reports_seq():
    frame = bytearray(proto.encode(proto.Message(42, "STATUS")))
    frame[-2] = ord("0") if frame[-2] != ord("0") else ord("1")
    bad = proto.decode_line(bytes(frame))
    assert isinstance(bad, proto.BadFrame) and bad.reason == "bad checksum" and bad.seq == 42


def test_crlf_and_lowercase_hex_accepted():
    frame = proto.encode(proto.Message(5, "STATUS")).rstrip(b"\n")
    assert proto.decode_line(frame.lower().replace(b"status", b"STATUS") + b"\r\n") == proto.Message(5, "STATUS")


@pytest.mark.parametrize("line", [b"", b"hello world", b"\x00\x01\x02"])
def test_noise_without_frame_start_is_none(line):
    assert proto.decode_line(line) is None


@pytest.mark.parametrize("line,reason", [
    (b"$1,GRIP", "no checksum"),
    (b"$1,GRIP*12", "malformed checksum"),
    (b"$1,GR\xffIP*0000", "non-ASCII bytes"),
    (b"$" + b"9" * 120 + b"*0000", "line too long"),
])
def test_malformed_frames(line, reason):
    bad = proto.decode_line(line)
    assert isinstance(bad, proto.BadFrame) and bad.reason == reason


def test_lowercase_verb_with_valid_crc_is_malformed():
    body = b"1,grip"
    line = b"$" + body + b"*" + f"{proto.crc16(body):04X}".encode()
    assert proto.decode_line(line) == proto.BadFrame("malformed body")


def test_encode_refuses_reserved_characters_and_bad_seq():
    with pytest.raises(ValueError):
        proto.encode(proto.Message(1, "ACK", ("a,b",)))
    with pytest.raises(ValueError):
        proto.encode(proto.Message(70000, "ACK"))
    with pytest.raises(ValueError):
        proto.encode(proto.Message(1, "ack"))


def test_line_buffer_joins_partial_lines():
    buf = proto.LineBuffer()
    frame = proto.encode(proto.Message(3, "ACK", ("RELEASE",)))
    assert buf.feed(frame[:5]) == []
    assert buf.pending == 5
    assert buf.feed(frame[5:] + b"$4,A") == [frame[:-1]]
    assert buf.pending == 4


def test_line_buffer_survives_a_flood_without_newline():
    buf = proto.LineBuffer()
    assert buf.feed(b"x" * 500) == []
    assert buf.pending <= proto.MAX_LINE_BYTES
    frame = proto.encode(proto.Message(9, "STAT", ("GRIP", "61.0")))
    (line,) = buf.feed(frame)
    assert proto.decode_line(line) == proto.Message(9, "STAT", ("GRIP", "61.0"))


def test_parse_status():
    assert proto.parse_status(proto.status_reply(1, "GRIP", 61.04)) == proto.Status("GRIP", 61.0)
    for bad in [proto.Message(1, "STAT", ("OPEN", "1.0")), proto.Message(1, "STAT", ("GRIP", "nan")),
                proto.Message(1, "STAT", ("GRIP",)), proto.Message(1, "ACK", ("GRIP", "1.0"))]:
        with pytest.raises(ValueError):
            proto.parse_status(bad)


def test_seq_wraps():
    assert proto.next_seq(65535) == 0
