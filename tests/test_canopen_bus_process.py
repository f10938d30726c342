"""The bus loop in its own process, and `deltacell sim-cell` serving drives to another process."""
import json
import os
import random
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from cia402_sim import sim_config, wait_for
from ground.config import ConfigError
from drivers.cia402 import open_motion_bus
from drivers.cia402.bus_process import ProcessMotionBus
from drivers.interfaces import DriverError, DriveState
from sim_backend.drives import start_sim_drives

ROOT = Path(__file__).resolve().parents[1]
OWN_EDS = ROOT / "config" / "eds" / "deltacell_sim_drive.eds"


def udp_config(n_axes=2, **can):
    port = random.randint(47000, 48999)
    return sim_config(n_axes, interface="udp_multicast", channel="239.74.163.2", udp_port=port, **can)


def ramp(end, n, axes=2):
    return np.repeat(np.linspace(0.0, end, n)[:, None], axes, axis=1)


def test_process_bus_drives_emulators_and_reports_their_faults():
    config = udp_config()
    with start_sim_drives(config) as sim:
        bus = open_motion_bus(config)
        try:
            assert isinstance(bus, ProcessMotionBus)
            bus.enable()
            bus.stream(ramp(4.0, 300))
            assert bus.wait_idle(5.0), bus.read().fault
            time.sleep(0.05)
            assert [a.position_deg for a in bus.read().axes] == pytest.approx([4.0, 4.0], abs=0.01)
            assert sim["a1"].position_user == pytest.approx(4000, abs=10)
            sim["a0"].inject("emcy", code=0x3210)
            assert wait_for(lambda: bus.read().fault is not None, 5.0)
            assert "0x3210" in bus.read().fault
            with pytest.raises(DriverError, match="fault latched"):
                bus.stream(ramp(1.0, 10))
            bus.fault_reset()
            bus.enable()
            assert bus.read().fault is None
        finally:
            bus.shutdown()


def test_the_virtual_bus_cannot_be_reached_from_a_process():
    with pytest.raises(ConfigError, match="bus_loop"):
        sim_config(1, bus_loop="process")
    config = sim_config(1)
    from drivers.cia402 import axis_specs, bus_spec
    with pytest.raises(DriverError, match="virtual"):
        ProcessMotionBus(axis_specs(config), bus_spec(config))


def test_controller_killed_mid_move_stops_the_drives(tmp_path):
    config = udp_config()
    toml = tmp_path / "cell.toml"
    toml.write_text(_toml(config))
    script = textwrap.dedent(f"""
        import numpy as np, sys, time
        from ground.config import load_config
        from drivers.cia402 import open_motion_bus
        bus = open_motion_bus(load_config({str(toml)!r}))
        bus.enable()
        bus.stream(np.repeat(np.linspace(0, 60, 20000)[:, None], 2, axis=1))
        print("moving", flush=True)
        time.sleep(60)
    """)
    with start_sim_drives(config) as sim:
        proc = subprocess.Popen([sys.executable, "-c", script], cwd=ROOT, stdout=subprocess.PIPE, text=True)
        try:
            assert proc.stdout.readline().strip() == "moving"
            assert wait_for(lambda: sim["a0"].position_user > 200, 5.0)
            os.kill(proc.pid, signal.SIGKILL)  # the daemon dies mid-move; its bus process is orphaned
            assert wait_for(lambda: all(sim[a].drive_state != DriveState.OPERATION_ENABLED
                                        for a in ("a0", "a1")), 5.0)
            stopped = sim["a0"].position_user
            time.sleep(0.2)
            assert abs(sim["a0"].position_user - stopped) < 100
        finally:
            proc.kill()
            proc.wait()


def test_sim_cell_serves_drives_and_chuck_to_another_process(tmp_path):
    config = udp_config()
    toml = tmp_path / "cell.toml"
    toml.write_text(_toml(config))
    proc = subprocess.Popen([sys.executable, "-m", "controller.cli", "sim-cell", "--config", str(toml), "--json"],
                            cwd=ROOT, stdout=subprocess.PIPE, text=True)
    try:
        where = json.loads(proc.stdout.readline())
        assert where["can"] == {"interface": "udp_multicast", "channel": "239.74.163.2",
                                "udp_port": config.can.udp_port}
        assert [a["node_id"] for a in where["axes"]] == [1, 2]
        if where["chuck_port"] is not None:
            assert os.path.exists(where["chuck_port"])
        bus = open_motion_bus(config)
        try:
            bus.enable()
            bus.stream(ramp(-2.0, 200))
            assert bus.wait_idle(5.0), bus.read().fault
            time.sleep(0.05)
            assert [a.position_deg for a in bus.read().axes] == pytest.approx([-2.0, -2.0], abs=0.01)
            assert bus.drives_info()[0]["identity"]["serial"] == "0x5E000001"
        finally:
            bus.shutdown()
    finally:
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=10) == 0


def test_sim_cell_moves_a_virtual_config_onto_udp_multicast(tmp_path):
    toml = tmp_path / "cell.toml"
    toml.write_text(f'[[axes]]\nname = "a"\nnode_id = 5\neds = "{OWN_EDS}"\n'
                    f'[can]\ninterface = "virtual"\nudp_port = {random.randint(47000, 48999)}\n')
    proc = subprocess.Popen([sys.executable, "-m", "controller.cli", "sim-cell", "--config", str(toml), "--json",
                             "--no-chuck"], cwd=ROOT, stdout=subprocess.PIPE, text=True)
    try:
        where = json.loads(proc.stdout.readline())
        assert where["can"]["interface"] == "udp_multicast" and where["chuck_port"] is None
    finally:
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=10) == 0


def _toml(config) -> str:
    lines = []
    for a in config.axes:
        lines += ["[[axes]]", f'name = "{a.name}"', f"node_id = {a.node_id}", f'eds = "{config.resolve(a.eds)}"']
    c = config.can
    lines += ["[can]", f'interface = "{c.interface}"', f'channel = "{c.channel}"', f"udp_port = {c.udp_port}",
              f"heartbeat_period_ms = {c.heartbeat_period_ms}", f"boot_timeout_s = {c.boot_timeout_s}"]
    return "\n".join(lines) + "\n"


def _bus_children() -> list[int]:
    """Our child processes running drivers.cia402.bus_process."""
    found = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            ppid = int(stat.read_text().rsplit(")", 1)[1].split()[1])
            cmdline = (stat.parent / "cmdline").read_bytes()
        except (OSError, ValueError, IndexError):
            continue
        if ppid == os.getpid() and b"drivers.cia402.bus_process" in cmdline:
            found.append(int(stat.parent.name))
    return found


def test_config_errors_come_back_from_the_bus_process_and_it_exits():
    from drivers.interfaces import DriverConfigError

    config = udp_config(1)  # nothing answers on this port
    with pytest.raises(DriverConfigError, match="never booted"):
        open_motion_bus(config)
    assert wait_for(lambda: not _bus_children(), 5.0)


def test_a_script_without_a_main_guard_can_open_the_bus(tmp_path):
    """The bus process is not multiprocessing's spawn: it does not re-run the caller's script."""
    config = udp_config(1)
    toml = tmp_path / "cell.toml"
    toml.write_text(_toml(config))
    script = tmp_path / "no_guard.py"
    script.write_text(textwrap.dedent(f"""
        from ground.config import load_config
        from drivers.cia402 import open_motion_bus
        bus = open_motion_bus(load_config({str(toml)!r}))
        print("axes", [a.name for a in bus.read().axes], flush=True)
        bus.shutdown()
    """))
    with start_sim_drives(config):
        out = subprocess.run([sys.executable, str(script)], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.count("axes ['a0']") == 1


def test_sim_cell_hosts_the_world_motors_parked_at_home_and_the_camera(tmp_path):
    from ground.config import load_config
    from ground.kinematics import RotaryDelta
    from sim_backend.sim_camera import SimCameraClient

    port = random.randint(47000, 48999)
    axes = "".join(f'[[axes]]\nname = "{n}"\nnode_id = {i + 1}\neds = "{OWN_EDS}"\n'
                   for i, n in enumerate(("q0", "q1", "q2", "yaw")))
    toml = tmp_path / "cell.toml"
    toml.write_text(axes + f'[can]\ninterface = "udp_multicast"\nchannel = "239.74.163.2"\nudp_port = {port}\n'
                    f'[cell]\nlibrary = "{ROOT / "config" / "parts"}"\n'
                    '[sim]\nparts = [{label = "gear6", x = -300.0, y = 100.0}]\n')
    config = load_config(toml)
    proc = subprocess.Popen([sys.executable, "-m", "controller.cli", "sim-cell", "--config", str(toml), "--json",
                             "--no-chuck", "--camera-socket", str(tmp_path / "cam.sock")],
                            cwd=ROOT, stdout=subprocess.PIPE, text=True)
    try:
        where = json.loads(proc.stdout.readline())
        assert where["camera_socket"] == str(tmp_path / "cam.sock")
        bus = open_motion_bus(config)
        try:
            q = np.array([a.position_deg for a in bus.read().axes])
        finally:
            bus.shutdown()
        home = config.cell.home
        xyz = RotaryDelta.from_config(config.robot).fk(q[None, :3])[0]
        assert xyz == pytest.approx([home.x, home.y, home.z], abs=0.5)
        camera = SimCameraClient(config.camera, where["camera_socket"])
        camera.configure()
        camera.activate()
        try:
            frame = camera.capture()
        finally:
            camera.shutdown()
        assert frame.image.shape[:2] == (config.camera.height_px, config.camera.width_px)
    finally:
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=10) == 0
