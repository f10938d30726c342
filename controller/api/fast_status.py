"""A fast lane for the most frequent request, ``GET /api/status`` with a bearer token.

Pollers (GUIs, dashboards, bench/api.py: 10 clients x 50 Hz) ask for the status hundreds of
times a second. Through FastAPI (routing, dependency resolution, exception middleware) one
such answer costs ~0.2-0.3 ms of the daemon's CPU and GIL, taken from the cell's own threads;
answered here from the pre-serialised snapshot it costs a few tens of microseconds.

Only the unambiguous case is answered here: exactly ``GET /api/status``, no query string,
one ``Authorization: Bearer TOKEN`` header naming a known token, and a fresh snapshot. Anything
else (no or wrong token, a cookie session, a credential in the query string, no snapshot) goes
on to the app, which answers with its full rules. It sits inside the Host/Origin guard and the
security/timing headers, so those apply as to every answer.
"""
from __future__ import annotations

from typing import Callable

from starlette.types import ASGIApp, Receive, Scope, Send

from controller.api.auth import TokenStore

STATUS_PATH = "/api/status"


def bearer_token(headers: list[tuple[bytes, bytes]]) -> str | None:
    """The token of the request's one ``Authorization: Bearer TOKEN`` header, else None."""
    found = [v for k, v in headers if k == b"authorization"]  # ASGI header names are lower-case
    if len(found) != 1:
        return None
    scheme, _, token = found[0].decode("latin-1").partition(" ")
    token = token.strip()
    return token if scheme.lower() == "bearer" and token else None


class StatusFastLane:
    """ASGI middleware answering a plain authenticated status poll with ``body()`` (None: no
    fresh snapshot, let the app answer)."""

    def __init__(self, app: ASGIApp, tokens: TokenStore, body: Callable[[], bytes | None]):
        self.app = app
        self.tokens = tokens
        self.body = body

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] == "http" and scope["path"] == STATUS_PATH and scope["method"] == "GET" \
                and not scope.get("query_string"):
            token = bearer_token(scope["headers"])
            if token is not None and self.tokens.role_of(token) is not None:  # every role may read
                body = self.body()
                if body is not None:
                    await send({"type": "http.response.start", "status": 200,
                                "headers": [(b"content-type", b"application/json"),
                                            (b"content-length", str(len(body)).encode())]})
                    await send({"type": "http.response.body", "body": body})
                    return
        await self.app(scope, receive, send)
