"""The paper's B-spline timing (§5.3, Fig. 18): a spline through joint-space via points.

The step's polyline P0 P1 P2 P3 is cut into via points at most ``spacing`` mm
apart; their joint angles (IK) are interpolated by a quintic B-spline in time
(scipy ``make_interp_spline``, zero velocity and acceleration at both ends, so
consecutive pieces join at rest with continuous acceleration). The via times
follow a jerk-limited Ruckig profile along the polyline's arc length. With
blending one spline runs through the whole step (it does not stop at P1 and
P2); without, each leg is its own rest-to-rest spline. A spline through via
points can bulge away from the polyline: the planner validates every sample.
Units mm, deg, s.
"""
from __future__ import annotations

import numpy as np
from scipy.interpolate import make_interp_spline

from controller.kinematics import RotaryDelta
from controller.planning.path import StepGeometry
from controller.planning.profiles import ProfileMaker
from controller.planning.timing import Limits, Sampled, TimingError, sample_within_limits

_REST = [(1, np.zeros(4)), (2, np.zeros(4))]


def _legs(geom: StepGeometry, spacing: float) -> list[np.ndarray]:
    """Via points [x, y, z, yaw] of each non-empty leg of P0 P1 P2 P3; the yaw turns in
    proportion to the arc length over the whole step (the cylinders do not care about yaw)."""
    p = geom.via_points()
    keep = [0] + [i for i in range(1, 4) if np.linalg.norm(p[i, :3] - p[i - 1, :3]) > 1e-6]
    p = p[keep] if len(keep) > 1 else p[[0, 3]]
    legs = []
    for a, b in zip(p[:-1], p[1:]):
        n = max(1, int(np.ceil(np.linalg.norm(b[:3] - a[:3]) / spacing)))
        legs.append(a + np.linspace(0.0, 1.0, n + 1)[:, None] * (b - a))
    arc = np.concatenate([[0.0], np.cumsum([np.linalg.norm(leg[-1, :3] - leg[0, :3]) for leg in legs])])
    y0, y1 = geom.start.yaw_deg, geom.goal.yaw_deg
    for leg, s0, s1 in zip(legs, arc[:-1], arc[1:]):
        f = np.linspace(s0, s1, len(leg)) / arc[-1] if arc[-1] > 1e-9 else np.linspace(0.0, 1.0, len(leg))
        leg[:, 3] = y0 + f * (y1 - y0)
    return legs


class BSplineTimer:
    def __init__(self, kin: RotaryDelta, lim: Limits, spacing: float = 30.0) -> None:
        self.kin = kin
        self.lim = lim
        self.spacing = spacing
        self.maker = ProfileMaker()

    def _times(self, via: np.ndarray) -> np.ndarray:
        """Via times (unit scale) from a jerk-limited profile along the arc length (or the yaw)."""
        lim = self.lim
        seg = np.linalg.norm(np.diff(via[:, :3], axis=0), axis=1)
        s = np.concatenate([[0.0], np.cumsum(seg)])
        if s[-1] < 1e-6:  # yaw only
            s = np.abs(via[:, 3] - via[0, 3])
            prof = self.maker.rest_to_rest(0.0, float(s[-1]), lim.q_vel[3], lim.q_acc[3], lim.q_jerk[3])
        else:
            prof = self.maker.rest_to_rest(0.0, float(s[-1]), lim.tcp_speed, lim.tcp_acc, lim.tcp_jerk)
        tt = np.linspace(0.0, prof.duration, max(64, 8 * len(via)))
        ss = np.maximum.accumulate(prof.position(tt))
        t = np.interp(s, ss, tt)
        t[-1] = prof.duration
        return np.maximum.accumulate(t + np.arange(len(t)) * 1e-9)  # strictly increasing knots

    def time(self, geom: StepGeometry, blend: bool, what: str) -> Sampled:
        legs = _legs(geom, self.spacing)
        if blend:
            legs = [np.concatenate([legs[0]] + [leg[1:] for leg in legs[1:]])]
        pieces = []
        offset = 0.0
        for via in legs:
            t = self._times(via)
            q = self.kin.ik_pose(via[:, :3], via[:, 3])
            if not np.isfinite(q).all():
                p = via[int(np.argmin(np.isfinite(q).all(axis=1))), :3]
                raise TimingError(f"{what}: via point ({p[0]:.0f}, {p[1]:.0f}, {p[2]:.0f}) mm is out of reach")
            spline = make_interp_spline(t, q, k=5 if len(t) >= 2 else 1, bc_type=(_REST, _REST), axis=0)
            pieces.append((offset, t[-1], spline, q[-1]))
            offset += t[-1]
        kin = self.kin

        def evaluate(t_unit: np.ndarray):
            q = np.empty((len(t_unit), 4))
            for start, dur, spline, _ in pieces:
                m = (t_unit >= start) & (t_unit <= start + dur)
                q[m] = spline(t_unit[m] - start)
            q[t_unit > offset] = pieces[-1][3]
            return kin.fk(q[:, :3]), q[:, 3].copy(), q

        return sample_within_limits(evaluate, offset, self.lim, what)
