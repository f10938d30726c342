"""The simulated cell in one process: emulated drives, chuck emulator, world and camera, glued.

``SimCell(config)`` starts, for a config with a [sim] section:
- CiA 402 drive emulators on the configured CAN bus (``start_sim_drives``) and the
  real CANopen driver talking to them (``open_motion_bus``), parked at the
  [cell].home pose (as if powered off there);
- the chuck emulator on a real pty and the real serial driver on it, hooked to
  the world (a grip seals when a part is under the tool; grip/release move it);
- the world (``sim_backend.world``) with [sim].parts, and the sim camera rendering it;
- a glue thread feeding the TCP into the world: the emulated joints (what the
  motors really did, not the controller's setpoints) through FK.

It exposes ``camera``, ``bus``, ``chuck`` (the drivers.interfaces the controller
uses), ``world``, ``prepare_cycle(k)`` (lay the table out again between cycles),
``inject(FaultSpec)`` (faults through the emulators' own fault switches) and
``close()``. Fault specs parse from DESIGN's ``--inject`` syntax with
``parse_inject``.
"""
from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from controller.errors import UserError

#: glue thread period: TCP -> world (s)
GLUE_PERIOD_S = 0.005

#: --inject kinds: target device and the parameters each takes
FAULT_KINDS: dict[str, tuple[str, frozenset[str]]] = {
    "heartbeat_loss": ("drive", frozenset({"axis", "at"})),
    "emcy": ("drive", frozenset({"axis", "code", "at"})),
    "following_error": ("drive", frozenset({"axis", "at"})),
    "tpdo_frozen": ("drive", frozenset({"axis", "at"})),
    "bus_off": ("drive", frozenset({"axis", "at"})),
    "chuck_timeout": ("chuck", frozenset({"at", "count"})),
    "chuck_garbage": ("chuck", frozenset({"at", "count"})),
    "chuck_port_gone": ("chuck", frozenset({"at"})),
    "vacuum_loss": ("chuck", frozenset({"at"})),
    "camera_fail": ("camera", frozenset({"at", "count"})),
    "corrupt_frame": ("camera", frozenset({"at", "count"})),
    "stale_frame": ("camera", frozenset({"at", "count"})),
}


@dataclass(frozen=True)
class FaultSpec:
    """One --inject fault: kind, seconds since the run started (None: at once), parameters."""

    kind: str
    at_s: float | None = None
    params: dict = field(default_factory=dict)

    def to_json(self) -> dict:
        return {"kind": self.kind, "at_s": self.at_s, **self.params}


def parse_inject(spec: str) -> FaultSpec:
    """``KIND[:key=value,...]`` (e.g. ``heartbeat_loss:axis=1,at=2.0``) -> FaultSpec; UserError if bad."""
    text = spec.strip()
    kind, _, rest = text.partition(":")
    if kind not in FAULT_KINDS:
        raise UserError(f"--inject {spec}: unknown fault '{kind}' (one of {', '.join(FAULT_KINDS)})")
    allowed = FAULT_KINDS[kind][1]
    params: dict = {}
    at = None
    for item in filter(None, (s.strip() for s in rest.split(","))):
        key, eq, value = item.partition("=")
        if not eq or key not in allowed:
            raise UserError(f"--inject {spec}: '{item}' is not one of {', '.join(sorted(allowed))} as key=value")
        try:
            if key == "at":
                at = float(value)
                if not math.isfinite(at) or at < 0:
                    raise ValueError
            elif key == "code":
                params[key] = int(value, 0)
                if not 0 <= params[key] <= 0xFFFF:
                    raise ValueError
            else:
                params[key] = int(value)
                if params[key] < 0:
                    raise ValueError
        except ValueError:
            raise UserError(f"--inject {spec}: {key}={value} is not a valid value") from None
    return FaultSpec(kind, at, params)


class SimCell:
    """The simulated devices of one cell (see the module docstring)."""

    def __init__(self, config, never_boot: tuple[str, ...] = ()) -> None:
        """``never_boot``: axis names whose emulated drive stays silent from power-up (the
        driver must refuse the cell naming it)."""
        from controller.kinematics import RotaryDelta
        from drivers.chuck_serial import SerialChuck
        from drivers.cia402 import open_motion_bus
        from sim_backend.chuck_emulator import ChuckEmulator
        from sim_backend.drives import start_sim_drives
        from sim_backend.sim_camera import SimCamera
        from sim_backend.world import PartPose, World

        self.config = config
        self._kin = RotaryDelta.from_config(config.robot)
        self.world = World.from_config(config)
        self._initial_parts = [PartPose(p.label, p.x, p.y, config.cell.table_z, p.yaw_deg, p.flipped)
                               for p in config.sim.parts]
        self._closers: list = []
        self._stop = threading.Event()
        try:
            self.drives = start_sim_drives(config, start=False)
            self._closers.append(self.drives.close)
            self._park_at_home()
            for name in never_boot:
                self.drives.inject("never_boots", name)
            self.drives.start()
            self.chuck_emulator = ChuckEmulator(has_part_under_tool=self._has_part_under_tool,
                                                on_event=self._on_chuck_event, seed=config.sim.seed)
            port = self.chuck_emulator.start()
            self._closers.append(self.chuck_emulator.stop)
            self.chuck = SerialChuck(config.chuck, port=port)
            self.camera = SimCamera.from_config(self.world, config)
            self.bus = open_motion_bus(config)
            self._closers.append(self.bus.shutdown)
        except BaseException:
            self.close()
            raise
        self._glue = threading.Thread(target=self._glue_loop, name="sim-tcp-glue", daemon=True)
        self._glue.start()

    # ------------------------------------------------------------ joints and TCP
    def _counts_per_deg(self, i: int) -> float:
        axis = self.config.axes[i]
        return axis.counts_per_rev * axis.gear_ratio / 360.0

    def _park_at_home(self) -> None:
        """Put the emulated motors at the home pose's joint angles before they boot."""
        from sim_backend.motor_model import MotorState

        h = self.config.cell.home
        q = self._kin.ik_pose(np.array([[h.x, h.y, h.z]]), np.array([h.yaw_deg]))[0]
        if not np.all(np.isfinite(q)):
            raise UserError(f"cell.home: ({h.x}, {h.y}, {h.z}) is outside the workspace")
        for i, emu in enumerate(self.drives.emulators.values()):
            # the emulator has no public 'place the motor' call; its motor state is its position
            emu._motor = MotorState(float(q[i]) * self._counts_per_deg(i), 0.0, 0.0)

    def joints_deg(self) -> np.ndarray:
        """The emulated motors' joint angles (deg) — the truth, whatever the controller believes."""
        q = np.zeros(4)
        for i, emu in enumerate(list(self.drives.emulators.values())[:4]):
            m = emu._motor
            q[i] = (m.position + emu._offset) / self._counts_per_deg(i)
        return q

    def tcp(self) -> np.ndarray:
        """(x, y, z, yaw_deg) of the TCP from the emulated joints."""
        q = self.joints_deg()
        xyz = self._kin.fk(q[None, :3])[0]
        return np.array([xyz[0], xyz[1], xyz[2], q[3]])

    def _sync_tcp(self) -> None:
        try:
            p = self.tcp()
        except Exception:  # noqa: BLE001 - emulators closing
            return
        if np.all(np.isfinite(p)):
            self.world.set_tcp(*p, t_s=time.monotonic())

    def _glue_loop(self) -> None:
        while not self._stop.wait(GLUE_PERIOD_S):
            self._sync_tcp()

    # the chuck acts where the motors really are, not where the glue last saw them
    def _has_part_under_tool(self) -> bool:
        self._sync_tcp()
        return self.world.has_part_under_tool()

    def _on_chuck_event(self, name: str) -> None:
        self._sync_tcp()
        self.world.on_chuck_event(name)

    # ------------------------------------------------------------ cycles, faults
    def prepare_cycle(self, index: int) -> None:
        """Lay the table out again as [sim].parts (the operator clears the assembly)."""
        self.world.reset(self._initial_parts)

    def inject(self, fault: FaultSpec) -> str:
        """Switch the fault on in its emulator; returns what was done (one line)."""
        from sim_backend.chuck_emulator import ChuckFault

        kind, p = fault.kind, fault.params
        target = FAULT_KINDS[kind][0]
        if target == "drive":
            axis = p.get("axis")
            if axis is not None and not 0 <= axis < len(self.drives.emulators):
                raise UserError(f"--inject {kind}: axis={axis} is not a configured axis "
                                f"(0..{len(self.drives.emulators) - 1})")
            extra = {"code": p["code"]} if "code" in p else {}
            if kind == "bus_off" and axis is None:
                self.drives.inject(kind, None)
            else:
                self.drives.inject(kind, 0 if axis is None else axis, **extra)
            return f"{kind} on axis {axis if axis is not None else 'all' if kind == 'bus_off' else 0}"
        if target == "chuck":
            if kind == "chuck_timeout":
                self.chuck_emulator.inject(ChuckFault.NO_REPLY, p.get("count"))
            elif kind == "chuck_garbage":  # noise before each reply and the reply's CRC broken
                self.chuck_emulator.inject(ChuckFault.GARBAGE, p.get("count"))
                self.chuck_emulator.inject(ChuckFault.BAD_CHECKSUM, p.get("count"))
            elif kind == "chuck_port_gone":  # cable pulled: clear_faults() plugs it back
                self.chuck_emulator.port_gone()
            else:
                self.chuck_emulator.inject(ChuckFault.VACUUM_LOSS)
            return kind
        self.camera.inject(kind, p.get("count", 1))
        return kind

    def clear_faults(self) -> None:
        """Switch every injected device fault off (a drive FAULT still needs the controller's reset)."""
        self.drives.clear()
        self.chuck_emulator.clear()
        self.camera.clear()
        self.chuck_emulator.restore_port()

    def restore(self) -> None:
        """The operator clears the cell after a fault: tool released, table laid out as
        [sim].parts, the motors back at home (as if moved there by hand, drives disabled)."""
        from drivers.interfaces import LifecycleState

        if self.chuck.lifecycle_state == LifecycleState.ACTIVE:
            self.chuck.release(timeout_s=2.0)
        self.world.reset(self._initial_parts)
        self._park_at_home()

    def close(self) -> None:
        self._stop.set()
        while self._closers:
            try:
                self._closers.pop()()
            except Exception:  # noqa: BLE001 - keep closing the rest
                pass
