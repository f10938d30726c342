"""The frames the last few acquisitions were made from, kept so that a client draws an
acquisition on its own frame and not on a later one (parts move between captures).

Bounded: the last ``keep`` frames added and their encoded PNGs; an older one is dropped
with its acquisition. Thread-safe (the cell's worker adds, API threads read).
"""
from __future__ import annotations

import threading
import time
from collections import OrderedDict
from dataclasses import dataclass
from typing import Callable

import numpy as np

#: frames kept by default: a step's acquire and verify captures over the last few steps
KEEP_FRAMES = 8


@dataclass(frozen=True)
class KeptFrame:
    """One acquisition's frame. Times in seconds."""

    sequence: int  # the camera's capture sequence number
    timestamp_s: float  # time.monotonic() at capture (the camera's Frame.timestamp_s)
    captured_at: float  # the same instant as Unix time
    purpose: str  # what the acquisition was for: "acquire" (a step) or "verify" (after it)
    image: np.ndarray  # HxW or HxWx3 uint8, as captured
    acquisition: dict  # the acquisition made from this frame; its "frame" names this frame

    def meta(self) -> dict:
        """JSON-able: sequence, timestamp_s, captured_at, for, size_px [w, h]."""
        h, w = self.image.shape[:2]
        return {**self.acquisition["frame"], "size_px": [int(w), int(h)]}


class AcquisitionFrames:
    """The last ``keep`` acquisition frames, by capture sequence, each with its acquisition."""

    def __init__(self, keep: int = KEEP_FRAMES) -> None:
        if keep < 1:
            raise ValueError(f"keep: at least 1 frame, got {keep}")
        self.keep = keep
        self._frames: OrderedDict[int, KeptFrame] = OrderedDict()
        self._png: dict[tuple[int, bool], bytes] = {}
        self._lock = threading.Lock()

    def add(self, frame, purpose: str, acquisition: dict) -> dict:
        """Keep ``frame`` (a drivers.interfaces.Frame) with the acquisition made from it; returns
        the acquisition with "frame": this frame's meta. Drops the oldest beyond ``keep``."""
        mono, wall = time.monotonic(), time.time()
        seq, ts = int(frame.sequence), float(frame.timestamp_s)
        meta = {"sequence": seq, "timestamp_s": ts, "captured_at": round(wall - (mono - ts), 6), "for": purpose}
        acq = {**acquisition, "frame": meta}
        kept = KeptFrame(seq, ts, meta["captured_at"], purpose, frame.image, acq)
        with self._lock:
            self._frames.pop(seq, None)
            self._frames[seq] = kept
            while len(self._frames) > self.keep:
                self._frames.popitem(last=False)
            self._png = {k: v for k, v in self._png.items() if k[0] in self._frames and k[0] != seq}
        return acq

    def get(self, sequence: int) -> KeptFrame | None:
        with self._lock:
            return self._frames.get(sequence)

    def latest(self) -> KeptFrame | None:
        with self._lock:
            return next(reversed(self._frames.values()), None)

    def listing(self) -> list[dict]:
        """Every kept frame's meta, newest first."""
        with self._lock:
            return [f.meta() for f in reversed(self._frames.values())]

    def sequences(self) -> list[int]:
        with self._lock:
            return list(self._frames)

    def png(self, sequence: int, overlay: Callable[[np.ndarray, dict], np.ndarray] | None = None) -> bytes | None:
        """The kept frame as PNG (its acquisition drawn by ``overlay`` when given); None if not kept.
        Encoded once per (frame, overlay or not)."""
        import cv2

        key = (sequence, overlay is not None)
        with self._lock:
            kept = self._frames.get(sequence)
            cached = self._png.get(key)
        if kept is None:
            return None
        if cached is not None:
            return cached
        image = overlay(kept.image, kept.acquisition) if overlay is not None else kept.image
        ok, buf = cv2.imencode(".png", image)
        if not ok:
            raise ValueError(f"frame {sequence}: cannot be encoded as PNG")
        data = buf.tobytes()
        with self._lock:
            if self._frames.get(sequence) is kept:  # not replaced or dropped meanwhile
                self._png[key] = data
        return data
