"""The simulated cell's devices in a process of their own, as a real cell's devices are separate computers.

``CellHost(config, camera_socket)`` runs what a cell has outside the controller:
the emulated CiA 402 drives (``start_sim_drives``) on a CAN bus that crosses
processes, the chuck emulator on a pseudo-terminal, and — for a config with a
[sim] section — the world model (``WorldHost``): the motors parked at
[cell].home, the TCP from the emulated joints fed into the world every few ms,
the chuck sealing on the part under the cup, the simulated camera serving
frames on a Unix socket (``sim_backend.sim_camera.FrameServer``).

It is driven over a control channel: ``multiprocessing.connection`` with an
authkey (HMAC challenge before anything is read), carrying JSON only (never a
pickle), one request and one reply at a time per connection:
``{"call": NAME, "args": {...}}`` -> ``{"ok": true, "value": ...}`` or
``{"ok": false, "user": bool, "error": "..."}``. Calls (``CONTROL_CALLS``):
``joints_deg``, ``tcp``, ``world_json``, ``prepare_cycle``, ``inject``
(kind, params), ``clear_faults``, ``restore`` (table laid out again, motors
parked at home), ``info``, ``drive_stats`` (each drive's ``stats()``), ``drive_trace``
(``{"start": max_rows}`` starts recording every SYNC's demand and position, ``{}`` returns
the rows and stops), ``plate`` (``{"on": bool}``: the operator lays the config's
[calibration.plate] on the table or takes it away; returns whether it lies there), ``close``.

``python -m sim_backend.cell_host ADDRESS`` is the child a ``SimCell`` starts:
it connects to ADDRESS with the authkey from ``DELTACELL_SIM_AUTHKEY``,
receives the config (JSON) and options, builds the CellHost, answers with
where its devices are, and serves the one connection until it closes or the
parent process dies (then it shuts everything down). ``deltacell sim-cell``
serves the same calls to any number of authenticated clients (``serve_control``).
"""
from __future__ import annotations

import gc
import json
import math
import os
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

GLUE_PERIOD_S = 0.004
#: SCHED_FIFO priority of the host's own threads (glue, chuck, camera, control), below the
#: emulators' (drivers.cia402.realtime.EMULATOR_PRIORITY): a normal-priority thread holding the
#: GIL would otherwise make the emulators wait for it behind every other process on the machine
HOST_PRIORITY = 20
AUTHKEY_ENV = "DELTACELL_SIM_AUTHKEY"  # the parent's authkey for ADDRESS (removed at once)
#: an armed vacuum loss tears the next gripped part off once it is lifted this far (mid-transfer)
LIFT_BEFORE_LOSS_MM = 30.0
PARENT_CHECK_S = 0.5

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
    "chuck_leak": ("chuck", frozenset({"at"})),  # until cleared: the cup never seals (torn cup, hose off)
    "camera_fail": ("camera", frozenset({"at", "count", "after"})),
    "corrupt_frame": ("camera", frozenset({"at", "count", "after"})),
    "stale_frame": ("camera", frozenset({"at", "count", "after"})),  # after=N: the next N captures pass
}

CONTROL_CALLS = ("joints_deg", "tcp", "world_json", "prepare_cycle", "inject", "clear_faults", "restore",
                 "info", "drive_stats", "drive_trace", "plate", "close")


class ControlError(Exception):
    """A control call the host refused; ``user`` when the request itself was bad (an unknown axis)."""

    def __init__(self, message: str, user: bool = False) -> None:
        super().__init__(message)
        self.user = user


class WorldHost:
    """World + camera server around running SimDrives, for a config with a [sim] section."""

    def __init__(self, config, drives, camera_socket: str | None) -> None:
        from ground.kinematics import RotaryDelta
        from sim_backend.world import PartPose, World

        self.config = config
        self.drives = drives
        self.world = self._make_world(config)
        self.initial_parts = [PartPose(p.label, p.x, p.y, config.cell.table_z, p.yaw_deg, p.flipped)
                              for p in config.sim.parts]
        self._kin = RotaryDelta.from_config(config.robot)
        self._per_deg = [a.counts_per_rev * a.gear_ratio / 360.0 for a in config.axes]
        self._armed_loss = None  # (chuck emulator, z where the part was gripped or None)
        self._arm_lock = threading.Lock()
        self._server = None
        self._renderer = None
        self.camera = None
        self.camera_socket = camera_socket
        self.park_at_home()
        if camera_socket:
            from sim_backend.render_process import ProcessRenderer
            from sim_backend.sim_camera import FrameServer, SimCamera

            self._renderer = ProcessRenderer()
            self.camera = self._camera_class().from_config(self.world, config, renderer=self._renderer)
            self._server = FrameServer(self.camera, camera_socket).start()
        self._last_positions: list[float] | None = None
        # the TCP from the joints every GLUE_PERIOD_S, beside the emulators (no thread of its own)
        self._glue = drives.every(GLUE_PERIOD_S, self._glue_step)

    def _make_world(self, config):
        from sim_backend.world import World

        return World.from_config(config)

    def _camera_class(self):
        from sim_backend.sim_camera import SimCamera

        return SimCamera

    def extra_call(self, name: str, args: dict):
        """A control call beyond CONTROL_CALLS (a subclass's); ControlError here."""
        raise ControlError(f"sim-cell: unknown call {name!r} (one of {', '.join(CONTROL_CALLS)})", user=True)

    def chuck_hooks(self) -> dict:
        """Keyword arguments for ChuckEmulator: the world decides whether a grip seals, where the
        motors are at that moment (not where the glue thread last saw them)."""
        return {"has_part_under_tool": self._has_part_under_tool, "on_event": self._on_chuck_event,
                "seed": self.config.sim.seed}

    def park_at_home(self) -> None:
        """The motors at rest at the [cell].home pose (an axis moved there by hand, drives disabled)."""
        from ground.errors import UserError

        h = self.config.cell.home
        q = self._kin.ik_pose(np.array([[h.x, h.y, h.z]]), np.array([h.yaw_deg]))[0]
        if not np.all(np.isfinite(q[:len(self.drives.emulators)])):
            raise UserError(f"cell.home: ({h.x}, {h.y}, {h.z}) is outside the workspace")
        for i, emulator in enumerate(list(self.drives.emulators.values())[:4]):
            emulator.place(float(q[i]) * self._per_deg[i])

    def joints_deg(self) -> np.ndarray:
        """The emulated motors' joint angles (deg): what the motors really did."""
        emulators = list(self.drives.emulators.values())[:4]
        return np.array([e.position_counts / self._per_deg[i] for i, e in enumerate(emulators)])

    def tcp(self) -> np.ndarray:
        """(x, y, z, yaw_deg) of the TCP from the emulated joints."""
        return np.array(self._tcp_point())

    def _tcp_point(self) -> tuple[float, float, float, float]:
        """``tcp`` in plain floats (the glue's every 4 ms: numpy's per-call cost would be most of it)."""
        e0, e1, e2, e3 = list(self.drives.emulators.values())[:4]
        d = self._per_deg
        x, y, z = self._kin.fk_point(e0.position_counts / d[0], e1.position_counts / d[1], e2.position_counts / d[2])
        return x, y, z, e3.position_counts / d[3]

    def arm_vacuum_loss(self, chuck_emulator) -> None:
        """The next part gripped loses its seal once lifted LIFT_BEFORE_LOSS_MM: in the middle of the
        transfer however fast the cycle runs (a timer after the grip may fire before the lift or
        after the release)."""
        with self._arm_lock:
            self._armed_loss = (chuck_emulator, None)

    def _sync_tcp(self) -> None:
        if len(self.drives.emulators) < 4:
            return
        p = self._tcp_point()
        if all(math.isfinite(v) for v in p):
            self.world.set_tcp(*p, t_s=time.monotonic())
            self._check_armed_loss(p[2])

    def disarm(self) -> None:
        with self._arm_lock:
            self._armed_loss = None

    def _check_armed_loss(self, z: float) -> None:
        from sim_backend.chuck_emulator import ChuckFault

        with self._arm_lock:
            if self._armed_loss is None or self.world.held_index is None:
                return
            chuck, z_grip = self._armed_loss
            if z_grip is None:
                self._armed_loss = (chuck, z)
                return
            if z - z_grip < LIFT_BEFORE_LOSS_MM:
                return
            self._armed_loss = None
        chuck.inject(ChuckFault.VACUUM_LOSS)  # a part is held: the seal breaks now

    def _has_part_under_tool(self) -> bool:
        self._sync_tcp()
        return self.world.has_part_under_tool()

    def _on_chuck_event(self, name: str) -> None:
        self._sync_tcp()
        self.world.on_chuck_event(name, t_s=time.monotonic())  # CLOCK_MONOTONIC: the controller's clock too

    def _glue_step(self) -> None:
        positions = [e.position_counts for e in list(self.drives.emulators.values())[:4]]
        if positions != self._last_positions:  # the world changes only when a motor moved (holding: nothing to do)
            self._last_positions = positions
            self._sync_tcp()

    def close(self) -> None:
        self._glue.cancel()
        if self._server is not None:
            self._server.close()
            self._server = None
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


class CellHost:
    """Everything of a simulated cell except the controller (see the module doc)."""

    def __init__(self, config, camera_socket: str | None = None, chuck: bool = True,
                 never_boot: tuple[str, ...] = (), conveyor: dict | None = None) -> None:
        """``conveyor``: the belt's world (sim_backend.conveyor_host) with these overrides
        (speed_mm_s, rate_per_min) instead of the table's."""
        from sim_backend.drives import start_sim_drives

        self.config = config
        self.world_host: WorldHost | None = None
        self.chuck_emulator = None
        self.chuck_port: str | None = None
        self.drives = start_sim_drives(config, start=False)
        try:
            unknown = [n for n in never_boot if n not in self.drives.emulators]
            if unknown:
                raise ValueError(f"never_boot: no axis named {', '.join(unknown)}")
            if config.sim is not None and conveyor is not None:
                from sim_backend.conveyor_host import ConveyorWorldHost

                self.world_host = ConveyorWorldHost(config, self.drives, camera_socket, **conveyor)
            elif config.sim is not None:
                self.world_host = WorldHost(config, self.drives, camera_socket)
            for name in never_boot:
                self.drives.inject("never_boots", name)
            self.drives.start()
            if chuck:
                from sim_backend.chucks import emulator_for

                hooks = self.world_host.chuck_hooks() if self.world_host is not None else {}
                self.chuck_emulator = emulator_for(config.chuck, **hooks)  # [chuck] protocol: line or modbus
                self.chuck_port = self.chuck_emulator.start()
        except BaseException:
            self.close()
            raise

    @property
    def camera_socket(self) -> str | None:
        return self.world_host.camera_socket if self.world_host is not None else None

    def info(self) -> dict:
        c = self.config.can
        return {"can": {"interface": c.interface, "channel": c.channel,
                        "udp_port": c.udp_port if c.interface == "udp_multicast" else None},
                "axes": [{"name": a.name, "node_id": a.node_id, "eds": str(self.config.resolve(a.eds))}
                         for a in self.config.axes],
                "chuck_port": self.chuck_port, "camera_socket": self.camera_socket,
                "world_parts": len(self.config.sim.parts) if self.world_host is not None else None}

    def _world(self) -> WorldHost:
        if self.world_host is None:
            raise ControlError("sim-cell: no world here (the config has no [sim] section)", user=True)
        return self.world_host

    # ------------------------------------------------------------ faults
    def inject(self, kind: str, params: dict) -> str:
        """Switch a fault on in its emulator (FAULT_KINDS); returns what was done (one line)."""
        from sim_backend.chuck_emulator import ChuckFault

        if kind not in FAULT_KINDS:
            raise ControlError(f"inject: unknown fault '{kind}' (one of {', '.join(FAULT_KINDS)})", user=True)
        target = FAULT_KINDS[kind][0]
        if target == "drive":
            axis = params.get("axis")
            n = len(self.drives.emulators)
            if axis is not None and not (isinstance(axis, int) and 0 <= axis < n):
                raise ControlError(f"--inject {kind}: axis={axis} is not a configured axis (0..{n - 1})", user=True)
            extra = {"code": int(params["code"])} if "code" in params else {}
            if kind == "bus_off" and axis is None:
                self.drives.inject(kind, None)
                return f"{kind} on axis all"
            self.drives.inject(kind, 0 if axis is None else axis, **extra)
            return f"{kind} on axis {0 if axis is None else axis}"
        if target == "chuck":
            chuck = self.chuck_emulator
            if chuck is None:
                raise ControlError(f"inject {kind}: this sim-cell runs no chuck emulator", user=True)
            count = params.get("count")
            if kind == "chuck_timeout":
                chuck.inject(ChuckFault.NO_REPLY, count)
            elif kind == "chuck_garbage":  # noise before each reply and the reply's CRC broken
                chuck.inject(ChuckFault.GARBAGE, count)
                chuck.inject(ChuckFault.BAD_CHECKSUM, count)
            elif kind == "chuck_port_gone":  # cable pulled: clear_faults() plugs it back
                chuck.port_gone()
            elif kind == "chuck_leak":
                chuck.inject(ChuckFault.LEAK)
            elif self.world_host is not None and self.world_host.world.held_index is None:
                self.world_host.arm_vacuum_loss(chuck)
            else:
                chuck.inject(ChuckFault.VACUUM_LOSS)
            return kind
        camera = self._world().camera
        if camera is None:
            raise ControlError(f"inject {kind}: this sim-cell serves no camera", user=True)
        camera.inject(kind, params.get("count", 1), int(params.get("after", 0)))
        return kind if not params.get("after") else f"{kind} after {int(params['after'])} capture(s)"

    def _lay_plate(self, on: bool) -> bool:
        camera = self._world().camera
        plate = self.config.calibration.plate
        if camera is None:
            raise ControlError("plate: this sim-cell serves no camera", user=True)
        if on and plate is None:
            raise ControlError("plate: the config has no [calibration.plate] to lay on the table", user=True)
        camera.lay_plate(plate if on else None)
        return camera.plate_laid

    def clear_faults(self) -> None:
        """Every injected device fault off (a drive FAULT still needs the controller's reset)."""
        self.drives.clear()
        if self.chuck_emulator is not None:
            self.chuck_emulator.clear()
            self.chuck_emulator.restore_port()
        if self.world_host is not None:
            self.world_host.disarm()
            if self.world_host.camera is not None:
                self.world_host.camera.clear()

    # ------------------------------------------------------------ the control channel
    def call(self, name: str, args: dict):
        """One control call -> a JSON-able value; ControlError when refused."""
        if name == "joints_deg":
            return self._world().joints_deg().tolist()
        if name == "tcp":
            return self._world().tcp().tolist()
        if name == "world_json":
            return self._world().world.to_json()
        if name == "prepare_cycle":
            w = self._world()
            w.world.reset(w.initial_parts)
            return None
        if name == "restore":
            w = self._world()
            w.world.reset(w.initial_parts)
            w.park_at_home()
            return None
        if name == "inject":
            params = args.get("params") or {}
            if not isinstance(params, dict):
                raise ControlError("inject: params must be an object", user=True)
            return self.inject(str(args.get("kind")), params)
        if name == "clear_faults":
            self.clear_faults()
            return None
        if name == "info":
            return self.info()
        if name == "plate":
            return self._lay_plate(bool(args.get("on")))
        if name == "drive_stats":
            return self.drives.stats()
        if name == "drive_trace":
            if "start" in args:
                rows = args["start"]
                if not isinstance(rows, int) or isinstance(rows, bool) or rows < 1:
                    raise ControlError(f"drive_trace: start must be a number of rows >= 1, got {rows!r}", user=True)
                self.drives.start_trace(rows)
                return None
            return self.drives.stop_trace()
        if self.world_host is not None:
            return self.world_host.extra_call(name, args)
        raise ControlError(f"sim-cell: unknown call {name!r} (one of {', '.join(CONTROL_CALLS)})", user=True)

    def close(self) -> None:
        if self.chuck_emulator is not None:
            self.chuck_emulator.stop()
            self.chuck_emulator = None
        if self.world_host is not None:
            self.world_host.close()
        self.drives.close()


def answer(host: CellHost, request: bytes) -> dict:
    """The reply to one request (bytes of JSON); never raises."""
    try:
        req = json.loads(request)
        if not isinstance(req, dict) or not isinstance(req.get("call"), str):
            raise ControlError("sim-cell: a request is {\"call\": NAME, \"args\": {...}}", user=True)
        args = req.get("args") or {}
        if not isinstance(args, dict):
            raise ControlError("sim-cell: args must be an object", user=True)
        return {"ok": True, "value": host.call(req["call"], args)}
    except ControlError as exc:
        return {"ok": False, "user": exc.user, "error": str(exc)}
    except ValueError as exc:  # bad JSON, a bad fault parameter
        return {"ok": False, "user": True, "error": f"sim-cell: bad request: {exc}"}
    except Exception as exc:  # noqa: BLE001 - every failure goes back to the caller
        return {"ok": False, "user": False, "error": f"sim-cell: {type(exc).__name__}: {exc}"}


def serve_connection(host: CellHost, conn, stop: threading.Event | None = None) -> None:
    """Answer requests on ``conn`` until it closes, ``close`` is called or ``stop`` is set."""
    while stop is None or not stop.is_set():
        try:
            if not conn.poll(0.2):
                continue
            request = conn.recv_bytes(1 << 20)
        except (EOFError, OSError):
            return
        try:
            is_close = json.loads(request).get("call") == "close"
        except (ValueError, AttributeError):
            is_close = False
        reply = {"ok": True, "value": None} if is_close else answer(host, request)
        try:
            conn.send_bytes(json.dumps(reply).encode())
        except (OSError, ValueError):
            return
        if is_close:
            return


def serve_control(host: CellHost, listener, stop: threading.Event) -> threading.Thread:
    """Accept authenticated connections on ``listener`` (a multiprocessing Listener with an authkey)
    in a thread, each served in a thread of its own, until ``stop`` is set."""

    from multiprocessing import AuthenticationError

    def accept_loop() -> None:
        while not stop.is_set():
            try:
                conn = listener.accept()
            except (OSError, EOFError, AuthenticationError):  # a failed authentication (not an OSError:
                # uncaught it ended this loop and every later client hung in the handshake), or closed
                if stop.is_set():
                    return
                continue
            threading.Thread(target=serve_connection, args=(host, conn, stop), name="sim-cell-control",
                             daemon=True).start()

    thread = threading.Thread(target=accept_loop, name="sim-cell-accept", daemon=True)
    thread.start()
    return thread


class ControlClient:
    """The controller's end of a control channel (a SimCell's child, or ``deltacell sim-cell``)."""

    CALL_TIMEOUT_S = 30.0

    def __init__(self, conn) -> None:
        self._conn = conn
        self._lock = threading.Lock()
        self.closed = False

    @classmethod
    def connect(cls, address: str, authkey: bytes) -> "ControlClient":
        """Connect to a ``deltacell sim-cell`` control socket; DriverError if it is not there or
        the key is wrong."""
        from multiprocessing import AuthenticationError
        from multiprocessing.connection import Client

        from drivers.interfaces import DriverError

        try:
            return cls(Client(address, family="AF_UNIX", authkey=authkey))
        except (OSError, EOFError, AuthenticationError) as exc:
            raise DriverError(f"sim-cell control {address}: cannot connect: {exc or type(exc).__name__}") from None

    def call(self, name: str, **args):
        """One call -> its value; UserError for a refused request, DriverError when the host is gone."""
        from ground.errors import UserError
        from drivers.interfaces import DriverError

        with self._lock:
            if self.closed:
                raise DriverError(f"sim-cell control: closed; cannot {name}")
            try:
                self._conn.send_bytes(json.dumps({"call": name, "args": args}).encode())
                if not self._conn.poll(self.CALL_TIMEOUT_S):
                    raise DriverError(f"sim-cell control: no answer to {name} within {self.CALL_TIMEOUT_S:g} s")
                reply = json.loads(self._conn.recv_bytes(1 << 24))
            except (EOFError, OSError, ValueError) as exc:
                raise DriverError(f"sim-cell control: lost during {name}: {exc or type(exc).__name__}") from None
        if reply.get("ok"):
            return reply.get("value")
        raise (UserError if reply.get("user") else DriverError)(reply.get("error", "sim-cell: call refused"))

    def close(self) -> None:
        with self._lock:
            if self.closed:
                return
            self.closed = True
            try:
                self._conn.send_bytes(json.dumps({"call": "close", "args": {}}).encode())
                self._conn.poll(2.0)
            except (OSError, ValueError):
                pass
            self._conn.close()


@dataclass(frozen=True)
class HostOptions:
    """What a SimCell asks its child for besides the config."""

    camera_socket: str | None
    never_boot: tuple[str, ...] = ()
    chuck: bool = True
    conveyor: dict | None = None


def config_to_json(config) -> dict:
    """A CellFileConfig as plain JSON (its folder included), for ``config_from_json`` in another process."""
    return {"config": config.model_dump(mode="json"), "base_dir": str(config.base_dir)}


def config_from_json(data: dict):
    from ground.config import parse_config

    return parse_config(data["config"], source="<sim cell config>", base_dir=Path(data["base_dir"]))


def _watch_parent(parent: int, done: threading.Event) -> None:
    while not done.wait(PARENT_CHECK_S):
        if os.getppid() != parent:
            done.set()
            return


def child_main() -> int:
    """The child of a SimCell (see the module doc)."""
    from drivers.child_process import connect_to_parent
    from drivers.cia402.realtime import promote_current_thread

    parent = os.getppid()
    promote_current_thread(HOST_PRIORITY)  # threads started from here inherit it
    sys.setswitchinterval(0.0005)  # the emulators get the GIL back within half a millisecond
    conn = connect_to_parent(AUTHKEY_ENV)
    setup = json.loads(conn.recv_bytes(1 << 22))
    options = HostOptions(setup["camera_socket"], tuple(setup.get("never_boot") or ()), bool(setup.get("chuck", True)),
                          setup.get("conveyor"))
    try:
        host = CellHost(config_from_json(setup), options.camera_socket, options.chuck, options.never_boot,
                        options.conveyor)
    except Exception as exc:  # noqa: BLE001 - the parent raises it with the same text
        conn.send_bytes(json.dumps({"ok": False, "error": str(exc), "type": type(exc).__name__}).encode())
        conn.close()
        return 1
    gc.freeze()  # the cyclic collector has little to scan in what was allocated for the set-up
    done = threading.Event()
    threading.Thread(target=_watch_parent, args=(parent, done), name="sim-cell-parent", daemon=True).start()
    try:
        conn.send_bytes(json.dumps({"ok": True, "value": host.info()}).encode())
        serve_connection(host, conn, done)
    finally:
        host.close()
        conn.close()
    return 0


if __name__ == "__main__":  # python -m sim_backend.cell_host ADDRESS
    sys.exit(child_main())
