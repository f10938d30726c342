"""Vertical-cylinder collision model (paper §5.1, Table 4) with vertical extents and a clearance.

Static solids stand on the table (or on another part): centre (x, y), radius,
z range [z_lo, z_hi]. Moving envelopes hang on the TCP: radius and a z range
[dz_lo, dz_hi] relative to the TCP (the chuck above it, the carried part below).
A mover at TCP p collides with a solid when

    |p_xy - c_xy| < R_solid + R_mover + clearance   and
    p_z + dz_lo   < z_hi + margin_z                 (the mover is not above the solid)

(movers are always above the table, so the other side of the z overlap cannot
fail). ``margin_z`` is the clearance for obstacles and 0 for the parts being
handled (the chuck touches the part it grips; the carried part touches its
support). Both inequalities hold with ``CONTACT_TOL_MM`` to spare before they
count: a TCP exactly on a boundary (a pose touching a clearance cylinder) stays
clear when FK(IK(p)) brings it back 1e-13 mm off. Units mm.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: the platform's joint housings reach this far beyond the joint circle; its plate is this thick
PLATFORM_RIM_MM = 25.0
PLATFORM_THICKNESS_MM = 40.0
#: touching a boundary (a part being handled, or an obstacle's clearance cylinder) is not a collision
#: within this much (mm): FK round-off is ~1e-12 mm
CONTACT_TOL_MM = 1e-6


@dataclass(frozen=True)
class Solids:
    """Static cylinders as arrays (k,): labels, centre, radius, top and the vertical margin."""

    labels: tuple[str, ...]
    x: np.ndarray
    y: np.ndarray
    radius: np.ndarray
    z_lo: np.ndarray
    z_hi: np.ndarray
    margin_z: np.ndarray

    @classmethod
    def of(cls, rows: list[tuple[str, float, float, float, float, float, float]]) -> "Solids":
        """From rows (label, x, y, radius, z_lo, z_hi, margin_z)."""
        if not rows:
            e = np.zeros(0)
            return cls((), e, e, e, e, e, e)
        labels, *cols = zip(*rows)
        return cls(tuple(labels), *(np.asarray(c, dtype=float) for c in cols))

    def __len__(self) -> int:
        return len(self.labels)


@dataclass(frozen=True)
class Movers:
    """Envelopes carried by the TCP as arrays (m,): labels, radius, z range relative to the TCP."""

    labels: tuple[str, ...]
    radius: np.ndarray
    dz_lo: np.ndarray
    dz_hi: np.ndarray

    @classmethod
    def of(cls, rows: list[tuple[str, float, float, float]]) -> "Movers":
        labels, *cols = zip(*rows)
        return cls(tuple(labels), *(np.asarray(c, dtype=float) for c in cols))


def robot_movers(ee_radius: float, ee_length: float, platform_radius: float, tool_length: float,
                 carried: tuple[float, float] | None = None) -> Movers:
    """The chuck, the platform and (radius, height) of the carried part hanging below the TCP."""
    rows = [("end effector", ee_radius, 0.0, ee_length),
            ("platform", platform_radius + PLATFORM_RIM_MM, tool_length, tool_length + PLATFORM_THICKNESS_MM)]
    if carried is not None:
        rows.append(("carried part", carried[0], -carried[1], 0.0))
    return Movers.of(rows)


def lowest_point(movers: Movers) -> float:
    """The lowest dz of the envelopes (mm relative to the TCP)."""
    return float(movers.dz_lo.min())


def collision_matrix(xyz: np.ndarray, solids: Solids, movers: Movers, clearance: float) -> np.ndarray:
    """(n, k, m) True where TCP sample i puts mover j into solid k."""
    if len(solids) == 0 or len(xyz) == 0:
        return np.zeros((len(xyz), len(solids), len(movers.labels)), dtype=bool)
    dx = xyz[:, 0:1] - solids.x[None, :]
    dy = xyz[:, 1:2] - solids.y[None, :]
    d = np.hypot(dx, dy)[:, :, None]  # (n,k,1)
    reach = (solids.radius[:, None] + movers.radius[None, :] + (clearance - CONTACT_TOL_MM))[None]  # (1,k,m)
    top = (solids.z_hi + solids.margin_z - CONTACT_TOL_MM)[:, None] - movers.dz_lo[None, :]  # TCP z needed (k,m)
    return (d < reach) & (xyz[:, 2, None, None] < top[None])


def first_collision(xyz: np.ndarray, solids: Solids, movers: Movers, clearance: float) -> tuple[int, str] | None:
    """(sample index, 'MOVER hits SOLID') of the first colliding sample, or None."""
    hit = collision_matrix(xyz, solids, movers, clearance)
    if not hit.any():
        return None
    i, k, m = np.argwhere(hit)[0]
    return int(i), f"{movers.labels[m]} hits {solids.labels[k]}"


def path_intervals(a: np.ndarray, b: np.ndarray, solids: Solids, movers: Movers,
                   clearance: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Where the horizontal segment a -> b (xy mm) passes over each solid, for each mover.

    Returns arrays (s_lo, s_hi, z_min) of the arc-length intervals [mm from a] in which the
    TCP must be at or above z_min to keep that mover clear of that solid.
    """
    if len(solids) == 0:
        e = np.zeros(0)
        return e, e, e
    ab = b - a
    length = float(np.hypot(*ab))
    u = ab / length if length > 1e-9 else np.array([1.0, 0.0])
    cx = solids.x - a[0]
    cy = solids.y - a[1]
    along = cx * u[0] + cy * u[1]  # (k,)
    across2 = cx * cx + cy * cy - along * along
    reach = solids.radius[:, None] + movers.radius[None, :] + clearance  # (k,m)
    half2 = reach ** 2 - np.maximum(across2, 0.0)[:, None]
    hit = half2 > 0
    half = np.sqrt(np.where(hit, half2, 0.0))
    s_lo = np.clip(along[:, None] - half, 0.0, length)
    s_hi = np.clip(along[:, None] + half, 0.0, length)
    z_min = (solids.z_hi + solids.margin_z)[:, None] - movers.dz_lo[None, :]
    if length <= 1e-9:  # a point: the solids it lies within reach of
        keep = hit & (np.abs(along)[:, None] < half)
    else:
        keep = hit & (s_hi > s_lo)
    return s_lo[keep], s_hi[keep], z_min[keep]
