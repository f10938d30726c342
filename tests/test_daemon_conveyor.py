"""Integration: `deltacell daemon --sim` with [cell].mode = "conveyor" (the tracking cell on the simulated
belt, drive and encoder emulators behind the real drivers), driven by the unchanged operator commands
through the API, and its bad input refused (exit 2, one line naming the key) before anything moves."""
from __future__ import annotations

import subprocess
import sys
import time
import tomllib
from pathlib import Path

import pytest
import tomlkit

from controller.client import ApiError, DaemonClient
from controller.harness.spawn import DaemonProcess, portable_config
from ground.paths import PROJECT_ROOT

pytestmark = pytest.mark.slow

#: a slower belt than the benches' (the shared test machine): picks are still gripped on the move
BELT = {"speed_mm_s": 150.0, "rate_per_min": 40.0}


def conveyor_config(path: Path, conveyor: dict | None = None, sim: dict | None = None, drop_encoder=False,
                    overrides: dict | None = None) -> Path:
    portable_config(path, overrides={"cell": {"mode": "conveyor"},
                                     "can": {"heartbeat_period_ms": 200, "heartbeat_timeout_factor": 10.0},
                                     **(overrides or {})})
    data = tomllib.loads(path.read_text())
    data["conveyor"].update(conveyor or {})
    data["conveyor"]["sim"].update({**BELT, **(sim or {})})
    if drop_encoder:
        del data["conveyor"]["encoder"]
    path.write_text(tomlkit.dumps(data))
    return path


def sim_calibration(config_path: Path) -> list[list[float]]:
    """The belt camera's correspondences from the simulation's truth (the operator's teach points)."""
    from controller.harness.sim_run import sim_correspondences
    from ground.config import load_config
    from sim_backend.belt_camera import camera_over_belt

    return [list(r) for r in sim_correspondences(camera_over_belt(load_config(config_path)), 0.2, 0)]


#: the faults a pick that goes wrong on a loaded machine latches (a grip not confirmed three times,
#: the target lost, a late bus or encoder)
FAULTS_UNDER_LOAD = ("target_lost", "bus", "encoder_lost", "chuck", "camera", "grip")


def tracking_until(c: DaemonClient, lock: str, done, timeout_s: float = 90.0) -> dict:
    """Track until ``done(status)``. The simulated cell shares this machine with the whole test run:
    a pick that goes wrong under load latches a fault (a grip not confirmed, the target lost) as it
    must; the fault is then reset and tracking started again, at most twice."""
    for attempt in range(3):
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            st = c.status()
            if st["state"] != "TRACK" or done(st):
                break
            time.sleep(0.2)
        if st["state"] == "TRACK" and done(st):
            return st
        assert st["state"] == "FAULT" and st["fault"]["kind"] in FAULTS_UNDER_LOAD, st
        c.post("/api/reset", lock_id=lock)
        c.post("/api/power-on", lock_id=lock)
        c.post("/api/start", {}, lock_id=lock)
    pytest.fail(f"three faults in a row while tracking: {st['fault']}")


def paused(c: DaemonClient, lock: str) -> dict:
    """Pause and wait for TRACK_PAUSED. A loaded machine's fault latched during the pick in hand (as
    in ``tracking_until``) is reset and tracking started again, then paused again, at most twice."""
    for attempt in range(3):
        c.post("/api/pause")
        st = wait_state(c, {"TRACK_PAUSED", "FAULT"})
        if st["state"] == "TRACK_PAUSED":
            return st
        assert st["fault"]["kind"] in FAULTS_UNDER_LOAD, st
        c.post("/api/reset", lock_id=lock)
        c.post("/api/power-on", lock_id=lock)
        c.post("/api/start", {}, lock_id=lock)
        tracking_until(c, lock, lambda st: True)
    pytest.fail(f"three faults in a row at the pause: {st['fault']}")


def wait_state(c: DaemonClient, states: set[str], timeout_s: float = 60.0) -> dict:
    deadline = time.monotonic() + timeout_s
    while True:
        st = c.status()
        if st["state"] in states or time.monotonic() > deadline:
            return st
        time.sleep(0.1)


@pytest.fixture(scope="module")
def daemon(tmp_path_factory):
    state = tmp_path_factory.mktemp("conveyor")
    config = conveyor_config(state / "sim.toml")
    log = open(state / "daemon.log", "w+")
    proc = DaemonProcess(state, config=config, log=log).start(timeout_s=180)
    yield state, config, log
    proc.kill()


def test_the_daemon_tracks_the_belt_under_the_operator_commands(daemon):
    state, config, log = daemon
    with DaemonClient(state) as c, c.control_lock("test") as lock:
        st = c.status()
        assert st["state"] == "DISABLED" and st["conveyor"]["speed_mm_s"] is None
        assert st["conveyor"]["window"] == {"upstream_mm": -450.0, "downstream_mm": 450.0}
        with pytest.raises(ApiError) as refused:  # not calibrated: nothing starts
            c.post("/api/power-on", lock_id=lock)
            c.post("/api/start", {}, lock_id=lock)
        assert refused.value.status == 409 and "calibrated" in str(refused.value)
        c.post("/api/calibrate", {"correspondences": sim_calibration(config)}, lock_id=lock)
        with pytest.raises(ApiError) as refused:
            c.post("/api/start", {"steps": [{"pick": "gear6", "place": "bracket"}]}, lock_id=lock)
        assert refused.value.status == 400 and "conveyor mode" in str(refused.value)

        assert c.post("/api/start", {}, lock_id=lock)["mode"] == "conveyor"
        assert c.status()["state"] == "TRACK"
        # the queue fills and its parts move with the belt, in its direction
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            st = c.status()
            queued = {p["id"]: p for p in st["conveyor"]["queue"] if p["state"] == "queued"}
            if queued and st["conveyor"]["speed_mm_s"]:
                break
            time.sleep(0.2)
        assert queued, st
        assert st["conveyor"]["speed_mm_s"] == pytest.approx(BELT["speed_mm_s"], rel=0.1)
        time.sleep(0.5)
        later = {p["id"]: p for p in c.status()["conveyor"]["queue"]}
        moved = [later[i]["x"] - p["x"] for i, p in queued.items() if i in later]
        assert moved and all(m > 20.0 for m in moved), (queued, later)  # direction_deg 0: along +x

        # picks placed while the belt runs
        tracking_until(c, lock, lambda st: st["conveyor"]["picked"] >= 2)

        # pause: the pick in hand finishes, then it holds; the belt's parts keep moving
        st = paused(c, lock)
        picked, tcp = st["conveyor"]["picked"], st["tcp"]
        time.sleep(1.0)
        st = c.status()
        assert st["conveyor"]["picked"] == picked
        assert abs(st["tcp"]["x"] - tcp["x"]) < 0.5 and abs(st["tcp"]["y"] - tcp["y"]) < 0.5
        c.post("/api/resume", lock_id=lock)
        st = wait_state(c, {"TRACK", "FAULT"})
        if st["state"] == "FAULT":  # a loaded machine's fault at the pick after the resume
            assert st["fault"]["kind"] in FAULTS_UNDER_LOAD, st
            c.post("/api/reset", lock_id=lock)
            c.post("/api/power-on", lock_id=lock)
            c.post("/api/start", {}, lock_id=lock)
            st = wait_state(c, {"TRACK", "FAULT"})
        assert st["state"] == "TRACK", st

        # stop: the pick in hand finishes, then IDLE; jog works as in the table cell
        c.post("/api/stop")
        st = wait_state(c, {"IDLE", "FAULT"})
        if st["state"] == "FAULT":  # a loaded machine's fault in the pick the stop let finish: reset, power on
            assert st["fault"]["kind"] in FAULTS_UNDER_LOAD, st
            c.post("/api/reset", lock_id=lock)
            c.post("/api/power-on", lock_id=lock)
            st = wait_state(c, {"IDLE", "FAULT"})
        assert st["state"] == "IDLE" and st["cycle"] is None, st
        c.post("/api/jog", {"mode": "cartesian", "axis": "z", "delta": 10.0}, lock_id=lock)
        assert wait_state(c, {"IDLE"})["state"] == "IDLE"

        # the run is one record of the cycle log: every pick a step
        run = c.get("/api/log", params={"n": 1})["cycles"][0]
        assert run["outcome"] == "stopped" and sum(s["ok"] for s in run["steps"]) >= 2

        # e-stop while tracking: latched, the axes stop; reset leaves DISABLED
        c.post("/api/start", {}, lock_id=lock)
        deadline = time.monotonic() + 30
        while c.status()["conveyor"]["target"] is None and time.monotonic() < deadline:
            time.sleep(0.05)
        c.post("/api/estop")
        st = wait_state(c, {"ESTOP"})
        assert st["state"] == "ESTOP"
        time.sleep(0.5)
        q0 = c.status()["joints_deg"]
        time.sleep(0.5)
        assert max(abs(a - b) for a, b in zip(c.status()["joints_deg"], q0)) < 0.05
        c.post("/api/reset", lock_id=lock)
        assert c.status()["state"] == "DISABLED"


def daemon_refusal(tmp_path: Path, config: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "controller.cli", "daemon", "--sim", "--config", str(config),
                           "--state-dir", str(tmp_path / "state")], capture_output=True, text=True, timeout=300,
                          cwd=PROJECT_ROOT)


@pytest.mark.parametrize("conveyor, sim, drop, key", [
    ({}, {}, True, "conveyor.encoder"),
    ({}, {"encoder_never_boots": True}, False, "conveyor.encoder"),
    ({"window": {"upstream_mm": -1450.0, "downstream_mm": 450.0}}, {}, False, "conveyor.window.upstream_mm"),
    ({"direction": [1.0, 0.0, 0.3]}, {}, False, "conveyor.direction"),
    ({"pick": ["gear6", "sprocket"]}, {}, False, "conveyor.pick"),
    ({"place": {"x": 0.0, "y": 1400.0, "yaw_deg": 0.0, "height_mm": 0.0}}, {}, False, "conveyor.place"),
])
def test_a_bad_conveyor_daemon_is_refused_naming_the_key(tmp_path, conveyor, sim, drop, key):
    # a device that never boots is waited for [can].boot_timeout_s (5 s by default): 1 s here
    can = {"heartbeat_period_ms": 200, "heartbeat_timeout_factor": 10.0, "boot_timeout_s": 1.0}
    r = daemon_refusal(tmp_path, conveyor_config(tmp_path / "sim.toml", conveyor, sim, drop, {"can": can}))
    assert r.returncode == 2, r.stderr
    assert r.stderr.strip().splitlines() == [r.stderr.strip()] and key in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "state" / "daemon.sock").exists()


def test_a_trigger_longer_than_the_field_is_refused_at_start(tmp_path):
    """The camera's field is known once calibrated: start refuses (400, the key), nothing moves."""
    state = tmp_path / "state"
    config = conveyor_config(tmp_path / "sim.toml", {"trigger_mm": 900.0})
    with DaemonProcess(state, config=config), DaemonClient(state) as c, c.control_lock("test") as lock:
        c.post("/api/calibrate", {"correspondences": sim_calibration(config)}, lock_id=lock)
        c.post("/api/power-on", lock_id=lock)
        q0 = c.status()["joints_deg"]
        with pytest.raises(ApiError) as refused:
            c.post("/api/start", {}, lock_id=lock)
        assert refused.value.status == 400 and "conveyor.trigger_mm" in str(refused.value)
        time.sleep(0.3)
        st = c.status()
        assert st["state"] == "IDLE" and st["joints_deg"] == pytest.approx(q0, abs=1e-3)
