"""The CiA 402 MotionBus against emulated drives on a virtual CAN bus."""
import time

import numpy as np
import pytest

from cia402_sim import sim_cell, sim_config, wait_for
from drivers.cia402 import open_motion_bus
from drivers.interfaces import DriverConfigError, DriverError, DriveState, LifecycleState
from sim_backend.drives import start_sim_drives


@pytest.fixture
def cell():
    with sim_cell(sim_config(2)) as (sim, bus):
        yield sim, bus


def ramp(start_deg, end_deg, n, axes=2):
    return np.repeat(np.linspace(start_deg, end_deg, n)[:, None], axes, axis=1)


def test_enable_stream_read_follows_the_setpoints(cell):
    sim, bus = cell
    assert bus.lifecycle_state == LifecycleState.ACTIVE
    bus.enable()
    assert all(a.drive_state == DriveState.OPERATION_ENABLED for a in bus.read().axes)
    bus.stream(ramp(0.0, 5.0, 300))
    assert bus.wait_idle(5.0), bus.read().fault
    time.sleep(0.05)  # let the axes settle on the last setpoint
    state = bus.read()
    assert state.fault is None and state.queued == 0
    for axis in state.axes:
        assert axis.position_deg == pytest.approx(5.0, abs=0.01)
        assert axis.following_error_deg < 0.05
    # the emulator's encoder saw the joint motion through the position factor (millidegrees)
    assert sim["a0"].position_user == pytest.approx(5000, abs=10)


def test_every_transition_is_confirmed_up_and_back(cell):
    sim, bus = cell
    bus.enable()
    bus.disable()
    steps = [(t.axis, t.from_state, t.to_state, t.ok) for t in bus.transitions]
    for axis in ("a0", "a1"):
        mine = [(f, to) for a, f, to, ok in steps if a == axis and ok]
        assert mine == [("SWITCH ON DISABLED", "READY TO SWITCH ON"), ("READY TO SWITCH ON", "SWITCHED ON"),
                        ("SWITCHED ON", "OPERATION ENABLED"), ("OPERATION ENABLED", "SWITCHED ON"),
                        ("SWITCHED ON", "READY TO SWITCH ON"), ("READY TO SWITCH ON", "SWITCH ON DISABLED")]
    assert all(sim[a].drive_state == DriveState.SWITCH_ON_DISABLED for a in ("a0", "a1"))


def test_enable_refuses_when_a_drive_does_not_confirm(cell):
    sim, bus = cell
    sim["a1"].inject("tpdo_frozen")  # the statusword never arrives: nothing can be confirmed
    with pytest.raises(DriverError):
        bus.enable()
    assert wait_for(lambda: bus.read().fault is not None, 5.0)  # the frozen TPDOs' watch latches it


def test_stream_refused_when_not_enabled_or_malformed(cell):
    sim, bus = cell
    with pytest.raises(DriverError, match="not enabled"):
        bus.stream(ramp(0, 1, 10))
    bus.enable()
    with pytest.raises(DriverError, match="shape"):
        bus.stream(np.zeros((10, 3)))
    with pytest.raises(DriverError, match="NaN"):
        bus.stream(np.full((3, 2), np.nan))
    assert bus.read().queued == 0


def test_quick_stop_drops_the_queue_and_stops_every_axis(cell):
    sim, bus = cell
    bus.enable()
    bus.stream(ramp(0.0, 30.0, 2000))
    time.sleep(0.1)
    bus.quick_stop()
    state = bus.read()
    assert state.queued == 0
    assert all(a.drive_state in (DriveState.QUICK_STOP_ACTIVE, DriveState.SWITCH_ON_DISABLED) for a in state.axes)
    stopped_at = [a.position_deg for a in state.axes]
    time.sleep(0.1)
    assert [a.position_deg for a in bus.read().axes] == pytest.approx(stopped_at, abs=0.5)
    assert max(stopped_at) < 30.0


def test_emcy_latches_quick_stops_all_axes_and_resets(cell):
    sim, bus = cell
    bus.enable()
    bus.stream(ramp(0.0, 20.0, 3000))
    time.sleep(0.05)
    sim["a1"].inject("emcy", code=0x4310)
    assert wait_for(lambda: bus.read().fault is not None)
    state = bus.read()
    assert "EMCY 0x4310" in state.fault and "a1" in state.fault
    assert state.queued == 0
    assert wait_for(lambda: sim["a0"].drive_state == DriveState.SWITCH_ON_DISABLED)
    assert wait_for(lambda: sim["a1"].drive_state == DriveState.FAULT)
    assert any("0x4310" in e for e in state.axes[1].errors)
    with pytest.raises(DriverError):
        bus.stream(ramp(0, 1, 5))
    bus.fault_reset()
    assert bus.read().fault is None
    bus.enable()
    assert all(a.drive_state == DriveState.OPERATION_ENABLED for a in bus.read().axes)


def test_drive_heartbeat_loss_is_detected_by_the_master(cell):
    sim, bus = cell
    bus.enable()
    t0 = time.monotonic()
    sim["a0"].inject("heartbeat_loss")
    assert wait_for(lambda: bus.read().fault is not None, 5.0)
    detected = time.monotonic() - t0
    assert "heartbeat lost" in bus.read().fault and "a0" in bus.read().fault
    # the other axis got the quick stop
    assert wait_for(lambda: sim["a1"].drive_state != DriveState.OPERATION_ENABLED)
    assert detected < 2.0
    with pytest.raises(DriverError, match="heartbeat"):
        bus.fault_reset()  # the cause is still there
    sim["a0"].clear("heartbeat_loss")
    assert wait_for(lambda: _reset_ok(bus), 5.0)


def _reset_ok(bus):
    try:
        bus.fault_reset()
        return True
    except DriverError:
        return False


def test_frozen_tpdos_latch_a_fault(cell):
    sim, bus = cell
    bus.enable()
    sim["a1"].inject("tpdo_frozen")
    assert wait_for(lambda: bus.read().fault is not None)
    assert "no TPDO feedback" in bus.read().fault


def test_following_error_latches_a_fault(cell):
    sim, bus = cell
    bus.enable()
    sim["a0"].inject("following_error")  # the axis jams
    bus.stream(ramp(0.0, 10.0, 500))
    assert wait_for(lambda: bus.read().fault is not None, 3.0)
    fault = bus.read().fault
    assert "following error" in fault and "a0" in fault
    assert bus.read().queued == 0


def test_bus_off_latches_a_fault_and_the_drives_stop(cell):
    sim, bus = cell
    bus.enable()
    bus.stream(ramp(0.0, 20.0, 3000))
    time.sleep(0.05)
    sim.inject("bus_off")
    assert wait_for(lambda: bus.read().fault is not None, 5.0)
    # the drives cannot hear the master any more: their own consumers quick-stop them
    assert wait_for(lambda: all(sim[a].drive_state != DriveState.OPERATION_ENABLED for a in ("a0", "a1")), 5.0)


def test_master_vanishing_mid_move_stops_the_drives():
    config = sim_config(2)
    sim = start_sim_drives(config)
    try:
        bus = open_motion_bus(config)
        bus.enable()
        bus.stream(ramp(0.0, 40.0, 5000))
        time.sleep(0.1)
        bus.loop.stop()  # the daemon dies: no SYNC, no setpoints, no heartbeat
        assert wait_for(lambda: all(sim[a].drive_state != DriveState.OPERATION_ENABLED for a in ("a0", "a1")), 5.0)
        positions = [sim[a].position_user for a in ("a0", "a1")]
        time.sleep(0.2)
        assert [sim[a].position_user for a in ("a0", "a1")] == pytest.approx(positions, abs=200)
        bus.shutdown()
    finally:
        sim.close()


def test_recover_returns_to_inactive_and_can_activate_again(cell):
    sim, bus = cell
    bus.enable()
    sim["a0"].inject("emcy", code=0x2310)
    assert wait_for(lambda: bus.lifecycle_state == LifecycleState.ERROR)
    bus.recover()
    assert bus.lifecycle_state == LifecycleState.INACTIVE and bus.error() is None
    bus.activate()
    bus.enable()
    assert bus.read().fault is None


def test_a_drive_that_never_boots_is_a_config_error():
    config = sim_config(2)
    sim = start_sim_drives(config, start=False)
    try:
        sim["a1"].inject("never_boots")
        sim.start()
        with pytest.raises(DriverConfigError, match="a1 .*never booted"):
            open_motion_bus(config)
    finally:
        sim.close()


def test_node_id_conflict_is_a_config_error():
    config = sim_config(1)
    sim = start_sim_drives(config)
    twin = start_sim_drives(config)  # a second device answering as node 1
    try:
        with pytest.raises(DriverConfigError, match="node-id conflict"):
            open_motion_bus(config)
    finally:
        twin.close()
        sim.close()


def test_missing_eds_and_missing_object_are_config_errors(tmp_path):
    with pytest.raises(DriverConfigError, match="no such EDS"):
        open_motion_bus(sim_config(1, eds=tmp_path / "absent.eds"))
    own = (sim_config(1).resolve("eds/deltacell_sim_drive.eds")).read_text()
    broken = tmp_path / "no_target.eds"
    broken.write_text(own.replace("[607A]", "[2F7A]").replace("=0x607A\n", "=0x2F7A\n"))
    with pytest.raises(DriverConfigError, match="0x607A"):
        open_motion_bus(sim_config(1, eds=broken))


def test_wrong_can_channel_is_a_config_error():
    with pytest.raises(DriverConfigError, match="socketcan.*nosuchcan0"):
        open_motion_bus(sim_config(1, interface="socketcan", channel="nosuchcan0"))


def test_homing_mode6_refused_when_the_mode_list_lacks_homing():
    with pytest.raises(DriverConfigError, match="lists no homing"):
        with sim_cell(sim_config(1, axis={"homing": "mode6"})):
            pass


def test_inverted_axis_and_gear_scale():
    config = sim_config(1, axis={"invert": True, "gear_ratio": 7.5, "counts_per_rev": 4096})
    with sim_cell(config) as (sim, bus):
        bus.enable()
        bus.stream(ramp(0.0, 2.0, 200, axes=1))
        assert bus.wait_idle(3.0), bus.read().fault
        time.sleep(0.05)
        assert bus.read().axes[0].position_deg == pytest.approx(2.0, abs=0.01)
        assert sim["a0"].position_user == pytest.approx(-2000, abs=5)  # the drive turns the other way
        counts = sim["a0"].position_counts
        assert counts == pytest.approx(-2.0 * 4096 * 7.5 / 360.0, abs=3)


def test_homing_mode6_where_the_mode_list_has_it(tmp_path):
    own = sim_config(1).resolve("eds/deltacell_sim_drive.eds").read_text()
    with_homing = tmp_path / "homing.eds"
    with_homing.write_text(own.replace("DefaultValue=0x00000185", "DefaultValue=0x000001A5"))  # + bit 5
    config = sim_config(2, eds=with_homing, axis={"homing": "mode6", "homing_method": 37})
    with sim_cell(config) as (sim, bus):
        bus.enable()
        bus.stream(ramp(0.0, 3.0, 200))
        assert bus.wait_idle(3.0), bus.read().fault
        assert not any(a.homed for a in bus.read().axes)
        bus.home()  # method 37: the current position becomes the home offset (0)
        state = bus.read()
        assert all(a.homed for a in state.axes)
        assert [a.position_deg for a in state.axes] == pytest.approx([0.0, 0.0], abs=0.005)
        assert all(a.drive_state == DriveState.OPERATION_ENABLED for a in state.axes)  # as before homing
        bus.stream(ramp(0.0, 1.0, 100))
        assert bus.wait_idle(3.0), bus.read().fault


def test_latency_probe_matches_the_first_cycle_that_sent_a_value():
    from drivers.cia402.cyclic import LatencyProbe

    probe = LatencyProbe()
    for cycle, (t, sp) in enumerate([(0.000, 10), (0.002, 20), (0.004, 20), (0.006, 30)]):
        probe.sent(cycle, t, sp)
    probe.reported(0.0075, 21)  # 20 +- 1 rounding: first sent at 0.002
    probe.reported(0.0080, 10)  # the first cycle of the probe: its run may have begun earlier
    assert probe.samples == pytest.approx([0.0055])


def test_a_drive_that_reboots_mid_operation_latches_a_fault(cell):
    sim, bus = cell
    bus.enable()
    bus._network.send_message(0, bytes([0x81, 2]))  # NMT reset node 2: boot-up, PRE-OPERATIONAL
    assert wait_for(lambda: bus.read().fault is not None, 5.0)
    assert "a1" in bus.read().fault
    assert wait_for(lambda: sim["a0"].drive_state != DriveState.OPERATION_ENABLED)  # the other axis stops
    with pytest.raises(DriverError, match="OPERATIONAL"):
        bus.fault_reset()  # the rebooted node needs recover() (re-configuration)


def test_sim_drives_fault_switches_are_checked():
    config = sim_config(2)
    with start_sim_drives(config) as sim:
        with pytest.raises(ValueError, match="unknown fault kind"):
            sim.inject("meteor", axis=0)
        sim.inject("tpdo_frozen")  # every axis
        assert all("tpdo_frozen" in sim[a].active_faults for a in ("a0", "a1"))
        sim.clear("tpdo_frozen", axis="a1")
        assert "tpdo_frozen" in sim["a0"].active_faults and "tpdo_frozen" not in sim["a1"].active_faults


def test_velocity_is_reported_while_moving_and_zero_at_rest(cell):
    sim, bus = cell
    bus.enable()
    bus.stream(ramp(0.0, 10.0, 1001))  # 10 deg in 2 s: 5 deg/s
    time.sleep(0.5)
    assert [a.velocity_deg_s for a in bus.read().axes] == pytest.approx([5.0, 5.0], abs=1.0)
    assert bus.wait_idle(5.0), bus.read().fault
    time.sleep(0.1)
    assert [a.velocity_deg_s for a in bus.read().axes] == pytest.approx([0.0, 0.0], abs=0.01)
