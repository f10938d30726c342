"""The controller's latest status as an immutable, pre-serialised snapshot, so that a poll of
``GET /api/status`` needs neither the controller's state lock, nor a worker thread (a thread hop
waits for the GIL while the cell's threads are busy), nor a JSON encoding of its own.

The snapshot is refreshed off the request path: from the controller's own ``status`` pushes
(~25/s), by this module's thread right after every ``transition`` and ``cycle`` event (it asks
the controller for a fresh status), and, before the answer of every state-changing API request leaves
(``RefreshOnWrite``), so that a client never reads a state older than its own command's outcome.
Snapshots never go backwards: one is kept only if its (``seq``, ``time``) is not older than the
kept one's, and a status computed before the latest transition is refused. A snapshot older than
``max_age_s`` (the controller stopped pushing) is not served: the poll then reads the controller.
"""
from __future__ import annotations

import queue
import threading
import time
from dataclasses import dataclass
from typing import Callable, Protocol

from controller.api.encode import to_json


class StatusSource(Protocol):
    def subscribe(self) -> queue.Queue: ...

    def unsubscribe(self, q: queue.Queue) -> None: ...

    def status(self) -> dict: ...


@dataclass(frozen=True)
class StatusSnapshot:
    """One status as the controller computed it: the dict (read-only by convention) and its JSON
    without the closing brace (``json_open``), so that the API appends its own keys cheaply."""

    status: dict
    json_open: bytes
    stored_at: float  # the cache's clock when kept

    @property
    def order(self) -> tuple[int, float]:
        return _order(self.status)

    def body(self, extra_json: bytes) -> bytes:
        """The JSON object with ``extra_json`` (``,"key":value...``) appended."""
        return self.json_open + extra_json + b"}"


def _order(status: dict) -> tuple[int, float]:
    seq, at = status.get("seq"), status.get("time")
    return (seq if isinstance(seq, int) else -1, float(at) if isinstance(at, (int, float)) else 0.0)


class StatusCache:
    def __init__(self, source: StatusSource, max_age_s: float = 0.5,
                 clock: Callable[[], float] = time.monotonic):
        self.max_age_s = max_age_s
        self._source = source
        self._clock = clock
        self._latest: StatusSnapshot | None = None
        self._invalid_before = 0.0  # epoch s: statuses computed earlier are out of date
        self._mutex = threading.Lock()
        self._closed = threading.Event()
        self._queue = source.subscribe()
        self._thread = threading.Thread(target=self._drain, name="status-cache", daemon=True)
        self._thread.start()

    def put(self, status: dict) -> StatusSnapshot | None:
        """Keep ``status`` unless it is older than the kept one or than the latest transition;
        returns the snapshot kept now (None if there is none)."""
        at = status.get("time")
        if not isinstance(at, (int, float)):
            return self._latest
        snap = StatusSnapshot(status, to_json(status)[:-1].encode(), self._clock())
        with self._mutex:
            kept = self._latest
            if at >= self._invalid_before and (kept is None or snap.order >= kept.order):
                self._latest = kept = snap
            return kept

    def refresh(self) -> StatusSnapshot | None:
        """Read the controller now and keep its status (blocks while its state lock is held)."""
        return self.put(self._source.status())

    def invalidate(self, since: float | None = None) -> None:
        """Forget the kept snapshot; statuses computed before ``since`` (default now) stay out."""
        with self._mutex:
            self._latest = None
            self._invalid_before = max(self._invalid_before, time.time() if since is None else since)

    def latest(self) -> StatusSnapshot | None:
        """The kept snapshot if it is fresh enough, else None (then read the controller)."""
        snap = self._latest
        if snap is not None and self._clock() - snap.stored_at <= self.max_age_s:
            return snap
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
            elif item.get("type") in ("transition", "cycle"):  # a cycle's end updates the counters
                at = data.get("at") if isinstance(data, dict) else None
                with self._mutex:
                    if isinstance(at, (int, float)):
                        self._invalid_before = max(self._invalid_before, at)
                try:
                    self.refresh()
                except Exception:  # noqa: BLE001 - a poll falls back to reading the controller
                    pass

    def close(self) -> None:
        self._closed.set()
        self._source.unsubscribe(self._queue)
        self._thread.join(1.0)


class RefreshOnWrite:
    """ASGI middleware: a state-changing ``/api/`` request's answer starts only once the status
    snapshot has been read afresh (in a worker thread), so a poll after it sees its effect."""

    def __init__(self, app, cache: StatusCache):
        self.app = app
        self.cache = cache

    async def __call__(self, scope, receive, send) -> None:
        if scope["type"] != "http" or scope.get("method") in ("GET", "HEAD", "OPTIONS") \
                or not scope.get("path", "").startswith("/api/"):
            await self.app(scope, receive, send)
            return
        from starlette.concurrency import run_in_threadpool

        async def refreshed(message: dict) -> None:
            if message["type"] == "http.response.start":
                try:
                    await run_in_threadpool(self.cache.refresh)
                except Exception:  # noqa: BLE001 - the command's answer must go out regardless
                    self.cache.invalidate()
            await send(message)

        await self.app(scope, receive, refreshed)
