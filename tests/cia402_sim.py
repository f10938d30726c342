"""Helpers for the CANopen tests: a config on a private virtual CAN channel, emulators + driver."""
from __future__ import annotations

import contextlib
import time
import uuid
from pathlib import Path

from ground.config import CellFileConfig, parse_config
from drivers.cia402 import open_motion_bus
from sim_backend.drives import start_sim_drives

#: ../shared/eds beside the project (or beside the folder of its git worktrees)
VENDOR_EDS = next((p / "shared" / "eds" for p in Path(__file__).resolve().parents[1:4]
                   if (p / "shared" / "eds").is_dir()), Path(__file__).resolve().parents[2] / "shared" / "eds")
TECHNOSOFT = VENDOR_EDS / "technosoft_ipos.eds"
ZEROERR = VENDOR_EDS / "ZeroErr_Driver_V1.5.eds"


def no_vendor_eds(path: Path) -> str:
    """The skip reason of a test that needs the vendor EDS ``path``."""
    return f"needs the vendor EDS {path}, which is not there (../shared/eds beside the project)"


def sim_config(n_axes: int = 2, eds: Path | str | None = None, axis: dict | None = None, **can) -> CellFileConfig:
    """Axes a0..a{n-1} on nodes 1..n, on a virtual channel no other test shares.

    Heartbeats at the default 100 ms with a consumer time of 8 periods (800 ms; the config's default
    is 3): these tests check behaviour, and a busy 2-core machine held the emulators off for
    330-390 ms at times, which a 300 ms consumer took for a lost drive.
    """
    axes = [{"name": f"a{i}", "node_id": i + 1, **({"eds": str(eds)} if eds else {}), **(axis or {})}
            for i in range(n_axes)]
    can_section = {"interface": "virtual", "channel": f"test-{uuid.uuid4().hex[:10]}",
                   "heartbeat_period_ms": 100, "heartbeat_timeout_factor": 8.0,
                   "boot_timeout_s": 1.0, **can}
    return parse_config({"axes": axes, "can": can_section})


@contextlib.contextmanager
def sim_cell(config: CellFileConfig, activate: bool = True):
    """Emulated drives + the real driver on them; everything closed afterwards."""
    sim = start_sim_drives(config)
    bus = None
    try:
        bus = open_motion_bus(config, activate=activate)
        yield sim, bus
    finally:
        if bus is not None:
            bus.shutdown()
        sim.close()


def wait_for(predicate, timeout_s: float = 2.0, step_s: float = 0.005) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(step_s)
    return predicate()


@contextlib.contextmanager
def raw_master(config: CellFileConfig, node_id: int, eds: Path | str):
    """A plain canopen master (no deltacell driver) on the config's virtual channel, with one RemoteNode."""
    import canopen

    network = canopen.Network()
    network.NOTIFIER_CYCLE = 0.1
    network.connect(interface="virtual", channel=config.can.channel, receive_own_messages=False)
    try:
        yield network, network.add_node(node_id, str(eds))
    finally:
        network.disconnect()
