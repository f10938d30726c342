"""`deltacell teach NAME [--pixel U V]`: store the robot's current pose under NAME.

With ``--pixel`` the point also records the image mark (u, v px) the TCP is
over, which makes it a calibration correspondence for `deltacell calibrate`.
"""
from __future__ import annotations

import argparse

from controller.commands._operator import add_operator_parser, connect, print_result


def register(subparsers: argparse._SubParsersAction) -> None:
    p = add_operator_parser(subparsers, "teach", "store the current pose under a name", json=True)
    p.add_argument("name", help="point name (letters, digits, _ . -; e.g. cal-1)")
    p.add_argument("--pixel", type=float, nargs=2, metavar=("U", "V"),
                   help="image mark under the TCP, px: makes the point a calibration correspondence")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    with connect(args) as client:
        with client.control_lock(f"cli teach {args.name}") as lock_id:
            point = client.post("/api/teach", {"name": args.name, "pixel": args.pixel}, lock_id=lock_id)
    pixel = f"  pixel ({point['pixel'][0]:.1f}, {point['pixel'][1]:.1f})" if point.get("pixel") else ""
    print_result(args, point, f"taught {point['name']}: x {point['x']:.2f} y {point['y']:.2f} "
                              f"z {point['z']:.2f} mm yaw {point['yaw_deg']:.2f} deg{pixel}")
    return 0
