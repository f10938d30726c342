"""What every camera shares: the lifecycle bookkeeping, frame numbering and the frame check.

A concrete camera implements ``_open`` (raise DriverConfigError when the
camera cannot be used: nothing moves), ``_grab`` (one image, or DriverError)
and ``_close``; the lifecycle is ``drivers.lifecycle.LatchedLifecycle``. ``capture`` checks each image with ``frame_problem``: a
malformed or torn frame raises ``CorruptFrame`` (transient, not latched);
any other DriverError from ``_grab`` latches the camera's fault until
``recover()``.
"""
from __future__ import annotations

import abc
import time

import numpy as np

from drivers.interfaces import Camera, DriverError, Frame
from drivers.lifecycle import LatchedLifecycle

#: exactly-zero rows at the bottom, at least this fraction of the height: a torn transfer (zero-filled buffer)
TORN_ROWS_FRACTION = 0.05


class CorruptFrame(DriverError):
    """A frame arrived but is unusable (wrong shape or type, zero-filled rows). Not latched."""


def frame_problem(image: object, size_px: tuple[int, int] | None = None) -> str | None:
    """Why ``image`` is not a usable frame, or None. ``size_px`` is (width, height) when it is fixed."""
    if not isinstance(image, np.ndarray) or image.dtype != np.uint8:
        return f"not a uint8 image ({getattr(image, 'dtype', type(image).__name__)})"
    if image.ndim not in (2, 3) or (image.ndim == 3 and image.shape[2] != 3) or image.size == 0:
        return f"bad shape {image.shape} (want HxW gray or HxWx3 BGR)"
    h, w = image.shape[:2]
    if size_px is not None and (w, h) != tuple(size_px):
        return f"size {w}x{h} px, expected {size_px[0]}x{size_px[1]}"
    rows_zero = ~image.reshape(h, -1).any(axis=1)
    if rows_zero.all():
        return "all-black frame"
    # an incomplete transfer leaves the rest of the buffer zero-filled: a run of black rows at the bottom
    tail = h - int(np.flatnonzero(~rows_zero)[-1]) - 1
    if tail >= max(2, TORN_ROWS_FRACTION * h):
        return f"last {tail} rows zero-filled (torn transfer)"
    return None


class CameraBase(LatchedLifecycle, Camera):
    """Lifecycle, fault latch and frame numbering for a camera; subclasses open, grab and close."""

    #: names the camera in messages, e.g. "camera.device '0'"
    name: str = "camera"
    #: (width, height) the frames must have, or None for any size
    size_px: tuple[int, int] | None = None

    def __init__(self) -> None:
        super().__init__()
        self._sequence = 0

    @abc.abstractmethod
    def _grab(self) -> np.ndarray | Frame:
        """One image; DriverError when the source fails. A Frame keeps its own sequence and timestamp."""

    def capture(self) -> Frame:
        with self._lock:
            self._require_ready("capture")
            try:
                image = self._grab()
            except CorruptFrame:
                raise
            except DriverError as exc:
                self._latch(str(exc))
                raise
            stamp = time.monotonic()
            given = image if isinstance(image, Frame) else None
            problem = frame_problem(given.image if given else image, self.size_px)
            if problem is not None:
                raise CorruptFrame(f"{self.name}: corrupt frame: {problem}")
            if given is not None:  # numbered at its source (e.g. another process)
                self._sequence = given.sequence
                return given
            self._sequence += 1
            return Frame(image, stamp, self._sequence)
