"""Live state for ``GET /api/events``: the controller's events as server-sent events.

Each controller event ``{"type": T, "data": D}`` becomes an SSE event named T
with D as JSON. ``status`` events carry the same body as ``GET /api/status``;
when the controller pushes none for ``1/min_status_hz`` the stream sends a
fresh one itself, so a client sees at least ``min_status_hz`` updates per second.
"""
from __future__ import annotations

import asyncio
import queue
import time
from typing import Any, AsyncIterator, Callable, Protocol

import anyio.to_thread
from fastapi.sse import ServerSentEvent

from controller.api.encode import to_json


class EventSource(Protocol):
    def subscribe(self) -> queue.Queue: ...

    def unsubscribe(self, q: queue.Queue) -> None: ...


def _drain(q: queue.Queue) -> list[dict]:
    items = []
    while True:
        try:
            items.append(q.get_nowait())
        except queue.Empty:
            return items


async def event_stream(source: EventSource, status: Callable[[], dict],
                       decorate: Callable[[dict], dict], limit: int | None = None,
                       min_status_hz: float = 10.0, poll_s: float = 0.02) -> AsyncIterator[ServerSentEvent]:
    """Yield SSE events until ``limit`` have been sent (None: until the client goes away).

    ``status()`` makes a full status body; ``decorate(d)`` completes a pushed
    controller status ``d`` the same way (adds what the API knows, e.g. the lock).
    """
    q = source.subscribe()
    sent = 0
    last_status = 0.0
    status_period = 1.0 / min_status_hz
    try:
        while limit is None or sent < limit:
            items: list[dict[str, Any]] = _drain(q)
            now = time.monotonic()
            if not any(i.get("type") == "status" for i in items) and now - last_status >= status_period:
                # in a worker thread: status() may wait for the controller's state lock
                items.append({"type": "status", "data": await anyio.to_thread.run_sync(status)})
            for item in items:
                kind = str(item.get("type", "message"))
                data = item.get("data")
                if kind == "status":
                    last_status = now
                    if isinstance(data, dict) and "lock" not in data:
                        data = decorate(data)
                sent += 1
                yield ServerSentEvent(event=kind, raw_data=to_json(data), id=str(sent))
                if limit is not None and sent >= limit:
                    return
            await asyncio.sleep(poll_s)
    finally:
        source.unsubscribe(q)
