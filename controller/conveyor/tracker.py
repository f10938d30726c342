"""The tracking cycle: see parts on the belt, queue them, intercept, grip while moving, place, next.

``TrackingCell`` runs on the cell's devices through their interfaces only (MotionBus, Chuck,
Camera, BeltEncoder), so it is the same on the simulated cell and on hardware:

- a vision thread triggers the camera every ``trigger_mm`` of belt travel, takes the exposure's
  encoder count from the encoder's history at the frame's stamp (less ``latency_s``), recognises
  the frame, maps its parts to the robot frame and merges them into the queue;
- the motion loop picks the next target (``window.choose``), plans its interception from where
  the robot stands (``intercept.plan_pick``) and streams it at the bus's pace a few tens of ms
  ahead. Each setpoint is corrected, by the plan's ``track`` weight, by where the target is now
  predicted (the queue's latest estimate carried by the live encoder count, ``setpoint_lag_s``
  ahead: setpoint -> motor) against where the plan assumed it: belt speed changes and later
  sightings are followed while riding with the part. The chuck grips and releases on the plan's
  marks, shifted by the lag;
- faults latch and stop the axes (quick stop) as in the table cell: the encoder lost (heartbeat
  or positions), the belt stopped while a pick rides on it, the target lost mid-approach (it
  would be gripped past the window's end, or is far from where its pick was planned), the vacuum
  lost while carrying, a chuck fault, a bus fault. A grip not confirmed (the cup did not seal, the
  chuck fine) misses that part (``grip_failed``) and the cell goes on; the chuck grips only once
  the drives report the TCP on the part (z and x-y), and not at all if the ride ends first.

``setpoint_lag_s`` (None in [conveyor]) is measured at start-up on the move to the start pose:
the delay that best lines the reported joint positions up with the setpoints streamed.
"""
from __future__ import annotations

import math
import sys
import threading
import time
from dataclasses import dataclass, field, replace
from typing import Any, Callable

import numpy as np

from controller.conveyor.belt import BeltFrame, belt_estimate, count_at_time
from controller.conveyor.intercept import (MovingTarget, Obstacle, PickParams, PickPlan, cart_limits, plan_pick,
                                           ruckig_segment, sample_segment)
from controller.conveyor.lookahead import Lookahead
from controller.conveyor.queue import Sighting, TrackEntry, merge, prune
from controller.conveyor.window import Window, choose
from controller.cycle import robot_parts
from drivers.interfaces import DriverError
from ground.errors import UserError

#: setpoints streamed at a time (rows; how many are kept queued: controller.conveyor.lookahead)
CHUNK_ROWS = 5
#: a live correction larger than this (mm) means the pick's target is not where it was planned
MAX_CORRECTION_MM = 40.0
#: the plan starts this long after it is made (planning takes 3-6 ms, 12 at most seen; its first row waits for it:
#: a pick started early grips the part upstream of where it was judged, maybe outside the window)
PLAN_LEAD_S = 0.025
#: a belt slower than this share of the speed a pick was planned at, while riding, is a stop
STOPPED_SHARE = 0.3
#: SCHED_FIFO priorities of the motion loop and the vision thread, the table cell's decision
#: window's (controller.cell.DECISION_PRIORITY = 10), the streaming one above: under normal
#: scheduling a machine busy with real-time simulated devices left the vision seconds per frame
MOTION_PRIORITY = 11
VISION_PRIORITY = 10
#: a sighting this close (mm, beyond its radius) to the TCP while the chuck holds is the carried part
HELD_MARGIN_MM = 40.0
#: the chuck grips once the drives report the TCP this close (mm) above the part's top
GRIP_Z_TOLERANCE_MM = 1.0
#: at the plan's end of the grip, the chuck grips with the TCP this close (mm) above the part's top
GRIP_LATE_Z_MM = 5.0
#: ... and only with the TCP (as the drives report it) this close (mm) to the part's grip point in
#: x-y: motors late behind the rows under load left it 6-10 mm behind the part, the cup did not seal
GRIP_XY_TOLERANCE_MM = 3.0
#: grips not confirmed in a row (no chuck fault) that mean the cup or its vacuum, not the parts
GRIP_FAILS_LATCH = 3
#: how often the chuck is read while it carries a part (s)
VACUUM_POLL_S = 0.01
#: a part's sighting this close (mm) to the frame's edge along the belt is cut off: not used
EDGE_PX = 3.0


@dataclass
class Devices:
    bus: Any  # drivers.interfaces.MotionBus
    chuck: Any  # Chuck
    camera: Any  # Camera
    encoder: Any  # BeltEncoder


@dataclass
class PickRecord:
    entry_id: int
    label: str
    seen_at_s: float
    started_s: float
    grip_at_s: float
    release_at_s: float
    intercept_s: float
    plan_ms: float
    iterations: int
    slowdowns: int
    grip_confirmed: bool | None = None
    released: bool | None = None
    error: str | None = None
    grip_xy_mm: float | None = None  # the TCP (drives) to the part's grip point at the grip command
    vacuum_lost: str | None = None  # set by the chuck's watch while carrying
    carrying: threading.Event = field(default_factory=threading.Event)  # cleared: the watch stops


@dataclass
class TrackingLog:
    """What the run did (times: time.monotonic())."""

    frames: int = 0
    sightings: int = 0
    duplicates_merged: int = 0
    picks: list[PickRecord] = field(default_factory=list)
    missed: list[tuple[int, str, str, str | None]] = field(default_factory=list)  # id, reason, detail, label
    fault: dict | None = None
    setpoint_lag_s: float | None = None
    vision_ms: list[float] = field(default_factory=list)
    plan_ms: list[float] = field(default_factory=list)
    timeline: list[tuple[float, str, str]] = field(default_factory=list)  # t, event, detail


def next_row_time(state, period_s: float) -> float:
    """When a row streamed now goes out (monotonic s): after the rows still queued, one a period.
    Local on purpose: a SYNC loop that slips under load makes any long-term cycle clock drift."""
    return state.timestamp_s + (state.queued + 1) * period_s


class SyncRate:
    """The bus's period as it runs (s per SYNC, from the cycle counter over >= 50 ms between reads):
    a loop slowed by a loaded machine sends the rows later than the nominal period says."""

    def __init__(self, period_s: float) -> None:
        self.nominal = period_s
        self.period = period_s
        self._ref: tuple[float, int] | None = None

    def feed(self, state) -> float:
        if self._ref is None or state.cycle < self._ref[1]:
            self._ref = (state.timestamp_s, state.cycle)
        dt, dc = state.timestamp_s - self._ref[0], state.cycle - self._ref[1]
        if dt >= 0.05 and dc > 0:
            measured = min(max(dt / dc, self.nominal), 3.0 * self.nominal)
            self.period = 0.7 * self.period + 0.3 * measured
            self._ref = (state.timestamp_s, state.cycle)
        return self.period


class TrackingFault(Exception):
    def __init__(self, kind: str, text: str) -> None:
        super().__init__(f"{kind}: {text}")
        self.kind, self.text = kind, text


class TrackingCell:
    """One conveyor-tracking robot (see the module docstring)."""

    def __init__(self, config, devices: Devices, acquire: Callable[[np.ndarray, tuple[str, ...]], dict],
                 calibration, part_heights: dict, grip_offsets: dict, kin,
                 progress: Callable[[str], None] = lambda s: None,
                 on_missed: Callable[[TrackEntry, str, tuple[float, float]], None] | None = None,
                 on_fault: Callable[[str, str], None] | None = None,
                 on_frame: Callable[[Any], None] | None = None) -> None:
        """``on_fault(kind, text)``: latches a fault the cell's way (and stops the axes) instead of
        the tracker's own quick stop; ``on_frame(frame)``: every triggered frame, once captured."""
        self.config = config
        self.conv = config.conveyor
        self.dev = devices
        self.acquire = acquire
        self.cal = calibration
        self.heights = part_heights
        self.grips = grip_offsets
        self.kin = kin
        self.progress = progress
        self.on_missed = on_missed
        self.on_fault = on_fault
        self.on_frame = on_frame
        self.est = None  # the latest belt estimate (BeltEstimate)
        self.target: int | None = None  # the entry being picked
        self.robot = config.robot
        self.period = config.robot.control_period_s
        self.frame = BeltFrame.of(self.conv)
        self.window = Window(self.conv.window.upstream_mm, self.conv.window.downstream_mm)
        self.pick_labels = tuple(self.conv.pick)
        self.params = pick_params(config, self.heights)
        self.lag_s = self.conv.setpoint_lag_s
        self.log = TrackingLog()
        self._lock = threading.Lock()
        self._queue: tuple[TrackEntry, ...] = ()
        self._next_id = 0
        self._stop = threading.Event()
        self._fault_event = threading.Event()
        self._vision: threading.Thread | None = None
        self._pose = None  # where the robot stands at rest (x, y, z, yaw)
        self._on_fixture = False  # _pose is a release's, on the fixture: the next pick rises off it
        self._releaser: threading.Thread | None = None  # the last pick's release, still confirming
        self._grip_fails = 0  # grips not confirmed in a row
        self.lookahead = Lookahead(self.period)  # rows queued ahead while riding
        self._blocked: dict[int, str] = {}  # the last collision that kept each entry queued
        self.sync_rate = SyncRate(self.period)
        import collections

        self._tcp_log: collections.deque = collections.deque(maxlen=2000)  # (t, x, y, holding)
        self.t0 = time.monotonic()

    # ------------------------------------------------------------------ start and stop
    def power_on(self) -> None:
        """Encoder up, axes enabled and homed, then to the start pose above the fixture (the lag measured)."""
        self.dev.bus.enable()
        self.dev.bus.home()
        self.prepare()

    def prepare(self) -> None:
        """Encoder up, then the enabled and homed axes to the start pose above the fixture (the lag measured)."""
        bus, enc = self.dev.bus, self.dev.encoder
        from drivers.interfaces import LifecycleState

        if enc.lifecycle_state == LifecycleState.INACTIVE:
            enc.activate()
        deadline = time.monotonic() + 2.0
        while enc.read().received < 3:
            if time.monotonic() > deadline:
                raise TrackingFault("encoder_lost", "no position from the belt encoder within 2 s of its start")
            time.sleep(0.01)
        q = np.array([a.position_deg for a in bus.read().axes])
        xyz = self.kin.fk(q[None, :3])[0]
        start = (float(xyz[0]), float(xyz[1]), float(xyz[2]), float(q[3]))
        f = self.params.fixture
        goal = (f[0], f[1], self.params.cruise_z, f[2])
        t, xyzs, yaw = self._move_rows(start, goal)
        sent = self._stream_fixed(t, xyzs, yaw, record=True)
        if self.lag_s is None:
            self.lag_s = sent
        self.log.setpoint_lag_s = self.lag_s
        self._pose = goal

    def _move_rows(self, start, goal):
        traj = ruckig_segment(start, (0.0,) * 4, goal, (0.0,) * 4, cart_limits(self.robot, 0.3))
        n = int(math.ceil(traj.duration / self.period)) + 1
        t = np.arange(n) * self.period
        rows = sample_segment(traj, np.minimum(t, traj.duration))
        return t, rows[:, :3], rows[:, 3]

    def _stream(self, q: np.ndarray) -> None:
        """Queue setpoint rows; a fault the bus latched since its last read is a TrackingFault
        (latched, reported), not a device error that ends the run without a report."""
        try:
            self.dev.bus.stream(q)
        except DriverError as exc:
            raise TrackingFault("bus", str(exc)) from None

    def _stream_fixed(self, t, xyz, yaw, record: bool) -> float | None:
        """Stream a fixed move; with ``record``, the measured setpoint -> motor lag (s, ``setpoint_lag``)."""
        q = self.kin.ik_pose(xyz, yaw)
        if not np.isfinite(q).all():
            raise UserError("conveyor: the move to the start pose above the fixture leaves the workspace")
        bus = self.dev.bus
        fe: list[tuple[float, float]] = []
        # a fixed move is queued whole: nothing corrects it on the way, and a loop that streamed it
        # 80 ms ahead let the queue run dry on a loaded machine (a following error latched)
        self._stream(q)
        while True:
            st = bus.read()
            if st.fault is not None:
                raise TrackingFault("bus", st.fault)
            if record:
                fe.extend((a.velocity_deg_s, a.following_error_deg) for a in st.axes[:3])
            if st.queued == 0:
                break
            time.sleep(self.period)
        if not record:
            return None
        return setpoint_lag(np.asarray(fe, float).reshape(-1, 2), self.period)

    def start(self) -> None:
        self._vision = threading.Thread(target=self._vision_loop, name="conveyor-vision", daemon=True)
        self._vision.start()

    def stop(self) -> None:
        self._stop.set()
        if self._vision is not None:
            self._vision.join(timeout=5.0)

    # ------------------------------------------------------------------ vision
    def _vision_loop(self) -> None:
        from drivers.cia402.realtime import promote_current_thread

        promote_current_thread(VISION_PRIORITY)
        last_count: float | None = None
        enc, cam = self.dev.encoder, self.dev.camera
        while not self._stop.is_set() and not self._fault_event.is_set():
            try:
                r = enc.read()
                if last_count is not None and abs(self.frame.travel_mm(last_count, r.count)) < self.conv.trigger_mm:
                    time.sleep(0.004)
                    continue
                t_start = time.monotonic()
                frame = cam.capture()
                if self.on_frame is not None:
                    self.on_frame(frame)
                count = count_at_time(enc.history(), frame.timestamp_s - self.conv.latency_s)
                last_count = count
                acq = self.acquire(frame.image, self.pick_labels)
                parts = robot_parts(acq, self.cal, self.heights, self.config.cell.unknown_part_height_mm,
                                    grip_offsets=self.grips)
            except DriverError as exc:
                self._latch("camera", str(exc))
                return
            except UserError as exc:
                self._event("vision", f"frame refused: {exc}")
                continue
            sightings = []
            held = self._held_at(frame.timestamp_s)
            for p, region in zip(parts, acq.get("parts", [])):
                if "touches_border" in (region.get("flags") or ()):
                    continue  # cut by the frame's edge: its centroid is not the part's
                if abs(float(self.frame.across(p.x, p.y))) > self.conv.width_mm / 2.0:
                    continue  # not on the belt
                if held is not None and math.hypot(p.x - held[0], p.y - held[1]) < p.radius_mm + HELD_MARGIN_MM:
                    continue  # the part the robot carries off
                sightings.append(Sighting(p.label if p.label in self.heights else None, p.x, p.y, p.yaw_deg, count,
                                          frame.timestamp_s, p.radius_mm, p.height_mm, p.symmetry,
                                          tuple(region.get("flags") or ())))
            with self._lock:
                first_new = self._next_id
                q, merged, self._next_id = merge(self._queue, sightings, self.frame, self._next_id)
                new = [e for e in q if e.id >= first_new]
                self._queue = prune(q, self.frame, count, self.window.downstream_mm + 600.0)
            for e in new:
                self._event("queued", f"{e.label} #{e.id} at ({e.x:.0f}, {e.y:.0f}) count {e.count:.0f} "
                                      f"frame {frame.sequence}")
            self.log.frames += 1
            self.log.sightings += len(sightings)
            self.log.duplicates_merged += merged
            self.log.vision_ms.append((time.monotonic() - t_start) * 1000.0)

    # ------------------------------------------------------------------ motion
    def run(self, duration_s: float, drain_s: float = 0.0, end_feed: Callable[[], None] | None = None,
            halt: Callable[[], bool] = lambda: False) -> TrackingLog:
        """Track for ``duration_s``, then ``end_feed()`` and go on until the queue is done or ``drain_s``;
        ``halt()`` true ends it between two picks."""
        from drivers.cia402.realtime import demote_current_thread, promote_current_thread

        t_feed_end = time.monotonic() + duration_s
        t_end = t_feed_end + drain_s
        fed = True
        promoted = promote_current_thread(MOTION_PRIORITY)
        switch = sys.getswitchinterval()
        sys.setswitchinterval(0.001)  # the GIL changes hands within a ms between motion and vision
        try:
            while time.monotonic() < t_end and not self._fault_event.is_set() and not halt():
                now = time.monotonic()
                if fed and now >= t_feed_end:
                    fed = False
                    if end_feed is not None:
                        end_feed()
                self._check_devices()
                if not fed and not self._pending():
                    break
                self._step()
            if not self._fault_event.is_set():
                self._retract()
        except TrackingFault as exc:
            self._latch(exc.kind, exc.text)
        finally:
            sys.setswitchinterval(switch)
            if promoted:
                demote_current_thread()
        return self.log

    def _pending(self) -> bool:
        with self._lock:
            return any(e.state == "queued" and e.label in self.pick_labels for e in self._queue)

    def _check_devices(self) -> None:
        err = self.dev.encoder.error()
        if err is not None:
            raise TrackingFault("encoder_lost", err)
        st = self.dev.bus.read()
        if st.fault is not None:
            raise TrackingFault("bus", st.fault)

    def _belt(self, t: float):
        self.est = belt_estimate(self.dev.encoder.history(), t)
        return self.est

    def refresh_belt(self) -> None:
        """The belt estimate brought up to date (while no pick runs: a paused cell's view)."""
        self._belt(time.monotonic())

    def entries(self) -> tuple[TrackEntry, ...]:
        """The queue as it stands."""
        with self._lock:
            return self._queue

    def _retract(self) -> None:
        """Up from the fixture after the last release to the cruise height, at rest (no pick follows)."""
        if self._releaser is not None:
            self._releaser.join(timeout=1.0)
        if not self._on_fixture:
            return
        x, y, z, yaw = self._pose
        goal = (x, y, self.params.cruise_z, yaw)
        t, xyz, yaws = self._move_rows(self._pose, goal)
        self._stream_fixed(t, xyz, yaws, record=False)
        self._pose, self._on_fixture = goal, False

    def _step(self) -> None:
        # the pick is planned for when its first row will go out: after the rows still queued (the
        # last pick's release), so that it follows on from them
        st = self.dev.bus.read()
        t_ready = max(time.monotonic() + PLAN_LEAD_S, next_row_time(st, self.sync_rate.period))
        est = self._belt(t_ready)
        count = est.count_at(t_ready)
        speed = est.speed_mm_s(self.frame)
        with self._lock:
            entries = self._queue
        along = lambda e: float(self.frame.along(*e.at(self.frame, count)))  # noqa: E731
        vx, vy = speed * self.frame.ux, speed * self.frame.uy
        t_plan = time.perf_counter()

        targets: dict[int, MovingTarget] = {}

        def plan(e: TrackEntry) -> PickPlan:
            targets[e.id] = self._target(e, count, vx, vy)
            return plan_pick(self.robot, self._pose, targets[e.id], self.params,
                             self._obstacles(entries, e, count, vx, vy), kin=self.kin,
                             from_release=self._on_fixture, to_release=True)

        choice = choose(entries, self.pick_labels, self.frame, self.window, along, speed, plan, 0.3)
        plan_ms = (time.perf_counter() - t_plan) * 1000.0
        for entry_id, reason, detail in choice.missed:
            self._mark(entry_id, "missed", reason, detail, count)
        for entry_id, detail in choice.blocked:
            if self._blocked.get(entry_id) != detail:  # once per entry and reason: it is retried every step
                self._blocked[entry_id] = detail
                self._event("blocked", f"#{entry_id}: {detail}")
        if choice.plan is None:
            if self._on_fixture:  # nothing to pick at once: up off the placed part, and wait there
                self._retract()
                return
            time.sleep(min(choice.wait_s, 0.02) if choice.wait_s is not None else 0.01)
            return
        self.log.plan_ms.append(plan_ms)
        self._execute(choice.entry, choice.plan, targets[choice.entry.id], t_ready, plan_ms, speed)

    def _target(self, e: TrackEntry, count: float, vx: float, vy: float) -> MovingTarget:
        x, y = e.at(self.frame, count)
        gx, gy = self._grip_point(e, x, y)
        return MovingTarget(gx, gy, 0.0, vx, vy, self.config.cell.table_z + e.height_mm, e.yaw_deg, e.symmetry,
                            e.radius_mm, e.height_mm, x - gx, y - gy)

    def _grip_point(self, e: TrackEntry, x: float, y: float) -> tuple[float, float]:
        from controller.cycle import part_to_table

        off = part_to_table(e.yaw_deg, False) @ np.asarray(self.grips.get(e.label, (0.0, 0.0)), float)
        return x + float(off[0]), y + float(off[1])

    def _obstacles(self, entries, target: TrackEntry, count: float, vx: float, vy: float) -> list[Obstacle]:
        tz = self.config.cell.table_z
        out = []
        for e in entries:
            if e.id == target.id or e.state in ("picked", "missed"):
                continue
            x, y = e.at(self.frame, count)
            out.append(Obstacle(f"{e.label or 'unknown part'} #{e.id}", x, y, e.radius_mm, tz, tz + e.height_mm,
                                0.0, vx, vy))
        return out

    def _mark(self, entry_id: int, state: str, reason: str | None, detail: str, count: float) -> None:
        gone = None
        with self._lock:
            entries = list(self._queue)
            for i, e in enumerate(entries):
                if e.id == entry_id:
                    entries[i] = replace(e, state=state, reason=reason)
                    if state == "missed":
                        self.log.missed.append((entry_id, reason or "other", detail, e.label))
                        gone = e
            self._queue = tuple(entries)
        if gone is not None:
            self._event("missed", f"{gone.label} #{gone.id}: {reason}: {detail}")
            if self.on_missed is not None:
                self.on_missed(gone, reason or "other", gone.at(self.frame, count))

    def _entry(self, entry_id: int) -> TrackEntry | None:
        with self._lock:
            return next((e for e in self._queue if e.id == entry_id), None)

    def _execute(self, entry: TrackEntry, plan: PickPlan, planned: MovingTarget, planned_at: float,
                 plan_ms: float, speed: float) -> None:
        """Stream ``plan`` with the live correction; grip and release on its marks.

        Times follow the rows as the bus sends them (a row streamed now goes out after those
        queued, ``BusClock``), not the wall clock: a late loop delays the motion, never the marks
        against it."""
        self._mark(entry.id, "picking", None, "", 0.0)
        self.target = entry.id
        try:
            self._ride(entry, plan, planned, planned_at, plan_ms, speed)
        finally:
            self.target = None
            if self.log.picks:  # however the ride ended (a fault, a device error): its vacuum watch stops
                self.log.picks[-1].carrying.clear()

    def _ride(self, entry: TrackEntry, plan: PickPlan, planned: MovingTarget, planned_at: float,
              plan_ms: float, speed: float) -> None:
        bus = self.dev.bus
        rec = PickRecord(entry.id, entry.label or "?", entry.first_seen_s, 0.0, plan.grip_at_s, plan.release_at_s,
                         plan.intercept_s, plan_ms, plan.iterations, plan.slowdowns)
        self.log.picks.append(rec)
        lag = self.lag_s or 0.0
        lag_rows = lag / self.period
        n = len(plan.t)
        i = 0
        gripper: threading.Thread | None = None
        releaser: threading.Thread | None = None
        ride = plan.segment("descend").t_start, plan.segment("lift").t_end
        grip_end = plan.segment("grip").t_end
        gave_up = False
        underruns = 0
        start_offset = (0.0, 0.0)
        while True:
            # (the first turn of a ride follows the planning or a wait for the target: not a stall)
            ahead = self.lookahead.turn(resting=i == 0)
            st = bus.read()
            if st.fault is not None:
                raise TrackingFault("bus", st.fault)
            err = self.dev.encoder.error()
            if err is not None:
                raise TrackingFault("encoder_lost", err)
            row_s = self.sync_rate.feed(st)
            first = next_row_time(st, row_s)
            self._note_tcp(st, gripper is not None and releaser is None)
            if 0 < i < n and st.queued == 0:
                underruns += 1
            # the plan's time at the motors now: the row going out, less the setpoint -> motor lag
            rel = (i - st.queued - lag_rows) * self.period
            if i == 0 and first < planned_at - 0.5 * row_s:
                time.sleep(min(planned_at - first, 0.05))
                continue
            if i < n and st.queued < ahead:
                k = min(n - i, max(CHUNK_ROWS, ahead - st.queued))
                if i == 0:
                    rec.started_s = first
                    late = (first - planned_at) * 1000.0
                    self._event("pick", f"{entry.label} #{entry.id}: intercept in {plan.intercept_s:.3f} s, "
                                        f"started {late:.0f} ms after the plan's start")
                live = self._entry(entry.id) or entry
                t_abs = first + np.arange(k) * row_s + lag  # when the motors will be at these rows
                est = self._belt(time.monotonic())
                counts = est.count_at(t_abs)
                lx, ly = live.at(self.frame, counts)
                gx, gy = self._grip_point(live, 0.0, 0.0)
                px, py = planned.at(plan.t[i:i + k])
                w = plan.track[i:i + k]
                xyz = plan.xyz[i:i + k].copy()
                xyz[:, 0] += w * (lx + gx - px)
                xyz[:, 1] += w * (ly + gy - py)
                dx, dy = lx + gx - px, ly + gy - py
                if i == 0:  # a late start (planning took a while) is taken up by the correction's ramp
                    start_offset = (float(dx[0]), float(dy[0]))
                dmax = float(np.max(w * np.hypot(dx - start_offset[0], dy - start_offset[1])))
                if dmax > MAX_CORRECTION_MM and rel < plan.grip_at_s:  # (once held, the belt no longer matters)
                    hist = self.dev.encoder.history()
                    raise TrackingFault("target_lost", f"{entry.label} #{entry.id} is {dmax:.0f} mm from where its "
                                                       "pick was planned (the belt or the part moved otherwise; "
                                                       f"row {i}, belt {est.speed_mm_s(self.frame):.0f} mm/s, "
                                                       f"planned at {speed:.0f}; last position "
                                                       f"{(time.monotonic() - hist[-1][0]) * 1000:.0f} ms old)")
                q = self.kin.ik_pose(xyz, plan.yaw[i:i + k])
                if not np.isfinite(q).all():
                    raise TrackingFault("target_lost", f"{entry.label} #{entry.id}: the corrected path leaves the "
                                                       "workspace")
                # riding with it: the belt must still run as planned, the grip must fall in the window
                if ride[0] - 0.05 <= rel <= ride[1] and speed > 1e-6 and \
                        est.speed_mm_s(self.frame) < STOPPED_SHARE * speed:
                    raise TrackingFault("belt_stopped", f"belt at {est.speed_mm_s(self.frame):.0f} mm/s while "
                                                        f"riding with {entry.label} #{entry.id} (planned at "
                                                        f"{speed:.0f} mm/s)")
                if rel < plan.grip_at_s:
                    t_grip = first + (plan.grip_at_s - plan.t[i]) * row_s / self.period + lag
                    ga = float(self.frame.along(*live.at(self.frame, est.count_at(t_grip))))
                    if ga > self.window.downstream_mm + 20.0:
                        raise TrackingFault("target_lost", f"{entry.label} #{entry.id} would be gripped at "
                                                           f"{ga:.0f} mm, past the window")
                self._stream(q)
                i += k
            # the motors late behind the rows (a loaded machine): the grip waits for them, as long as
            # the plan rides with the part (gripping in the air fails the pick)
            if gripper is None and not gave_up and rel >= plan.grip_at_s:
                tcp = self._tcp_xyz(st)
                tcp_dz = tcp[2] - plan.grip_pose[2]
                live = self._entry(entry.id) or entry
                gx, gy = self._grip_point(live, *live.at(self.frame, self.est.count_at(st.timestamp_s)))
                dxy = math.hypot(tcp[0] - gx, tcp[1] - gy)
                if dxy <= GRIP_XY_TOLERANCE_MM and (
                        tcp_dz <= GRIP_Z_TOLERANCE_MM or (rel >= grip_end and tcp_dz <= GRIP_LATE_Z_MM)):
                    rec.grip_xy_mm = dxy
                    gripper = self._chuck_thread(rec, "grip")
                    self._event("grip", f"{entry.label} #{entry.id} at plan time {rel:.3f} s, the TCP {dxy:.1f} mm "
                                        f"from its grip point (x {tcp[0] - gx:+.1f}, y {tcp[1] - gy:+.1f}, "
                                        f"z {tcp_dz:+.1f}); {underruns} underrun(s)")
                elif rel >= ride[1]:  # the ride is over and the TCP never got onto the part: no grip
                    gave_up = True
                    rec.grip_confirmed = False
                    rec.error = (f"grip not confirmed: not commanded, the TCP never on the part while riding "
                                 f"(last {dxy:.1f} mm from its grip point: x {tcp[0] - gx:+.1f}, "
                                 f"y {tcp[1] - gy:+.1f}, z {tcp_dz:+.1f}; {underruns} underrun(s))")
            if rec.vacuum_lost is not None and releaser is None:
                self._mark(entry.id, "missed", "other", rec.vacuum_lost, 0.0)
                raise TrackingFault("vacuum_loss", rec.vacuum_lost)
            if releaser is None and rel >= plan.release_at_s:
                rec.carrying.clear()  # the vacuum's watch ends (the grip's thread with it)
                if gripper is not None:
                    gripper.join(timeout=1.0)
                if rec.grip_confirmed is not True:
                    self._grip_failed(entry, rec)
                releaser = self._chuck_thread(rec, "release")
            # the plan ends at rest after the release: the next pick is planned now and streamed on
            # after the rows still queued (no stop between the two)
            if i >= n and releaser is not None:
                break
            time.sleep(self.period)
        self._releaser = releaser
        self._pose, self._on_fixture = plan.end_state, True
        if rec.grip_confirmed:
            self._grip_fails = 0
            self._mark(entry.id, "picked", None, "", 0.0)
            self._event("placed", f"{entry.label} #{entry.id}")

    def _grip_failed(self, entry: TrackEntry, rec: PickRecord) -> None:
        """A grip not confirmed: the part is missed (``grip_failed``) and the cell goes on, the plan
        carrying on empty to the fixture, unless the chuck reports a fault or failed otherwise
        (a device fault, latched) or ``GRIP_FAILS_LATCH`` grips in a row failed (the cup or its
        vacuum, not the parts: latched)."""
        text = rec.error or "grip not confirmed"
        try:
            device = None if "grip not confirmed" in text else text
            device = device or self.dev.chuck.read().fault
        except DriverError as exc:
            device = str(exc)
        self._mark(entry.id, "missed", "grip_failed", text, 0.0)
        if device is not None:
            raise TrackingFault("chuck", f"{entry.label} #{entry.id}: {device}")
        self._grip_fails += 1
        if self._grip_fails >= GRIP_FAILS_LATCH:
            raise TrackingFault("grip", f"{self._grip_fails} grips in a row not confirmed, the last "
                                        f"{entry.label} #{entry.id}: {text} (the cup, its hose or the vacuum?)")

    def _note_tcp(self, state, holding: bool) -> None:
        """Where the drives report the TCP (for the vision: a carried part is no sighting)."""
        q = np.array([a.position_deg for a in state.axes[:3]])
        p = self.kin.fk(q[None, :])[0]
        self._tcp_log.append((state.timestamp_s, float(p[0]), float(p[1]), holding))

    def _held_at(self, t_s: float) -> tuple[float, float] | None:
        """The TCP's (x, y) nearest ``t_s`` if the chuck held a part then, else None."""
        log = list(self._tcp_log)
        if not log:
            return None
        t, x, y, holding = min(log, key=lambda r: abs(r[0] - t_s))
        return (x, y) if holding and abs(t - t_s) < 0.05 else None

    def _tcp_xyz(self, state) -> np.ndarray:
        """The TCP (x, y, z mm) as the drives report their positions."""
        q = np.array([a.position_deg for a in state.axes[:3]])
        return self.kin.fk(q[None, :])[0, :3]

    def _chuck_thread(self, rec: PickRecord, what: str) -> threading.Thread:
        def run() -> None:
            try:
                if what == "grip":
                    self.dev.chuck.grip(timeout_s=0.2)
                    rec.grip_confirmed = True
                    self._watch_vacuum(rec)
                else:
                    self.dev.chuck.release(timeout_s=0.3)
                    rec.released = True
            except DriverError as exc:
                rec.error = str(exc)
                if what == "grip":
                    rec.grip_confirmed = False
                else:
                    rec.released = False

        if what == "grip":
            rec.carrying.set()
        else:
            rec.carrying.clear()  # the watch stops before the valve turns
        thread = threading.Thread(target=run, name=f"conveyor-{what}", daemon=True)
        thread.start()
        return thread

    def _watch_vacuum(self, rec: PickRecord) -> None:
        """While the part is carried (until the release): its vacuum read every ``VACUUM_POLL_S``;
        a seal lost (or a chuck fault) sets ``rec.vacuum_lost``, which the ride latches."""
        while rec.carrying.wait(0) and not self._fault_event.is_set():
            try:
                st = self.dev.chuck.read()
            except DriverError as exc:
                rec.vacuum_lost = f"chuck read failed while carrying {rec.label} #{rec.entry_id}: {exc}"
                return
            if not rec.carrying.is_set():
                return
            if not st.gripped or st.fault is not None:
                rec.vacuum_lost = (f"vacuum lost while carrying {rec.label} #{rec.entry_id} "
                                   f"({st.vacuum_kpa:.1f} kPa)" + (f": {st.fault}" if st.fault else ""))
                return
            time.sleep(VACUUM_POLL_S)

    # ------------------------------------------------------------------ faults and events
    def _latch(self, kind: str, text: str) -> None:
        if self.log.fault is not None:
            return
        detected = time.monotonic()
        try:
            if self.on_fault is not None:
                self.on_fault(kind, text)
            else:
                self.dev.bus.quick_stop()
            reaction = "quick_stop"
        except DriverError:
            reaction = "quick_stop failed"
        self.log.fault = {"kind": kind, "text": text, "detected_mono": detected, "stopped_mono": time.monotonic(),
                          "reaction": reaction, "state": "FAULT"}
        self._fault_event.set()
        self._event("fault", f"{kind}: {text} -> {reaction}")

    def _event(self, what: str, detail: str) -> None:
        t = time.monotonic() - self.t0
        self.log.timeline.append((t, what, detail))
        if what in ("fault", "missed", "placed"):
            self.progress(f"  t={t:6.2f} s  {what}: {detail}")


def pick_params(config, heights: dict[str, float]) -> PickParams:
    """The pick's geometry from the config ([conveyor], [cell]) and the part heights (mm)."""
    conv, cell = config.conveyor, config.cell
    f = conv.place
    tallest = max([heights.get(label, cell.unknown_part_height_mm) for label in conv.pick] or [50.0])
    return PickParams(conv.approach_mm, conv.lift_mm, cell.grip_time_s, conv.track_s, cell.release_time_s,
                      cell.table_z + f.height_mm + tallest + conv.approach_mm, (f.x, f.y, f.yaw_deg, f.height_mm),
                      cell.table_z, cell.clearance_mm)


def setpoint_lag(samples: np.ndarray, period_s: float, min_speed_deg_s: float = 20.0) -> float:
    """Setpoint -> motor delay (s) from the drives' own (joint velocity, following error) readings
    while moving: one bus period (a CSP setpoint sent at a SYNC is reached at the next, the drive
    interpolating to it) plus the motors' lag behind their demand, following error / velocity
    (median over the samples faster than ``min_speed_deg_s``). Both come in the same TPDO, so no
    read or transport delay enters."""
    v, fe = samples[:, 0], samples[:, 1]
    fast = np.abs(v) > min_speed_deg_s
    motor = float(np.median(fe[fast] / v[fast])) if fast.sum() >= 5 else 0.0
    return period_s + max(0.0, motor)
