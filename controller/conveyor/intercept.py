"""Interception of a part on the moving belt: plan, time with ruckig, validate in the belt's frame.

One pick is a chain of segments (ruckig's community build has no intermediate waypoints: each
segment starts in the state the last one ended in; the vertical moves are halves of rest-to-rest
profiles, joined to the ruckig segments at their peak velocity, so that nothing stops between):

0. ``leave`` (a pick chained after the last one's release, ``from_release``): the first half of
   the retract, straight up off the part just placed, handing over to the intercept still rising.
1. ``intercept``: multi-DOF ruckig (x, y, z, yaw) to half of ``approach_mm`` above the part's grip
   point where the part will be at T, arriving with the belt's velocity and the descent's peak
   velocity; T is found by iterating T <- duration(T).
2. ``descend``, ``grip``, ``lift``: in the belt's frame (the TCP moves with the part in x-y): the
   descent's last half onto the part's top, the chuck's grip time plus ``track_s`` riding along,
   the first half of a ``lift_mm`` lift.
3. ``transfer``: ruckig from the lift (at belt velocity, rising) to half of ``approach_mm`` above
   the fixture, descending, the tool turned so that the part lands at the fixture's yaw, centred.
4. ``place``, ``release``, ``retract``: the place's last half onto the fixture, the chuck's
   release time, up to the cruise height at rest (``to_release``: no retract, the plan ends at
   rest on the fixture and the next pick's ``leave`` takes it up).

The sampled path (at the control period) is validated: IK of every sample inside the joint
limits and the conditioning bound, the joint and TCP derivative limits (else each segment over
them is slowed by the ratio it exceeds them by and the pick planned again; ``Shares``), and collisions of the chuck, the platform
and the carried part against the other parts on the belt as moving cylinders (checked in the
belt's frame, where they stand still) and against the fixed obstacles. ``track`` (0..1) per
sample says how much of the live belt correction the executor adds (0 far from the belt, 1
while riding with the part; smooth in between). Units mm, deg, s; t = 0 at the plan's start.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from controller.cycle import fold_yaw
from controller.kinematics import RotaryDelta
from controller.planning.collision import Solids, collision_matrix, robot_movers
from controller.planning.planner import Segment
from controller.planning.profiles import ProfileMaker
from controller.conveyor.moves import (MAX_SLOWDOWNS, SLOW_MARGIN, HalfProfile, InterceptError, Shares,
                                       cart_limits, move_limits, per_axis_shares, ruckig_segment, sample_segment)
from controller.planning.timing import Limits, limit_ratio, step_limit_ratios
from ground.config import RobotConfig

__all__ = ["HalfProfile", "InterceptError", "MovingTarget", "Obstacle", "PickParams", "PickPlan", "Shares",
           "cart_limits", "first_hit", "move_limits", "nearest_yaw", "per_axis_shares", "plan_pick",
           "ruckig_segment", "sample_segment"]

#: T <- duration(T) iterations at most, and the agreement sought (s)
MAX_ITERATIONS = 20
T_TOLERANCE_S = 1e-4
@dataclass(frozen=True)
class MovingTarget:
    """A part on the belt: grip point (x, y) at plan time ``t_ref`` moving at (vx, vy) mm/s; its top
    z, yaw (deg), symmetry; the centroid's offset from the grip point (mm, robot frame)."""

    x: float
    y: float
    t_ref: float
    vx: float
    vy: float
    top_z: float
    yaw_deg: float
    symmetry: int = 1
    radius_mm: float = 50.0
    height_mm: float = 20.0
    centroid_dx: float = 0.0
    centroid_dy: float = 0.0

    def at(self, t) -> tuple[np.ndarray, np.ndarray]:
        """Grip point (x, y) at plan times t."""
        t = np.asarray(t, dtype=float)
        return self.x + self.vx * (t - self.t_ref), self.y + self.vy * (t - self.t_ref)


@dataclass(frozen=True)
class Obstacle:
    """A cylinder: (x, y) at plan time ``t_ref``, moving at (vx, vy) (0 for a fixed one), radius, z range."""

    label: str
    x: float
    y: float
    radius_mm: float
    z_lo: float
    z_hi: float
    t_ref: float = 0.0
    vx: float = 0.0
    vy: float = 0.0


@dataclass(frozen=True)
class PickParams:
    """The pick's geometry: approach and lift heights, dwell times, cruise height, fixture."""

    approach_mm: float
    lift_mm: float
    grip_s: float
    track_s: float
    release_s: float
    cruise_z: float
    fixture: tuple[float, float, float, float]  # x, y, yaw_deg, height_mm (of what the part is set onto)
    table_z: float
    clearance_mm: float
    ee_radius_mm: float = 40.0
    ee_length_mm: float = 100.0


@dataclass(frozen=True)
class PickPlan:
    """A timed, validated pick sampled at the control period (t from 0)."""

    t: np.ndarray
    xyz: np.ndarray
    yaw: np.ndarray
    q: np.ndarray
    grip: np.ndarray  # chuck holds the part
    track: np.ndarray  # weight of the live belt correction
    segments: tuple[Segment, ...]
    intercept_s: float  # T: the first segment's duration
    iterations: int
    grip_at_s: float  # the TCP reaches the part's top (the chuck is commanded here)
    release_at_s: float
    grip_pose: tuple[float, float, float, float]  # predicted x, y, z, yaw at the grip
    place_pose: tuple[float, float, float, float]
    slowdowns: int = 0
    end_state: tuple[float, float, float, float] = field(default=(0.0, 0.0, 0.0, 0.0))

    @property
    def duration_s(self) -> float:
        return float(self.t[-1]) if len(self.t) else 0.0

    def segment(self, name: str) -> Segment:
        return next(s for s in self.segments if s.name == name)


def nearest_yaw(current: float, part_yaw: float, symmetry: int) -> float:
    """The tool yaw (deg) nearest ``current`` that lines up with a part at ``part_yaw`` of symmetry k."""
    return current + fold_yaw(part_yaw - current, symmetry)


def plan_pick(robot: RobotConfig, start: tuple[float, float, float, float], target: MovingTarget,
              params: PickParams, obstacles: Sequence[Obstacle] = (), kin: RotaryDelta | None = None,
              lim: Limits | None = None, from_release: bool = False, to_release: bool = False,
              shares: Shares | None = None) -> PickPlan:
    """The pick of ``target`` from ``start`` (x, y, z, yaw at rest at t = 0); InterceptError when
    none is valid (see the module docstring). ``from_release``: ``start`` is where the last pick
    released its part on the fixture; the plan rises off it (``leave``: the first half of the
    retract) straight into the intercept. ``to_release``: the plan ends at rest after the release,
    on the fixture (the next pick, or ``retract_move``, takes it up). ``shares``: how much of the
    limits to plan with at first (default ``Shares()``); a segment whose plan still exceeds the
    joint or TCP limits is slowed by the ratio it exceeds them by, the others keep their pace."""
    kin = kin or RotaryDelta.from_config(robot)
    lim = lim or Limits.of(robot)
    shares = shares or Shares()
    for slowdown in range(MAX_SLOWDOWNS + 1):
        plan = _plan_once(robot, start, target, params, shares, lim.period_s, from_release, to_release)
        problem = _check(plan, kin, lim, target, params, obstacles)
        if problem is None:
            return PickPlan(**{**plan.__dict__, "slowdowns": slowdown})
        if problem.kind != "limits":
            raise problem
        shares = _slow_down(shares, plan, lim)
    raise problem


def _slow_down(shares: Shares, plan: PickPlan, lim: Limits) -> Shares:
    """``shares`` with each segment over the limits slowed by the ratio it exceeds them by: the
    ruckig moves each on its own, the vertical moves together (one profile for all of them)."""
    starts = np.searchsorted(plan.t, [s.t_start for s in plan.segments])
    ratios = step_limit_ratios(plan.xyz, plan.q, starts, lim)
    worst: dict[str, float] = {}
    for seg, r in zip(plan.segments, ratios):
        name = seg.name if seg.name in ("intercept", "transfer") else "vertical"
        worst[name] = max(worst.get(name, 0.0), float(r))
    over = {name: r for name, r in worst.items() if r > 1.0}
    if not over:  # a difference across a junction: slow both ruckig moves a little
        over = {"intercept": SLOW_MARGIN, "transfer": SLOW_MARGIN}
    for name, r in over.items():
        shares = shares.slowed(name, r * SLOW_MARGIN)
    return shares


def _plan_once(robot: RobotConfig, start, target: MovingTarget, p: PickParams, shares: Shares, dt: float,
               from_release: bool = False, to_release: bool = False) -> PickPlan:
    sx, sy, sz, syaw = start
    v_belt = (target.vx, target.vy)
    yaw_g = nearest_yaw(syaw, target.yaw_deg, target.symmetry)
    if abs(yaw_g) > 300.0:  # keep the yaw joint well inside its +-360 deg
        yaw_g -= math.copysign(360.0 / target.symmetry * math.ceil(300.0 / (360.0 / target.symmetry)), yaw_g)
    # the vertical moves are the halves of rest-to-rest profiles over their whole height, joined to the
    # ruckig segments at the half's peak velocity: the descent's and the place's last half, the lift's first
    maker = ProfileMaker()
    kz = shares.k("vertical")
    zv, za, zj = (robot.tcp_speed_max * shares.vertical / kz, robot.tcp_acc_max * shares.vertical / kz ** 2,
                  robot.tcp_jerk_max * shares.vertical / kz ** 3)
    down = HalfProfile.of(maker.rest_to_rest(target.top_z + p.approach_mm, target.top_z, zv, za, zj), last=True)
    up = HalfProfile.of(maker.rest_to_rest(target.top_z, target.top_z + p.lift_mm, zv, za, zj), last=False)
    place_z = p.table_z + p.fixture[3] + target.height_mm
    settle = HalfProfile.of(maker.rest_to_rest(place_z + p.approach_mm, place_z, zv, za, zj), last=True)
    approach_z = target.top_z + p.approach_mm / 2.0
    leave = HalfProfile.of(maker.rest_to_rest(sz, sz + p.approach_mm, zv, za, zj), last=False) if from_release \
        else None
    t0 = leave.t_half if leave else 0.0
    s0 = (sx, sy, sz + p.approach_mm / 2.0, syaw) if leave else (sx, sy, sz, syaw)
    v0 = (0.0, 0.0, leave.v_half, 0.0) if leave else (0.0,) * 4
    # 1. intercept: iterate T on the part's predicted pose at T
    big_t, iterations, traj = 0.3, 0, None
    for iterations in range(1, MAX_ITERATIONS + 1):
        gx, gy = target.at(t0 + big_t)
        limits = move_limits(robot, shares, "intercept", (float(gx) - sx, float(gy) - sy),
                             max(abs(down.v_half), abs(v0[2])))
        traj = ruckig_segment(s0, v0, (float(gx), float(gy), approach_z, yaw_g),
                              (v_belt[0], v_belt[1], down.v_half, 0.0), limits)
        new_t = float(traj.duration)
        if abs(new_t - big_t) < T_TOLERANCE_S:
            big_t = new_t
            break
        big_t = 0.5 * (big_t + new_t) if iterations > 8 else new_t  # damped once it oscillates
    else:
        raise InterceptError("the interception time does not converge (the belt outruns the robot?)", "limits")
    big_t = float(traj.duration)
    lift_z = target.top_z + p.lift_mm / 2.0
    # 3. transfer from the lift's top (still rising, at belt velocity) to the place's approach
    fx, fy, fyaw, fh = p.fixture
    turn = fold_yaw(fyaw - target.yaw_deg, target.symmetry)
    c, s = math.cos(math.radians(turn)), math.sin(math.radians(turn))
    # the grip point sits at -centroid offset from the centroid: turned with the tool, it lands there
    px = fx - (c * target.centroid_dx - s * target.centroid_dy)
    py = fy - (s * target.centroid_dx + c * target.centroid_dy)
    place_z = p.table_z + fh + target.height_mm
    t_desc = t0 + big_t
    t_grip = t_desc + down.t_half
    t_lift = t_grip + p.grip_s + p.track_s
    t_lifted = t_lift + up.t_half
    lx, ly = target.at(t_lifted)
    transfer = ruckig_segment((float(lx), float(ly), lift_z, yaw_g), (v_belt[0], v_belt[1], up.v_half, 0.0),
                              (px, py, place_z + p.approach_mm / 2.0, yaw_g + turn), (0.0, 0.0, settle.v_half, 0.0),
                              move_limits(robot, shares, "transfer", (px - float(lx), py - float(ly)),
                                          max(abs(up.v_half), abs(settle.v_half))))
    t_place = t_lifted + float(transfer.duration)
    t_release = t_place + settle.t_half
    t_retract = t_release + p.release_s
    cruise = max(p.cruise_z, place_z + p.approach_mm)
    back = maker.rest_to_rest(place_z, cruise, zv, za, zj)
    t_end = t_retract if to_release else t_retract + back.duration
    segments = ((Segment("leave", 0.0, t0),) if leave else ()) + (
                Segment("intercept", t0, t_desc), Segment("descend", t_desc, t_grip),
                Segment("grip", t_grip, t_lift), Segment("lift", t_lift, t_lifted),
                Segment("transfer", t_lifted, t_place), Segment("place", t_place, t_release),
                Segment("release", t_release, t_retract)) + (
                () if to_release else (Segment("retract", t_retract, t_end),))
    n = int(math.ceil(t_end / dt - 1e-9)) + 1
    t = np.arange(n) * dt
    out = np.empty((n, 4))
    track = np.zeros(n)
    for seg in segments:
        m = (t >= seg.t_start) & ((t < seg.t_end) if seg is not segments[-1] else True)  # (the last runs to the grid's end)
        if not m.any():
            continue
        tau = t[m] - seg.t_start
        name = seg.name
        if name == "leave":
            out[m, 0], out[m, 1], out[m, 3] = sx, sy, syaw
            out[m, 2] = leave.position(tau)
        elif name == "intercept":
            out[m] = sample_segment(traj, tau)
            track[m] = _smoothstep(tau / max(big_t, 1e-9))
        elif name in ("descend", "grip", "lift"):
            gx, gy = target.at(t[m])
            out[m, 0], out[m, 1], out[m, 3] = gx, gy, yaw_g
            out[m, 2] = down.position(tau) if name == "descend" else (
                target.top_z if name == "grip" else up.position(tau))
            track[m] = 1.0
        elif name == "transfer":
            out[m] = sample_segment(transfer, tau)
            track[m] = 1.0 - _smoothstep(tau / max(float(transfer.duration), 1e-9))
        else:
            out[m, 0], out[m, 1], out[m, 3] = px, py, yaw_g + turn
            out[m, 2] = settle.position(tau) if name == "place" else (
                place_z if name == "release" else back.position(tau))
    grip = (t >= t_grip) & (t < t_release)
    gx0, gy0 = target.at(t_grip)
    return PickPlan(t, out[:, :3].copy(), out[:, 3].copy(), np.zeros((n, 4)), grip, track, segments, big_t,
                    iterations, t_grip, t_release, (float(gx0), float(gy0), target.top_z, yaw_g),
                    (px, py, place_z, yaw_g + turn),
                    end_state=(px, py, place_z if to_release else cruise, yaw_g + turn))


def _smoothstep(x: np.ndarray) -> np.ndarray:
    """0 -> 1 with zero slope and curvature at both ends (quintic)."""
    x = np.clip(x, 0.0, 1.0)
    return x * x * x * (10.0 - 15.0 * x + 6.0 * x * x)


def _check(plan: PickPlan, kin: RotaryDelta, lim: Limits, target: MovingTarget, p: PickParams,
           obstacles: Sequence[Obstacle]) -> InterceptError | None:
    """Fill ``plan.q`` and return the first problem (None: valid)."""
    q = kin.ik_pose(plan.xyz, plan.yaw)
    plan.q[:] = q
    bad = ~np.isfinite(q).all(axis=1)
    at = lambda i: f"at t={plan.t[i]:.2f} s near ({plan.xyz[i, 0]:.0f}, {plan.xyz[i, 1]:.0f}, {plan.xyz[i, 2]:.0f})"  # noqa: E731
    if bad.any():
        return InterceptError(f"out of reach {at(int(np.argmax(bad)))}", "unreachable")
    inside = kin.within_joint_limits(q)
    if not inside.all():
        return InterceptError(f"beyond the joint limits {at(int(np.argmin(inside)))}", "unreachable")
    cond = kin.condition_number_at(plan.xyz, q[:, :3])
    if cond.max() > lim.max_condition:
        return InterceptError(f"poorly conditioned {at(int(np.argmax(cond)))}", "unreachable")
    if limit_ratio(plan.xyz, q, lim) > 1.0:
        return InterceptError("exceeds the joint or TCP limits", "limits")
    hit = first_hit(plan, target, p, obstacles, kin)
    return None if hit is None else InterceptError(hit, "collision")


def first_hit(plan: PickPlan, target: MovingTarget, p: PickParams, obstacles: Sequence[Obstacle],
              kin: RotaryDelta) -> str | None:
    """The first collision of the plan with a moving or fixed cylinder (None: clear)."""
    free = robot_movers(p.ee_radius_mm, p.ee_length_mm, kin.platform_radius, kin.tool_length)
    carrying = robot_movers(p.ee_radius_mm, p.ee_length_mm, kin.platform_radius, kin.tool_length,
                            carried=(target.radius_mm, target.height_mm))
    g = plan.grip
    gripped_before = np.maximum.accumulate(g)
    # riding with the part (grip to the lift's end) the carried part rises straight up in the belt's
    # frame: a neighbour on the belt keeps its distance, which may be the belt's spacing, under the
    # clearance (so for it no clearance then; the fixed obstacles keep theirs)
    ride = g & (plan.t < plan.segment("lift").t_end)
    phases = ((~gripped_before, free), (ride, carrying), (g & ~ride, carrying), (gripped_before & ~g, free))
    cx, cy = target.x + target.centroid_dx, target.y + target.centroid_dy
    the_part = Obstacle("the target", cx, cy, target.radius_mm, target.top_z - target.height_mm, target.top_z,
                        target.t_ref, target.vx, target.vy)
    fx, fy, _, fh = p.fixture
    placed = Obstacle("the placed part", fx, fy, target.radius_mm, p.table_z + fh, p.table_z + fh + target.height_mm)
    # leaving the fixture: the part released there before, its top where the chuck starts (its
    # radius taken as this part's)
    before = (Obstacle("the placed part", plan.xyz[0, 0], plan.xyz[0, 1], target.radius_mm, p.table_z + fh,
                       float(plan.xyz[0, 2])),) if plan.segments[0].name == "leave" else ()
    for k, (mask, movers) in enumerate(phases):
        if not mask.any():
            continue
        idx = np.flatnonzero(mask)
        extra = ((the_part, *before) if k == 0 else ((placed,) if k == 3 else ()))
        for group in _by_velocity((*obstacles, *extra)):
            o0 = group[0]
            # in the frame moving with this group (the belt's, or the fixed one) they stand still
            rel = plan.xyz[idx].copy()
            rel[:, 0] -= o0.vx * plan.t[idx]
            rel[:, 1] -= o0.vy * plan.t[idx]
            riding = k == 1 and (abs(o0.vx) > 1e-9 or abs(o0.vy) > 1e-9)
            rows = [(o.label, o.x - o.vx * o.t_ref, o.y - o.vy * o.t_ref, o.radius_mm, o.z_lo, o.z_hi,
                     0.0 if riding or o.label in ("the target", "the placed part") else p.clearance_mm)
                    for o in group]
            hit = collision_matrix(rel, Solids.of(rows), movers, 0.0 if riding else p.clearance_mm)
            if hit.any():
                i, j, m = np.argwhere(hit)[0]
                return f"{movers.labels[m]} hits {rows[j][0]} at t={plan.t[idx[i]]:.2f} s"
    low = plan.xyz[:, 2] + np.where(plan.grip, -target.height_mm, 0.0) < p.table_z - 1e-6
    if low.any():
        return f"goes below the table at t={plan.t[int(np.argmax(low))]:.2f} s"
    return None


def _by_velocity(obstacles: Sequence[Obstacle]) -> list[list[Obstacle]]:
    groups: dict[tuple[float, float], list[Obstacle]] = {}
    for o in obstacles:
        groups.setdefault((round(o.vx, 6), round(o.vy, 6)), []).append(o)
    return list(groups.values())
