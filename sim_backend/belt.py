"""The simulated belt: its speed profile, the parts arriving on it, and the world riding on it.

Belt frame (DESIGN.md §8): ``s`` mm of travel along the unit direction u in the robot's x-y
plane; the belt's centreline passes through the robot's z axis. A part put on the belt at
travel ``s0`` at (x0, y0) is at (x0, y0) + (s - s0) * u once the belt has travelled to ``s``.

- ``SpeedProfile`` / ``belt_speed``: constant, ramp (0 -> speed), stop_start (slows to a stop,
  stands, runs up again), each with an optional sinusoidal ripple (0.05: +-5 %). mm/s, s.
- ``Belt``: integrates the profile (thread-safe); ``travel(t)`` is s at time t since its start.
- ``arrivals``: where along the belt's travel each part is put on it (mean spacing from the rate
  at the nominal speed, jittered, never overlapping its predecessor), its label, lateral offset
  and yaw, all from a seed: the same seed gives the same stream.
- ``BeltWorld``: a ``World`` whose parts not held ride on the belt (they move by the belt's
  travel each update), new parts appear at the belt's start, parts past its end fall off
  (counted, with their labels), a part released off the belt lands on the still fixture where
  its placement is measured, then is taken away. Every grip records the truth at that instant:
  the TCP against the part's grip point and yaw (``grips``).
"""
from __future__ import annotations

import math
import threading
import time
from dataclasses import asdict, dataclass, replace
from typing import Literal, Mapping, Sequence

import numpy as np

from sim_backend.world import EndEffector, PartGeometry, PartPose, World

#: integration step of the belt's travel (s)
BELT_STEP_S = 0.0005
#: the least gap between two parts' envelopes on the belt (mm)
MIN_GAP_MM = 10.0


@dataclass(frozen=True)
class SpeedProfile:
    """A belt speed profile (mm/s, s); see the module docstring."""

    kind: Literal["constant", "ramp", "stop_start"] = "constant"
    speed_mm_s: float = 300.0
    ramp_s: float = 2.0
    stop_at_s: float = 10.0
    stop_for_s: float = 2.0
    ripple: float = 0.0
    ripple_hz: float = 0.5

    @classmethod
    def of(cls, sim) -> "SpeedProfile":
        """From a ``ConveyorSim`` config section."""
        return cls(sim.profile, sim.speed_mm_s, sim.ramp_s, sim.stop_at_s, sim.stop_for_s, sim.ripple, sim.ripple_hz)


def belt_speed(p: SpeedProfile, t: np.ndarray | float) -> np.ndarray:
    """Belt speed (mm/s) at times t (s since the belt started)."""
    t = np.asarray(t, dtype=float)
    v = np.full(t.shape, p.speed_mm_s)
    if p.kind == "ramp":
        v = p.speed_mm_s * np.clip(t / p.ramp_s, 0.0, 1.0)
    elif p.kind == "stop_start":
        slope = p.ramp_s / 4.0
        down = np.clip((t - p.stop_at_s) / slope, 0.0, 1.0)
        up = np.clip((t - p.stop_at_s - slope - p.stop_for_s) / slope, 0.0, 1.0)
        v = p.speed_mm_s * (1.0 - down + up)
    if p.ripple:
        v = v * (1.0 + p.ripple * np.sin(2.0 * math.pi * p.ripple_hz * t))
    return np.maximum(v, 0.0)


class Belt:
    """The belt's travel ``s`` (mm) integrated from its profile; time from ``t0`` (monotonic s)."""

    def __init__(self, profile: SpeedProfile, t0: float | None = None) -> None:
        self.profile = profile
        self.t0 = time.monotonic() if t0 is None else t0
        self._lock = threading.Lock()
        self._t = 0.0
        self._s = 0.0
        self._stopped_at: float | None = None  # an unexpected stop (fault drill): held from then on

    def travel(self, now: float | None = None) -> float:
        """s (mm) at monotonic time ``now`` (default: now); never runs backwards."""
        t = (time.monotonic() if now is None else now) - self.t0
        with self._lock:
            if t > self._t:
                n = max(1, math.ceil((t - self._t) / BELT_STEP_S))
                ts = self._t + (np.arange(n) + 0.5) * (t - self._t) / n  # midpoints
                v = belt_speed(self.profile, ts)
                if self._stopped_at is not None:
                    v = np.where(ts >= self._stopped_at, 0.0, v)
                self._s += float(v.sum()) * (t - self._t) / n
                self._t = t
            return self._s

    def speed(self, now: float | None = None) -> float:
        t = (time.monotonic() if now is None else now) - self.t0
        if self._stopped_at is not None and t >= self._stopped_at:
            return 0.0
        return float(belt_speed(self.profile, t))

    def stop(self, now: float | None = None) -> None:
        """Stop the belt now and keep it stopped (an unexpected stop)."""
        self.travel(now)
        with self._lock:
            self._stopped_at = self._t


@dataclass(frozen=True)
class Arrival:
    """One part put on the belt: at travel ``s_mm``, its label, offset across the belt (mm, +left of u), yaw."""

    s_mm: float
    label: str
    lateral_mm: float
    yaw_deg: float


def arrivals(labels: Sequence[str], geometry: Mapping[str, PartGeometry], rate_per_min: float, speed_mm_s: float,
             width_mm: float, seed: int, jitter: float = 0.3, until_mm: float = 1e6,
             first_mm: float | None = None) -> list[Arrival]:
    """The stream of parts put on the belt up to travel ``until_mm`` (see the module docstring).

    The mean spacing is the belt travel per arrival at the nominal speed (mm); a part never lies
    closer than ``MIN_GAP_MM`` to its predecessor's envelope along the belt. The first arrives at
    ``first_mm`` of travel (None: somewhere within the first spacing)."""
    rng = np.random.default_rng(seed)
    spacing = max(speed_mm_s, 1.0) * 60.0 / rate_per_min
    out: list[Arrival] = []
    s, r_prev = 0.0, 0.0
    while True:
        label = str(labels[int(rng.integers(len(labels)))])
        r = geometry[label].radius_mm
        step = spacing * (1.0 + jitter * (2.0 * rng.random() - 1.0))
        first = spacing * rng.random() if first_mm is None else first_mm
        s = s + max(step, r_prev + r + MIN_GAP_MM) if out else first
        if s > until_mm:
            return out
        half = max(0.0, width_mm / 2.0 - r)
        out.append(Arrival(s, label, float(rng.uniform(-half, half)), float(rng.uniform(0.0, 360.0))))
        r_prev = r


@dataclass(frozen=True)
class GripTruth:
    """The world's truth at a grip: which arrival, TCP vs the part's grip point (mm) and yaw (deg)."""

    arrival: int
    label: str
    t_s: float
    error_mm: float
    error_deg: float
    part_x: float
    part_y: float


@dataclass(frozen=True)
class PlaceTruth:
    arrival: int
    label: str
    t_s: float
    error_mm: float
    error_deg: float
    on_top_mm: float


def fold_deg(a: float, symmetry: int) -> float:
    """a (deg) folded into (-180/k, 180/k] for a part of rotational symmetry k."""
    period = 360.0 / max(1, symmetry)
    return (a + period / 2.0) % period - period / 2.0


class BeltWorld(World):
    """The world with a belt (see the module docstring). ``update(now)`` moves the belt; set_tcp
    and the chuck hooks update it too, so the world is current whenever it is asked."""

    def __init__(self, geometry: Mapping[str, PartGeometry], table_z: float, belt: Belt,
                 stream: Sequence[Arrival], direction: tuple[float, float], fixture: tuple[float, float, float, float],
                 *, start_mm: float, end_mm: float, width_mm: float, end_effector: EndEffector = EndEffector()) -> None:
        super().__init__([], geometry, table_z, end_effector)
        self.belt = belt
        self.u = (float(direction[0]), float(direction[1]))
        self.n = (-self.u[1], self.u[0])
        self.fixture = fixture  # x, y, yaw_deg, height_mm
        self.start_mm, self.end_mm, self.width_mm = start_mm, end_mm, width_mm
        self._stream = list(stream)
        self._next = 0
        self._s_last = 0.0
        self._arrival_of: list[int] = []  # per world part: its index in the stream
        self.arrived_s: dict[int, float] = {}  # arrival index -> monotonic time it appeared
        self.fell_off: list[tuple[int, str]] = []
        self.taken_off: list[int] = []  # arrivals taken off the belt by hand (a fault drill)
        self.feeding = True  # parts arrive while True (``stop_feeding``: the line's feed ends)
        self._feed_from_mm = 0.0  # the stream's travel 0 is this belt travel (``start_feeding``)
        self.grips: list[GripTruth] = []
        self.grip_attempts: list[dict] = []  # each grip command: the nearest part's grip point - TCP
        self.placements: list[PlaceTruth] = []

    @classmethod
    def from_config(cls, config, t0: float | None = None, speed_mm_s: float | None = None,
                    rate_per_min: float | None = None, end_effector: EndEffector = EndEffector(),
                    first_mm: float | None = None) -> "BeltWorld":
        """From a config with [conveyor] (its [conveyor.sim] is the truth), speed / rate overridden."""
        from sim_backend.world import load_part_geometry

        conv = config.conveyor
        sim = conv.sim_truth
        if speed_mm_s is not None or rate_per_min is not None:
            sim = sim.model_copy(update={k: v for k, v in (("speed_mm_s", speed_mm_s),
                                                           ("rate_per_min", rate_per_min)) if v is not None})
        geometry = load_part_geometry(config.library_dir)
        deg = sim.direction_deg if sim.direction_deg is not None else None
        u = (math.cos(math.radians(deg)), math.sin(math.radians(deg))) if deg is not None else conv.unit
        stream = arrivals(sim.parts, geometry, sim.rate_per_min, sim.speed_mm_s, sim.width_mm, sim.seed,
                          sim.spacing_jitter, first_mm=first_mm)
        f = conv.place
        return cls(geometry, config.cell.table_z, Belt(SpeedProfile.of(sim), t0), stream, u,
                   (f.x, f.y, f.yaw_deg, f.height_mm), start_mm=sim.start_mm, end_mm=sim.end_mm,
                   width_mm=sim.width_mm, end_effector=end_effector)

    # ------------------------------------------------------------ the belt
    def along(self, x: float, y: float) -> float:
        return x * self.u[0] + y * self.u[1]

    def on_belt(self, p: PartPose) -> bool:
        a, c = self.along(p.x, p.y), p.x * self.n[0] + p.y * self.n[1]
        return (not p.held and abs(p.z - self.table_z) < 1.0 and self.start_mm - 1.0 <= a <= self.end_mm
                and abs(c) <= self.width_mm / 2.0)

    def update(self, now: float | None = None) -> float:
        """Move the belt to ``now``: carry the parts on it, put arrivals on, let parts fall off; s (mm)."""
        now = time.monotonic() if now is None else now
        s = self.belt.travel(now)
        with self._lock:
            ds = s - self._s_last
            self._s_last = s
            if ds > 0:
                dx, dy = ds * self.u[0], ds * self.u[1]
                for i, p in enumerate(self._parts):
                    if self.on_belt(p):
                        self._parts[i] = replace(p, x=p.x + dx, y=p.y + dy)
            while self.feeding and self._next < len(self._stream) and \
                    self._stream[self._next].s_mm + self._feed_from_mm <= s:
                a = self._stream[self._next]
                along = self.start_mm + (s - a.s_mm - self._feed_from_mm)
                x = along * self.u[0] + a.lateral_mm * self.n[0]
                y = along * self.u[1] + a.lateral_mm * self.n[1]
                self._parts.append(PartPose(a.label, x, y, self.table_z, a.yaw_deg))
                self._arrival_of.append(self._next)
                self.arrived_s[self._next] = now
                self._next += 1
            gone = [i for i, p in enumerate(self._parts)
                    if i != self._held and not p.held and self.along(p.x, p.y) > self.end_mm
                    and abs(p.z - self.table_z) < 1.0]
            for i in gone:
                self.fell_off.append((self._arrival_of[i], self._parts[i].label))
            self._remove(gone)
        return s

    def start_feeding(self) -> None:
        """Parts arrive from now on, the stream's first as if the belt had started now."""
        s = self.update()
        with self._lock:
            self._feed_from_mm = s
            self.feeding = True

    def stop_feeding(self) -> None:
        """No more parts arrive (those on the belt ride on)."""
        with self._lock:
            self.feeding = False

    def _remove(self, indices: list[int]) -> None:
        """Take parts out of the world (lock held); the held index follows."""
        if not indices:
            return
        drop = set(indices)
        held_arrival = self._arrival_of[self._held] if self._held is not None else None
        keep = [i for i in range(len(self._parts)) if i not in drop]
        self._parts = [self._parts[i] for i in keep]
        self._arrival_of = [self._arrival_of[i] for i in keep]
        self._held = None if held_arrival is None else self._arrival_of.index(held_arrival)
        self._touching = self._contacts()

    def take_off_nearest(self) -> str:
        """Take the part on the belt nearest below the TCP off it (someone takes it away); one line."""
        with self._lock:
            t = self._tcp
            on_belt = [i for i, p in enumerate(self._parts) if self.on_belt(p)]
            if not on_belt:
                return "target_lost: no part on the belt"
            i = min(on_belt, key=lambda j: (self._parts[j].x - t.x) ** 2 + (self._parts[j].y - t.y) ** 2)
            label = self._parts[i].label
            self.taken_off.append(self._arrival_of[i])
            self._remove([i])
            return f"target lost: the {label} nearest the tool taken off the belt"

    def arrival_index(self, world_index: int) -> int:
        with self._lock:
            return self._arrival_of[world_index]

    def stream(self) -> tuple[Arrival, ...]:
        return tuple(self._stream)

    # ------------------------------------------------------------ motion and chuck
    def set_tcp(self, x: float, y: float, z: float, yaw_deg: float, t_s: float | None = None) -> None:
        self.update(t_s)
        super().set_tcp(x, y, z, yaw_deg, t_s)

    def on_chuck_event(self, name: str, t_s: float | None = None) -> None:
        with self._lock:  # (the world is as of the last set_tcp: the chuck's hook sets the TCP first)
            if name == "grip_leaking":  # the cup over the part does not seal: an attempt, nothing held
                self._log_attempt()
                return
            if name == "grip":
                self._log_attempt()
                index = self.part_under_tool()
                if index is not None:
                    p, t = self._parts[index], self._tcp
                    gx, gy = self._grip_point(p)
                    k = self.geometry[p.label].symmetry
                    self.grips.append(GripTruth(self._arrival_of[index], p.label, time.monotonic(),
                                                math.hypot(gx - t.x, gy - t.y), abs(fold_deg(t.yaw_deg - p.yaw_deg, k)),
                                                p.x, p.y))
                super().on_chuck_event(name, t_s)
            elif name in ("release", "vacuum_lost"):
                held = self._held
                super().on_chuck_event(name, t_s)
                if held is not None and not self.on_belt(self._parts[held]):
                    self._placed(held)

    def _log_attempt(self) -> None:
        """Where the TCP was against the nearest part's grip point when the chuck was told to grip."""
        t = self._tcp
        best = None
        for i, p in enumerate(self._parts):
            gx, gy = self._grip_point(p)
            d = math.hypot(gx - t.x, gy - t.y)
            if best is None or d < best[0]:
                best = (d, i, gx - t.x, gy - t.y, t.z - (p.z + self.geometry[p.label].height_mm))
        if best is not None:
            self.grip_attempts.append({"t_s": time.monotonic(), "arrival": self._arrival_of[best[1]],
                                       "dx_mm": best[2], "dy_mm": best[3], "dz_mm": best[4]})

    def _placed(self, index: int) -> None:
        """A part set down off the belt: measured against the fixture, then taken away (lock held)."""
        p = self._parts[index]
        fx, fy, fyaw, fh = self.fixture
        k = self.geometry[p.label].symmetry
        self.placements.append(PlaceTruth(self._arrival_of[index], p.label, time.monotonic(),
                                          math.hypot(p.x - fx, p.y - fy), abs(fold_deg(p.yaw_deg - fyaw, k)),
                                          abs(p.z - (self.table_z + fh))))
        self._remove([index])

    def truth_json(self) -> dict:
        """The belt's truth for a report: arrivals (label, when), grips, placements, parts gone, on the belt."""
        with self._lock:
            return {"stream": [asdict(a) for a in self._stream[:self._next]],
                    "arrived_s": {str(k): v for k, v in self.arrived_s.items()},
                    "grips": [asdict(g) for g in self.grips], "grip_attempts": list(self.grip_attempts), "placements": [asdict(p) for p in self.placements],
                    "fell_off": [a for a, _ in self.fell_off], "taken_off": list(self.taken_off),
                    "parts": [{**asdict(p), "arrival": self._arrival_of[i], "on_belt": self.on_belt(p),
                               "along_mm": self.along(p.x, p.y)} for i, p in enumerate(self._parts)],
                    "belt_mm": self._s_last, "collisions": self._n_collisions,
                    "collision_log": [{"mover": c.mover, "label": c.part_label, "t_s": c.t_s}
                                      for c in self._collisions[:20]]}

    def to_json(self) -> dict:
        out = super().to_json()
        with self._lock:
            out.update(belt_mm=self._s_last, arrived=self._next, fell_off=len(self.fell_off),
                       grips=len(self.grips), placed=len(self.placements))
        return out
