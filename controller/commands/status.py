"""`deltacell status [--json]`: the daemon's cell state, pose, chuck, cycle, fault and lock."""
from __future__ import annotations

import argparse

from controller.commands._operator import add_operator_parser, connect, format_status, print_result


def register(subparsers: argparse._SubParsersAction) -> None:
    p = add_operator_parser(subparsers, "status", "show the daemon's cell state", json=True)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    with connect(args) as client:
        status = client.status()
    print_result(args, status, format_status(status))
    return 0
