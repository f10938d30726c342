"""A fast stand-in for controller.cell.CellController, for testing the API layer.

It runs the real transition table (controller.cell_states) but moves nothing:
commands change the state and are recorded in ``calls``, so a test can check
that a refused request reached no motion command.
"""
from __future__ import annotations

import queue
import threading
import time

import cv2
import numpy as np

from controller.acquisition_frames import AcquisitionFrames
from controller.cell import draw_acquisition
from controller.cell_states import CellState, Event, StateError, StateMachine, allowed_events
from ground.errors import UserError
from drivers.interfaces import Frame

MOTION_CALLS = frozenset({"power_on", "start", "resume", "jog", "jog_velocity", "goto", "calibrate"})


class FakeCell:
    def __init__(self) -> None:
        self.calls: list[tuple] = []
        self._subs: list[queue.Queue] = []
        self._sm = StateMachine(CellState.DISABLED, listener=self._on_transition)
        self._points: dict[str, dict] = {}
        self._jog: dict | None = None
        self._seq = 0
        self._mutex = threading.Lock()
        self.frames = AcquisitionFrames(keep=3)
        self._acq: dict | None = None
        self.cycle_s: float | None = None  # set: a started cycle ends by itself after this long

    # ------------------------------------------------------------ helpers for tests
    @property
    def state(self) -> CellState:
        return self._sm.state

    def moved(self) -> bool:
        return any(c[0] in MOTION_CALLS for c in self.calls)

    def _on_transition(self, tr) -> None:
        self._seq += 1
        self._publish({"type": "transition", "data": {"from": tr.source.value, "event": tr.event.value,
                                                      "to": tr.target.value, "at": tr.at}})

    def _publish(self, item: dict) -> None:
        for q in list(self._subs):
            q.put_nowait(item)

    # ------------------------------------------------------------ the CellController API
    def status(self) -> dict:
        state = self._sm.state
        return {"state": state.value, "fault": None, "homed": state not in (CellState.DISABLED,),
                "calibrated": False, "cycle": None,
                "tcp": {"x": 0.0, "y": 0.0, "z": -1500.0, "yaw_deg": 0.0},
                "joints_deg": [30.0, 30.0, 30.0, 0.0],
                "chuck": {"commanded": "release", "gripped": False, "vacuum_kpa": 0.0},
                "jog": self._jog, "allowed": [e.value for e in allowed_events(state)],
                "counters": {"cycles_done": 0, "steps_done": 0, "steps_failed": 0, "faults": 0},
                "last_error": None, "seq": self._seq, "time": time.time()}

    def subscribe(self) -> queue.Queue:
        q: queue.Queue = queue.Queue()
        self._subs.append(q)
        q.put_nowait({"type": "status", "data": self.status()})
        return q

    def unsubscribe(self, q: queue.Queue) -> None:
        if q in self._subs:
            self._subs.remove(q)

    def power_on(self) -> dict:
        self.calls.append(("power_on",))
        self._sm.fire(Event.POWER_ON)
        self._sm.fire(Event.HOMED)
        return self.status()

    def power_off(self) -> dict:
        self.calls.append(("power_off",))
        self._sm.fire(Event.POWER_OFF)
        return self.status()

    def start(self, cycles: int = 1, method: str | None = None, steps: list | None = None) -> dict:
        self._sm.fire(Event.START)
        self.calls.append(("start", cycles, method, steps))
        if self.cycle_s is not None:  # a cycle that ends by itself: capture, acquire, give up
            threading.Timer(self.cycle_s, self._finish_cycle).start()
        return {"cycle_id": 1, "steps": steps or [{"pick": "bracket", "place": "plate"}], "cycles": cycles}

    def _finish_cycle(self) -> None:
        with self._sm.lock:
            if self._sm.state == CellState.CAPTURE:
                self._sm.fire(Event.CAPTURED)
                self._sm.fire(Event.ABORT)

    def stop(self) -> dict:
        self.calls.append(("stop",))
        self._sm.fire(Event.STOP)
        return self.status()

    def pause(self) -> dict:
        self._sm.fire(Event.PAUSE)
        return self.status()

    def resume(self) -> dict:
        self._sm.fire(Event.RESUME)
        self.calls.append(("resume",))
        return self.status()

    def estop(self, reason: str = "operator e-stop") -> dict:
        self.calls.append(("estop", reason))
        self._jog = None
        self._sm.fire(Event.ESTOP)
        return self.status()

    def reset(self) -> dict:
        self.calls.append(("reset",))
        self._sm.fire(Event.RESET)
        return self.status()

    def jog(self, mode, axis, delta, speed=None, wait=True) -> dict:
        if abs(delta) > 50:
            raise UserError(f"jog {axis} by {delta}: beyond the soft limits")
        self._sm.fire(Event.JOG)
        self.calls.append(("jog", mode, axis, delta, speed))
        threading.Timer(0.2, self._step_done).start()  # a short step ends by itself
        return {"mode": mode, "axis": axis, "delta": delta}

    def _step_done(self) -> None:
        with self._sm.lock:
            if self._sm.state == CellState.JOG and self._jog is None:
                self._sm.fire(Event.JOG_DONE)

    def jog_velocity(self, mode, axis, velocity) -> dict:
        self._sm.fire(Event.JOG)
        self.calls.append(("jog_velocity", mode, axis, velocity))
        self._jog = {"mode": mode, "axis": axis, "velocity": velocity, "lease_s": 0.3}
        return {"mode": mode, "axis": axis, "velocity": velocity}

    def jog_renew(self) -> dict:
        if self._jog is None:
            raise StateError("no hold-to-run jog is running")
        self.calls.append(("jog_renew",))
        return {"renewed": True}

    def jog_stop(self) -> dict:
        self.calls.append(("jog_stop",))
        self._jog = None
        self._sm.fire(Event.JOG_DONE)
        return self.status()

    def teach(self, name: str, pixel=None) -> dict:
        self.calls.append(("teach", name, pixel))
        point = {"name": name, "x": 0.0, "y": 0.0, "z": -1500.0, "yaw_deg": 0.0,
                 "joints_deg": [30.0, 30.0, 30.0, 0.0], "pixel": list(pixel) if pixel else None,
                 "taught_at": time.time()}
        self._points[name] = point
        return point

    def points(self) -> list[dict]:
        return [self._points[k] for k in sorted(self._points)]

    def delete_point(self, name: str) -> None:
        if self._points.pop(name, None) is None:
            raise UserError(f"no taught point named {name!r}")

    def goto(self, name: str, wait: bool = False) -> dict:
        if name not in self._points:
            raise UserError(f"goto {name!r}: no taught point of that name")
        self._sm.fire(Event.GOTO)
        self.calls.append(("goto", name))
        self._sm.fire(Event.PLANNED)
        self._sm.fire(Event.ARRIVED)
        return {"name": name, "duration_s": 0.5}

    def calibrate(self, correspondences=None) -> dict:
        rows = correspondences or [(*p["pixel"], p["x"], p["y"]) for p in self._points.values() if p["pixel"]]
        if len(rows) < 4:
            raise UserError(f"calibrate: {len(rows)} correspondences; at least 4 are needed")
        self.calls.append(("calibrate", len(rows)))
        return {"homography": [[2.0, 0, -500], [0, -2.0, 500], [0, 0, 1]], "yaw_offset_deg": 0.0,
                "mirror": True, "rms_residual_mm": 0.1, "max_residual_mm": 0.2,
                "residuals_mm": [0.1] * len(rows), "points": len(rows), "condition": 10.0}

    def recent_cycles(self, n: int = 20) -> list[dict]:
        return [{"id": 2, "started_at": 1000.0, "ended_at": 1012.5, "outcome": "done", "ok": True,
                 "steps": [{"pick": "gear6", "place": "flange", "ok": True}], "faults": [], "detail": {}},
                {"id": 1, "started_at": 900.0, "ended_at": None, "outcome": "running", "ok": None,
                 "steps": [], "faults": [], "detail": {}}][:n]

    def record_acquisition(self, image: np.ndarray, sequence: int, what: str, acq: dict) -> dict:
        """Keep ``acq`` as made from ``image`` (capture ``sequence``) and publish it, as the cell does."""
        self._acq = self.frames.add(Frame(image, time.monotonic(), sequence), what, acq)
        cycle = getattr(self, "_cycle", None)
        self._publish({"type": "acquisition", "data": {"parts": len(acq.get("parts", [])), "method": acq.get("method"),
                                                       "for": what, "sequence": sequence,
                                                       "cycle": dict(cycle) if cycle else None}})
        return self._acq

    def last_acquisition(self):
        return self._acq

    def acquisition_at(self, sequence: int):
        kept = self.frames.get(sequence)
        return None if kept is None else kept.acquisition

    def acquisition_frames(self) -> list[dict]:
        return self.frames.listing()

    def acquisition_frame_png(self, sequence: int, overlay: bool = False):
        return self.frames.png(sequence, draw_acquisition if overlay else None)

    def last_plan(self):  # numpy values and a NaN, as a real plan may carry
        return {"duration_s": 1.0, "segments": [], "trajectory": {"t": np.array([0.0, 0.5])},
                "min_clearance_mm": float("nan")}

    def camera_png(self, overlay: bool = True) -> bytes:
        ok, buf = cv2.imencode(".png", np.zeros((4, 4), np.uint8))
        return buf.tobytes()

    def shutdown(self) -> None:
        self.calls.append(("shutdown",))


class ServedFake:
    """The real API and uvicorn server on a Unix socket in ``state_dir``, over a FakeCell, in a thread."""

    def __init__(self, state_dir, tcp_port: int | None = None, jog_lease_s: float = 0.3):
        from controller.api.app import ApiSettings, build_api
        from controller.api.auth import TokenStore
        from controller.api.paths import state_paths
        from controller.api.server import bind_loopback, bind_unix

        self.cell = FakeCell()
        self.paths = state_paths(state_dir)
        self.paths.root.mkdir(parents=True, exist_ok=True)
        self.tokens = TokenStore.load_or_create(self.paths.tokens)
        self.sockets = [bind_unix(self.paths.socket)]
        if tcp_port is not None:
            self.sockets.append(bind_loopback("127.0.0.1", tcp_port))
        port = self.sockets[1].getsockname()[1] if tcp_port is not None else None
        self.tcp_port = port
        self.app = build_api(self.cell, self.tokens,
                             ApiSettings(jog_lease_s=jog_lease_s, tcp_host="127.0.0.1" if port else None,
                                         tcp_port=port))
        self._stop = threading.Event()
        self._started = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        from controller.api.server import serve

        serve(self.app, self.sockets, on_started=self._started.set, stop=self._stop)

    def __enter__(self) -> "ServedFake":
        self._thread.start()
        if not self._started.wait(10):
            raise RuntimeError("the API server did not start")
        return self

    def __exit__(self, *exc) -> None:
        from controller.api.app import close_api

        self._stop.set()
        self._thread.join(10)
        close_api(self.app)
        for s in self.sockets:
            s.close()
        self.paths.socket.unlink(missing_ok=True)


def listening_addresses(port: int) -> list[str]:
    """Local addresses (hex, as /proc/net/tcp* spell them: 0100007F is 127.0.0.1) listening on ``port``."""
    found = []
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            with open(table) as f:
                rows = f.read().splitlines()[1:]
        except OSError:
            continue
        for row in rows:
            fields = row.split()
            addr, hexport = fields[1].split(":")
            if int(hexport, 16) == port and fields[3] == "0A":  # 0A: LISTEN
                found.append(addr)
    return found
