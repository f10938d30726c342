"""Options and helpers shared by several subcommands."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any


def add_config_option(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", type=Path, default=None, metavar="PATH",
                        help="cell configuration TOML (default: config/sim.toml with --sim or "
                             "when no config/cell.toml exists)")


def add_json_option(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", action="store_true", help="print the result as JSON")


def print_json(obj: Any) -> None:
    """Print one JSON document on one line (JSON Lines friendly)."""
    sys.stdout.write(json.dumps(obj, separators=(",", ":"), allow_nan=False) + "\n")
    sys.stdout.flush()
