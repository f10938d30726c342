"""The controller's latest status, kept from its own pushes, so that polls need neither its state
lock nor a worker thread (a thread hop waits for the GIL while the cell's threads are busy).

The controller pushes ``status`` events (~20/s) and a ``transition`` event on every state change.
A cached status is served while it is younger than ``max_age_s`` and nothing has happened since:
a transition, or a state-changing API request (``invalidate``), makes the next poll read the
controller afresh. A status computed before the latest such event (its ``time``, seconds since
the epoch, is older) is never cached, so a late push cannot bring back a state already left.
"""
from __future__ import annotations

import queue
import threading
import time
from typing import Callable

from controller.api.events import EventSource


class StatusCache:
    def __init__(self, source: EventSource, max_age_s: float = 0.1,
                 clock: Callable[[], float] = time.monotonic):
        self.max_age_s = max_age_s
        self._source = source
        self._clock = clock
        self._latest: tuple[float, dict] | None = None  # (clock() when stored, status)
        self._invalid_before = 0.0  # epoch s: statuses computed earlier are out of date
        self._mutex = threading.Lock()
        self._closed = threading.Event()
        self._queue = source.subscribe()
        self._thread = threading.Thread(target=self._drain, name="status-cache", daemon=True)
        self._thread.start()

    def put(self, status: dict) -> None:
        """Keep ``status`` unless it was computed before the latest invalidation."""
        at = status.get("time")
        with self._mutex:
            if isinstance(at, (int, float)) and at >= self._invalid_before:
                self._latest = (self._clock(), status)

    def invalidate(self, since: float | None = None) -> None:
        """Forget the kept status; statuses computed before ``since`` (default now) stay out."""
        with self._mutex:
            self._latest = None
            self._invalid_before = max(self._invalid_before, time.time() if since is None else since)

    def latest(self) -> dict | None:
        """The kept status if it is fresh enough, else None (then read the controller)."""
        with self._mutex:
            if self._latest is not None and self._clock() - self._latest[0] <= self.max_age_s:
                return self._latest[1]
            return None

    def _drain(self) -> None:
        while not self._closed.is_set():
            try:
                item = self._queue.get(timeout=0.2)
            except queue.Empty:
                continue
            data = item.get("data")
            if item.get("type") == "status" and isinstance(data, dict):
                self.put(data)
            elif item.get("type") == "transition":
                at = data.get("at") if isinstance(data, dict) else None
                self.invalidate(at if isinstance(at, (int, float)) else None)

    def close(self) -> None:
        self._closed.set()
        self._source.unsubscribe(self._queue)
        self._thread.join(1.0)


class InvalidateOnWrite:
    """ASGI middleware: after every state-changing ``/api/`` request, ``cache.invalidate()``."""

    def __init__(self, app, cache: StatusCache):
        self.app = app
        self.cache = cache

    async def __call__(self, scope, receive, send) -> None:
        try:
            await self.app(scope, receive, send)
        finally:
            if scope["type"] == "http" and scope.get("method") not in ("GET", "HEAD", "OPTIONS") \
                    and scope.get("path", "").startswith("/api/"):
                self.cache.invalidate()
