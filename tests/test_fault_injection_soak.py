"""bench/soak.py, short: random faults and fault-free cycles on one simulated cell, nothing lost."""
import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

pytestmark = pytest.mark.slow


def test_short_soak_detects_every_fault_and_loses_nothing(tmp_path):
    out = tmp_path / "out"
    proc = subprocess.run([sys.executable, str(ROOT / "bench" / "soak.py"), "--cycles", "4", "--fault-rate", "0.5",
                           "--seed", "3", "--out", str(out), "--state-dir", str(tmp_path / "state"), "--json",
                           "--no-progress"], cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert proc.returncode in (0, 1) and "Traceback" not in proc.stderr, proc.stderr[-2000:]
    summary = json.loads((out / "soak.json").read_text())
    assert summary["cycles"] == 4 and summary["drills"] >= 1
    assert summary["wrong_reactions"] == []
    assert summary["faults_detected"] == summary["faults_correct_reaction"] == summary["faults_injected"]
    assert summary["collisions"] == 0
    assert summary["api_errors"] == 0, summary["api_error_samples"]
    assert summary["teach_points_lost"] == 0 and summary["log_rows_lost"] == 0
    assert summary["log_rows_unfinished"] == 0 and summary["log_rows_expected"] >= 1
    assert summary["final_state"] in ("IDLE", "DISABLED")
    assert len(summary["series"]["rss_mb"]) == 4 and (out / "soak_memory.png").stat().st_size > 1000
