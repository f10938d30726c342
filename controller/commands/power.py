"""`deltacell power on|off`: enable and home the drives (DISABLED -> IDLE), or disable them.

The daemon comes up DISABLED and never enables the drives by itself.
"""
from __future__ import annotations

import argparse

from controller.commands._operator import add_operator_parser, connect, format_status, print_result


def register(subparsers: argparse._SubParsersAction) -> None:
    p = add_operator_parser(subparsers, "power", "enable and home the drives (on) or disable them (off)",
                            json=True)
    p.add_argument("switch", choices=["on", "off"])
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    with connect(args) as client:
        if args.switch == "on":
            with client.control_lock("cli power on") as lock_id:
                status = client.post("/api/power-on", lock_id=lock_id)
        else:
            status = client.post("/api/power-off")
    print_result(args, status, format_status(status))
    return 0
