"""The cell controller: the state machine driving capture -> acquire -> plan -> execute.

``CellController`` is the one object the daemon, ``deltacell run`` and the
benches talk to. Every state change goes through the transition table in
``controller.cell_states`` (``TRANSITIONS``); setpoints reach the axes only
through ``_stream``, which refuses them outside ``MOTION_STATES``. FAULT and
ESTOP latch until ``reset()``.

Threads: the caller's (API handlers), one worker (a cycle, a goto, a jog) and
one monitor (polls the bus and the chuck at ~50 Hz, latches faults, pushes
status events to subscribers at ~20 Hz).

Errors: ``StateError`` (a UserError) for a command in the wrong state — the
daemon maps it to HTTP 409, so catch it before UserError; ``UserError`` for
bad arguments (400/422); nothing moves when either is raised.

JSON shapes (all plain dicts, JSON-able):

status()::

    {"state": "IDLE", "fault": null | {"kind": "bus", "text": "...", "at": 1765680000.1},
     "homed": true, "calibrated": true,
     "cycle": null | {"id": 12, "index": 0, "of": 1, "step_index": 1, "steps": 2,
                      "pick": "bracket", "place": "plate", "started_at": 1765680000.0},
     "tcp": {"x": 0.0, "y": 0.0, "z": -1500.0, "yaw_deg": 0.0},
     "joints_deg": [q0, q1, q2, q3],
     "chuck": {"commanded": "release", "gripped": false, "vacuum_kpa": 0.0},
     "jog": null | {"mode": "joint", "axis": 1, "velocity": 10.0, "lease_s": 0.3},
     "allowed": ["start", "jog", ...],       # events the table accepts now
     "counters": {"cycles_done": 0, "steps_done": 0, "steps_failed": 0, "faults": 0},
     "last_error": null | "one line",        # why the last cycle/goto was aborted
     "seq": 123, "time": 1765680000.2}

subscribe() queue items: ``{"type": "status", "data": status()}``, ``{"type":
"transition", "data": {"from", "event", "to", "at"}}``, ``{"type": "log",
"data": {"level", "message", "at", "cycle_id", "state"}}``, ``{"type":
"acquisition"|"plan"|"cycle", "data": ...}``. A slow subscriber's queue is
bounded (oldest items dropped).
"""
from __future__ import annotations

import logging
import queue
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from controller.backend import Backend
from controller.cell_states import (BUSY_STATES, LATCHED_STATES, MOTION_STATES, CellState, Event,
                                    StateError, StateMachine, Transition, allowed_events)
from controller.config import CellFileConfig
from controller.errors import UserError

log = logging.getLogger("deltacell.cell")

__all__ = ["CellController", "CellState", "Event", "StateError", "POINT_NAME_RE"]

POINT_NAME_RE = r"^[A-Za-z0-9][A-Za-z0-9_.\-]{0,63}$"
_SUBSCRIBER_QUEUE = 256


class _Aborted(Exception):
    """The worker must stop now (fault, estop or stop while paused); state already handled."""


@dataclass
class _JogLease:
    mode: str
    axis: int | str
    velocity: float
    expires: float


class CellController:
    """The cell: state machine + orchestration of camera, vision, planner, axes and chuck.

    ``config_path``: the config file ``calibrate`` writes [calibration] back to (None:
    the result goes to the store only). ``services``: the vision/planning/kinematics
    functions (``controller.services.Services``; default: the project's own).
    """

    def __init__(self, config: CellFileConfig, backend: Backend, store, *, services=None,
                 config_path: Path | None = None) -> None:
        from controller.services import default_services

        self.config = config
        self.backend = backend
        self.store = store
        self.services = services if services is not None else default_services(config)
        self.config_path = config_path
        self._sm = StateMachine(CellState.DISABLED, listener=self._on_transition)
        self._fault: dict | None = None
        self._last_error: str | None = None
        self._homed = False
        self._abort = threading.Event()
        self._stop_req = threading.Event()
        self._pause_req = threading.Event()
        self._resume_req = threading.Event()
        self._worker: threading.Thread | None = None
        self._subs: list[queue.Queue] = []
        self._subs_lock = threading.Lock()
        self._seq = 0
        self._joints = np.zeros(4)
        self._tcp = {"x": 0.0, "y": 0.0, "z": 0.0, "yaw_deg": 0.0}
        self._chuck = {"commanded": "none", "gripped": False, "vacuum_kpa": 0.0}
        self._cycle: dict | None = None
        self._counters = {"cycles_done": 0, "steps_done": 0, "steps_failed": 0, "faults": 0}
        self._last_frame = None
        self._last_acq: dict | None = None
        self._last_plan: dict | None = None
        self._jog: _JogLease | None = None
        self._calibration = self._initial_calibration()
        self._closed = threading.Event()
        self._monitor = threading.Thread(target=self._monitor_loop, name="cell-monitor", daemon=True)
        self._read_devices()
        self._monitor.start()

    # ------------------------------------------------------------------ state
    @property
    def state(self) -> CellState:
        """The current state (CellState)."""
        return self._sm.state

    def status(self) -> dict:
        """The JSON-able status (shape in the module docstring)."""
        with self._sm.lock:
            state = self._sm.state
            jog = self._jog
            return {
                "state": state.value,
                "fault": dict(self._fault) if self._fault else None,
                "homed": self._homed,
                "calibrated": self._calibration is not None,
                "cycle": dict(self._cycle) if self._cycle else None,
                "tcp": dict(self._tcp),
                "joints_deg": [float(v) for v in self._joints],
                "chuck": dict(self._chuck),
                "jog": None if jog is None else {"mode": jog.mode, "axis": jog.axis,
                                                 "velocity": jog.velocity,
                                                 "lease_s": self.config.daemon.jog_lease_s},
                "allowed": [e.value for e in allowed_events(state)],
                "counters": dict(self._counters),
                "last_error": self._last_error,
                "seq": self._seq,
                "time": time.time(),
            }

    def subscribe(self) -> queue.Queue:
        """A queue receiving status/transition/log/acquisition/plan/cycle events (see module doc)."""
        q: queue.Queue = queue.Queue(maxsize=_SUBSCRIBER_QUEUE)
        with self._subs_lock:
            self._subs.append(q)
        q.put_nowait({"type": "status", "data": self.status()})
        return q

    def unsubscribe(self, q: queue.Queue) -> None:
        with self._subs_lock:
            if q in self._subs:
                self._subs.remove(q)

    events = subscribe  # alias named in the brief

    def wait(self, timeout_s: float | None = None) -> CellState:
        """Block until the worker (cycle, goto, jog) has finished; returns the state then."""
        worker = self._worker
        if worker is not None:
            worker.join(timeout_s)
        return self.state

    # ------------------------------------------------------------ power
    def power_on(self, timeout_s: float = 30.0) -> dict:
        """DISABLED -> HOMING -> IDLE: enable every axis (CSP) and home; blocks until IDLE."""
        raise NotImplementedError

    def power_off(self) -> dict:
        """IDLE -> DISABLED: disable every axis (brakes hold). Returns status()."""
        raise NotImplementedError

    # ------------------------------------------------------------ cycles
    def start(self, cycles: int = 1, method: str | None = None, steps: list | None = None) -> dict:
        """IDLE -> CAPTURE: run ``cycles`` assembly cycles in the worker; returns at once.

        ``method``: 'fd'|'svm'|'fused' overriding every step's own; ``steps``: a list of
        {"pick": LABEL, "place": LABEL, "method"?: ...} replacing [cell].tasks.
        Returns {"cycle_id": first cycle's id, "steps": [...], "cycles": n}.
        """
        raise NotImplementedError

    def stop(self) -> dict:
        """Finish the current step, then IDLE (at once when nothing moves or when PAUSED)."""
        raise NotImplementedError

    def pause(self) -> dict:
        """Decelerate along the path and hold (EXECUTE -> PAUSED at the next chance)."""
        raise NotImplementedError

    def resume(self) -> dict:
        """PAUSED -> EXECUTE: continue the paused trajectory from where it stopped."""
        raise NotImplementedError

    def estop(self, reason: str = "operator e-stop") -> dict:
        """Any state -> ESTOP: quick stop every axis now, drop the queued setpoints (latched)."""
        raise NotImplementedError

    def reset(self) -> dict:
        """FAULT/ESTOP -> DISABLED: reset drive and chuck faults and clear the latch."""
        raise NotImplementedError

    # ------------------------------------------------------------ jog / teach
    def jog(self, mode: str, axis: int | str, delta: float, speed: float | None = None,
            wait: bool = True) -> dict:
        """One jog step from IDLE: ``mode`` 'joint' (axis 0..3, delta deg) or 'cartesian'
        (axis 'x'|'y'|'z'|'yaw', delta mm or deg). ``speed`` mm/s at the TCP (capped at
        [robot].jog_speed_max <= 250 mm/s; joint steps are slowed to keep the TCP under
        it). A target beyond the soft limits is refused (UserError) and nothing moves.
        """
        raise NotImplementedError

    def jog_velocity(self, mode: str, axis: int | str, velocity: float) -> dict:
        """Hold-to-run jog at ``velocity`` (deg/s joint, mm/s or deg/s cartesian; TCP <= 250 mm/s).

        Moves until ``jog_stop()`` or until ``jog_renew()`` has not been called for
        [daemon].jog_lease_s; stops short of the soft limits.
        """
        raise NotImplementedError

    def jog_renew(self) -> dict:
        """Extend the hold-to-run lease by [daemon].jog_lease_s (StateError when no jog runs)."""
        raise NotImplementedError

    def jog_stop(self) -> dict:
        """End a hold-to-run jog now (decelerates, then IDLE)."""
        raise NotImplementedError

    def teach(self, name: str, pixel: tuple[float, float] | None = None) -> dict:
        """Store the current pose under ``name`` (durably). ``pixel`` (u_px, v_px): the image
        mark under the TCP, making the point a calibration correspondence.
        Returns {"name", "x", "y", "z", "yaw_deg", "joints_deg", "pixel", "taught_at"}.
        """
        raise NotImplementedError

    def points(self) -> list[dict]:
        """Every taught point (shape as teach() returns), by name."""
        return self.store.points()

    def delete_point(self, name: str) -> None:
        """Forget a taught point (UserError when unknown)."""
        raise NotImplementedError

    def goto(self, name: str, wait: bool = False) -> dict:
        """IDLE -> PLAN -> EXECUTE -> IDLE: move to a taught point through plan_move (avoiding
        the last acquisition's parts). Planning is synchronous (refusals raise UserError,
        nothing moves); execution runs in the worker. Returns {"name", "duration_s"}.
        """
        raise NotImplementedError

    # ------------------------------------------------------------ calibration
    def calibrate(self, correspondences: list[tuple[float, float, float, float]] | None = None) -> dict:
        """Image -> table homography from >= 4 (u_px, v_px, x_mm, y_mm); None: the taught points
        that carry a pixel. Refuses an ill-conditioned set (UserError). Stores the result
        in the store and (when ``config_path``) in its [calibration] section.
        Returns {"homography", "yaw_offset_deg", "mirror", "rms_residual_mm",
        "max_residual_mm", "residuals_mm", "points", "condition"}.
        """
        raise NotImplementedError

    # ------------------------------------------------------------ views
    def last_acquisition(self) -> dict | None:
        """The last acquisition (DESIGN acquire JSON) + per part "robot": {x, y, yaw_deg}."""
        return self._last_acq

    def last_plan(self) -> dict | None:
        """The last plan: Plan.to_json() + "trajectory": {t, xyz, yaw, q, grip} lists (the rows
        the axes receive) + "segments" [{name, t_start, t_end}] + "scene" (the scene JSON)."""
        return self._last_plan

    def camera_png(self, overlay: bool = True) -> bytes:
        """The latest camera frame as PNG (with the last acquisition drawn when ``overlay``)."""
        raise NotImplementedError

    def shutdown(self) -> None:
        """Stop the worker and monitor, disable the axes, close the backend (idempotent)."""
        raise NotImplementedError

    # ------------------------------------------------------------ internals
    def _initial_calibration(self):
        return None

    def _on_transition(self, tr: Transition) -> None:
        self._seq += 1
        log.info("%s --%s--> %s", tr.source.value, tr.event.value, tr.target.value,
                 extra={"state": tr.target.value,
                        "cycle_id": self._cycle["id"] if self._cycle else None})
        self._publish({"type": "transition", "data": {"from": tr.source.value, "event": tr.event.value,
                                                      "to": tr.target.value, "at": tr.at}})

    def _publish(self, item: dict) -> None:
        with self._subs_lock:
            subs = list(self._subs)
        for q in subs:
            try:
                q.put_nowait(item)
            except queue.Full:
                try:
                    q.get_nowait()
                    q.put_nowait(item)
                except (queue.Empty, queue.Full):
                    pass

    def _read_devices(self) -> None:
        pass

    def _monitor_loop(self) -> None:
        while not self._closed.wait(0.02):
            self._read_devices()
