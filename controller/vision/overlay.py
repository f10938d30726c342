"""Overlay drawing for ``deltacell acquire --overlay``: labels, centroids, orientation arrows, obstacle circles."""
from __future__ import annotations

import math

import cv2
import numpy as np

from controller.vision.pipeline import Acquisition

TARGET_BGR = (40, 200, 40)
OBSTACLE_BGR = (30, 110, 240)
UNKNOWN_BGR = (60, 60, 220)


def part_axis(angle_deg: float, flipped: bool) -> tuple[float, float]:
    """Screen direction (unit, y down) of the reference part's +x axis for a pose."""
    a = math.radians(angle_deg)
    dx, dy = math.cos(a), -math.sin(a)
    return (-dx, -dy) if flipped else (dx, dy)


def draw_overlay(gray: np.ndarray, acq: Acquisition, scale: int = 2) -> np.ndarray:
    """A BGR picture (``scale`` x the image) of an acquisition."""
    big = cv2.resize(gray, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)
    out = cv2.cvtColor(big, cv2.COLOR_GRAY2BGR)
    sh = 4  # fractional bits for sub-pixel drawing
    f = float(1 << sh)

    def pt(x: float, y: float) -> tuple[int, int]:
        return int(round(((x + 0.5) * scale - 0.5) * f)), int(round(((y + 0.5) * scale - 0.5) * f))

    for p in acq.parts:
        color = TARGET_BGR if p.role == "target" else (OBSTACLE_BGR if p.label else UNKNOWN_BGR)
        cx, cy = p.centroid_px
        if p.role != "target":
            cv2.circle(out, pt(cx, cy), int(round(p.radius_px * scale * f)), color, 1, cv2.LINE_AA, sh)
        if p.region is not None:
            c = p.region.contour_px
            poly = np.array([pt(x, y) for x, y in c], np.int32).reshape(-1, 1, 2)
            cv2.polylines(out, [poly], True, color, 1, cv2.LINE_AA, sh)
        cv2.drawMarker(out, (int(round((cx + 0.5) * scale - 0.5)), int(round((cy + 0.5) * scale - 0.5))), color,
                       cv2.MARKER_CROSS, 10, 1, cv2.LINE_AA)
        if p.angle_deg is not None:
            dx, dy = part_axis(p.angle_deg, p.flipped)
            r = 0.8 * p.radius_px
            cv2.arrowedLine(out, pt(cx, cy), pt(cx + r * dx, cy + r * dy), color, 2, cv2.LINE_AA, sh, 0.25)
        text = (p.label or "unknown") + (f" {p.angle_deg:.1f}deg" if p.angle_deg is not None else "")
        if p.flipped:
            text += " flipped"
        if p.flags:
            text += " [" + ",".join(p.flags) + "]"
        org = (int(max(2, (cx - p.radius_px) * scale)), int(max(12, (cy - p.radius_px) * scale - 4)))
        cv2.putText(out, text, org, cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 3, cv2.LINE_AA)
        cv2.putText(out, text, org, cv2.FONT_HERSHEY_SIMPLEX, 0.45, color, 1, cv2.LINE_AA)
    return out
