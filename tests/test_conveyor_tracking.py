"""Conveyor tracking's pure parts: the queue's duplicate merge (rollover too), the window rules,
interception of a moving target (hypothesis property tests), belt calibration."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings, strategies as st

from controller.conveyor.belt import BeltFrame, belt_estimate, count_at_time
from controller.conveyor.calibrate import BeltCalibrationError, BeltSighting, fit_belt
from controller.conveyor.intercept import InterceptError, MovingTarget, Obstacle, PickParams, plan_pick
from controller.conveyor.queue import Sighting, merge, prune
from controller.conveyor.window import Window, choose
from controller.kinematics import RotaryDelta
from ground.config import RobotConfig

FRAME = BeltFrame(1.0, 0.0, 40.0)
ROBOT = RobotConfig()
KIN = RotaryDelta.from_config(ROBOT)
PARAMS = PickParams(approach_mm=30.0, lift_mm=50.0, grip_s=0.035, track_s=0.05, release_s=0.035, cruise_z=-1740.0,
                    fixture=(0.0, 550.0, 0.0, 0.0), table_z=-1800.0, clearance_mm=10.0)


def sight(label, x, y, yaw, count, t=0.0):
    return Sighting(label, x, y, yaw, count, t, 60.0, 20.0)


# ---------------------------------------------------------------- queue
def test_a_part_seen_in_two_frames_is_one_entry():
    q, merged, nid = merge((), [sight("gear6", -400.0, 20.0, 30.0, 1000), sight("bracket", -700.0, -50.0, 10.0, 1000)],
                           FRAME, 0)
    assert len(q) == 2 and merged == 0
    # 200 mm later (8000 counts): both moved 200 mm along +x; a new one upstream
    q, merged, nid = merge(q, [sight("gear6", -200.6, 20.3, 30.5, 9000), sight("bracket", -499.0, -50.0, 9.0, 9000),
                               sight("gear6", -700.0, 100.0, 200.0, 9000)], FRAME, nid)
    assert merged == 2 and len(q) == 3 and nid == 3
    g = next(e for e in q if e.id == 0)
    assert g.seen == 2 and g.at(FRAME, 9000)[0] == pytest.approx(-200.3, abs=0.01)


def test_same_place_other_label_or_turned_is_another_part():
    q, _, nid = merge((), [sight("gear6", -400.0, 20.0, 30.0, 0)], FRAME, 0)
    q2, merged, _ = merge(q, [sight("bracket", -200.0, 20.0, 30.0, 8000)], FRAME, nid)
    assert merged == 0 and len(q2) == 2
    q3, merged, _ = merge(q, [sight("gear6", -200.0, 20.0, 120.0, 8000)], FRAME, nid)
    assert merged == 0 and len(q3) == 2


def test_merge_across_the_counter_rollover():
    rng = 1 << 16
    frame = BeltFrame(1.0, 0.0, 40.0, range_counts=rng)
    q, _, nid = merge((), [sight("gear6", -400.0, 0.0, 0.0, rng - 4000)], frame, 0)
    q, merged, _ = merge(q, [sight("gear6", -200.0, 0.0, 0.0, 4000)], frame, nid)  # 8000 counts on, wrapped
    assert merged == 1 and len(q) == 1


def test_a_late_frame_of_a_part_being_picked_adds_no_phantom():
    from dataclasses import replace

    q, _, nid = merge((), [sight("gear6", -400.0, 0.0, 0.0, 0, t=1.0)], FRAME, 0)
    q = (replace(q[0], state="picked"),)
    # exposed before the pick, recognised after it: the same part, no new entry
    q2, merged, _ = merge(q, [sight("gear6", -200.0, 0.0, 0.0, 8000, t=1.5)], FRAME, nid)
    assert merged == 1 and len(q2) == 1 and q2[0].state == "picked" and q2[0].x == -400.0
    # one elsewhere on the belt is another part
    q3, merged, _ = merge(q, [sight("gear6", -300.0, 0.0, 0.0, 8000, t=2.5)], FRAME, nid)
    assert merged == 0 and len(q3) == 2


def test_prune_drops_done_and_gone():
    q, _, _ = merge((), [sight("gear6", 0.0, 0.0, 0.0, 0), sight("gear6", 900.0, 0.0, 0.0, 0)], FRAME, 0)
    assert [e.id for e in prune(q, FRAME, 0, beyond_mm=800.0)] == [0]


def test_belt_estimate_and_exposure_count():
    hist = [(t, int(round(1000 + 12000 * t))) for t in np.arange(0.0, 0.2, 0.002)]
    est = belt_estimate(hist, 0.2)
    assert est.counts_per_s == pytest.approx(12000, rel=1e-3)
    assert est.count == pytest.approx(1000 + 12000 * 0.2, abs=2)
    assert count_at_time(hist, 0.1011) == pytest.approx(1000 + 12000 * 0.1011, abs=1)


# ---------------------------------------------------------------- window
def _plan_fn(speed):
    def plan(e):
        return plan_pick(ROBOT, (0.0, 550.0, -1740.0, 0.0),
                         MovingTarget(e.x, e.y, 0.0, speed, 0.0, -1780.0, e.yaw_deg, 1, 60.0, 20.0), PARAMS, kin=KIN)
    return plan


def test_window_rules():
    w = Window(-450.0, 450.0)
    q, _, _ = merge((), [sight("gear6", -200.0, 0.0, 0.0, 0), sight("gear6", 100.0, 50.0, 0.0, 0),
                         sight("gear6", 500.0, 0.0, 0.0, 0), sight("gear6", 380.0, 0.0, 0.0, 0),
                         sight("flange", 200.0, 0.0, 0.0, 0)], FRAME, 0)
    c = choose(q, ["gear6"], FRAME, w, lambda e: e.x, 300.0, _plan_fn(300.0), 0.3)
    # 500: already past; 380: would leave before it is lifted; 100 leaves first among the rest
    assert {m[0]: m[1] for m in c.missed} == {2: "left_window", 3: "left_window"}
    assert c.entry.id == 1 and c.plan is not None
    # only one upstream: wait until it has come
    q, _, _ = merge((), [sight("gear6", -900.0, 0.0, 0.0, 0)], FRAME, 0)
    c = choose(q, ["gear6"], FRAME, w, lambda e: e.x, 300.0, _plan_fn(300.0), 0.3)
    assert c.entry.id == 0 and c.plan is None and c.wait_s == pytest.approx((900 - 450) / 300 - 0.3, abs=0.01)


def test_a_grip_on_the_upstream_edge_waits_until_it_falls_inside():
    """The planned grip must lie inside the window by a margin: one that would land on the upstream
    edge itself (where the world's truth may put it a hair outside) is not chased yet."""
    from controller.conveyor.window import EDGE_MARGIN_MM

    w = Window(-450.0, 450.0)
    plan = _plan_fn(300.0)
    probe = merge((), [sight("gear6", -500.0, 0.0, 0.0, 0)], FRAME, 0)[0]
    grip_at = plan(probe[0]).grip_at_s
    for offset, chosen in ((0.0, False), (EDGE_MARGIN_MM + 1.0, True)):
        x = -450.0 - 300.0 * grip_at + offset  # the grip falls on the edge, or inside it
        q, _, _ = merge((), [sight("gear6", x, 0.0, 0.0, 0)], FRAME, 0)
        c = choose(q, ["gear6"], FRAME, w, lambda e: e.x, 300.0, plan, 0.3)
        assert (c.plan is not None) == chosen and not c.missed


def test_a_part_whose_plan_collides_stays_queued_and_says_with_what():
    w = Window(-450.0, 450.0)
    q, _, _ = merge((), [sight("gear6", 0.0, 0.0, 0.0, 0)], FRAME, 0)

    def plan(e):
        raise InterceptError("end_effector hits flange #3 at t=0.21 s", "collision")

    c = choose(q, ["gear6"], FRAME, w, lambda e: e.x, 300.0, plan, 0.3)
    assert c.plan is None and not c.missed and c.blocked == ((0, "end_effector hits flange #3 at t=0.21 s"),)


def test_an_unreachable_part_is_missed_with_its_reason():
    w = Window(-450.0, 450.0)
    q, _, _ = merge((), [sight("gear6", 0.0, -1500.0, 0.0, 0)], FRAME, 0)
    c = choose(q, ["gear6"], FRAME, w, lambda e: e.x, 300.0, _plan_fn(300.0), 0.3)
    assert c.entry is None and c.missed[0][1] == "unreachable"


# ---------------------------------------------------------------- interception (property tests)
@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(x=st.floats(-400.0, 100.0), y=st.floats(-180.0, 180.0), yaw=st.floats(0.0, 360.0),
       speed=st.sampled_from([100.0, 200.0, 300.0, 500.0]), direction=st.floats(-30.0, 30.0))
def test_interception_meets_the_moving_part(x, y, yaw, speed, direction):
    ux, uy = math.cos(math.radians(direction)), math.sin(math.radians(direction))
    target = MovingTarget(x, y, 0.0, speed * ux, speed * uy, -1780.0, yaw, 1, 60.0, 20.0)
    plan = plan_pick(ROBOT, (0.0, 550.0, -1740.0, 0.0), target, PARAMS, kin=KIN)
    grip = plan.segment("grip")
    i = (plan.t >= grip.t_start) & (plan.t <= plan.segment("lift").t_start)
    gx, gy = target.at(plan.t[i])
    # riding with the part through the grip: at its grip point, on its top, turned as it is
    assert np.abs(plan.xyz[i, 0] - gx).max() < 1e-6 and np.abs(plan.xyz[i, 1] - gy).max() < 1e-6
    assert np.allclose(plan.xyz[i, 2], -1780.0)
    assert abs(((plan.yaw[i] - yaw + 180.0) % 360.0) - 180.0).max() < 1e-6
    # velocity matched at the grip: the TCP's velocity is the belt's
    k = int(np.argmax(i))
    v = (plan.xyz[k + 1, :2] - plan.xyz[k, :2]) / ROBOT.control_period_s
    assert np.allclose(v, [speed * ux, speed * uy], atol=1e-6)
    # the first segment arrives where the part is after T
    ax, ay = target.at(plan.intercept_s)
    assert plan.segment("intercept").t_end == pytest.approx(plan.intercept_s)
    assert plan.grip_pose[0] == pytest.approx(float(target.at(plan.grip_at_s)[0]))
    assert abs(plan.xyz[int(round(plan.intercept_s / 0.002)), 0] - ax) < speed * 0.002 + 1e-6
    # placed centred on the fixture at its yaw (the grip point is the centroid here)
    assert plan.place_pose[:2] == pytest.approx((0.0, 550.0))
    assert abs(((plan.place_pose[3] - plan.grip_pose[3]) - (0.0 - yaw) + 180.0) % 360.0 - 180.0) < 1e-6
    assert np.isfinite(plan.q).all() and plan.duration_s < 2.0


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(x=st.floats(-400.0, 100.0), yaw=st.floats(0.0, 360.0), speed=st.sampled_from([100.0, 300.0, 500.0]))
@example(x=-294.29366514191963, yaw=0.0, speed=300.0)  # ruckig's "error in step 2" on the transfer at 1.0-0.99
def test_the_vertical_moves_blend_into_the_ruckig_segments(x, yaw, speed):
    """No stop between the intercept and the descent, the lift and the transfer, the transfer and the
    place: the TCP arrives over the part already descending and leaves it already rising, riding with
    it in x-y, and its velocity never jumps (within the TCP's acceleration limit per period)."""
    target = MovingTarget(x, 0.0, 0.0, speed, 0.0, -1780.0, yaw, 1, 60.0, 20.0)
    plan = plan_pick(ROBOT, (0.0, 550.0, -1740.0, 0.0), target, PARAMS, kin=KIN)
    dt = ROBOT.control_period_s
    v = np.diff(plan.xyz, axis=0) / dt
    assert np.abs(np.diff(v, axis=0)).max() / dt <= ROBOT.tcp_acc_max * 1.05
    first = lambda name: int(np.searchsorted(plan.t, plan.segment(name).t_start))  # noqa: E731
    for name, sign in (("descend", -1.0), ("transfer", 1.0), ("place", -1.0)):
        assert sign * v[first(name), 2] > 50.0, name  # mm/s: moving through the junction, not at rest
    k = first("descend")
    assert v[k, 0] == pytest.approx(speed, abs=1e-6)
    # the approach's last half and the lift's first half ride with the part, over its top
    assert -1780.0 < plan.xyz[k, 2] <= -1780.0 + PARAMS.approach_mm / 2.0
    lifted = first("transfer")
    half = -1780.0 + PARAMS.lift_mm / 2.0
    assert half - v[lifted - 1, 2] * dt - 1e-6 <= plan.xyz[lifted - 1, 2] <= half + 1e-6
    assert plan.xyz[lifted - 1, 0] == pytest.approx(float(target.at(plan.t[lifted - 1])[0]), abs=1e-6)


def test_picks_chain_from_release_to_release():
    """A pick planned ``to_release`` ends at rest on the fixture, the part just let go; the next one,
    planned ``from_release`` from there, first rises straight off it and only then turns to the
    belt: no retract to rest above the fixture in between, no jump at the junction."""
    dt = ROBOT.control_period_s
    first = plan_pick(ROBOT, (0.0, 550.0, -1740.0, 0.0), MovingTarget(-300.0, 0.0, 0.0, 300.0, 0.0, -1780.0, 0.0,
                      1, 60.0, 20.0), PARAMS, kin=KIN, to_release=True)
    assert first.segments[-1].name == "release" and first.end_state == pytest.approx(first.place_pose)
    assert np.allclose(first.xyz[-3:], first.xyz[-1])  # at rest: the release's dwell
    after = plan_pick(ROBOT, first.end_state, MovingTarget(-100.0, 50.0, 0.0, 300.0, 0.0, -1780.0, 40.0, 1, 60.0,
                      20.0), PARAMS, kin=KIN, from_release=True, to_release=True)
    leave = after.segment("leave")
    assert after.segments[0] is leave and after.segment("intercept").t_start == pytest.approx(leave.t_end)
    assert after.xyz[0] == pytest.approx(first.xyz[-1], abs=1e-6)
    rising = after.t < leave.t_end
    assert np.allclose(after.xyz[rising, :2], first.xyz[-1, :2])  # straight up off the placed part
    assert np.all(np.diff(after.xyz[rising, 2]) > 0)
    k = int(np.searchsorted(after.t, leave.t_end))
    assert (after.xyz[k, 2] - after.xyz[k - 1, 2]) / dt > 50.0  # still rising into the intercept
    v = np.diff(after.xyz, axis=0) / dt
    assert np.abs(np.diff(v, axis=0)).max() / dt <= ROBOT.tcp_acc_max * 1.05
    # the intercept (from the leave's end) meets the part's grip point
    grip = after.segment("grip")
    i = (after.t >= grip.t_start) & (after.t < grip.t_end)
    assert np.allclose(after.xyz[i, 0], -100.0 + 300.0 * after.t[i]) and np.allclose(after.xyz[i, 1], 50.0)


def test_leaving_the_fixture_checks_the_part_placed_there():
    """The part released on the fixture before is an obstacle from a chained pick's first sample:
    the plan as made clears it; the same plan dragged sideways through it is refused."""
    from dataclasses import replace

    from controller.conveyor.intercept import first_hit

    start = (0.0, 550.0, -1780.0, 0.0)  # a 20 mm part just released on the fixture
    target = MovingTarget(-200.0, 0.0, 0.0, 300.0, 0.0, -1780.0, 0.0, 1, 60.0, 20.0)
    plan = plan_pick(ROBOT, start, target, PARAMS, kin=KIN, from_release=True, to_release=True)
    assert first_hit(plan, target, PARAMS, (), KIN) is None
    xyz = plan.xyz.copy()
    early = (plan.t > 0.0) & (plan.t < plan.segment("intercept").t_start + 0.05)
    xyz[early, 2] = -1790.0  # 10 mm into the placed part while moving off it
    hit = first_hit(replace(plan, xyz=xyz), target, PARAMS, (), KIN)
    assert hit is not None and "the placed part" in hit


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(gap=st.floats(60.0, 400.0), lateral=st.floats(-150.0, 150.0))
def test_validation_against_moving_cylinders(gap, lateral):
    """A plan is returned only when no sample brings the chuck or the carried part into another part
    on the belt: checked here again, sample by sample, in the robot frame."""
    target = MovingTarget(-200.0, 0.0, 0.0, 300.0, 0.0, -1780.0, 0.0, 1, 60.0, 20.0)
    other = Obstacle("neighbour", -200.0 - gap, lateral, 70.0, -1800.0, -1770.0, 0.0, 300.0, 0.0)
    try:
        plan = plan_pick(ROBOT, (0.0, 550.0, -1740.0, 0.0), target, PARAMS, [other], kin=KIN)
    except InterceptError as exc:
        assert exc.kind == "collision"
        return
    ox = other.x + other.vx * plan.t
    d = np.hypot(plan.xyz[:, 0] - ox, plan.xyz[:, 1] - other.y)
    ee_low = plan.xyz[:, 2]
    low = np.where(plan.grip, ee_low - target.height_mm, ee_low)
    reach = np.where(plan.grip, np.maximum(40.0, target.radius_mm), 40.0) + other.radius_mm + PARAMS.clearance_mm
    assert not np.any((d < reach - 1e-6) & (low < other.z_hi - 1e-6))


def test_a_neighbour_at_the_belts_spacing_does_not_block_the_pick():
    """Parts may arrive closer than the clearance (the sim: 10 mm apart): riding with the
    part and lifting it straight up in the belt's frame keeps that distance, so the pick is valid;
    a neighbour overlapping the carried part's footprint is still refused."""
    target = MovingTarget(-200.0, 0.0, 0.0, 300.0, 0.0, -1780.0, 0.0, 1, 52.0, 20.0)
    behind = lambda gap: Obstacle("bracket", -200.0 - 52.0 - 70.0 - gap, 0.0, 70.0, -1800.0, -1788.0,  # noqa: E731
                                  0.0, 300.0, 0.0)
    plan = plan_pick(ROBOT, (0.0, 550.0, -1740.0, 0.0), target, PARAMS, [behind(4.0)], kin=KIN)
    assert plan.grip.any()
    with pytest.raises(InterceptError) as e:
        plan_pick(ROBOT, (0.0, 550.0, -1740.0, 0.0), target, PARAMS, [behind(-5.0)], kin=KIN)
    assert e.value.kind == "collision"


def test_fixed_obstacle_in_the_way_is_refused():
    target = MovingTarget(-200.0, 0.0, 0.0, 300.0, 0.0, -1780.0, 0.0, 1, 60.0, 20.0)
    post = Obstacle("post", 0.0, 300.0, 60.0, -1800.0, -1500.0)  # fixed, tall, on the way to the fixture
    with pytest.raises(InterceptError) as e:
        plan_pick(ROBOT, (-300.0, 0.0, -1740.0, 0.0), target, PARAMS, [post], kin=KIN)
    assert e.value.kind == "collision" and "post" in str(e.value)


def test_a_plan_over_the_limits_is_slowed_only_where_and_as_far_as_needed():
    """Arm joints of a third of their acceleration (the planner plans in Cartesian space and does
    not see them), a short intercept from over the belt and a long transfer to the fixture: only
    the transfer exceeds the joint limits and only it is slowed; the plan keeps within every limit
    (limit_ratio <= 1) and takes no longer than the fixed x0.75 step of the whole plan would."""
    from controller.conveyor.intercept import per_axis_shares
    from controller.planning.timing import Limits, limit_ratio

    weak = ROBOT.model_copy(update={"joint_acc_max_deg_s2": [7000.0, 7000.0, 7000.0, 30000.0]})
    start = (-250.0, 0.0, -1740.0, 0.0)
    target = MovingTarget(-200.0, 0.0, 0.0, 300.0, 0.0, -1780.0, 0.0, 1, 60.0, 20.0)
    free = plan_pick(ROBOT, start, target, PARAMS, kin=KIN)
    slowed = plan_pick(weak, start, target, PARAMS, kin=KIN)
    assert free.slowdowns == 0 and slowed.slowdowns >= 1
    assert limit_ratio(free.xyz, free.q, Limits.of(weak)) > 1.0
    assert limit_ratio(slowed.xyz, slowed.q, Limits.of(weak)) <= 1.0
    seg = lambda plan, name: plan.segment(name).t_end - plan.segment(name).t_start  # noqa: E731
    for name in ("intercept", "descend", "grip", "lift", "place"):
        assert seg(slowed, name) == pytest.approx(seg(free, name), abs=1e-9), name
    assert seg(slowed, "transfer") > seg(free, "transfer")
    # the old policy: every axis 0.55 of the limits, the whole plan x0.75 until it passes
    share = 0.55
    while (old := plan_pick(weak, start, target, PARAMS, kin=KIN, shares=per_axis_shares(share))).slowdowns:
        share *= 0.75
    assert slowed.duration_s <= old.duration_s


# ---------------------------------------------------------------- calibration
def test_calibration_recovers_scale_and_direction():
    rng = np.random.default_rng(0)
    k, deg = -37.5, 12.0
    u = np.array([math.cos(math.radians(deg)), math.sin(math.radians(deg))])
    p0 = np.array([-400.0, 30.0])
    sightings = [BeltSighting(5000 + k * s, *(p0 + s * u + rng.normal(0, 0.2, 2)), t) for t, s in
                 enumerate([0.0, 150.0, 300.0, 450.0])]
    cal = fit_belt(sightings)
    assert cal.counts_per_mm == pytest.approx(k, rel=2e-3)
    assert cal.direction_deg == pytest.approx(deg, abs=0.1)
    assert cal.rms_residual_mm < 0.5 and len(cal.residuals_mm) == 4


def test_calibration_needs_travel():
    with pytest.raises(BeltCalibrationError, match="at least 2"):
        fit_belt([BeltSighting(0, 0, 0, 0)])
    with pytest.raises(BeltCalibrationError, match="did not change"):
        fit_belt([BeltSighting(0, 0, 0, 0), BeltSighting(0, 100, 0, 1)])


# ---------------------------------------------------------------- latency and the bus's pace
def test_setpoint_lag_from_the_drives_own_readings():
    from controller.conveyor.tracker import setpoint_lag

    v = np.array([0.0, 5.0, 100.0, 200.0, 300.0, 200.0, 100.0, 50.0])
    samples = np.column_stack([v, v * 0.0015])  # the motors 1.5 ms behind their demand
    assert setpoint_lag(samples, 0.002) == pytest.approx(0.0035)
    assert setpoint_lag(np.zeros((4, 2)), 0.002) == pytest.approx(0.002)  # nothing moved: one period


def test_sync_rate_follows_a_slowed_bus_loop():
    from types import SimpleNamespace

    from controller.conveyor.tracker import SyncRate, next_row_time

    rate = SyncRate(0.002)
    for k in range(20):  # the loop sends a SYNC every 3 ms instead of 2
        rate.feed(SimpleNamespace(timestamp_s=0.06 * k, cycle=20 * k))
    assert rate.period == pytest.approx(0.003, rel=0.01)
    assert next_row_time(SimpleNamespace(timestamp_s=1.0, queued=9), rate.period) == pytest.approx(1.03, rel=1e-3)
