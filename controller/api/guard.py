"""Host and Origin checks against DNS rebinding and cross-site requests (ASGI middleware).

Over TCP the Host header must name this daemon on loopback
(``127.0.0.1:PORT``, ``localhost:PORT``, ``[::1]:PORT``); a rebinding attacker's
page arrives with its own host name and is refused. A present Origin header
must be ``http://`` plus one of those hosts, on TCP and on the Unix socket.
Requests over the Unix socket (uvicorn reports its server address without a
port) carry no Host restriction: no browser reaches that socket.
"""
from __future__ import annotations

from starlette.responses import JSONResponse
from starlette.types import ASGIApp, Receive, Scope, Send
from starlette.websockets import WebSocketClose


def loopback_hosts(port: int) -> frozenset[str]:
    """The Host header values that name a daemon listening on loopback ``port``."""
    return frozenset({f"127.0.0.1:{port}", f"localhost:{port}", f"[::1]:{port}"})


def loopback_origins(port: int) -> frozenset[str]:
    return frozenset(f"http://{h}" for h in loopback_hosts(port))


def refusal(scope: Scope, tcp_port: int | None) -> str | None:
    """Why this request must be refused (one line), or None when Host and Origin are fine."""
    headers = {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope.get("headers", [])}
    server = scope.get("server")
    via_unix = server is None or server[1] is None
    host = headers.get("host")
    if not via_unix:
        allowed = loopback_hosts(tcp_port if tcp_port is not None else server[1])
        if host is None or host.lower() not in allowed:
            return f"Host header {host!r} does not name this daemon ({', '.join(sorted(allowed))})"
    origin = headers.get("origin")
    if origin is not None:
        allowed_origins = loopback_origins(tcp_port) if tcp_port is not None else frozenset()
        if origin.lower() not in allowed_origins:
            return f"Origin {origin!r} is not this daemon's page"
    return None


class HostOriginGuard:
    """Refuse (403, ``{"error": ...}``) requests whose Host or Origin fail ``refusal``."""

    def __init__(self, app: ASGIApp, tcp_port: int | None):
        self.app = app
        self.tcp_port = tcp_port

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] in ("http", "websocket"):
            reason = refusal(scope, self.tcp_port)
            if reason is not None:
                if scope["type"] == "websocket":
                    await WebSocketClose(code=1008, reason=reason[:120])(scope, receive, send)
                else:
                    await JSONResponse({"error": reason}, status_code=403)(scope, receive, send)
                return
        await self.app(scope, receive, send)


#: sent with every answer: no framing (clickjacking), no MIME sniffing, no Referer (the GUI's
#: one-time code is in its URL), and API answers are never cached
SECURITY_HEADERS = ((b"x-frame-options", b"DENY"), (b"x-content-type-options", b"nosniff"),
                    (b"referrer-policy", b"no-referrer"),
                    (b"content-security-policy", b"frame-ancestors 'none'"))


class SecurityHeaders:
    """Add SECURITY_HEADERS to every HTTP answer (and ``Cache-Control: no-store`` under /api)."""

    def __init__(self, app: ASGIApp):
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        api = scope.get("path", "").startswith("/api/")

        async def send_with_headers(message: dict) -> None:
            if message["type"] == "http.response.start":
                headers = list(message.get("headers", []))
                present = {k.lower() for k, _ in headers}
                headers += [h for h in SECURITY_HEADERS if h[0] not in present]
                if api and b"cache-control" not in present:
                    headers.append((b"cache-control", b"no-store"))
                message = {**message, "headers": headers}
            await send(message)

        await self.app(scope, receive, send_with_headers)
