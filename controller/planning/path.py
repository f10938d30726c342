"""Geometry of one step (home -> pick, pick -> place, place -> home, or a point-to-point move).

Each step is the paper's P0 P1 P2 P3 (Fig. 11): straight up from P0 to the
cruise height, across in a straight horizontal line, straight down to P3. Two
strategies choose the cruise height:

- ``liftover`` (the paper): above every solid in the scene, for every envelope;
- ``smart``: only as high as the solids the horizontal line actually passes over
  require for the envelopes that pass over them (the carried part counts), and
  at least ``lift_mm`` off a surface the step starts or ends on.

Blending (see ``timing``) may start the horizontal motion before P1 and the
descent before P2; it stays above ``required_z(s)``, the height the TCP needs
at arc length s along the line: the crossed solids' tops (+ clearance), and
45-degree departure / approach cones -- until the lowest envelope clears the
table by the clearance, and, where the step starts or ends in contact (the
chuck on a part, a part on its support), until it is the clearance above the
contact -- so that nothing slides sideways over a surface. Units mm, degrees.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from controller.planning.collision import Movers, Solids, lowest_point, path_intervals
from controller.planning.scene import Pose

#: extra height the planner keeps above what collision checking requires (sampling between checks)
PLAN_MARGIN_MM = 1.0


@dataclass(frozen=True)
class StepGeometry:
    name: str
    start: Pose
    goal: Pose
    z_top: float  # cruise height of the TCP, mm
    s_lo: np.ndarray  # intervals of arc length (mm from start) ...
    s_hi: np.ndarray
    z_min: np.ndarray  # ... and the TCP height each requires
    z_table_clear: float  # TCP height at which the lowest envelope clears the table by the clearance
    length: float  # horizontal distance start -> goal
    depart_mm: float = 0.0  # rise at least this much (at >= 45 deg) before moving away from the start
    approach_mm: float = 0.0  # likewise onto the goal
    z_floor: float = -np.inf  # the least cruise height the rules and the solids allow (no planning margin)

    @property
    def direction(self) -> np.ndarray:
        d = np.array([self.goal.x - self.start.x, self.goal.y - self.start.y])
        return d / self.length if self.length > 1e-9 else np.array([1.0, 0.0])

    def via_points(self) -> np.ndarray:
        """(4,4) rows [x, y, z, yaw]: P0, P1 (above P0), P2 (above P3), P3."""
        s, g, z = self.start, self.goal, self.z_top
        return np.array([[s.x, s.y, s.z, s.yaw_deg], [s.x, s.y, z, s.yaw_deg],
                         [g.x, g.y, z, g.yaw_deg], [g.x, g.y, g.z, g.yaw_deg]])

    def xy_at(self, s: np.ndarray) -> np.ndarray:
        """(n,2) points at arc lengths s along the horizontal line."""
        return np.array([self.start.x, self.start.y]) + s[:, None] * self.direction[None, :]

    def required_z(self, s: np.ndarray) -> np.ndarray:
        """(n,) least TCP height at arc length s (mm) while moving horizontally (planning margin included)."""
        s = np.asarray(s, dtype=float)
        to_go = self.length - s
        cone = np.minimum(self.z_table_clear, np.minimum(self.start.z + s, self.goal.z + to_go))
        # off the start contact in the first half of the line, onto the goal contact in the second
        contact = np.where(s <= 0.5 * self.length, self.start.z + np.minimum(s, self.depart_mm),
                           self.goal.z + np.minimum(to_go, self.approach_mm))
        # (the cones are rules, not collisions: no planning margin)
        need = np.maximum(np.maximum(cone, contact), min(self.start.z, self.goal.z))
        if len(self.z_min):
            inside = (s[:, None] >= self.s_lo[None, :]) & (s[:, None] <= self.s_hi[None, :])
            need = np.maximum(need, np.where(inside, self.z_min[None, :] + PLAN_MARGIN_MM, -np.inf).max(axis=1))
        return np.minimum(need, self.z_top)


def step_geometry(name: str, start: Pose, goal: Pose, solids: Solids, movers: Movers, *,
                  clearance: float, table_z: float, lift_start: float, lift_goal: float,
                  strategy: str) -> StepGeometry:
    """The cruise height and the height constraints of one step (see the module docstring)."""
    a = np.array([start.x, start.y])
    b = np.array([goal.x, goal.y])
    length = float(np.hypot(*(b - a)))
    s_lo, s_hi, z_min = path_intervals(a, b, solids, movers, clearance)
    keep = z_min > min(start.z, goal.z)  # constraints below both ends hold anyway: the arch never dips below them
    s_lo, s_hi, z_min = s_lo[keep], s_hi[keep], z_min[keep]
    z_table_clear = table_z + clearance - lowest_point(movers)
    depart = min(clearance, lift_start)
    approach = min(clearance, lift_goal)
    # the rules (hard) and what the solids need, which gets the planning margin on top
    floor = max(start.z, goal.z, start.z + lift_start, goal.z + lift_goal, start.z + depart, goal.z + approach)
    if length > 1e-9:
        floor = max(floor, min(z_table_clear, (start.z + goal.z + length) / 2.0))
    solid = float(z_min.max()) if len(z_min) else -np.inf
    if strategy == "liftover" and len(solids):
        solid = max(solid, float(((solids.z_hi + solids.margin_z)[:, None] - movers.dz_lo[None, :]).max()))
    top = max(floor, solid + PLAN_MARGIN_MM)
    if strategy == "liftover":  # (preferred, not a rule: the fallback may cruise lower)
        top = max(top, z_table_clear + PLAN_MARGIN_MM)
    return StepGeometry(name, start, goal, top, s_lo, s_hi, z_min, z_table_clear, length, depart, approach,
                        max(floor, solid))
