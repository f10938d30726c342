"""The pose estimate both pose methods return, and angle helpers."""
from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class PoseEstimate:
    """Pose of a region relative to a library part, DESIGN.md §2 conventions.

    ``angle_deg`` in [0, 360/symmetry), counter-clockwise on screen; when
    ``flipped`` it is the angle for the reference mirrored left-right about its
    centroid. ``residual`` is the method's normalised mismatch (0 = perfect).
    """

    angle_deg: float
    scale: float
    flipped: bool
    centroid_px: tuple[float, float]
    residual: float
    ambiguous: bool = False


def reduce_angle(angle_deg: float, symmetry: int = 1) -> float:
    """Angle reduced to [0, 360/symmetry)."""
    period = 360.0 / max(1, int(symmetry))
    a = float(angle_deg) % period
    return 0.0 if a >= period - 1e-9 else a


def angle_error(a_deg: float, b_deg: float, symmetry: int = 1) -> float:
    """Smallest absolute difference of two angles modulo 360/symmetry (deg)."""
    period = 360.0 / max(1, int(symmetry))
    d = (float(a_deg) - float(b_deg)) % period
    return min(d, period - d)
