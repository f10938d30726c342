"""deltacell controller: everything that decides (vision, kinematics, planning, cell, API)."""
from pathlib import Path

#: Repository root (the project is installed editable; config/ lives beside the packages).
PROJECT_ROOT = Path(__file__).resolve().parent.parent
CONFIG_DIR = PROJECT_ROOT / "config"

__all__ = ["PROJECT_ROOT", "CONFIG_DIR"]
