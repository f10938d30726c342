"""Planning: cylinder collision model, lift-over path, B-spline and Ruckig timing, validation.

Units mm, degrees, seconds. The stable API (the cell controller and the GUI use it)::

    from controller.planning import Scene, plan_pick_place, plan_move, validate, PlanningError

    scene = Scene.from_json(d)            # DESIGN §3 scene dict; SceneError (UserError) names the field
    plan = plan_pick_place(scene, robot, interp="ruckig" | "bspline", strategy="smart" | "liftover",
                           blend=True, grip_s=0.035, release_s=0.035)
    plan = plan_move(start, goal, obstacles, robot, interp=..., strategy=..., blend=True,
                     table_z=-1800.0, clearance_mm=10.0, end_effector=None)
        # start/goal: Pose or {x, y, z, yaw_deg}; obstacles: Cylinder or {x, y, radius_mm, height_mm}
    problems = validate(plan.trajectory, scene, robot)    # [] when valid

    planner = Planner(robot)              # the same, keeping kinematics, limits and Ruckig objects between
    planner.pick_place(scene, interp=..., strategy=..., blend=..., grip_s=..., release_s=...)   # plans
    planner.move(start, goal, obstacles, interp=..., ...)
    first = planner.pick_place_first(scene, ...)   # the same keywords; first.plan: home -> pick only
    plan = other_planner.pick_place_rest(first)    # the whole plan, its home -> pick = first.plan's

``Plan``: ``trajectory`` (``Trajectory``: t (n,) s, xyz (n,3) mm, yaw (n,) deg, q (n,4) deg,
grip (n,) bool -- sampled at ``robot.control_period_s``), ``segments`` (``Segment`` name,
t_start, t_end: "home->pick", "grip", "pick->place", "release", "place->home"; or "move"),
``duration_s``, ``plan_ms`` (wall), ``plan_cpu_ms`` (this thread's CPU), ``limits`` (dict of the
limits used), ``collision_free``, ``steps`` (via points P0..P3, cruise height and time scale per
step), ``to_json(trajectory=False)``, ``to_csv(path)`` (header ``t,x,y,z,yaw,q0,q1,q2,q3,grip``).

A scene that cannot be planned, or whose plan fails validation, raises ``PlanningError``
(a ``UserError``: exit 2) with the reason on one line; nothing is returned that was not validated.

Paths (``path``): each step is the paper's P0 P1 P2 P3. ``liftover`` lifts above everything in the
scene; ``smart`` only above what the horizontal line crosses (for the envelope that crosses it,
the carried part included) and at least ``scene.lift_mm`` off a contact. Leaving or reaching a
contact or the table the TCP rises at >= 45 deg until it is ``clearance_mm`` clear, so nothing
slides over a surface. Timing (``timing``, ``bspline``): ruckig -- per-axis jerk-limited
profiles (z up, along the line, z down, yaw over the whole step), overlapped when blending;
bspline -- quintic B-spline through joint-space via points (corners rounded and via times
from Ruckig segments chained by via velocities when blending). Both are slowed uniformly
until the joint velocity/acceleration/jerk limits and the TCP speed/acceleration norms hold.
A step that fails validation is retried without blending (and, for bspline, with denser via
points); a step whose path leaves the workspace (or cannot be timed at its cruise height) is
retried at the least height its rules and solids allow (+1 um, without the 1 mm planning margin,
stopping at P1 and P2) and at higher lifts (+10 .. +400 mm) before the plan is refused.

Collision model: vertical cylinders with their z extents -- obstacles (with the clearance
horizontally and above), the part being picked and the support it is placed on (touching
allowed), the chuck (``end_effector``: radius, length up from the TCP), the platform
(platform radius + 25 mm, 40 mm thick, ``tool_length`` above the TCP) and, between grip and
release, the carried part hanging below the TCP; the lowest envelope never goes below the table.
"""
from controller.planning.planner import (FirstLeg, Plan, Planner, PlanningError, Segment, StepInfo, plan_move,
                                        plan_pick_place)
from controller.planning.scene import Cylinder, EndEffector, Pose, Scene, SceneError, Target
from controller.planning.validate import Trajectory, validate

__all__ = ["Cylinder", "EndEffector", "FirstLeg", "Plan", "Planner", "PlanningError", "Pose", "Scene", "SceneError", "Segment",
           "StepInfo", "Target", "Trajectory", "plan_move", "plan_pick_place", "validate"]
