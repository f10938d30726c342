"""`deltacell points [--json] [--delete NAME]`: the taught points."""
from __future__ import annotations

import argparse
from urllib.parse import quote

from controller.commands._operator import add_operator_parser, connect, print_result


def register(subparsers: argparse._SubParsersAction) -> None:
    p = add_operator_parser(subparsers, "points", "list the taught points", json=True)
    p.add_argument("--delete", metavar="NAME", help="forget the point NAME")
    p.set_defaults(func=run)


def _line(p: dict) -> str:
    pixel = f"  px ({p['pixel'][0]:.1f}, {p['pixel'][1]:.1f})" if p.get("pixel") else ""
    return (f"{p['name']:<20} x {p['x']:9.2f}  y {p['y']:9.2f}  z {p['z']:9.2f} mm  "
            f"yaw {p['yaw_deg']:8.2f} deg{pixel}")


def run(args: argparse.Namespace) -> int:
    with connect(args) as client:
        if args.delete:
            with client.control_lock(f"cli points --delete {args.delete}") as lock_id:
                client.request("DELETE", f"/api/points/{quote(args.delete, safe='')}", lock_id=lock_id)
        points = client.get("/api/points")
    text = "\n".join(_line(p) for p in points) if points else "no taught points"
    print_result(args, points, text)
    return 0
