"""The CiA 402 master on emulated drives of every kind (tests/eds_corners.py, ../shared/eds):
interpolated position unbuffered and buffered, SYNC from a drive, node guarding both ways,
a drive that does not confirm ip mode, layouts over one-entry and fixed mappings."""
import time

import numpy as np
import pytest

from cia402_sim import TECHNOSOFT, sim_cell, sim_config, wait_for
from drivers.interfaces import DriverConfigError, DriverError, DriveState
from eds_corners import write_corner
from sim_backend.drives import start_sim_drives

SW_IP_ACTIVE = 1 << 12


@pytest.fixture(scope="module")
def corner(tmp_path_factory):
    d = tmp_path_factory.mktemp("corners")
    return lambda name: write_corner(name, d)


def _move_and_check(sim, bus, amplitude_deg=3.0, n=300):
    bus.enable()
    start = np.array([a.position_deg for a in bus.read().axes])
    rows = start[None, :] + np.linspace(0.0, amplitude_deg, n)[:, None]
    bus.stream(rows)
    assert bus.wait_idle(n * bus.cycle_period_s + 3.0), bus.read().fault
    moved = lambda: np.array([a.position_deg for a in bus.read().axes]) - start  # noqa: E731
    wait_for(lambda: np.allclose(moved(), amplitude_deg, atol=0.01), 2.0)  # the last rows' feedback
    np.testing.assert_allclose(moved(), amplitude_deg, atol=0.01)


def test_ip_only_streams_in_interpolated_position_mode(corner):
    with sim_cell(sim_config(2, eds=corner("ip_only"))) as (sim, bus):
        assert [d.plan.mode_name for d in bus.drives] == ["ip", "ip"]
        _move_and_check(sim, bus)
        assert all(d.channel.statusword & SW_IP_ACTIVE for d in bus.drives)
        bus.disable()
        assert all(a.drive_state == DriveState.SWITCH_ON_DISABLED for a in bus.read().axes)


def test_buffered_ip_on_the_drives_sync_has_no_setpoint_missing(corner):
    config = sim_config(2, eds=corner("ip_buffered"), axis={"ip_buffer": 8}, sync="node")
    with sim_cell(config) as (sim, bus):
        assert bus.sync_source == "node" and sim["a0"].sync_producer is not None
        assert bus.loop.lead_cycles == 8
        missing = [sim[i].setpoints_missing for i in range(2)]
        _move_and_check(sim, bus)
        assert [sim[i].setpoints_missing for i in range(2)] == missing
        bus.disable()
    assert sim["a0"].sync_producer is None  # the master stopped the drive's SYNC on the way out


def test_a_buffer_kept_full_ahead_is_left_without_an_overflow(corner):
    # 15 ahead in a FIFO of 16: each controlword frame of the walk down would be one record more
    with sim_cell(sim_config(1, eds=corner("ip_buffered"), axis={"ip_buffer": 15}, sync="node")) as (sim, bus):
        _move_and_check(sim, bus, n=100)
        bus.disable()
        time.sleep(0.2)  # the walk's last frames have reached the drive
        assert sim["a0"].drive_state == DriveState.SWITCH_ON_DISABLED, sim["a0"].drive_state
        assert not any("0x8682" in e for e in bus.read().axes[0].errors), bus.read().axes[0].errors


def test_sync_node_that_cannot_produce_sync_is_refused(corner, tmp_path):
    text = open(corner("ip_only")).read().replace("[1005]", "[2F05]").replace("=0x1005\n", "=0x2F05\n")
    eds = tmp_path / "no_1005.eds"
    eds.write_text(text)
    with pytest.raises(DriverConfigError, match="no configured drive can produce SYNC"):
        with sim_cell(sim_config(1, eds=eds, sync="node")):
            pass


def test_a_drive_that_does_not_confirm_ip_mode_is_refused_naming_the_axis(corner):
    with sim_cell(sim_config(1, eds=corner("ip_only"))) as (sim, bus):
        emulator = sim["a0"]
        honest = emulator._dynamic_value[0x6041]
        emulator._dynamic_value[0x6041] = lambda: honest() & ~SW_IP_ACTIVE  # never reports ip mode active
        with pytest.raises(DriverConfigError, match=r"axis a0 \(node 1\): interpolated position mode not confirmed: "
                                                    r"controlword bit 4 .* statusword bit 12"):
            bus.enable()
        assert wait_for(lambda: bus.read().axes[0].drive_state == DriveState.SWITCH_ON_DISABLED)


def test_a_buffer_that_runs_dry_latches_a_fault(corner):
    with sim_cell(sim_config(1, eds=corner("ip_buffered"), axis={"ip_buffer": 8}, sync="node")) as (sim, bus):
        bus.enable()
        bus.loop.stop()  # the master's loop gone, the drive's SYNC goes on: the buffer underflows
        assert wait_for(lambda: sim["a0"].drive_state == DriveState.FAULT, 5.0), sim["a0"].drive_state
        assert any("0x8681" in e for e in bus.read().axes[0].errors) or bus.read().fault


def test_node_guarding_watches_both_ways(corner):
    with sim_cell(sim_config(2, eds=corner("node_guarding"))) as (sim, bus):
        assert [d.plan.master_watch for d in bus.drives] == ["node_guarding"] * 2
        _move_and_check(sim, bus, n=100)
        sim.inject("bus_off", axis="a1")  # the drive stops answering the guard requests
        assert wait_for(lambda: bus.read().fault is not None, 5.0)
        assert "axis a1 (node 2): node guarding: no reply for" in bus.read().fault
        sim.clear("bus_off", axis="a1")
    config = sim_config(1, eds=corner("node_guarding"))
    with sim_cell(config) as (sim, bus):
        bus.enable()
        bus.loop.stop()  # the master vanishes: no more guard requests, the drive's life time passes
        assert wait_for(lambda: sim["a0"].drive_state != DriveState.OPERATION_ENABLED, 3.0)


@pytest.mark.skipif(not TECHNOSOFT.is_file(), reason="vendor EDS not present")
def test_technosoft_streams_in_ip_with_guarding():
    with sim_cell(sim_config(2, eds=TECHNOSOFT)) as (sim, bus):
        assert [(d.plan.mode_name, d.plan.master_watch) for d in bus.drives] == [("ip", "node_guarding")] * 2
        _move_and_check(sim, bus)


@pytest.mark.parametrize("name", ["one_entry_rpdo1", "fixed_mappings"])
def test_layouts_over_small_and_fixed_mappings_stream(corner, name):
    with sim_cell(sim_config(2, eds=corner(name))) as (sim, bus):
        _move_and_check(sim, bus)


def test_explicit_mapping_and_sdo_overlay_are_applied(corner):
    axis = {"rpdo": [{"pdo": 2, "entries": ["0x6040:00", "0x607A:00"]}],
            "sdo": [{"index": 0x6065, "subindex": 0, "value": 123456}]}
    with sim_cell(sim_config(1, axis=axis)) as (sim, bus):
        assert [p.name for p in bus.drives[0].plan.rpdos] == ["RPDO2"]
        assert bus.drives[0].node.sdo[0x1400][1].raw & (1 << 31)  # RPDO1 disabled
        _move_and_check(sim, bus, n=100)


def test_guarded_drive_without_replies_never_configures_silently(corner):
    config = sim_config(1, eds=corner("node_guarding"))
    sim = start_sim_drives(config)
    try:
        from drivers.cia402 import open_motion_bus

        sim.inject("bus_off", axis="a0")
        with pytest.raises(DriverError):
            open_motion_bus(config)
    finally:
        sim.close()
