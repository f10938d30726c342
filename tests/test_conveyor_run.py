"""`deltacell run --sim --conveyor` and `deltacell calibrate-belt --sim` end to end on the simulated
cell (drive and encoder emulators behind the real drivers), and their bad input (exit 2, before
anything moves)."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from ground.paths import CONFIG_DIR, PROJECT_ROOT

SIM = (CONFIG_DIR / "sim.toml").read_text()


def deltacell(*args: str, timeout: float = 300.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "controller.cli", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=PROJECT_ROOT, env={**os.environ})


def config_with(tmp_path: Path, old: str, new: str) -> Path:
    assert old in SIM
    path = tmp_path / "sim.toml"
    path.write_text(SIM.replace(old, new))
    for name in ("parts", "eds"):
        (tmp_path / name).symlink_to(CONFIG_DIR / name)
    return path


@pytest.mark.parametrize("old, new, key", [
    ("direction_deg = 0.0          # travel", "direction = [1.0, 0.0, 0.3]  # travel", "conveyor.direction"),
    ("window = { upstream_mm = -450.0", "window = { upstream_mm = -1450.0", "conveyor.window.upstream_mm"),
    ("trigger_mm = 200.0", "trigger_mm = 900.0", "conveyor.trigger_mm"),
    ('encoder = { node_id = 10, eds = "eds/deltacell_sim_encoder.eds" }', "", "conveyor.encoder"),
    ('pick = ["gear6", "bracket"]', 'pick = ["gear6", "sprocket"]', "conveyor.pick"),
])
def test_bad_input_is_refused_naming_the_key(tmp_path, old, new, key):
    r = deltacell("run", "--sim", "--conveyor", "--duration", "2", "--config", str(config_with(tmp_path, old, new)),
                  timeout=120)
    assert r.returncode == 2, r.stderr
    assert key in r.stderr and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


#: a device that never boots is waited for [can].boot_timeout_s (5 s by default): 1 s here
SHORT_BOOT = ("\n[can]\n", "\n[can]\nboot_timeout_s = 1.0\n")
#: the heartbeats watched 8 periods (800 ms), as tests/cia402_sim.py does: the runs share this machine
#: with the whole suite (3 periods were lost at start-up there, the run refused before it began)
LOADED = ("\n[can]\n", "\n[can]\nheartbeat_timeout_factor = 8.0\n")


def tracking_run(tmp_path: Path, *args: str) -> tuple[subprocess.CompletedProcess, dict]:
    """`deltacell run --sim --conveyor ARGS` on the sim config with LOADED's heartbeat watch; the
    process and its report (its stderr said when it wrote none)."""
    out = tmp_path / "report.json"
    r = deltacell("run", "--sim", "--conveyor", *args, "--config", str(config_with(tmp_path, *LOADED)),
                  "--report", str(out), timeout=300)
    assert out.exists(), r.stderr
    return r, json.loads(out.read_text())


def test_an_encoder_that_never_boots_is_refused(tmp_path):
    r = deltacell("run", "--sim", "--conveyor", "--duration", "2", "--inject", "encoder_never_boots",
                  "--config", str(config_with(tmp_path, *SHORT_BOOT)), timeout=180)
    assert r.returncode == 2 and "conveyor.encoder" in r.stderr and "never booted" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr


@pytest.mark.parametrize("old, new, key", [
    ("direction_deg = 0.0          # travel", "direction = [0.0, 1.0, -0.5]  # travel", "conveyor.direction"),
    ('encoder = { node_id = 10, eds = "eds/deltacell_sim_encoder.eds" }', "", "conveyor.encoder"),
    ("[conveyor.sim]               # simulated belt only", "[conveyor.sim]\nencoder_never_boots = true",
     "conveyor.encoder"),
])
def test_calibrate_belt_refuses_bad_input_naming_the_key(tmp_path, old, new, key):
    path = config_with(tmp_path, old, new)
    path.write_text(path.read_text().replace(*SHORT_BOOT))
    r = deltacell("calibrate-belt", "--sim", "--config", str(path), timeout=180)
    assert r.returncode == 2, r.stderr
    assert key in r.stderr and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


def test_a_short_tracking_run_accounts_for_every_part(tmp_path):
    """Every part of a pick label that entered the window is picked or missed by one reason; the
    picks were gripped on the moving part (the world's truth) and placed on the fixture."""
    r, rep = tracking_run(tmp_path, "--belt-speed", "200", "--rate", "40", "--duration", "8")
    assert rep["mode"] == "conveyor" and rep["belt_speed_mm_s"] == 200.0
    assert rep["arrived"] >= (1 if rep["faults"] else 2)  # (a fault ends the arrivals early)
    assert rep["picked"] + sum(rep["missed"].values()) == rep["arrived"]
    assert rep["collisions"] == 0
    assert r.returncode == (0 if rep["ok"] else 1)
    if rep["faults"]:  # a fault on this shared machine (a late position, a stalled bus) is latched, axes stopped
        assert all(f["reaction"] == "quick_stop" and f["state"] == "FAULT" for f in rep["faults"])
    else:
        assert rep["picked"] >= 1
    for p in rep["picks"]:
        assert p["grip_error_mm"] is not None and p["grip_error_mm"] < 5.0  # the cup sealed on the moving part
        assert p["placement_error_mm"] < 5.0
    assert rep["duplicates_merged"] >= 1  # frames overlap: each part is seen more than once


def test_encoder_lost_is_latched_with_a_quick_stop(tmp_path):
    r, rep = tracking_run(tmp_path, "--duration", "6", "--inject", "encoder_lost:at=2.0")
    f = rep["faults"][0]
    assert f["kind"] == "encoder_lost" and f["injected_at_s"] is not None
    assert f["detected_at_s"] is not None and f["detected_at_s"] >= f["injected_at_s"]
    assert f["reaction"] == "quick_stop" and f["state"] == "FAULT"
    assert rep["picked"] + sum(rep["missed"].values()) == rep["arrived"]


def test_calibrate_belt_recovers_the_true_scale_and_direction(tmp_path):
    path = config_with(tmp_path, "[conveyor.sim]               # simulated belt only",
                       "[conveyor.sim]\ncounts_per_mm = 37.5\ndirection_deg = 4.0")
    path.write_text(path.read_text().replace(*LOADED))
    r = deltacell("calibrate-belt", "--sim", "--config", str(path), "--json", "--write", timeout=300)
    assert r.returncode == 0, r.stderr
    res = json.loads(r.stdout)
    assert res["counts_per_mm"] == pytest.approx(37.5, rel=0.01)
    assert res["direction_deg"] == pytest.approx(4.0, abs=0.3)
    assert res["sightings"] >= 2 and res["rms_residual_mm"] < 1.0
    text = path.read_text()
    assert f"counts_per_mm = {res['counts_per_mm']!r}" in text


def test_vacuum_lost_while_carrying_is_latched_with_a_quick_stop(tmp_path):
    """The next part gripped loses its seal mid-transfer: the tracker's watch of the chuck while it
    carries sees it and latches, as EXECUTE does (vacuum_loss, quick stop); the part is missed."""
    r, rep = tracking_run(tmp_path, "--duration", "8", "--inject", "vacuum_loss:at=1.0")
    f = rep["faults"][0]
    assert f["kind"] == "vacuum_loss"
    assert rep["picked"] + sum(rep["missed"].values()) == rep["arrived"]
    if f["detected_as"] is None:  # armed, but no part was gripped after it (a loaded machine's slow run)
        assert not [p for p in rep["picks"] if p["gripped_at_s"] is not None and p["gripped_at_s"] > f["injected_at_s"]]
        return
    assert f["detected_as"].startswith("vacuum_loss: vacuum lost while carrying"), f
    assert f["detected_at_s"] >= f["injected_at_s"] and f["reaction"] == "quick_stop" and f["state"] == "FAULT"
    assert rep["missed"]["other"] >= 1


def test_a_grip_not_confirmed_misses_the_part_and_a_leaking_cup_latches(tmp_path):
    """From 1 s on the cup never seals: a grip not confirmed misses its part (grip_failed) and the
    cell goes on to the next pick; the third in a row is taken for the cup, not the parts, and
    latched (a quick stop)."""
    r, rep = tracking_run(tmp_path, "--duration", "10", "--inject", "chuck_leak:at=1.0")
    f = rep["faults"][0]
    assert f["kind"] == "chuck_leak" and f["reaction"] == "quick_stop" and f["state"] == "FAULT"
    failed = [m for m in rep["controller_missed"] if m["reason"] == "grip_failed"]
    assert all("grip not confirmed" in m["detail"] for m in failed)
    if f["detected_as"].startswith("grip: "):
        assert "3 grips in a row not confirmed" in f["detected_as"] and len({m["entry"] for m in failed}) == 3
        first = next(e["t_s"] for e in rep["timeline"] if e["event"] == "missed" and "grip_failed" in e["detail"])
        assert any(e["event"] == "pick" and e["t_s"] > first for e in rep["timeline"])  # not latched: on to the next
    else:  # a loaded machine's fault came first (a late position, a stalled bus): latched all the same
        assert f["detected_as"].split(":")[0] in ("target_lost", "bus", "encoder_lost")
    # nothing the leaking cup touched was carried off: every part is on the belt's account
    assert rep["picked"] + sum(rep["missed"].values()) == rep["arrived"]
    assert all(p["gripped_at_s"] is None or p["gripped_at_s"] < f["injected_at_s"] for p in rep["picks"])
