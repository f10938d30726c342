"""What `deltacell sim-cell` hosts for a daemon in another process: the world the devices act on.

``WorldHost`` ties the emulated drives (already started by ``start_sim_drives``)
to the world model: it parks the motors at the [cell].home pose, feeds the TCP
computed from the emulated joints (forward kinematics of what the motors really
did) into the world every few milliseconds, gives the chuck emulator the
world's "is a part under the cup" and grip/release events, and serves the
simulated camera's frames on a Unix socket (``[camera] socket``) through
``sim_backend.sim_camera.FrameServer``.
"""
from __future__ import annotations

import threading
import time

import numpy as np

GLUE_PERIOD_S = 0.004


class WorldHost:
    """World + camera server around running SimDrives, for a config with a [sim] section."""

    def __init__(self, config, drives, camera_socket: str | None) -> None:
        from controller.kinematics import RotaryDelta
        from sim_backend.world import World

        self.config = config
        self.drives = drives
        self.world = World.from_config(config)
        self._kin = RotaryDelta.from_config(config.robot)
        self._per_deg = [a.counts_per_rev * a.gear_ratio / 360.0 for a in config.axes]
        self._stop = threading.Event()
        self._server = None
        self.camera_socket = camera_socket
        self._park_at_home()
        if camera_socket:
            from sim_backend.sim_camera import FrameServer, SimCamera

            self._server = FrameServer(SimCamera.from_config(self.world, config), camera_socket).start()
        self._glue = threading.Thread(target=self._glue_loop, name="sim-cell-world", daemon=True)
        self._glue.start()

    def chuck_hooks(self) -> dict:
        """Keyword arguments for ChuckEmulator: the world decides whether a grip seals."""
        return {"has_part_under_tool": self.world.has_part_under_tool, "on_event": self.world.on_chuck_event,
                "seed": self.config.sim.seed}

    def _park_at_home(self) -> None:
        h = self.config.cell.home
        q = self._kin.ik_pose(np.array([[h.x, h.y, h.z]]), np.array([h.yaw_deg]))[0]
        for i, emulator in enumerate(list(self.drives.emulators.values())[:4]):
            if np.isfinite(q[i]):
                emulator.place(float(q[i]) * self._per_deg[i])

    def joints_deg(self) -> np.ndarray:
        """The emulated motors' joint angles (deg)."""
        emulators = list(self.drives.emulators.values())[:4]
        return np.array([e.position_counts / self._per_deg[i] for i, e in enumerate(emulators)])

    def _glue_loop(self) -> None:
        while not self._stop.wait(GLUE_PERIOD_S):
            q = self.joints_deg()
            if q.size < 4:
                continue
            xyz = self._kin.fk(q[None, :3])[0]
            if np.all(np.isfinite(xyz)):
                self.world.set_tcp(float(xyz[0]), float(xyz[1]), float(xyz[2]), float(q[3]), t_s=time.monotonic())

    def close(self) -> None:
        self._stop.set()
        self._glue.join(timeout=1.0)
        if self._server is not None:
            self._server.close()
