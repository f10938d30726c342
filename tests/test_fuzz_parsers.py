"""Fuzz (hypothesis) the cell's parsers: chuck protocol lines and streams, scene JSON, config files.

Whatever the bytes: the chuck parser returns a Message, a BadFrame or None (never
raises), a frame survives garbage around it and no corrupted frame is taken for a
valid one; a scene or config either loads or is refused with a UserError naming
the input — never another exception.
"""
import json
import math

from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from ground.config import ConfigError, load_config, parse_config
from ground.errors import UserError
from controller.planning import Scene
from drivers import chuck_protocol as proto

FAST = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])

field_text = st.text(st.characters(min_codepoint=0x21, max_codepoint=0x7E, blacklist_characters="$*,\n\r"),
                     min_size=0, max_size=8)
messages = st.builds(proto.Message, st.integers(0, proto.SEQ_MODULO - 1),
                     st.sampled_from(proto.COMMANDS + (proto.ACK, proto.STAT, proto.NAK)),
                     st.lists(field_text.filter(bool), max_size=3).map(tuple))


def _encodable(msg):
    try:
        return proto.encode(msg)
    except ValueError:  # longer than a line may be: refused at the sender
        return None


# ---------------------------------------------------------------- chuck protocol

@FAST
@given(st.binary(max_size=200))
def test_any_bytes_decode_to_message_badframe_or_none(line):
    out = proto.decode_line(line)
    assert out is None or isinstance(out, (proto.Message, proto.BadFrame))


@FAST
@given(messages, st.binary(max_size=40).filter(lambda b: b"\n" not in b), st.binary(max_size=40))
def test_a_frame_survives_garbage_before_it_and_after_its_line(msg, before, after):
    frame = _encodable(msg)
    assume(frame is not None and len(before) + len(frame) <= proto.MAX_LINE_BYTES)
    buf = proto.LineBuffer()
    lines = buf.feed(before + frame) + buf.feed(after)
    decoded = [proto.decode_line(x) for x in lines]
    assert msg in decoded


@FAST
@given(messages, st.data())
def test_a_corrupted_byte_is_never_taken_for_a_valid_frame(msg, data):
    frame = _encodable(msg)
    assume(frame is not None)
    i = data.draw(st.integers(1, len(frame) - 2))  # not the leading '$' nor the newline
    new = data.draw(st.integers(0, 255).filter(lambda b: b != frame[i] and b not in (ord("\n"), ord("$"))))
    out = proto.decode_line(frame[:i] + bytes([new]) + frame[i + 1:])
    crc_start = frame.rindex(b"*") + 1
    if crc_start <= i and chr(frame[i]).lower() == chr(new).lower():
        # a CRC digit in the other case: the same checksum (either case is accepted,
        # docs/chuck_protocol.md), the same message: nothing false is taken in
        assert out == msg
    else:
        assert not isinstance(out, proto.Message)


@FAST
@given(st.lists(st.binary(max_size=60), max_size=20))
def test_line_buffer_never_holds_more_than_a_line(chunks):
    buf = proto.LineBuffer()
    for c in chunks:
        for line in buf.feed(c):
            assert b"\n" not in line
        assert buf.pending <= proto.MAX_LINE_BYTES


@FAST
@given(messages)
def test_status_fields_parse_or_raise_valueerror(msg):
    try:
        proto.parse_status(msg)
    except ValueError:
        pass


# ---------------------------------------------------------------- scene JSON

json_values = st.recursive(
    st.none() | st.booleans() | st.integers(-10**6, 10**6) | st.floats(allow_nan=True, allow_infinity=True)
    | st.text(max_size=10),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner, max_size=4),
    max_leaves=12)

number = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(-10**9, 10**9), st.text(max_size=4),
                   st.none(), st.booleans())
scene_keys = {
    "home": st.fixed_dictionaries({"x": number, "y": number, "z": number, "yaw_deg": number}),
    "pick": st.fixed_dictionaries({"x": number, "y": number, "yaw_deg": number, "height_mm": number,
                                   "radius_mm": number}),
    "place": st.fixed_dictionaries({"x": number, "y": number, "yaw_deg": number, "height_mm": number}),
    "obstacles": st.lists(st.fixed_dictionaries({"x": number, "y": number, "radius_mm": number,
                                                 "height_mm": number}), max_size=3) | json_values,
    "table_z": number, "clearance_mm": number, "end_effector": json_values, "limits": json_values,
}


@FAST
@given(st.fixed_dictionaries({}, optional=scene_keys) | json_values)
def test_scene_json_loads_or_is_refused_with_a_user_error(data):
    try:
        scene = Scene.from_json(data)
    except UserError as exc:  # (the CLI prints it on one line, escaping line breaks a key may hold)
        assert str(exc).strip()
        return
    for v in (scene.pick.x, scene.pick.y, scene.place.x, scene.place.y, scene.table_z):
        assert math.isfinite(float(v))


# ---------------------------------------------------------------- config files

section_values = st.dictionaries(
    st.sampled_from(["table_z", "clearance_mm", "tasks", "home", "library", "method", "interface", "bitrate",
                     "sync_period_ms", "heartbeat_period_ms", "port", "baudrate", "protocol", "driver",
                     "width_px", "base_radius", "joint_min_deg", "colour", "name", "node_id"]),
    json_values, max_size=4)
configs = st.dictionaries(st.sampled_from(["robot", "can", "chuck", "camera", "cell", "daemon", "sim", "axes",
                                           "calibration", "nonsense"]),
                          section_values | st.lists(section_values, max_size=2) | json_values, max_size=4)


@FAST
@given(configs)
def test_config_dict_parses_or_names_the_bad_key(data):
    try:
        parse_config(data)
    except ConfigError as exc:
        assert str(exc).strip()


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow,
                                                                 HealthCheck.function_scoped_fixture])
@given(st.binary(max_size=300) | st.text(max_size=300).map(str.encode))
def test_config_file_bytes_load_or_are_refused_in_one_line(tmp_path, raw):
    path = tmp_path / "cell.toml"
    path.write_bytes(raw)
    try:
        load_config(path)
    except ConfigError as exc:
        assert str(path) in str(exc)


def test_the_design_example_scene_loads_and_a_nan_pick_is_refused():
    # anchors for the fuzz above: a valid scene does load, an invalid one is refused naming the key
    ok = {"home": {"x": 0, "y": 0, "z": -1500, "yaw_deg": 0},
          "pick": {"x": -300, "y": 100, "yaw_deg": 30, "height_mm": 40, "radius_mm": 45},
          "place": {"x": 350, "y": -50, "yaw_deg": 90, "height_mm": 60},
          "obstacles": [{"x": 20, "y": 40, "radius_mm": 60, "height_mm": 120}],
          "table_z": -1800, "clearance_mm": 10}
    Scene.from_json(json.loads(json.dumps(ok)))
    bad = {**ok, "pick": {**ok["pick"], "x": float("nan")}}
    try:
        Scene.from_json(bad)
        raise AssertionError("a NaN pick was accepted")
    except UserError as exc:
        assert "pick" in str(exc)
