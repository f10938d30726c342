"""CellController on fake devices: cycle, guards, latch, pause/stop, jog, teach, goto, calibration."""
import math
import os
import threading
import time

import numpy as np
import pytest

import cellfakes as cf
from fifo import fifo_permitted
from controller.cell import CellController, CellState, StateError
from ground.config import parse_config
from ground.errors import CellFault, UserError
from ground.store import Store


def _config(tasks=(("a", "b"),), **cell):
    return parse_config({"cell": {"tasks": [{"pick": p, "place": q} for p, q in tasks], **cell},
                         "robot": {"control_period_s": cf.PERIOD}})


@pytest.fixture
def cell(tmp_path):
    made = []

    def make(parts=None, tasks=(("a", "b"),), plan_error=None, calibrate=True, rest_error=None, **cell_kw):
        world = cf.World(parts or {"a": (-300.0, 100.0, 10.0), "b": (300.0, -100.0, 40.0),
                                   "c": (0.0, 0.0, 0.0)})
        backend = cf.fake_backend(world)
        ctl = CellController(_config(tasks, **cell_kw), backend, Store(tmp_path / f"s{len(made)}.db"),
                             services=cf.fake_services(world, plan_error, rest_error))
        made.append(ctl)
        if calibrate:
            ctl.calibrate(cf.identity_calibration_rows())
        ctl.world = world
        return ctl

    yield make
    for c in made:
        c.shutdown()


def _wait_state(ctl, states, timeout=20.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if ctl.state in states:
            return ctl.state
        time.sleep(0.005)
    raise AssertionError(f"state stayed {ctl.state}, wanted {states}")


def test_full_cycle_places_a_on_b(cell):
    ctl = cell()
    q = ctl.subscribe()
    ctl.power_on()
    assert ctl.state is CellState.IDLE
    ctl.start(cycles=1)
    assert ctl.wait(30) is CellState.IDLE, ctl.status()
    a, b = ctl.world.parts["a"], ctl.world.parts["b"]
    assert math.hypot(a["x"] - b["x"], a["y"] - b["y"]) < 0.5
    assert a["z"] == pytest.approx(cf.HEIGHTS["b"])
    assert (a["yaw"] - b["yaw"]) % 360 == pytest.approx(0.0, abs=0.5)
    log = ctl.recent_cycles(1)[0]
    assert log["outcome"] == "done" and log["ok"] is True and log["steps"][0]["pick"] == "a"
    seen = []
    while not q.empty():
        item = q.get_nowait()
        if item["type"] == "transition":
            seen.append(item["data"]["to"])
    for s in ("CAPTURE", "ACQUIRE", "PLAN", "EXECUTE", "GRIP", "RELEASE", "VERIFY", "IDLE"):
        assert s in seen
    plan = ctl.last_plan()
    assert len(plan["trajectory"]["q"]) == len(plan["trajectory"]["t"]) > 10
    assert ctl.status()["counters"]["cycles_done"] == 1


def test_two_step_stack(cell):
    ctl = cell(tasks=(("a", "b"), ("c", "a")))
    ctl.power_on()
    ctl.start()
    assert ctl.wait(60) is CellState.IDLE, ctl.status()
    a, b, c = (ctl.world.parts[k] for k in "abc")
    assert math.hypot(c["x"] - b["x"], c["y"] - b["y"]) < 0.5
    assert c["z"] == pytest.approx(cf.HEIGHTS["b"] + cf.HEIGHTS["a"])


def test_wrong_state_commands_refused_with_reason(cell):
    ctl = cell()
    with pytest.raises(StateError, match="DISABLED"):
        ctl.start()
    with pytest.raises(StateError, match="jog: allowed only in IDLE"):
        ctl.jog("joint", 0, 1.0)
    with pytest.raises(StateError):
        ctl.resume()
    with pytest.raises(StateError, match="nothing to reset"):
        ctl.reset()
    assert ctl.backend.bus.streamed_rows == 0


def test_start_needs_calibration(cell):
    ctl = cell(calibrate=False)
    ctl.power_on()
    with pytest.raises(StateError, match="not calibrated"):
        ctl.start()
    assert ctl.state is CellState.IDLE


@pytest.mark.parametrize("kwargs, match", [
    ({"cycles": 0}, "cycles"), ({"cycles": "3"}, "cycles"), ({"method": "magic"}, "method"),
    ({"steps": [{"pick": "a"}]}, r"steps\[0\]"), ({"steps": [{"pick": "zz", "place": "a"}]}, "unknown part"),
    ({"steps": [{"pick": "a", "place": "a"}]}, "same part"),
])
def test_bad_start_arguments(cell, kwargs, match):
    ctl = cell()
    ctl.power_on()
    with pytest.raises(UserError, match=match):
        ctl.start(**kwargs)
    assert ctl.state is CellState.IDLE and ctl.backend.bus.streamed_rows == 0


def test_estop_latches_until_reset(cell):
    ctl = cell()
    ctl.power_on()
    ctl.start()
    _wait_state(ctl, {CellState.EXECUTE})
    ctl.estop("test")
    assert ctl.state is CellState.ESTOP
    assert ctl.backend.bus.quick_stops >= 1
    ctl.wait(10)
    rows = ctl.backend.bus.streamed_rows
    for cmd in (ctl.start, ctl.power_on, lambda: ctl.jog("joint", 0, 1.0), lambda: ctl.goto("x")):
        with pytest.raises(UserError):
            cmd()
    assert ctl.backend.bus.streamed_rows == rows  # nothing moved while latched
    assert ctl.status()["fault"]["kind"] == "estop"
    assert ctl.recent_cycles(1)[0]["outcome"] == "estop"
    ctl.reset()
    assert ctl.state is CellState.DISABLED and ctl.status()["fault"] is None
    ctl.power_on()
    assert ctl.state is CellState.IDLE


def test_bus_fault_latches_fault(cell):
    ctl = cell()
    ctl.power_on()
    ctl.start()
    _wait_state(ctl, {CellState.EXECUTE})
    ctl.backend.bus.inject("heartbeat lost: node 2")
    _wait_state(ctl, {CellState.FAULT})
    ctl.wait(10)
    st = ctl.status()
    assert st["fault"]["kind"] == "bus" and "heartbeat" in st["fault"]["text"]
    with pytest.raises(StateError, match="latch"):
        ctl.start()
    ctl.reset()
    assert ctl.state is CellState.DISABLED


def test_reset_refused_while_cause_persists(cell):
    ctl = cell()
    ctl.power_on()
    ctl.backend.bus.inject("bus off")
    _wait_state(ctl, {CellState.FAULT})
    ctl.backend.bus.fault_reset = lambda: None  # the cause does not go away
    with pytest.raises(CellFault, match="persists"):
        ctl.reset()
    assert ctl.state is CellState.FAULT


def test_grip_not_confirmed_is_fault(cell):
    ctl = cell()
    ctl.backend.chuck.fail_grip = True
    ctl.power_on()
    ctl.start()
    _wait_state(ctl, {CellState.FAULT})
    assert ctl.status()["fault"]["kind"] == "grip"
    assert ctl.world.parts["a"]["x"] == -300.0


def _lose_vacuum_in_transfer(cell):
    """A cell whose part lost its vacuum while carried (FAULT latched)."""
    ctl = cell()
    ctl.power_on()
    ctl.start()
    deadline = time.monotonic() + 20
    while ctl.world.held is None and time.monotonic() < deadline:
        time.sleep(0.002)
    time.sleep(0.05)
    ctl.backend.chuck.lose_vacuum()
    _wait_state(ctl, {CellState.FAULT})
    return ctl


def test_vacuum_loss_in_transfer_is_fault(cell):
    ctl = _lose_vacuum_in_transfer(cell)
    assert ctl.status()["fault"]["kind"] == "vacuum_loss"
    assert ctl.backend.chuck.commanded == "grip"  # kept commanded while latched


def test_power_on_after_a_vacuum_loss_releases_the_grip_left_on(cell):
    """The grip stays commanded through the latch and the reset; the part is gone, so power on
    switches the vacuum off (a grip command to a chuck still sucking on nothing is no new grip)."""
    ctl = _lose_vacuum_in_transfer(cell)
    ctl.wait(10)
    ctl.reset()
    assert ctl.backend.chuck.commanded == "grip"  # nothing commands a DISABLED cell's chuck
    ctl.power_on()
    assert ctl.backend.chuck.commanded == "release" and ctl.status()["chuck"]["commanded"] == "release"


def test_power_on_keeps_a_grip_that_still_holds_a_part(cell):
    ctl = cell()
    ctl.power_on()
    ctl.backend.bus.inject("bus off")
    ctl.backend.chuck.commanded, ctl.backend.chuck.vacuum = "grip", 60.0  # a part in the tool
    _wait_state(ctl, {CellState.FAULT})
    ctl.reset()
    ctl.power_on()
    assert ctl.backend.chuck.commanded == "grip" and ctl.status()["chuck"]["gripped"]


def test_missing_part_aborts_without_motion(cell):
    ctl = cell(parts={"b": (300.0, -100.0, 0.0)})
    ctl.power_on()
    ctl.start()
    assert ctl.wait(10) is CellState.IDLE
    assert ctl.backend.bus.streamed_rows == 0
    assert "pick part 'a' is not in the image" in ctl.status()["last_error"]
    assert ctl.recent_cycles(1)[0]["outcome"] == "aborted"


def test_plan_failure_aborts_without_motion(cell):
    ctl = cell(plan_error="no clearance over obstacle 0")
    ctl.power_on()
    ctl.start()
    assert ctl.wait(10) is CellState.IDLE
    assert ctl.backend.bus.streamed_rows == 0
    assert "no clearance" in ctl.status()["last_error"]


def test_a_staged_plan_whose_rest_fails_comes_back_along_home_to_pick_and_aborts(cell):
    """The motion starts on the validated home -> pick; when the rest then has no plan the robot
    turns back along the same path to where it began, the chuck never acts, the step aborts."""
    ctl = cell(rest_error="place: no clearance over obstacle 2")
    ctl.power_on()
    home = ctl.backend.bus.read().axes
    ctl.start()
    assert ctl.wait(20) is CellState.IDLE, ctl.status()
    bus = ctl.backend.bus
    assert bus.streamed_rows > 0  # it did move ...
    assert [a.position_deg for a in bus.read().axes] == pytest.approx([a.position_deg for a in home], abs=1e-6)
    assert ctl.backend.chuck.commanded == "none" and ctl.world.held is None
    assert ctl.world.parts["a"]["x"] == -300.0 and ctl.world.parts["a"]["z"] == 0.0  # A not moved
    assert "no clearance over obstacle 2" in ctl.status()["last_error"]
    record = ctl.recent_cycles(1)[0]
    assert record["ok"] is False


def test_the_rest_of_a_staged_plan_is_planned_on_another_thread_once_the_motion_started(tmp_path):
    """rest() runs on the cell's planner thread, after the first setpoint reached the bus, and
    the motion executed is the whole plan (A ends on B)."""
    import dataclasses

    world = cf.World({"a": (-300.0, 100.0, 10.0), "b": (300.0, -100.0, 40.0)})
    fake = cf.fake_services(world)
    seen = []
    ctl = None

    def staged(scene):
        first, rest = fake.plan_pick_place_staged(scene)
        first = dataclasses.replace(first, summary={**first.summary, "plan_ms": 1.5})

        def watched_rest(scene2=None):
            seen.append((threading.current_thread().name, ctl.backend.bus.streamed_rows))
            whole = rest(scene2)
            return dataclasses.replace(whole, summary={**whole.summary, "plan_ms": 2.5})

        return first, watched_rest

    ctl = CellController(_config(), cf.fake_backend(world), Store(tmp_path / "s.db"),
                         services=dataclasses.replace(fake, plan_pick_place_staged=staged))
    try:
        ctl.calibrate(cf.identity_calibration_rows())
        ctl.power_on()
        ctl.start(cycles=1)
        assert ctl.wait(30) is CellState.IDLE, ctl.status()
        assert ctl.recent_cycles(1)[0]["ok"] is True
        assert len(seen) == 1
        thread, rows_before = seen[0]
        assert thread == "cell-planner" and rows_before > 0
        assert world.parts["a"]["x"] == pytest.approx(300.0, abs=1.0)
        last = ctl.last_plan()
        assert last["segments"] == [{"name": "all", "t_start": 0.0, "t_end": pytest.approx(7 * 40 * cf.PERIOD)}]
        # plan_ms: the planning before the motion; plan_rest_ms: the rest's
        assert (last["plan_ms"], last["plan_rest_ms"]) == (1.5, 2.5)
    finally:
        ctl.shutdown()


def _staged_vision_cell(tmp_path, coarse_b):
    """A cell whose acquisition for A alone (the staged decision's) reports B as ``coarse_b``
    makes of the true B entry (by its contour: no yaw, say); every call's targets and thread."""
    import dataclasses

    world = cf.World({"a": (-300.0, 100.0, 10.0), "b": (300.0, -100.0, 40.0)})
    fake = cf.fake_services(world)
    calls = []

    def acquire(image, targets, method):
        calls.append((tuple(targets), threading.current_thread().name))
        out = fake.acquire(image, targets, method)
        if tuple(targets) == ("a",):
            out["parts"] = [coarse_b(p) if p["label"] == "b" else p for p in out["parts"]]
        return out

    ctl = CellController(_config(), cf.fake_backend(world), Store(tmp_path / "s.db"),
                         services=dataclasses.replace(fake, acquire=acquire))
    ctl.calibrate(cf.identity_calibration_rows())
    ctl.power_on()
    return ctl, world, calls


def _contour_only(p, du=0.0):
    return {**p, "centroid_px": [p["centroid_px"][0] + du, p["centroid_px"][1]], "angle_deg": None,
            "flags": ["contour_only"], "candidates": [p["label"]]}


def test_a_staged_decision_takes_b_by_its_contour_and_places_on_b_as_measured_in_full(tmp_path):
    """In the window only A is acquired in full (B by its contour, 1.5 px off and without a yaw);
    the planner thread acquires the same frame for A and B and plans the rest on that B: A
    ends on B's true position, and the step's record holds the full acquisition."""
    ctl, world, calls = _staged_vision_cell(tmp_path, lambda p: _contour_only(p, du=1.5))
    try:
        ctl.start(cycles=1)
        assert ctl.wait(30) is CellState.IDLE, ctl.status()
        record = ctl.recent_cycles(1)[0]
        assert record["ok"] is True, record
        assert calls == [(("a",), "cell-worker"), (("a", "b"), "cell-planner"), (("a", "b"), "cell-worker")]
        assert world.parts["a"]["x"] == pytest.approx(300.0, abs=0.2)
        assert world.parts["a"]["y"] == pytest.approx(-100.0, abs=0.2)
        assert ctl.last_plan()["scene"]["place"]["x"] == pytest.approx(300.0, abs=0.2)
    finally:
        ctl.shutdown()


def test_every_acquisition_announced_is_kept_by_then(tmp_path):
    """A client that fetches the acquisition of each "acquisition" event at once (the GUI does)
    finds it: the staged decision's own acquisition is not announced, the full one is once kept."""
    ctl, world, calls = _staged_vision_cell(tmp_path, lambda p: _contour_only(p, du=1.5))
    events = ctl.subscribe()
    found = []

    def follow():
        while True:
            item = events.get()
            if item is None:
                return
            if item["type"] == "acquisition":
                d = item["data"]
                found.append((d["for"], ctl.acquisition_at(d["sequence"]) is not None, d["cycle"]["id"],
                              d["cycle"]["step_index"]))

    follower = threading.Thread(target=follow, daemon=True)
    follower.start()
    try:
        ctl.start(cycles=1)
        assert ctl.wait(30) is CellState.IDLE, ctl.status()
    finally:
        events.put(None)
        follower.join(5)
        ctl.shutdown()
    # each names the step it was made for (the GUI labels its frame with it, whatever the status says)
    assert found == [("acquire", True, 1, 0), ("verify", True, 1, 0)]


def test_a_staged_decision_that_cannot_find_b_by_its_contour_decides_on_the_full_acquisition(tmp_path):
    """B's contour alone taken for another part: the decision is made again in the window on the
    acquisition of A and B in full (both on the worker), and the step goes on from it."""
    ctl, world, calls = _staged_vision_cell(tmp_path, lambda p: {**_contour_only(p), "label": "c"})
    try:
        ctl.start(cycles=1)
        assert ctl.wait(30) is CellState.IDLE, ctl.status()
        assert ctl.recent_cycles(1)[0]["ok"] is True
        assert calls == [(("a",), "cell-worker"), (("a", "b"), "cell-worker"), (("a", "b"), "cell-worker")]
        assert world.parts["a"]["x"] == pytest.approx(300.0, abs=0.2)
    finally:
        ctl.shutdown()


def _cycle_goes_back_along_home_to_pick(ctl, world, reason: str) -> None:
    """Calibrate, power on and run one cycle: the robot moved, came back to where it began, the
    chuck never acted, and the step aborted for ``reason``."""
    ctl.calibrate(cf.identity_calibration_rows())
    ctl.power_on()
    home = [a.position_deg for a in ctl.backend.bus.read().axes]
    ctl.start(cycles=1)
    assert ctl.wait(30) is CellState.IDLE, ctl.status()
    assert ctl.backend.bus.streamed_rows > 0
    assert [a.position_deg for a in ctl.backend.bus.read().axes] == pytest.approx(home, abs=1e-6)
    assert ctl.backend.chuck.commanded == "none" and world.held is None
    assert reason in ctl.status()["last_error"]


def test_a_staged_decision_whose_full_acquisition_moves_a_goes_back_and_aborts(tmp_path):
    """The first leg ends where the staged acquisition put A; when the full acquisition of the
    same frame puts A elsewhere the robot comes back along home -> pick, nothing gripped."""
    import dataclasses

    world = cf.World({"a": (-300.0, 100.0, 10.0), "b": (300.0, -100.0, 40.0)})
    fake = cf.fake_services(world)

    def acquire(image, targets, method):
        out = fake.acquire(image, targets, method)
        if threading.current_thread().name == "cell-planner":
            out["parts"] = [{**p, "centroid_px": [p["centroid_px"][0] + 0.5, p["centroid_px"][1]]}
                            if p["label"] == "a" else p for p in out["parts"]]
        return out

    ctl = CellController(_config(), cf.fake_backend(world), Store(tmp_path / "s.db"),
                         services=dataclasses.replace(fake, acquire=acquire))
    try:
        _cycle_goes_back_along_home_to_pick(ctl, world, "off the first acquisition")
    finally:
        ctl.shutdown()


def test_a_first_leg_towards_a_taken_by_its_contour_goes_back_when_the_full_acquisition_denies_a(tmp_path):
    """The staged decision acquires by Services.acquire_first_leg (A may be labelled by its
    contour there); when the full acquisition of the same frame, during the first leg, labels
    that region otherwise, the robot comes back along home -> pick and nothing is gripped."""
    import dataclasses

    world = cf.World({"a": (-300.0, 100.0, 10.0), "b": (300.0, -100.0, 40.0)})
    fake = cf.fake_services(world)
    calls = []

    def first_leg(image, targets, method):
        calls.append(("first_leg", tuple(targets), threading.current_thread().name))
        out = fake.acquire(image, targets, method)
        out["parts"] = [{**p, "flags": ["contour_only"], "candidates": ["a"]} if p["label"] == "a" else p
                        for p in out["parts"]]
        return out

    def acquire(image, targets, method):
        calls.append(("acquire", tuple(targets), threading.current_thread().name))
        out = fake.acquire(image, targets, method)
        if threading.current_thread().name == "cell-planner":  # the appearance says: not A
            out["parts"] = [{**p, "label": None, "score": 0.0} if p["label"] == "a" else p for p in out["parts"]]
        return out

    ctl = CellController(_config(), cf.fake_backend(world), Store(tmp_path / "s.db"),
                         services=dataclasses.replace(fake, acquire=acquire, acquire_first_leg=first_leg))
    try:
        _cycle_goes_back_along_home_to_pick(ctl, world, "does not confirm")
        assert calls == [("first_leg", ("a",), "cell-worker"), ("acquire", ("a", "b"), "cell-planner")]
        assert world.parts["a"]["x"] == pytest.approx(-300.0)
    finally:
        ctl.shutdown()


def _paused_cell(cell):
    """A cell paused in the middle of its first motion."""
    ctl = cell()
    ctl.power_on()
    ctl.start()
    _wait_state(ctl, {CellState.EXECUTE})
    ctl.pause()
    _wait_state(ctl, {CellState.PAUSED})
    return ctl


def test_pause_resume_completes_on_path(cell):
    ctl = _paused_cell(cell)
    q1 = ctl.backend.bus.read().axes
    time.sleep(0.1)
    q2 = ctl.backend.bus.read().axes
    assert [a.position_deg for a in q1] == [a.position_deg for a in q2]  # held still
    ctl.resume()
    assert ctl.wait(30) is CellState.IDLE
    assert ctl.recent_cycles(1)[0]["outcome"] == "done"


def test_stop_while_paused_goes_idle(cell):
    ctl = _paused_cell(cell)
    ctl.stop()
    assert ctl.wait(10) is CellState.IDLE
    assert ctl.recent_cycles(1)[0]["outcome"] == "stopped"


def test_stop_finishes_the_step(cell):
    ctl = cell(tasks=(("a", "b"), ("c", "a")))
    ctl.power_on()
    ctl.start()
    _wait_state(ctl, {CellState.EXECUTE})
    ctl.stop()
    assert ctl.wait(30) is CellState.IDLE
    log = ctl.recent_cycles(1)[0]
    assert log["outcome"] == "stopped" and len(log["steps"]) == 1
    assert ctl.world.parts["a"]["z"] == pytest.approx(cf.HEIGHTS["b"])  # step 1 done
    assert ctl.world.parts["c"]["z"] == 0.0  # step 2 not started


def test_jog_steps_and_soft_limits(cell):
    ctl = cell()
    ctl.power_on()
    res = ctl.jog("joint", 1, 5.0, speed=100.0)
    assert ctl.state is CellState.IDLE
    assert ctl.backend.bus.read().axes[1].position_deg == pytest.approx(5.0)
    assert res["to"][1] == pytest.approx(5.0)
    ctl.jog("cartesian", "x", 20.0, speed=200.0)
    assert ctl.backend.bus.read().axes[0].position_deg == pytest.approx(2.0, abs=1e-9)
    rows = ctl.backend.bus.streamed_rows
    with pytest.raises(UserError, match="soft limits"):
        ctl.jog("joint", 0, 500.0)
    with pytest.raises(UserError, match="250"):
        ctl.jog("joint", 0, 1.0, speed=400.0)
    with pytest.raises(UserError, match="workspace"):
        ctl.jog("cartesian", "z", -1000.0)
    with pytest.raises(UserError, match="axis"):
        ctl.jog("cartesian", "w", 1.0)
    assert ctl.backend.bus.streamed_rows == rows


def _tcp_speeds(rows):
    xyz = np.array([cf.fk(r)[:3] for r in rows])
    return np.linalg.norm(np.diff(xyz, axis=0), axis=1) / cf.PERIOD


def test_jog_tcp_speed_stays_under_limit(cell):
    ctl = cell()
    ctl.power_on()
    ctl.jog("cartesian", "y", 60.0, speed=250.0)
    ctl.jog("joint", 0, 10.0)  # a joint jog is slowed to keep the TCP under the limit too
    speeds = _tcp_speeds(ctl.backend.bus.history)
    assert 200.0 < speeds.max() <= 250.0 + 1e-6
    assert ctl.backend.bus.read().axes[0].position_deg == pytest.approx(10.0)


def test_a_step_jog_cut_by_jog_stop_decelerates_along_its_path_and_stops_short(cell):
    ctl = cell()
    ctl.power_on()
    res = ctl.jog("cartesian", "x", 300.0, speed=50.0, wait=False)  # ~6 s of motion
    assert res["duration_s"] > 5.0 and ctl.state is CellState.JOG
    time.sleep(0.3)
    ctl.jog_stop()  # what the API does when the holder stops renewing the hold-to-run lease
    assert ctl.state is CellState.IDLE
    x = ctl.backend.bus.read().axes[0].position_deg * 10
    assert 0 < x < 290.0
    history = np.array(ctl.backend.bus.history)
    assert np.allclose(history[:, 1:], 0.0)  # still on the step's line
    speeds = _tcp_speeds(history)
    assert speeds.max() <= 50.0 + 1e-6 and speeds[-1] < 2.0  # no jump: it ramps down to rest


def test_hold_to_run_stops_without_renewal(cell):
    ctl = cell()
    ctl.power_on()
    ctl.jog_velocity("cartesian", "x", 100.0)
    assert ctl.wait(10) is CellState.IDLE  # the lease ran out by itself
    moved_once = ctl.backend.bus.read().axes[0].position_deg * 10
    assert 0 < moved_once < 100.0
    ctl.jog_velocity("cartesian", "x", 100.0)
    for _ in range(10):
        time.sleep(0.1)
        ctl.jog_renew()
    ctl.jog_stop()
    assert ctl.state is CellState.IDLE
    assert ctl.backend.bus.read().axes[0].position_deg * 10 - moved_once > moved_once  # renewed: further
    assert _tcp_speeds(ctl.backend.bus.history).max() <= 100.0 + 1e-6
    with pytest.raises(StateError, match="no hold-to-run"):
        ctl.jog_renew()


def test_hold_to_run_stops_short_of_soft_limit(cell):
    ctl = cell()
    ctl.power_on()
    ctl.jog_velocity("joint", 0, 50.0)
    for _ in range(60):
        time.sleep(0.05)
        if ctl.state is CellState.IDLE:
            break
        ctl.jog_renew()
    ctl.jog_stop()
    q0 = ctl.backend.bus.read().axes[0].position_deg
    assert q0 <= ctl.config.robot.joint_max_deg[0] + 1e-9


def test_teach_points_and_goto(cell):
    ctl = cell()
    ctl.power_on()
    ctl.jog("cartesian", "x", 50.0)
    p = ctl.teach("above-a", pixel=(100.0, 200.0))
    assert p["x"] == pytest.approx(50.0) and p["pixel"] == [100.0, 200.0]
    ctl.jog("cartesian", "y", -40.0)
    ctl.goto("above-a", wait=True)
    assert ctl.state is CellState.IDLE
    assert ctl.backend.bus.read().axes[1].position_deg == pytest.approx(0.0, abs=1e-9)
    assert [q["name"] for q in ctl.points()] == ["above-a"]
    with pytest.raises(UserError, match="no taught point"):
        ctl.goto("nowhere")
    with pytest.raises(UserError, match="name"):
        ctl.teach("bad name!")
    with pytest.raises(UserError, match="outside"):
        ctl.teach("p", pixel=(900, 10))
    ctl.delete_point("above-a")
    assert ctl.points() == []


def test_goto_beyond_soft_limits_refused(cell):
    ctl = cell()
    ctl.power_on()
    ctl.store.put_point("far", 900.0, 0.0, -1500.0, 0.0, [90, 0, 0, 0])  # x 900 -> q0 90 ok
    ctl.store.put_point("bad", 0.0, 0.0, -1500.0, 500.0, [0, 0, 0, 500])  # yaw beyond +-360
    rows = ctl.backend.bus.streamed_rows
    with pytest.raises(UserError, match="soft limits"):
        ctl.goto("bad")
    assert ctl.state is CellState.IDLE and ctl.backend.bus.streamed_rows == rows


def test_calibrate_from_taught_points(cell, tmp_path):
    ctl = cell(calibrate=False)
    ctl.power_on()
    for i, (u, v, x, y) in enumerate(cf.identity_calibration_rows()):
        ctl.store.put_point(f"cal-{i}", x, y, -1700.0, 0.0, [0, 0, 0, 0], pixel=(u, v))
    res = ctl.calibrate()
    assert res["points"] == 5 and res["rms_residual_mm"] < 1e-6 and res["mirror"] is True
    assert ctl.status()["calibrated"] is True
    assert ctl.store.latest_calibration()["points"] == 5
    with pytest.raises(UserError, match="at least 4"):
        ctl.calibrate([(0, 0, 0, 0)])


def test_calibration_restored_from_store(tmp_path):
    world = cf.World({"a": (0.0, 0.0, 0.0)})
    store = Store(tmp_path / "s.db")
    first = CellController(_config(), cf.fake_backend(world), store, services=cf.fake_services(world))
    first.calibrate(cf.identity_calibration_rows())
    first.shutdown()
    again = CellController(_config(), cf.fake_backend(world), Store(tmp_path / "s.db"),
                           services=cf.fake_services(world))
    try:
        assert again.status()["calibrated"] is True
        assert again._calibration.points == 5
    finally:
        again.shutdown()


def test_camera_png(cell):
    ctl = cell()
    png = ctl.camera_png(overlay=False)
    assert png[:8] == b"\x89PNG\r\n\x1a\n"


def test_status_is_json(cell):
    import json

    ctl = cell()
    st = ctl.status()
    json.dumps(st)
    assert st["state"] == "DISABLED" and "power_on" in st["allowed"]


def test_setpoints_refused_outside_motion_states(cell):
    ctl = cell()
    ctl.power_on()
    rows = np.zeros((3, 4))
    with pytest.raises(StateError, match="motion refused in state IDLE"):
        ctl._stream(rows)
    ctl.estop("x")
    with pytest.raises(Exception):
        ctl._stream(rows)
    assert ctl.backend.bus.streamed_rows == 0


def test_structured_json_logs_carry_cycle_and_state(cell, capsys):
    import io
    import json as _json

    from controller.api.logs import configure_logging

    import logging

    names = ("deltacell", "controller", "drivers", "sim_backend", "uvicorn.error")
    saved = {n: (logging.getLogger(n).handlers[:], logging.getLogger(n).level, logging.getLogger(n).propagate)
             for n in names}
    buf = io.StringIO()
    configure_logging(json_lines=True, level="INFO", stream=buf)
    try:
        ctl = cell()
        ctl.power_on()
        ctl.start()
        assert ctl.wait(30) is CellState.IDLE
    finally:
        for n, (handlers, level, propagate) in saved.items():
            lg = logging.getLogger(n)
            lg.handlers[:], lg.propagate = handlers, propagate
            lg.setLevel(level)
    records = [_json.loads(line) for line in buf.getvalue().splitlines() if line.strip()]
    cell_recs = [r for r in records if r.get("logger") == "deltacell.cell"]
    assert any(r.get("state") == "CAPTURE" and r.get("cycle_id") is not None for r in cell_recs)
    assert {"time", "level", "message"} <= set(cell_recs[0])


def test_real_backend_refuses_sim_devices_naming_the_key():
    from controller.backend import build_backend
    from ground.config import load_config

    cfg = load_config(sim=True)
    with pytest.raises(UserError, match=r"chuck\.port: 'sim' needs --sim"):
        build_backend(cfg, sim=False)
    with pytest.raises(UserError, match=r"\[sim\] section"):
        build_backend(parse_config({}), sim=True)


def test_calibrate_writes_config_back_and_a_new_controller_uses_it(tmp_path):
    from ground.config import load_config

    cfg_path = tmp_path / "cell.toml"
    cfg_path.write_text("# my cell\n[robot]\ncontrol_period_s = 0.004\n\n[cell]\ntasks = [{ pick = \"a\", place = \"b\" }]\n")
    world = cf.World({"a": (0.0, 0.0, 0.0)})
    ctl = CellController(load_config(cfg_path), cf.fake_backend(world), Store(tmp_path / "s.db"),
                         services=cf.fake_services(world), config_path=cfg_path)
    try:
        res = ctl.calibrate(cf.identity_calibration_rows())
    finally:
        ctl.shutdown()
    assert res["written_to"] == str(cfg_path)
    reloaded = load_config(cfg_path)
    assert reloaded.calibration.points == 5 and "# my cell" in cfg_path.read_text()
    again = CellController(reloaded, cf.fake_backend(world), Store(tmp_path / "other.db"),
                           services=cf.fake_services(world))
    try:
        assert again.status()["calibrated"] is True  # from the config, not the (empty) store
    finally:
        again.shutdown()


def test_jog_below_the_table_refused_and_hold_to_run_stops_above_it(cell):
    ctl = cell()
    ctl.power_on()
    rows = ctl.backend.bus.streamed_rows
    with pytest.raises(UserError, match="below the table"):
        ctl.jog("cartesian", "z", -350.0)  # -1500 -> -1850 (table at -1800)
    with pytest.raises(UserError, match="below the table"):
        ctl.jog("joint", 2, 35.0)  # toy robot: z = -1500 - 10 q2
    assert ctl.backend.bus.streamed_rows == rows
    ctl.jog_velocity("cartesian", "z", -200.0)
    for _ in range(40):
        time.sleep(0.05)
        if ctl.state is CellState.IDLE:
            break
        ctl.jog_renew()
    ctl.jog_stop()
    z = cf.fk([a.position_deg for a in ctl.backend.bus.read().axes])[2]
    assert -1800.0 <= z < -1700.0  # went down, stopped short of the table


def test_tiny_jog_steps_move_exactly(cell):
    ctl = cell()
    ctl.power_on()
    for delta in (1e-9, 1e-4, -1e-4):
        ctl.jog("joint", 0, delta)
        assert ctl.state is CellState.IDLE
    assert ctl.backend.bus.read().axes[0].position_deg == pytest.approx(1e-9, abs=1e-12)


def _watched_cycle(tmp_path, watch, after=None):
    """One fake cycle whose acquire and plan calls record ("acquire" | "plan", watch()); returns
    (those records, the cycle's stored record, after() called before the controller shuts down)."""
    import dataclasses

    world = cf.World({"a": (-300.0, 100.0, 10.0), "b": (300.0, -100.0, 40.0)})
    fake = cf.fake_services(world)
    seen = []

    def acquire(image, targets, method):
        seen.append(("acquire", watch()))
        return fake.acquire(image, targets, method)

    def plan(scene):
        seen.append(("plan", watch()))
        return fake.plan_pick_place(scene)

    ctl = CellController(_config(), cf.fake_backend(world), Store(tmp_path / "s.db"),
                         services=dataclasses.replace(fake, acquire=acquire, plan_pick_place=plan,
                                                      plan_pick_place_staged=None))
    try:
        ctl.calibrate(cf.identity_calibration_rows())
        ctl.power_on()
        ctl.start(cycles=1)
        assert ctl.wait(30) is CellState.IDLE, ctl.status()
        record = ctl.recent_cycles(1)[0]
        assert record["ok"] is True
        return seen, record, after() if after is not None else None
    finally:
        ctl.shutdown()


@pytest.mark.skipif(not fifo_permitted(), reason="SCHED_FIFO not permitted here")
def test_image_to_motion_runs_under_sched_fifo_until_the_motion_starts(tmp_path):
    """Capture to first setpoint: the worker at DECISION_PRIORITY with the GC held off; the verify
    acquisition after the motion at normal priority with the GC back on."""
    import gc
    import os

    from controller.cell import DECISION_PRIORITY

    seen, _, _ = _watched_cycle(tmp_path, lambda: (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority,
                                                   gc.isenabled()))
    fifo = (os.SCHED_FIFO, DECISION_PRIORITY, False)
    assert seen == [("acquire", fifo), ("plan", fifo), ("acquire", (os.SCHED_OTHER, 0, True))]


@pytest.mark.skipif(not fifo_permitted(), reason="SCHED_FIFO not permitted here")
def test_the_other_threads_run_just_below_the_worker_in_the_window(tmp_path):
    """While the worker decides (acquire, plan), the process's other normal threads (here the
    monitor, the chuck poller and a bystander) run under SCHED_FIFO one below DECISION_PRIORITY,
    so one holding the GIL is not held off a core by normal processes and the worker preempts
    it; after the motion started they are back to normal scheduling, and a thread already
    real-time is left as it was."""
    import os
    import threading

    from controller.cell import DECISION_PRIORITY, OTHER_THREADS_PRIORITY

    assert OTHER_THREADS_PRIORITY == DECISION_PRIORITY - 1

    def policy(tid: int) -> tuple[int, int]:
        return os.sched_getscheduler(tid) & ~os.SCHED_RESET_ON_FORK, os.sched_getparam(tid).sched_priority

    stop = threading.Event()
    ids: dict[str, int] = {}

    def bystander(name: str, rt: bool) -> None:
        if rt:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(5))
        ids[name] = threading.get_native_id()
        stop.wait()

    for name, rt in (("normal", False), ("rt", True)):
        threading.Thread(target=bystander, args=(name, rt), daemon=True).start()
    while len(ids) < 2:
        time.sleep(0.01)

    def others() -> dict[str, tuple[int, int]]:
        named = {t.name: t.native_id for t in threading.enumerate() if t.name in ("cell-monitor", "cell-chuck")}
        return {name: policy(tid) for name, tid in {**named, **ids}.items()}

    try:
        seen, _, after = _watched_cycle(tmp_path, others, after=others)
    finally:
        stop.set()
    raised, rt = (os.SCHED_FIFO, OTHER_THREADS_PRIORITY), (os.SCHED_FIFO, 5)
    window = {"cell-monitor": raised, "cell-chuck": raised, "normal": raised, "rt": rt}
    assert seen[:2] == [("acquire", window), ("plan", window)]
    assert seen[2] == ("acquire", {**{n: (os.SCHED_OTHER, 0) for n in window}, "rt": rt})  # the verify
    assert after == seen[2][1]


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="needs two CPUs allowed")
def test_image_to_motion_has_a_cpu_of_its_own_until_the_motion_starts(tmp_path):
    """From the capture to the first setpoint the worker is pinned to its CPU and a child process's
    threads are kept off it; the process's own other threads (the monitor, a bystander) are
    gathered on it where the worker runs real-time (one holding the GIL on the other CPU waited
    there behind the children's real-time threads), else left where they were; after the motion
    started (the verify acquisition) every one is back on every CPU it had."""
    import subprocess
    import sys
    import threading

    everything = set(os.sched_getaffinity(0))
    stop = threading.Event()
    bystander = threading.Thread(target=stop.wait, daemon=True)
    bystander.start()
    child = subprocess.Popen([sys.executable, "-c", "import sys; sys.stdin.read()"], stdin=subprocess.PIPE)

    def cpus() -> dict[str, set[int]]:
        monitor = next(t.native_id for t in threading.enumerate() if t.name == "cell-monitor")
        return {"worker": set(os.sched_getaffinity(0)), "monitor": set(os.sched_getaffinity(monitor)),
                "bystander": set(os.sched_getaffinity(bystander.native_id)),
                "child": set(os.sched_getaffinity(child.pid))}

    try:
        seen, _, after = _watched_cycle(tmp_path, cpus, after=cpus)
    finally:
        stop.set()
        child.stdin.close()
        child.wait(10)
    for phase, window in seen[:2]:
        (cpu,) = window["worker"]
        assert window["child"] == everything - {cpu}, (phase, window)
        own = {cpu} if fifo_permitted() else everything
        assert window["monitor"] == window["bystander"] == own, (phase, window)
    assert seen[2] == ("acquire", {name: everything for name in ("worker", "monitor", "bystander", "child")})
    assert after == seen[2][1]


def test_a_step_records_where_its_image_to_motion_time_went(tmp_path):
    """timing_ms per phase: wall, the worker's CPU and (where Linux keeps scheduler statistics)
    its run-queue wait (read just after the clocks: a preemption between the reads lands in the
    next phase's wall, so no sum is checked here)."""
    import os

    _, record, _ = _watched_cycle(tmp_path, lambda: None)
    (step,) = record["steps"]
    timing = step["timing_ms"]
    schedstat = os.path.exists("/proc/thread-self/schedstat")
    for phase in ("captured", "acquire", "scene", "plan", "checks", "planned"):
        assert timing[phase] >= 0.0 and timing[phase + "_cpu"] >= 0.0
        assert (phase + "_runq" in timing) is schedstat
        if schedstat:
            assert timing[phase + "_runq"] >= 0.0
    assert timing["image_to_motion"] >= timing["acquire"] + timing["plan"]
