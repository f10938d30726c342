"""Fault injection on the whole simulated cell: every --inject kind latches the right reaction.

One simulated cell (emulated CiA 402 drives behind the real CANopen driver, the chuck
emulator on a pty behind the real serial driver, the rendered camera) and one
CellController are shared by the module; each drill injects one fault at the phase
where it matters and checks on the emulated motors' truth: a quick stop of all axes
within three heartbeat periods of the detection, a latched FAULT naming the cause
that holds after the cause is gone, motion refused until the operator's reset, the
grip kept commanded on vacuum loss, nothing planned from a bad frame.
"""
import time

import pytest

from controller.harness.spawn import portable_config
from ground.errors import CellFault
from controller.harness.fault_drill import (CAMERA_KINDS, GOOD_PLANS, LATCH_STATE, PHASE, drill, open_drill_cell, problems,
                                     run_cycle)
from sim_backend.sim_cell import FAULT_KINDS, parse_inject

pytestmark = pytest.mark.slow

SPECS = {
    "heartbeat_loss": "heartbeat_loss:axis=1",
    "emcy": "emcy:axis=0,code=0x2310",
    "following_error": "following_error:axis=2",
    "bus_off": "bus_off",
    "tpdo_frozen": "tpdo_frozen:axis=3",
    "chuck_timeout": "chuck_timeout",
    "chuck_garbage": "chuck_garbage",
    "chuck_port_gone": "chuck_port_gone",
    "vacuum_loss": "vacuum_loss",
    "camera_fail": "camera_fail",
    "corrupt_frame": "corrupt_frame",
    "stale_frame": "stale_frame",
}


@pytest.fixture(scope="module")
def cell(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("faults")
    # 100 ms heartbeats; a consumer time of 5 periods rides out a starved thread on a loaded machine
    config = portable_config(tmp / "sim.toml", overrides={"can": {"heartbeat_period_ms": 100,
                                                                  "heartbeat_timeout_factor": 5.0}})
    c = open_drill_cell(config, tmp / "state")
    yield c
    c.close()


#: injected kinds drilled elsewhere: chuck_leak (the cup never seals from then on) shows at the next
#: grip, not while a part is carried: tests/test_conveyor_run.py drills it on the belt
DRILLED_ELSEWHERE = {"chuck_leak"}


def test_every_inject_kind_has_a_drill():
    assert set(SPECS) | DRILLED_ELSEWHERE == set(FAULT_KINDS) and set(SPECS) == set(PHASE)


@pytest.mark.parametrize("kind", list(SPECS))
def test_fault_gets_the_correct_reaction(cell, kind):
    r = drill(cell, parse_inject(SPECS[kind]))
    assert problems(r) == [], r
    assert r.injected_at_s <= r.detected_at_s <= r.stopped_at_s
    assert r.state == "FAULT" and r.reset_state == "DISABLED"
    expected_kind = {"vacuum_loss": "vacuum_loss", "camera_fail": "camera", "corrupt_frame": "camera",
                     "stale_frame": "camera"}.get(kind, "chuck" if kind.startswith("chuck") else "bus")
    assert r.fault_kind == expected_kind
    if kind in CAMERA_KINDS:  # found at the capture aimed at (stale_frame: the verify capture, after one plan
        # from the good acquire frame), never planned from
        assert r.plans_after_injection == GOOD_PLANS.get(kind, 0) and r.reaction == "hold"
        assert r.latched_in == LATCH_STATE[kind]
    else:
        assert r.reaction == "quick_stop"
        assert r.stopped_at_s - r.detected_at_s <= 3 * r.heartbeat_period_s
    if kind == "vacuum_loss":
        assert r.chuck_commanded == "grip"
    # the drill injects while the part is carried: every kind takes effect at once
    assert r.injected_at_s <= r.effective_at_s <= r.detected_at_s
    assert r.detect_latency_s == pytest.approx(r.detected_at_s - r.effective_at_s)


@pytest.mark.parametrize("kind", ["vacuum_loss", "camera_fail"])
def test_the_next_cycle_assembles_right_after_the_drill(cell, kind):
    """The operator's reset and clearing leave a cell that assembles (after a vacuum loss the
    grip stayed commanded with nothing in the tool: the next grip failed at 6 kPa)."""
    r = drill(cell, parse_inject(SPECS[kind]))
    assert problems(r) == [], r
    row = run_cycle(cell)
    assert row["fault"] is None and row["outcome"] == "done" and row["ok"], row


def test_cell_assembles_again_after_the_drills(cell):
    row = run_cycle(cell)
    assert row["fault"] is None and row["outcome"] == "done" and row["ok"], row


def test_reset_refused_while_the_cause_persists(cell):
    ctl, sim = cell.ctl, cell.sim
    if ctl.state.value == "DISABLED":
        ctl.power_on()
    sim.inject(parse_inject("heartbeat_loss:axis=0"))
    assert _wait_state(ctl, "FAULT")
    with pytest.raises(CellFault, match="persists"):
        ctl.reset()
    assert ctl.state.value == "FAULT"
    sim.clear_faults()
    for _ in range(30):
        try:
            assert ctl.reset()["state"] == "DISABLED"
            break
        except CellFault:
            time.sleep(0.1)
    assert ctl.state.value == "DISABLED"
    sim.restore()


def test_a_drive_that_never_boots_refuses_the_cell(tmp_path):
    from ground.config import load_config
    from drivers.interfaces import DriverConfigError
    from sim_backend.sim_cell import SimCell

    # a bus of its own: the module's cell owns the default virtual channel
    config = load_config(portable_config(tmp_path / "sim.toml", overrides={"can": {"channel": "noboot",
                                                                                      "boot_timeout_s": 1.0}}), sim=True)
    with pytest.raises(DriverConfigError, match=r"q1 .*never booted"):
        SimCell(config, never_boot=("q1",))


def _wait_state(ctl, state, timeout=10.0):
    deadline = time.monotonic() + timeout
    while ctl.state.value != state and time.monotonic() < deadline:
        time.sleep(0.01)
    return ctl.state.value == state
