"""`deltacell sim-cell [--config PATH] [--json]`: emulated drives + chuck in their own process.

The drives sit on a CAN bus that crosses processes (udp_multicast on loopback,
or socketcan such as vcan0 when the config says so), the chuck on a
pseudo-terminal, so a daemon connects to them as to real hardware. A config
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
    p.add_argument("--no-chuck", action="store_true", help="drives only")
    add_json_option(p)
    p.set_defaults(func=run)


def cross_process_can(config):
    """The config with its [can] on a bus other processes can reach (virtual -> udp_multicast)."""
    if config.can.interface != "virtual":
        return config
    can = config.can.model_copy(update={"interface": "udp_multicast", "channel": DEFAULT_GROUP})
    return config.model_copy(update={"can": can})


def run(args: argparse.Namespace) -> int:
    import signal
    import sys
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
    chuck = None
    try:
        port = None
        if not args.no_chuck:
            try:
                from sim_backend.chuck_emulator import ChuckEmulator
            except ImportError:
                ChuckEmulator = None
            if ChuckEmulator is not None:
                chuck = ChuckEmulator()
                port = chuck.start()
        c = config.can
        where = {"can": {"interface": c.interface, "channel": c.channel,
                         "udp_port": c.udp_port if c.interface == "udp_multicast" else None},
                 "axes": [{"name": a.name, "node_id": a.node_id, "eds": str(config.resolve(a.eds))}
                          for a in config.axes],
                 "chuck_port": port}
        if args.json:
            print_json(where)
        else:
            bus = f"{c.interface} {c.channel}" + (f" port {c.udp_port}" if c.interface == "udp_multicast" else "")
            print(f"sim-cell: {len(config.axes)} drives on {bus} "
                  f"(nodes {', '.join(str(a.node_id) for a in config.axes)})")
            print(f"sim-cell: chuck on {port}" if port else "sim-cell: no chuck")
            print("sim-cell: running; Ctrl-C stops", flush=True)
        sys.stdout.flush()
        while not stop.wait(0.2):
            pass
    finally:
        if chuck is not None:
            chuck.stop()
        drives.close()
    return 0
