"""PNG of a plan: the scene's cylinders and the path in 3D, steps coloured as in the paper's Fig. 17
(green, blue, red), and the joint curves over time as in Fig. 18. Units mm, deg, s."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from controller.planning.planner import Plan
from controller.planning.scene import Scene

STEP_COLOURS = {"home->pick": "tab:green", "pick->place": "tab:blue", "place->home": "tab:red",
                "move": "tab:blue"}


def _cylinder(ax, x: float, y: float, r: float, z0: float, z1: float, colour: str, alpha: float) -> None:
    th = np.linspace(0.0, 2.0 * np.pi, 32)
    zz = np.array([z0, z1])
    tt, hh = np.meshgrid(th, zz)
    ax.plot_surface(x + r * np.cos(tt), y + r * np.sin(tt), hh, color=colour, alpha=alpha, linewidth=0)
    ax.plot(x + r * np.cos(th), y + r * np.sin(th), np.full_like(th, z1), color=colour, lw=0.8)


def plot_plan(plan: Plan, scene: Scene | None, out: Path | str) -> None:
    """Write the 3D scene + path and the joint curves of ``plan`` to the PNG ``out``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tr = plan.trajectory
    fig = plt.figure(figsize=(13, 5.5))
    ax = fig.add_subplot(1, 2, 1, projection="3d")
    if scene is not None:
        tz = scene.table_z
        for i, o in enumerate(scene.obstacles):
            _cylinder(ax, o.x, o.y, o.radius_mm, tz, tz + o.height_mm, "0.45", 0.35)
            ax.text(o.x, o.y, tz + o.height_mm, f"O{i}", fontsize=8)
        pk, pl = scene.pick, scene.place
        _cylinder(ax, pk.x, pk.y, pk.radius_mm, tz, tz + pk.height_mm, "tab:orange", 0.5)
        ax.text(pk.x, pk.y, tz + pk.height_mm, "A", fontsize=9)
        if pl.radius_mm > 0:
            _cylinder(ax, pl.x, pl.y, pl.radius_mm, tz, tz + pl.height_mm, "tab:purple", 0.5)
        ax.text(pl.x, pl.y, tz + pl.height_mm, "B", fontsize=9)
    for seg in plan.segments:
        i0, i1 = int(round(seg.t_start / plan.limits["control_period_s"])), \
            int(round(seg.t_end / plan.limits["control_period_s"]))
        colour = STEP_COLOURS.get(seg.name)
        if colour is not None:
            p = tr.xyz[i0:i1 + 1]
            ax.plot(p[:, 0], p[:, 1], p[:, 2], color=colour, lw=2, label=seg.name)
    for step in plan.steps:
        ax.plot(step.via[:, 0], step.via[:, 1], step.via[:, 2], ":", color="0.3", lw=0.8)
    lo = np.minimum(tr.xyz.min(axis=0), [ax.get_xlim()[0], ax.get_ylim()[0], ax.get_zlim()[0]])
    hi = np.maximum(tr.xyz.max(axis=0), [ax.get_xlim()[1], ax.get_ylim()[1], ax.get_zlim()[1]])
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_zlim(lo[2], hi[2])
    ax.set_box_aspect(np.maximum(hi - lo, 1.0))  # true proportions
    ax.set_xlabel("x mm")
    ax.set_ylabel("y mm")
    ax.set_zlabel("z mm")
    ax.legend(loc="upper left", fontsize=8)
    ax.set_title(f"{plan.interp}, {plan.strategy}{', blended' if plan.blend else ''}: "
                 f"{plan.duration_s:.3f} s, {'collision-free' if plan.collision_free else 'COLLIDES'}")
    bx = fig.add_subplot(1, 2, 2)
    for j in range(3):
        bx.plot(tr.t, tr.q[:, j], label=f"q{j}")
    bx.set_xlabel("t s")
    bx.set_ylabel("arm angle deg")
    yaw_ax = bx.twinx()
    yaw_ax.plot(tr.t, tr.q[:, 3], "k--", lw=1, label="q3 (yaw)")
    yaw_ax.set_ylabel("yaw deg")
    for seg in plan.segments:
        if seg.name in ("grip", "release"):
            bx.axvspan(seg.t_start, seg.t_end, color="0.85")
            bx.text(seg.t_start, bx.get_ylim()[1], seg.name, fontsize=8, va="top")
    lines = bx.get_legend_handles_labels()
    yl = yaw_ax.get_legend_handles_labels()
    bx.legend(lines[0] + yl[0], lines[1] + yl[1], fontsize=8, loc="lower right")
    bx.set_title("joint trajectories (cf. paper Fig. 18)")
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)
