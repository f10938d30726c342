"""The moves a conveyor pick is made of, and how much of the robot's limits they use: per-DOF
(x, y, z, yaw) limits from ``Shares``, time-optimal jerk-limited ruckig segments between states
with velocities, halves of rest-to-rest vertical profiles. Units mm, deg, s."""
from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Sequence

import numpy as np
from ruckig import InputParameter, Result, Ruckig, RuckigError, Trajectory as RuckigTrajectory

from ground.config import RobotConfig
from ground.errors import UserError


class InterceptError(UserError):
    """No valid interception: the reason in a few words (``kind``: unreachable | collision | limits)."""

    def __init__(self, message: str, kind: str = "unreachable") -> None:
        super().__init__(message)
        self.kind = kind


#: how much of the robot's limits a pick plans with at first (``Shares``), how often a segment that
#: still exceeds them may be slowed, and the margin over the ratio it exceeded by
MAX_SLOWDOWNS = 6
SLOW_MARGIN = 1.01
#: the limits' scales (velocity and acceleration, jerk) ruckig_segment tries in turn
RUCKIG_RETRIES = ((1.0, 1.0), (0.999, 0.999), (1.0, 0.98), (1.0, 0.95), (0.99, 0.9), (0.97, 0.8))
#: the yaw's share relative to the Cartesian axes' in ``cart_limits`` (the tracker's own moves)
YAW_SHARE = 0.8
#: an x-y axis's share of the TCP norms is its component of the move's direction, but at least this
#: much of it (the belt's velocity at the grip may lie across the move)
AXIS_FLOOR = 0.25


@dataclass(frozen=True)
class Shares:
    """How much of the robot's limits a pick's plan uses (0..1). ``xy``: of the TCP norms along the
    x-y direction of each ruckig move (per axis its direction component, at least ``AXIS_FLOOR`` of
    it; ``per_axis``: each x-y axis gets all of ``xy``, as before session 13); ``z``: of the TCP
    norms for z in the ruckig moves (low: x-y and z share the norm there); ``vertical``: of them for
    the vertical moves (descend, lift, place, leave, retract: riding at constant x-y velocity, z has
    the norm to itself); ``yaw``: of the yaw joint's limits.
    ``slow``: per segment (``intercept``, ``transfer``, ``vertical``) a time scale >= 1 that divides
    velocity, acceleration and jerk limits by slow, slow^2, slow^3 (the segment takes about slow x
    as long): raised only for a segment whose plan exceeds the joint or TCP limits."""

    xy: float = 0.95
    z: float = 0.25
    vertical: float = 1.0
    yaw: float = 0.9
    per_axis: bool = False
    slow: tuple[tuple[str, float], ...] = ()

    def k(self, segment: str) -> float:
        return dict(self.slow).get(segment, 1.0)

    def slowed(self, segment: str, by: float) -> "Shares":
        k = {**dict(self.slow), segment: self.k(segment) * by}
        return replace(self, slow=tuple(sorted(k.items())))


#: the old fixed policy (every axis 0.55 of the TCP limits, the whole plan x0.75 when over a limit),
#: kept to compare against (tests)
def per_axis_shares(share: float) -> Shares:
    return Shares(xy=share, z=share, vertical=share, yaw=share * 0.8, per_axis=True)


def cart_limits(robot: RobotConfig, share: float) -> tuple[list[float], list[float], list[float]]:
    """Per-DOF (x, y, z, yaw) velocity, acceleration, jerk limits: ``share`` of the TCP norms for each
    Cartesian axis, of the yaw joint's for the yaw."""
    y = share * YAW_SHARE
    v = [robot.tcp_speed_max * share] * 3 + [robot.joint_vel_max_deg_s[3] * y]
    a = [robot.tcp_acc_max * share] * 3 + [robot.joint_acc_max_deg_s2[3] * y]
    j = [robot.tcp_jerk_max * share] * 3 + [robot.joint_jerk_max_deg_s3[3] * y]
    return v, a, j


def move_limits(robot: RobotConfig, shares: Shares, segment: str, d_xy: tuple[float, float],
                v_z: float = 0.0) -> tuple[list[float], list[float], list[float]]:
    """Per-DOF (x, y, z, yaw) velocity, acceleration, jerk limits of the ruckig move ``segment`` whose
    x-y displacement is ``d_xy`` (mm): see ``Shares``; z's velocity limit is kept at least 1 % above
    ``v_z`` (mm/s), the vertical moves' peak velocity the move must start or end with."""
    k = shares.k(segment)
    if shares.per_axis:
        ax = [shares.xy, shares.xy]
    else:
        n = math.hypot(*d_xy)
        ax = [shares.xy * max(abs(c) / n if n > 1e-9 else 1.0, AXIS_FLOOR) for c in d_xy]
    z, y = shares.z, shares.yaw
    v = [robot.tcp_speed_max * a / k for a in ax] + [max(robot.tcp_speed_max * z / k, 1.01 * abs(v_z)),
                                                      robot.joint_vel_max_deg_s[3] * y / k]
    a = [robot.tcp_acc_max * a / k ** 2 for a in ax] + [robot.tcp_acc_max * z / k ** 2,
                                                         robot.joint_acc_max_deg_s2[3] * y / k ** 2]
    j = [robot.tcp_jerk_max * a / k ** 3 for a in ax] + [robot.tcp_jerk_max * z / k ** 3,
                                                          robot.joint_jerk_max_deg_s3[3] * y / k ** 3]
    return v, a, j


def ruckig_segment(start: Sequence[float], start_v: Sequence[float], goal: Sequence[float], goal_v: Sequence[float],
                   limits: tuple[list[float], list[float], list[float]]) -> RuckigTrajectory:
    """Time-optimal jerk-limited (x, y, z, yaw) from a start to a target position and velocity (both
    at zero acceleration) within per-DOF limits (mm, deg, s); InterceptError when ruckig cannot."""
    inp = InputParameter(4)
    inp.current_position = list(start)
    inp.current_velocity = list(start_v)
    inp.current_acceleration = [0.0] * 4
    inp.target_position = list(goal)
    inp.target_velocity = list(goal_v)
    inp.target_acceleration = [0.0] * 4
    traj = RuckigTrajectory(4)
    result: object = None
    # ruckig's synchronisation now and then fails numerically on one exact set of limits (RuckigError
    # "error in step 2", a start or goal velocity on one DOF): the same move within limits a little
    # lower is as good. (velocity and acceleration scale, jerk scale): the jerk alone first, it costs
    # the least time (a transfer off the belt at 300 mm/s failed at 1.0-0.99 and passed at jerk 0.98)
    for sva, sj in RUCKIG_RETRIES:
        v, a, j = limits
        inp.max_velocity, inp.max_acceleration = [x * sva for x in v], [x * sva for x in a]
        inp.max_jerk = [x * sj for x in j]
        try:
            result = Ruckig(4).calculate(inp, traj)
        except RuckigError as e:
            result = str(e).strip().splitlines()[0]
            continue
        if result in (Result.Working, Result.Finished):
            return traj
    raise InterceptError(f"ruckig cannot reach the target ({result})", "limits")


def sample_segment(traj: RuckigTrajectory, tau: np.ndarray) -> np.ndarray:
    """Positions (n, 4) of a ruckig trajectory at times tau (s from its start)."""
    return np.array([traj.at_time(float(x))[0] for x in tau]).reshape(len(tau), 4)


@dataclass(frozen=True)
class HalfProfile:
    """One half of a rest-to-rest 1-DOF profile: the first (rest to the peak velocity ``v_half`` at
    mid-height) or the last (from it to rest); time from the half's own start (s, mm)."""

    full: object  # planning.profiles.Profile1D
    last: bool
    t_half: float
    v_half: float

    @classmethod
    def of(cls, full, last: bool) -> "HalfProfile":
        h = 0.5 * full.duration
        e = 1e-6
        v = float(full.position(np.array([h + e]))[0] - full.position(np.array([h - e]))[0]) / (2 * e)
        return cls(full, last, h, v)

    def position(self, tau: np.ndarray) -> np.ndarray:
        return self.full.position(np.asarray(tau) + (self.t_half if self.last else 0.0))
