"""MSM pose: the paper's modulus-shift matching (§3.2), implemented from its pseudo-code.

1. contour-point images of reference and target: Canny edge pixels of the
   filled silhouettes (Region.edge_px);
2. their centroids (mean of the edge pixels);
3. polar coordinates about those centroids; 4. sorted by phase angle;
5. modulus and phase series (Mr, Ar), (Mt, At);
6. both resized to the same number of points by uniform truncation;
7.-8. the target modulus is shifted circularly one point at a time and the
   L1 difference sum |Mr - Mt| recorded for every shift (O(N^2));
   Rotational angle = (At(mindiff) - At(1)) / pi * 180; scale from the modulus sums.

As in the pseudo-code, the angle is read at index ``mindiff`` (the number of
shifts) rather than ``mindiff + 1``, which costs up to one point spacing;
phases are measured in the image frame (y down), so the counter-clockwise
DESIGN.md angle is the negative of the phase difference. Scale is reported
as target/reference, sum(Mt)/sum(Mr) (the pseudo-code writes the inverse, the
scale of the reference w.r.t. the target). Location is the centroid of the
filled silhouette's pixels (§3.1, Eq. 5). For parts that are not mirror
symmetric the mirrored reference is matched too (smaller difference wins).
"""
from __future__ import annotations

import math

import numpy as np

from controller.vision.library import LibraryPart
from controller.vision.pose import PoseEstimate, reduce_angle
from controller.vision.preprocess import Region


def _polar_sorted(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    p = points.astype(np.float64)
    c = p.mean(axis=0)
    d = p - c
    phase = np.arctan2(d[:, 1], d[:, 0])
    order = np.argsort(phase, kind="stable")
    return np.hypot(d[:, 0], d[:, 1])[order], phase[order]


def _truncate(m: np.ndarray, a: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Keep ``n`` points, dropping the others evenly along the contour."""
    if len(m) == n:
        return m, a
    idx = np.round(np.linspace(0, len(m) - 1, n)).astype(int)
    return m[idx], a[idx]


def modulus_shift_match(ref_points: np.ndarray, target_points: np.ndarray) -> tuple[float, float, float]:
    """(angle_deg CCW on screen, scale target/ref, normalised L1 difference) by the paper's MSM."""
    mr, ar = _polar_sorted(ref_points)
    mt, at = _polar_sorted(target_points)
    num = min(len(mr), len(mt))
    mr, ar = _truncate(mr, ar, num)
    mt, at = _truncate(mt, at, num)
    # diff(i) = sum |Mr - Mt shifted left by i|, i = 1..Num (every shift, as the loop does)
    shifts = np.arange(1, num + 1)
    idx = (np.arange(num)[None, :] + shifts[:, None]) % num
    diff = np.abs(mr[None, :] - mt[idx]).sum(axis=1)
    best = int(np.argmin(diff))  # first minimum, like the strict "<" update
    mindiff = int(shifts[best])  # 1-based shift count
    rotation = (at[mindiff - 1] - at[0]) / math.pi * 180.0  # At(mindiff) - At(1), 1-based
    scale = float(mt.sum() / mr.sum())
    return (-rotation) % 360.0, scale, float(diff[best] / max(mr.sum(), 1e-9))


def estimate_pose(region: Region, part: LibraryPart) -> PoseEstimate:
    """Pose of ``region`` as an instance of ``part`` by modulus-shift matching."""
    ref = part.region.edge_px.astype(np.float64)
    options = [(False, ref)]
    if not part.mirror_symmetric:
        c = ref.mean(axis=0)
        options.append((True, np.stack([2 * c[0] - ref[:, 0], ref[:, 1]], axis=1)))
    target = region.edge_px.astype(np.float64)
    results = [(flip, *modulus_shift_match(pts, target)) for flip, pts in options]
    flipped, angle, scale, residual = min(results, key=lambda r: r[3])
    return PoseEstimate(reduce_angle(angle, part.symmetry), scale, flipped, region.pixel_centroid_px, residual)
