"""The emulated drive's communication objects as its EDS declares them, seen from a plain canopen
master on a virtual bus: PDO mapping capacity and rules, node guarding / life guarding, 0x1016
present or not, and SYNC production (0x1005 bit 30)."""
import contextlib
import threading
import time

import pytest
from canopen.sdo import SdoAbortedError

from cia402_sim import raw_master, sim_config, wait_for
from drivers.cia402 import state_machine as sm
from drivers.interfaces import DriveState
from eds_corners import BASE_EDS, Eds, write_corner
from sim_backend.drive_emulator import EMCY_HEARTBEAT
from sim_backend.drives import start_sim_drives


@contextlib.contextmanager
def drives_on(eds, n_axes: int = 1):
    """Emulated drives (nodes 1..n) on ``eds`` and a raw canopen master with node 1; EMCYs collected."""
    config = sim_config(n_axes, eds=eds)
    with start_sim_drives(config) as sim, raw_master(config, 1, eds) as (network, node):
        emcys = []
        node.emcy.add_callback(emcys.append)
        yield sim, network, node, emcys


def abort_code(write) -> int:
    with pytest.raises(SdoAbortedError) as refused:
        write()
    return refused.value.code


def write(node, index, sub, value) -> None:
    node.sdo[index][sub].raw = value


def remap(node, comm: int, cob: int, entries: list[int], transmission: int | None = None,
          count: bool = True) -> None:
    """CiA 301's procedure: invalidate, (sub0 = 0,) the entries, (sub0 = n,) validate; ``count``
    False for a read-only sub0."""
    mapping = comm + 0x200
    write(node, comm, 1, cob | 1 << 31)
    if count:
        write(node, mapping, 0, 0)
    for sub, entry in enumerate(entries, start=1):
        write(node, mapping, sub, entry)
    if count:
        write(node, mapping, 0, len(entries))
    if transmission is not None:
        write(node, comm, 2, transmission)
    write(node, comm, 1, cob)


def enable(node) -> None:
    for cw in (sm.CW_SHUTDOWN, sm.CW_SWITCH_ON, sm.CW_ENABLE_OPERATION):
        node.sdo[0x6040].raw = cw


# ---------------------------------------------------------------- PDO mapping
def test_a_one_entry_rpdo1_refuses_a_second_entry(tmp_path):
    with drives_on(write_corner("one_entry_rpdo1", tmp_path)) as (_, network, node, _e):
        write(node, 0x1400, 1, 0x201 | 1 << 31)
        write(node, 0x1600, 0, 0)
        write(node, 0x1600, 1, 0x607A0020)
        assert abort_code(lambda: write(node, 0x1600, 2, 0x60400010)) == 0x06090011  # no sub 2
        assert abort_code(lambda: write(node, 0x1600, 0, 2)) == 0x06090031  # above its capacity
        write(node, 0x1600, 0, 1)
        write(node, 0x1400, 1, 0x201)
        assert node.sdo[0x1600][0].raw == 1 and node.sdo[0x1600][1].raw == 0x607A0020
        assert abort_code(lambda: node.sdo[0x1600][2].raw) == 0x06090011


def test_the_cia301_mapping_procedure_is_enforced(tmp_path):
    with drives_on(BASE_EDS) as (_, network, node, _e):
        # RPDO2 is valid by default: its mapping cannot change
        assert abort_code(lambda: write(node, 0x1601, 0, 0)) == 0x06010000
        write(node, 0x1401, 1, 0x301 | 1 << 31)
        assert abort_code(lambda: write(node, 0x1601, 1, 0x60400010)) == 0x06010000  # sub0 still 2
        write(node, 0x1601, 0, 0)
        assert abort_code(lambda: write(node, 0x1601, 1, 0x60410010)) == 0x06040041  # statusword: read-only
        assert abort_code(lambda: write(node, 0x1601, 1, 0x60650020)) == 0x06040041  # not PDO-mappable
        assert abort_code(lambda: write(node, 0x1601, 1, 0x607A0010)) == 0x06040041  # wrong length
        for sub in (1, 2, 3):
            write(node, 0x1601, sub, 0x607A0020)
        assert abort_code(lambda: write(node, 0x1601, 0, 3)) == 0x06040042  # 96 bits > 8 bytes
        write(node, 0x1601, 0, 2)
        write(node, 0x1401, 1, 0x301)
        remap(node, 0x1801, 0x281, [0x60640020])


def test_fixed_mappings_are_read_only_and_carry_the_stream(tmp_path):
    with drives_on(write_corner("fixed_mappings", tmp_path)) as (sim, network, node, _e):
        write(node, 0x1800, 1, 0x181 | 1 << 31)
        assert abort_code(lambda: write(node, 0x1A00, 0, 0)) == 0x06010002  # read-only
        assert abort_code(lambda: write(node, 0x1A00, 1, 0x60640020)) == 0x06010002
        write(node, 0x1800, 2, 1)  # the communication parameters stay writable
        write(node, 0x1800, 1, 0x181)
        received = []
        network.subscribe(0x181, lambda cob, data, ts: received.append(bytes(data)))
        node.nmt.state = "OPERATIONAL"
        emulator = sim["a0"]
        emulator.place(1234)
        count = emulator.sync_count
        network.sync.transmit()
        assert wait_for(lambda: received and emulator.sync_count > count)
        status, position = int.from_bytes(received[-1][:2], "little"), int.from_bytes(received[-1][2:6], "little")
        assert sm.decode_statusword(status) == DriveState.SWITCH_ON_DISABLED and position == 1234


def test_a_read_only_sub0_takes_entries_padded_with_dummies(tmp_path):
    """sub0 fixed at 2 (read-only) with writable entries: exactly two, a dummy where one is unused."""
    eds = Eds(BASE_EDS)
    for index, name in ((0x1601, "Receive PDO 2 Mapping"), (0x1A01, "Transmit PDO 2 Mapping")):
        eds.compound(index, name, 0x8, [
            {"name": "Number of mapped objects", "data_type": 0x5, "access": "ro", "default": 2},
            {"name": "Mapped object 1", "data_type": 0x7, "access": "rw", "default": 0},
            {"name": "Mapped object 2", "data_type": 0x7, "access": "rw", "default": 0}])
    with drives_on(eds.write(tmp_path / "fixed_count.eds")) as (sim, network, node, _e):
        dummy = 0x00050008  # UNSIGNED8 ([DummyUsage] Dummy0005=1)
        remap(node, 0x1401, 0x301, [0x60400010, dummy], transmission=255, count=False)
        remap(node, 0x1801, 0x281, [0x60410010, dummy], transmission=1, count=False)
        received = []
        network.subscribe(0x281, lambda cob, data, ts: received.append(bytes(data)))
        node.nmt.state = "OPERATIONAL"
        emulator = sim["a0"]
        assert wait_for(lambda: emulator.nmt_state == "OPERATIONAL")
        network.send_message(0x301, sm.CW_SHUTDOWN.to_bytes(2, "little") + b"\x55")  # event-driven RPDO
        assert wait_for(lambda: emulator.drive_state == DriveState.READY_TO_SWITCH_ON)
        network.sync.transmit()
        assert wait_for(lambda: received)
        assert len(received[-1]) == 3 and received[-1][2] == 0  # the dummy sends zero
        assert sm.decode_statusword(int.from_bytes(received[-1][:2], "little")) == DriveState.READY_TO_SWITCH_ON


def test_value_limits_of_the_eds_are_kept(tmp_path):
    with drives_on(BASE_EDS) as (_, network, node, _e):
        assert abort_code(lambda: setattr(node.sdo[0x6007], "raw", 4)) == 0x06090031  # HighLimit 3
        node.sdo[0x6007].raw = 3


# ---------------------------------------------------------------- heartbeat consumer / guarding
def test_no_0x1016_no_heartbeat_consumer(tmp_path):
    with drives_on(write_corner("node_guarding", tmp_path)) as (_, network, node, _e):
        # the master's OD (the same EDS) has no 0x1016 either: raw SDO transfers
        assert abort_code(lambda: node.sdo.upload(0x1016, 1)) == 0x06020000  # object does not exist
        assert abort_code(lambda: node.sdo.download(0x1016, 1, (127 << 16 | 300).to_bytes(4, "little"))) == 0x06020000


class GuardReplies:
    """The master's side of node guarding for the test: RTRs sent by hand, replies collected."""

    def __init__(self, network, node_id: int = 1) -> None:
        self.network, self.node_id, self.replies = network, node_id, []
        network.subscribe(0x700 + node_id, lambda cob, data, ts: self.replies.append(bytes(data)))

    def request(self) -> int:
        n = len(self.replies)
        self.network.send_message(0x700 + self.node_id, b"", remote=True)
        assert wait_for(lambda: len(self.replies) > n), "no guard reply"
        return self.replies[-1][0]


def test_guard_replies_carry_the_nmt_state_and_an_alternating_toggle_bit(tmp_path):
    with drives_on(write_corner("node_guarding", tmp_path)) as (sim, network, node, emcys):
        guard = GuardReplies(network)
        replies = [guard.request() for _ in range(4)]
        assert replies == [0x7F, 0xFF, 0x7F, 0xFF]  # PRE-OPERATIONAL, toggle 0, 1, 0, 1
        node.nmt.state = "OPERATIONAL"
        assert wait_for(lambda: sim["a0"].nmt_state == "OPERATIONAL")
        assert guard.request() == 0x05
        node.nmt.send_command(0x82)  # reset communication: toggle back to 0
        assert wait_for(lambda: sim["a0"].nmt_state == "PRE-OPERATIONAL")
        assert guard.request() == 0x7F
        assert not emcys  # guard time 0: no life guarding


def test_life_guarding_expiry_sends_emcy_8130_and_reacts_per_6007(tmp_path):
    with drives_on(write_corner("node_guarding", tmp_path)) as (sim, network, node, emcys):
        emulator = sim["a0"]
        # guard time, ms, and life time factor: 800 ms life time (300 ms tripped on this shared
        # machine's scheduling stalls of the test's own guard thread, at load 9)
        node.sdo[0x100C].raw = 100
        node.sdo[0x100D].raw = 8
        node.sdo[0x6007].raw = 3  # quick stop on a lost master
        enable(node)
        guard = GuardReplies(network)
        stop = threading.Event()

        def master() -> None:
            while not stop.wait(0.05):
                network.send_message(0x701, b"", remote=True)

        thread = threading.Thread(target=master, daemon=True)
        thread.start()
        try:
            assert wait_for(lambda: len(guard.replies) >= 5, 2.0)
            assert emulator.drive_state == DriveState.OPERATION_ENABLED and not emcys
        finally:
            stop.set()
            thread.join()
        assert wait_for(lambda: any(e.code == EMCY_HEARTBEAT for e in emcys), 5.0)
        assert emulator.drive_state in (DriveState.QUICK_STOP_ACTIVE, DriveState.SWITCH_ON_DISABLED)
        # the next request re-arms it: a second loss is seen again
        enable(node)
        guard.request()
        assert wait_for(lambda: sum(e.code == EMCY_HEARTBEAT for e in emcys) == 2, 5.0)


def test_a_drive_without_guarding_objects_does_not_answer_guard_requests(tmp_path):
    with drives_on(write_corner("no_master_watch", tmp_path)) as (_, network, node, _e):
        replies = []
        network.subscribe(0x701, lambda cob, data, ts: replies.append(bytes(data)))
        network.send_message(0x701, b"", remote=True)
        time.sleep(0.1)
        assert not [r for r in replies if r and r[0] & 0x7F != 0]  # heartbeats (0x1017 = 0) none either


# ---------------------------------------------------------------- SYNC production
def test_sync_produced_from_the_drive_on_1005_bit_30(tmp_path):
    """The drive produces SYNC at the 0x1006 period from its own thread; the other drive in its
    process (which does not hear its own process's frames) follows it too."""
    with drives_on(BASE_EDS, n_axes=2) as (sim, network, node, _e):
        syncs = []
        network.subscribe(0x80, lambda cob, data, ts: syncs.append(time.monotonic()))
        network.nmt.send_command(0x01)  # start every node
        assert wait_for(lambda: all(e.nmt_state == "OPERATIONAL" for e in sim.emulators.values()))
        node.sdo[0x1006].raw = 5000  # 5 ms
        node.sdo[0x1005].raw = 0x80 | 1 << 30
        producer = sim["a0"].sync_producer
        assert producer is not None and producer.period_s == 0.005
        assert wait_for(lambda: len(syncs) >= 20, 3.0)
        assert wait_for(lambda: sim["a0"].sync_count >= 20 and sim["a1"].sync_count >= 20, 3.0)
        assert sim["a1"].sync_producer is None
        node.sdo[0x1005].raw = 0x80  # bit 30 off: no more SYNC
        assert sim["a0"].sync_producer is None
        time.sleep(0.3)  # the last ones sent may still be on their way to this receiver
        n = len(syncs)
        time.sleep(0.1)
        assert len(syncs) == n


def test_sync_production_refused_without_0x1006(tmp_path):
    eds = Eds(BASE_EDS).remove(0x1006).write(tmp_path / "no1006.eds")
    with drives_on(eds) as (sim, network, node, _e):
        assert abort_code(lambda: setattr(node.sdo[0x1005], "raw", 0x80 | 1 << 30)) == 0x06090030
        assert sim["a0"].sync_producer is None


# ---------------------------------------------------------------- on the simulated cell's bus
@contextlib.contextmanager
def udp_drive(eds):
    """One emulated drive and a canopen master on udp_multicast (the cell's bus: BatchNotifier)."""
    import random

    import canopen

    from drivers.cia402.can_bus import BatchNotifier, connect_network, open_can_bus

    config = sim_config(1, eds=eds, interface="udp_multicast", channel="239.74.163.3",
                        udp_port=random.randint(47000, 48999))
    with start_sim_drives(config) as sim:
        assert isinstance(sim.network.notifier, BatchNotifier)
        c = config.can
        network = canopen.Network(open_can_bus(c.interface, c.channel, c.bitrate, c.udp_port))
        network.NOTIFIER_CYCLE = 0.05
        connect_network(network)
        try:
            yield sim, network, network.add_node(1, str(eds))
        finally:
            network.disconnect()


def test_guarding_and_sync_production_over_udp_multicast(tmp_path):
    with udp_drive(write_corner("node_guarding", tmp_path)) as (sim, network, node):
        guard = GuardReplies(network)
        assert [guard.request() for _ in range(3)] == [0x7F, 0xFF, 0x7F]
        syncs = []
        network.subscribe(0x80, lambda cob, data, ts: syncs.append(ts))
        node.nmt.state = "OPERATIONAL"
        node.sdo[0x1006].raw = 4000
        node.sdo[0x1005].raw = 0x80 | 1 << 30
        assert wait_for(lambda: len(syncs) >= 20 and sim["a0"].sync_count >= 20, 3.0)
        node.sdo[0x1005].raw = 0x80
