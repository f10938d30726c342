"""`deltacell sim-cell [--config PATH] [--camera-socket PATH] [--no-chuck] [--json]`: the simulated cell's
devices in their own process.

The drives sit on a CAN bus that crosses processes (udp_multicast on loopback,
or socketcan such as vcan0 when the config says so), the chuck on a
pseudo-terminal, so a daemon connects to them as to real hardware. With a [sim]
section the world model is hosted here too: the motors start parked at
[cell].home, the chuck seals on the parts the emulated joints put it on, and the
simulated camera serves frames on a Unix socket (the daemon's [camera] socket). A config
whose [can] is the in-process "virtual" bus is moved to udp_multicast on
239.74.163.2 (port can.udp_port); the daemon's config must then say
``interface = "udp_multicast"``, ``channel = "239.74.163.2"``. Runs until
interrupted (Ctrl-C, SIGTERM).
"""
from __future__ import annotations

import argparse

from controller.commands._common import add_config_option, add_json_option, print_json

DEFAULT_GROUP = "239.74.163.2"


def register(subparsers) -> None:
    p = subparsers.add_parser("sim-cell", help="run the emulated drives and chuck in this process for a daemon",
                              description=__doc__.split("\n\n")[1])
    add_config_option(p)
    p.add_argument("--no-chuck", action="store_true", help="drives only (no chuck emulator)")
    p.add_argument("--camera-socket", default=None, metavar="PATH",
                   help="Unix socket for the simulated camera (default: [camera] socket, else a temporary one)")
    add_json_option(p)
    p.set_defaults(func=run)


def cross_process_can(config):
    """The config with its [can] on a bus other processes can reach (virtual -> udp_multicast)."""
    if config.can.interface != "virtual":
        return config
    can = config.can.model_copy(update={"interface": "udp_multicast", "channel": DEFAULT_GROUP})
    return config.model_copy(update={"can": can})


def run(args: argparse.Namespace) -> int:
    import os
    import signal
    import sys
    import tempfile
    import threading

    from controller.config import load_config
    from controller.errors import UserError
    from drivers.interfaces import DriverConfigError
    from sim_backend.drives import start_sim_drives

    config = cross_process_can(load_config(args.config, sim=True))
    if not config.axes:
        raise UserError("config: axes: no axis configured")
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    try:
        drives = start_sim_drives(config)
    except DriverConfigError as exc:
        raise UserError(str(exc)) from None
    chuck = host = None
    try:
        port = None
        if config.sim is not None:
            from sim_backend.cell_host import WorldHost

            socket_path = args.camera_socket or config.camera.socket or \
                os.path.join(tempfile.mkdtemp(prefix="deltacell-sim-cell-"), "camera.sock")
            host = WorldHost(config, drives, socket_path)
        if not args.no_chuck:
            from sim_backend.chuck_emulator import ChuckEmulator

            chuck = ChuckEmulator(**(host.chuck_hooks() if host is not None else {}))
            port = chuck.start()
        c = config.can
        where = {"can": {"interface": c.interface, "channel": c.channel,
                         "udp_port": c.udp_port if c.interface == "udp_multicast" else None},
                 "axes": [{"name": a.name, "node_id": a.node_id, "eds": str(config.resolve(a.eds))}
                          for a in config.axes],
                 "chuck_port": port, "camera_socket": host.camera_socket if host is not None else None}
        if args.json:
            print_json(where)
        else:
            bus = f"{c.interface} {c.channel}" + (f" port {c.udp_port}" if c.interface == "udp_multicast" else "")
            print(f"sim-cell: {len(config.axes)} drives on {bus} "
                  f"(nodes {', '.join(str(a.node_id) for a in config.axes)})")
            print(f"sim-cell: chuck on {port}" if port else "sim-cell: no chuck")
            if host is not None:
                print(f"sim-cell: world with {len(config.sim.parts)} parts; camera on {host.camera_socket}")
            print("sim-cell: running; Ctrl-C stops", flush=True)
        sys.stdout.flush()
        while not stop.wait(0.2):
            pass
    finally:
        if chuck is not None:
            chuck.stop()
        if host is not None:
            host.close()
        drives.close()
    return 0
