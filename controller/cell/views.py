"""What the operator sees of the cell's work: the last camera frame, the kept acquisitions with
their frames, the last plan, and the camera image as PNG.

``CellViews`` is written by the rooms that capture, acquire and plan, and read by the face's
views (the API, the GUI, reports). An acquisition is kept and announced before a client can
ask for it; the last plan is turned into JSON only when asked for, never on the way to motion.
"""
from __future__ import annotations

import math

import numpy as np

from controller.acquisition_frames import AcquisitionFrames
from controller.cell.context import CellContext
from controller.cell_states import BUSY_STATES
from controller.cycle import RobotPart
from controller.services import Motion
from drivers.interfaces import DriverError, Frame
from ground.errors import CellFault


class CellViews:
    """The last frame, acquisitions and plan of one cell."""

    def __init__(self, ctx: CellContext) -> None:
        self.ctx = ctx
        self.last_frame: Frame | None = None
        self.last_acq: dict | None = None
        self._acq_frames = AcquisitionFrames()  # the frames of the last few acquisitions
        self._last_plan: tuple | None = None  # (Motion, scene)
        self._last_plan_json: tuple | None = None  # (the _last_plan it was made from, JSON)
        #: called with (Motion, scene dict) for every plan made (run --plots, benches)
        self.plan_listeners: list = []

    def keep_acquisition(self, frame: Frame, what: str, acq: dict, parts: list[RobotPart], method: str) -> None:
        """The last acquisition (with its frame, for the GUI), then announced: kept before a client asks."""
        self.last_acq = self._acq_frames.add(frame, what, {**acq, "robot_parts": [p.to_json() for p in parts]})
        cycle = self.ctx.cycle  # the step it was made for (a status pushed later may still be on its way)
        self.ctx.events.publish({"type": "acquisition", "data": {"parts": len(parts), "method": method,
                                                                 "for": what, "sequence": frame.sequence,
                                                                 "cycle": dict(cycle) if cycle else None}})

    def set_last_plan(self, motion: Motion, scene: dict) -> None:
        """A plan made: kept, handed to the plan listeners and announced."""
        self._last_plan = (motion, scene)  # turned into JSON when asked for, not on the way to motion
        for listener in list(self.plan_listeners):
            listener(motion, scene)
        self.ctx.events.publish({"type": "plan", "data": {"duration_s": motion.duration_s,
                                                          "plan_ms": motion.summary.get("plan_ms"),
                                                          "plan_rest_ms": motion.summary.get("plan_rest_ms"),
                                                          "segments": list(motion.segments)}})

    def acquisition_at(self, sequence: int) -> dict | None:
        """The kept acquisition made from frame ``sequence`` (None when not kept)."""
        kept = self._acq_frames.get(sequence)
        return None if kept is None else kept.acquisition

    def acquisition_frames(self) -> list[dict]:
        """The kept acquisition frames, newest first: [{sequence, timestamp_s, captured_at, for, size_px}]."""
        return self._acq_frames.listing()

    def acquisition_frame_png(self, sequence: int, overlay: bool = False) -> bytes | None:
        """The frame acquisition ``sequence`` was made from as PNG (its own acquisition drawn on it
        when ``overlay``); None when that frame is no longer kept."""
        return self._acq_frames.png(sequence, (self.ctx.services.overlay or draw_acquisition) if overlay else None)

    def last_plan(self) -> dict | None:
        """The last plan: the planner's JSON + "trajectory": {t, xyz, yaw, q, grip} lists (the
        rows the axes receive) + "segments" [{name, t_start, t_end}] + "scene"."""
        last = self._last_plan
        if last is None:
            return None
        if self._last_plan_json is None or self._last_plan_json[0] is not last:
            self._last_plan_json = (last, {**last[0].to_json(), "scene": last[1]})
        return self._last_plan_json[1]

    def camera_png(self, overlay: bool = True) -> bytes:
        """The latest camera frame as PNG (with the last acquisition drawn when ``overlay``); a new
        frame is captured when the cell is not busy."""
        import cv2

        frame = self.last_frame
        if frame is None or self.ctx.sm.state not in BUSY_STATES:
            try:
                frame = self.ctx.backend.camera.capture()
                self.last_frame = frame
            except DriverError as exc:
                if frame is None:
                    raise CellFault(f"camera: {exc}") from None
        image = frame.image
        if overlay and self.last_acq is not None:
            image = (self.ctx.services.overlay or draw_acquisition)(image, self.last_acq)
        ok, buf = cv2.imencode(".png", image)
        if not ok:
            raise CellFault("camera: frame cannot be encoded as PNG")
        return buf.tobytes()


def draw_acquisition(image: np.ndarray, acq: dict) -> np.ndarray:
    """The acquisition drawn on the frame: targets green with label/angle, obstacles red, unknown grey."""
    import cv2

    out = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR) if image.ndim == 2 else image.copy()
    for p in acq.get("parts", []):
        u, v = p["centroid_px"]
        r = float(p.get("radius_px") or 10.0)
        colour = (0, 200, 0) if p.get("role") == "target" else (0, 0, 220) if p.get("label") else (128, 128, 128)
        c = (int(round(u)), int(round(v)))
        cv2.circle(out, c, int(round(r)), colour, 1, cv2.LINE_AA)
        a = math.radians(float(p.get("angle_deg") or 0.0))
        cv2.line(out, c, (int(round(u + r * math.cos(a))), int(round(v - r * math.sin(a)))), colour, 1,
                 cv2.LINE_AA)
        text = f"{p.get('label') or '?'} {float(p.get('angle_deg') or 0):.1f}"
        cv2.putText(out, text, (c[0] - int(r), c[1] - int(r) - 3), cv2.FONT_HERSHEY_SIMPLEX, 0.35, colour, 1,
                    cv2.LINE_AA)
    return out
