"""`deltacell goto NAME`: move to a taught point through the planner (around the seen parts).

Holds the control lock until the move has ended; exit 1 if it ends in FAULT/ESTOP.
"""
from __future__ import annotations

import argparse

from controller.commands._operator import (add_operator_parser, connect, fail_if_latched, print_result,
                                           wait_settled)


def register(subparsers: argparse._SubParsersAction) -> None:
    p = add_operator_parser(subparsers, "goto", "move to a taught point (collision-free)", json=True)
    p.add_argument("name", help="a taught point's name (see `deltacell points`)")
    p.add_argument("--timeout", type=float, default=120.0, metavar="S", help="give up waiting after S seconds")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    with connect(args) as client:
        with client.control_lock(f"cli goto {args.name}") as lock_id:
            move = client.post("/api/goto", {"name": args.name}, lock_id=lock_id)
            status = wait_settled(client, args.timeout)
    fail_if_latched(status, f"goto {args.name}")
    tcp = status["tcp"]
    print_result(args, {"move": move, "status": status},
                 f"at {args.name}: x {tcp['x']:.2f} y {tcp['y']:.2f} z {tcp['z']:.2f} mm "
                 f"yaw {tcp['yaw_deg']:.2f} deg (planned {move['duration_s']:.2f} s)")
    return 0
