"""The pyserial chuck driver against the chuck emulator on a real pseudo-terminal."""
import os
import time

import pytest
import serial

from ground.config import ChuckConfig, ConfigError, parse_config
from drivers import chuck_protocol as proto
from drivers.chuck_serial import ChuckNak, SerialChuck
from drivers.interfaces import DriverConfigError, DriverError, LifecycleState
from sim_backend.chuck_emulator import ChuckEmulator, ChuckFault, VacuumModel, vacuum_at


class Bench:
    """An emulator with a switchable part under the tool, recording its events."""

    def __init__(self):
        self.part_under_tool = True
        self.events: list[str] = []
        self.emu = ChuckEmulator(lambda: self.part_under_tool, self.events.append)


@pytest.fixture
def bench():
    b = Bench()
    b.emu.start()
    yield b
    b.emu.stop()


def chuck_config(**kw) -> ChuckConfig:
    return ChuckConfig(**{"timeout_s": 0.1, "retries": 3, **kw})


def make_chuck(bench, **kw):
    chuck = SerialChuck(chuck_config(**kw), port=str(bench.emu.link_path))
    chuck.configure()
    chuck.activate()
    return chuck


@pytest.fixture
def chuck(bench):
    c = make_chuck(bench)
    yield c
    c.shutdown()


def test_emulator_path_is_a_real_tty(bench):
    fd = os.open(bench.emu.link_path, os.O_RDWR | os.O_NOCTTY)
    try:
        assert os.isatty(fd)
    finally:
        os.close(fd)


def test_grip_confirmed_by_vacuum_and_release(bench, chuck):
    assert chuck.device_name == ChuckEmulator.DEVICE_NAME
    state = chuck.grip()
    assert state.gripped and state.commanded == "grip" and state.vacuum_kpa >= chuck.grip_vacuum_kpa
    assert chuck.read().gripped
    state = chuck.release()
    assert not state.gripped and state.commanded == "release" and state.vacuum_kpa < chuck.release_vacuum_kpa
    assert bench.events == ["grip", "release"]
    assert chuck.error() is None


def test_grip_on_nothing_is_not_confirmed_and_not_latched(bench, chuck):
    bench.part_under_tool = False
    with pytest.raises(DriverError, match="grip not confirmed"):
        chuck.grip(timeout_s=0.15)
    assert chuck.error() is None
    assert chuck.lifecycle_state is LifecycleState.ACTIVE
    assert 0 < chuck.read().vacuum_kpa < chuck.grip_vacuum_kpa


def test_vacuum_model_rises_over_tens_of_ms():
    m = VacuumModel()
    assert vacuum_at(0.0, m.sealed_kpa, m.rise_tau_s, 0.005) < 40.0
    assert vacuum_at(0.0, m.sealed_kpa, m.rise_tau_s, 0.05) > 40.0
    assert vacuum_at(0.0, m.open_kpa, m.rise_tau_s, 10.0) == pytest.approx(m.open_kpa)


def test_garbage_before_replies_is_survived(bench, chuck):
    bench.emu.inject(ChuckFault.GARBAGE)
    for _ in range(10):
        assert chuck.read().commanded == "none"
    assert chuck.grip().gripped
    assert chuck.error() is None


@pytest.mark.parametrize("fault", [ChuckFault.DROP_REPLY, ChuckFault.PARTIAL_LINE, ChuckFault.BAD_CHECKSUM])
def test_lost_reply_is_retried_without_executing_twice(bench, chuck, fault):
    n_before = len(bench.emu.executed)
    bench.emu.inject(fault, count=1)
    chuck._transact(proto.GRIP)
    assert bench.emu.executed[n_before:] == ["GRIP"]  # the retry (same seq) was answered from the cache
    assert chuck.retries_sent >= 1
    assert chuck.error() is None


def test_duplicate_replies_do_not_confuse_later_transactions(bench, chuck):
    bench.emu.inject(ChuckFault.DUPLICATE_REPLY)
    chuck.grip()
    for _ in range(5):
        state = chuck.read()
        assert state.gripped
    assert chuck.error() is None


def test_device_that_stops_answering_latches_a_fault(bench):
    chuck = make_chuck(bench, retries=2)
    chuck.timeout_s = 0.05
    try:
        retries_before = chuck.retries_sent
        bench.emu.inject(ChuckFault.NO_REPLY)
        with pytest.raises(DriverError, match="no reply to STATUS after 3 attempts"):
            chuck.read()
        assert chuck.retries_sent - retries_before == 2
        assert chuck.lifecycle_state is LifecycleState.ERROR
        assert "no reply" in chuck.error()
        n = len(bench.emu.executed)
        with pytest.raises(DriverError, match="fault latched"):
            chuck.grip()
        assert len(bench.emu.executed) == n  # nothing was sent while latched
        bench.emu.clear()
        chuck.recover()
        assert chuck.error() is None and chuck.lifecycle_state is LifecycleState.INACTIVE
        chuck.activate()
        assert chuck.grip().gripped
    finally:
        chuck.shutdown()


def test_vacuum_lost_mid_transfer_latches(bench, chuck):
    chuck.grip()
    bench.emu.inject(ChuckFault.VACUUM_LOSS)
    assert bench.events == ["grip", "vacuum_lost"]
    deadline = time.monotonic() + 2.0
    state = chuck.read()
    while state.fault is None and time.monotonic() < deadline:
        state = chuck.read()
    assert not state.gripped
    assert "vacuum lost" in state.fault
    assert chuck.lifecycle_state is LifecycleState.ERROR


def held_vacuum_after_a_seal_break(open_kpa: float, **chuck_kw):
    """Grip (confirmed at 40 kPa), then the seal breaks and the vacuum settles at ``open_kpa``:
    the chuck's reading once settled (or the first fault)."""
    b = Bench()
    b.emu = ChuckEmulator(lambda: True, b.events.append, model=VacuumModel(open_kpa=open_kpa, noise_kpa=0.05))
    b.emu.start()
    chuck = make_chuck(b, **chuck_kw)
    try:
        assert chuck.grip().gripped
        b.emu.inject(ChuckFault.VACUUM_LOSS)
        assert b.events == ["grip", "vacuum_lost"]
        deadline = time.monotonic() + 2.0
        state = chuck.read()
        while state.fault is None and state.vacuum_kpa > open_kpa + 0.5 and time.monotonic() < deadline:
            state = chuck.read()
        for _ in range(5):  # settled: a few more polls
            state = chuck.read() if state.fault is None else state
        return state
    finally:
        chuck.shutdown()
        b.emu.stop()


def test_held_part_just_under_the_grip_threshold_stays_gripped():
    state = held_vacuum_after_a_seal_break(36.0)  # grip 40, hold 0.75 x 40 = 30
    assert 35.0 < state.vacuum_kpa < 40.0
    assert state.fault is None and state.gripped


def test_held_part_well_under_the_hold_threshold_latches():
    state = held_vacuum_after_a_seal_break(36.0, hold_vacuum_kpa=38.0)
    assert not state.gripped and "vacuum lost" in state.fault and "below 38.0 kPa" in state.fault
    state = held_vacuum_after_a_seal_break(20.0)
    assert not state.gripped and "below 30.0 kPa" in state.fault


def test_vacuum_loss_armed_before_the_grip_breaks_mid_transfer(bench, chuck):
    bench.emu.vacuum_loss_after_s = 0.5  # long enough for the grip to be confirmed first on a busy machine
    bench.emu.inject(ChuckFault.VACUUM_LOSS)
    assert chuck.grip().gripped  # the seal holds at first
    assert bench.events == ["grip"]
    deadline = time.monotonic() + 5.0
    state = chuck.read()
    while state.fault is None and time.monotonic() < deadline:
        time.sleep(0.01)
        state = chuck.read()
    assert "vacuum lost" in state.fault
    assert bench.events == ["grip", "vacuum_lost"]
    bench.emu.clear()
    chuck.recover()
    chuck.activate()
    chuck.release()
    assert chuck.grip().gripped  # one shot: the next grip holds
    time.sleep(1.5 * bench.emu.vacuum_loss_after_s)
    assert chuck.read().gripped


def test_leak_never_seals(bench, chuck):
    """A leaking cup over a part: the grip is not confirmed and the world hears that nothing is held
    ("grip_leaking": it must not carry the part along)."""
    bench.emu.inject(ChuckFault.LEAK)
    with pytest.raises(DriverError, match="grip not confirmed"):
        chuck.grip(timeout_s=0.1)
    assert bench.events == ["grip_leaking"]


def test_read_from_another_thread_is_not_held_up_by_a_grip_wait(bench, chuck):
    import threading

    bench.emu.inject(ChuckFault.LEAK)
    errors = []
    grip = threading.Thread(target=lambda: errors.append(pytest.raises(DriverError, chuck.grip, timeout_s=2.0)))
    grip.start()
    while bench.emu.valve != "GRIP":
        time.sleep(0.005)
    state = chuck.read()  # served between the grip's status polls
    assert grip.is_alive() and state.commanded == "grip" and not state.gripped
    grip.join()
    assert "grip not confirmed" in str(errors[0].value)


def test_supply_lost_is_a_nak(bench, chuck):
    bench.emu.inject(ChuckFault.SUPPLY_LOST)
    with pytest.raises(ChuckNak, match=r"NAK 4 \(DEVICE_FAULT\)") as exc:
        chuck.grip()
    assert exc.value.code == proto.NakCode.DEVICE_FAULT
    assert bench.emu.valve == "NONE"


def test_commands_refused_before_activate(bench):
    chuck = SerialChuck(chuck_config(), port=str(bench.emu.link_path))
    try:
        with pytest.raises(DriverError, match="not possible in state unconfigured"):
            chuck.grip()
        chuck.configure()
        with pytest.raises(DriverError, match="inactive"):
            chuck.grip()
        assert bench.emu.valve == "NONE"
    finally:
        chuck.shutdown()


def test_absent_port_is_a_config_error(tmp_path):
    chuck = SerialChuck(chuck_config(port=str(tmp_path / "ttyUSB9")))
    with pytest.raises(DriverConfigError, match=r"chuck\.port .*ttyUSB9.*cannot open"):
        chuck.configure()


def test_silent_device_at_configure_is_a_config_error(bench):
    bench.emu.inject(ChuckFault.NO_REPLY)
    chuck = SerialChuck(chuck_config(timeout_s=0.03, retries=1), port=str(bench.emu.link_path))
    with pytest.raises(DriverConfigError, match="no reply to HELLO"):
        chuck.configure()
    assert chuck.lifecycle_state is LifecycleState.UNCONFIGURED


def raw_exchange(path, line: bytes) -> proto.Message | proto.BadFrame | None:
    with serial.Serial(str(path), timeout=1.0) as port:
        port.write(line)
        return proto.decode_line(port.readline())


def test_emulator_naks_bad_checksum_and_unknown_commands(bench):
    good = proto.encode(proto.Message(77, "STATUS"))
    corrupted = good[:-2] + (b"0" if good[-2:-1] != b"0" else b"1") + b"\n"
    assert raw_exchange(bench.emu.link_path, corrupted) == proto.Message(77, "NAK", ("3",))
    assert raw_exchange(bench.emu.link_path, proto.encode(proto.Message(78, "EXPLODE"))) == \
        proto.Message(78, "NAK", ("1",))
    assert raw_exchange(bench.emu.link_path, proto.encode(proto.Message(79, "GRIP", ("now",)))) == \
        proto.Message(79, "NAK", ("2",))
    assert bench.emu.valve == "NONE"


def test_chuck_config_thresholds_consistent():
    with pytest.raises(ConfigError, match="release_vacuum_kpa must be below"):
        parse_config({"chuck": {"grip_vacuum_kpa": 10.0, "release_vacuum_kpa": 20.0}})
    cfg = parse_config({"chuck": {"port": "/dev/ttyACM0", "retries": 1}}).chuck
    chuck = SerialChuck(cfg)
    assert (chuck.port, chuck.retries, chuck.grip_vacuum_kpa) == ("/dev/ttyACM0", 1, 40.0)
    assert chuck.hold_vacuum_kpa == 30.0  # default: 0.75 x grip
    for hold in (5.0, 40.5):  # at/below release, above grip
        with pytest.raises(ConfigError, match="hold_vacuum_kpa"):
            parse_config({"chuck": {"hold_vacuum_kpa": hold}})
    assert parse_config({"chuck": {"hold_vacuum_kpa": 40.0}}).chuck.hold_threshold_kpa == 40.0


def test_other_protocol_refused_at_configure(bench):
    chuck = SerialChuck(chuck_config(protocol="modbus"), port=str(bench.emu.link_path))
    with pytest.raises(DriverConfigError, match="chuck.protocol 'modbus'"):
        chuck.configure()
    assert bench.emu.executed == []


def test_failing_world_hooks_do_not_stop_the_device(caplog):
    def boom(*_):
        raise RuntimeError("world bug")

    with ChuckEmulator(has_part_under_tool=boom, on_event=boom) as emu:
        chuck = SerialChuck(chuck_config(), port=str(emu.link_path))
        chuck.configure()
        chuck.activate()
        with pytest.raises(DriverError, match="grip not confirmed"):
            chuck.grip(timeout_s=0.1)  # no seal
        assert chuck.release().commanded == "release"  # still answering
        chuck.shutdown()
    assert "has_part_under_tool failed" in caplog.text and "listener failed" in caplog.text


def test_clear_disarms_a_vacuum_loss_that_never_broke_a_seal(bench, chuck):
    bench.emu.vacuum_loss_after_s = 0.05
    bench.emu.inject(ChuckFault.VACUUM_LOSS)  # nothing sealed: armed for the next grip
    bench.emu.clear()  # the operator's clearing: every fault off, the armed loss too
    assert chuck.grip().gripped
    time.sleep(0.3)
    state = chuck.read()
    assert state.fault is None and state.gripped and bench.events == ["grip"]
