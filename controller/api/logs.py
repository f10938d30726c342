"""The daemon's log output: readable lines, or JSON Lines (python-json-logger) for a log collector.

Fields passed with ``extra=`` (e.g. ``cycle_id``, ``state``) appear in both
forms: as JSON keys, or appended as ``key=value`` to the readable line.
"""
from __future__ import annotations

import contextlib
import logging
import sys
import time
from collections.abc import Iterator
from typing import TextIO

from pythonjsonlogger.json import JsonFormatter

#: LogRecord attributes that are not ``extra=`` fields.
_STANDARD = frozenset(vars(logging.LogRecord("", 0, "", 0, "", None, None))) | {"message", "asctime"}


class ReadableFormatter(logging.Formatter):
    """``time level logger: message key=value ...`` with the record's extra fields."""

    def __init__(self) -> None:
        super().__init__("%(asctime)s %(levelname)s %(name)s: %(message)s")

    def format(self, record: logging.LogRecord) -> str:
        line = super().format(record)
        extras = {k: v for k, v in vars(record).items() if k not in _STANDARD}
        return line + "".join(f" {k}={v}" for k, v in extras.items())


#: the loggers configure_logging sets up
LOGGER_NAMES = ("deltacell", "controller", "drivers", "sim_backend", "uvicorn.error")


class _CurrentStderr(logging.StreamHandler):
    """A StreamHandler writing to whatever ``sys.stderr`` is at emit time (a replaced or closed
    captured stream is never kept)."""

    def __init__(self) -> None:
        super().__init__(sys.stderr)

    @property
    def stream(self) -> TextIO:
        return sys.stderr

    @stream.setter
    def stream(self, _value) -> None:
        pass


def configure_logging(json_lines: bool = False, level: str = "INFO",
                      stream: TextIO | None = None) -> logging.Handler:
    """Send the ``deltacell`` loggers (and uvicorn's errors) to ``stream`` (the current
    ``sys.stderr`` by default)."""
    handler = logging.StreamHandler(stream) if stream is not None else _CurrentStderr()
    if json_lines:
        handler.setFormatter(JsonFormatter("%(asctime)s %(levelname)s %(name)s %(message)s",
                                           rename_fields={"levelname": "level", "name": "logger",
                                                          "asctime": "time"}))
    else:
        handler.setFormatter(ReadableFormatter())
    for name in LOGGER_NAMES:
        logger = logging.getLogger(name)
        logger.handlers[:] = [handler]
        logger.setLevel(level)
        logger.propagate = False
    return handler


@contextlib.contextmanager
def logging_configured(json_lines: bool = False, level: str = "INFO",
                       stream: TextIO | None = None) -> Iterator[logging.Handler]:
    """configure_logging for the ``with`` block, then the loggers as they were (a command run
    in-process, ``main(["daemon", ...])``, leaves no handler or propagation change behind)."""
    loggers = [logging.getLogger(n) for n in LOGGER_NAMES]
    saved = [(lg.handlers[:], lg.level, lg.propagate) for lg in loggers]
    try:
        yield configure_logging(json_lines, level, stream)
    finally:
        for lg, (handlers, lvl, propagate) in zip(loggers, saved):
            lg.handlers[:], lg.propagate = handlers, propagate
            lg.setLevel(lvl)


class CommandLog:
    """ASGI middleware: one INFO record per state-changing API request (method, path, status, listener).

    GETs (status polling at 50 Hz) are not logged; refusals are logged at WARNING.
    """

    def __init__(self, app, logger: logging.Logger | None = None):
        self.app = app
        self.log = logger or logging.getLogger("deltacell.api")

    async def __call__(self, scope, receive, send) -> None:
        if scope["type"] != "http" or scope.get("method") in ("GET", "HEAD", "OPTIONS") \
                or not scope.get("path", "").startswith("/api/"):
            await self.app(scope, receive, send)
            return
        status = {"code": 500}

        async def watch(message: dict) -> None:
            if message["type"] == "http.response.start":
                status["code"] = message["status"]
            await send(message)

        try:
            await self.app(scope, receive, watch)
        finally:
            server = scope.get("server")
            via = "unix" if server is None or server[1] is None else f"tcp:{server[1]}"
            level = logging.INFO if status["code"] < 400 else logging.WARNING
            self.log.log(level, "%s %s -> %d", scope["method"], scope["path"], status["code"],
                         extra={"method": scope["method"], "path": scope["path"], "status": status["code"],
                                "listener": via})


class ServerTiming:
    """ASGI middleware: ``Server-Timing: app;dur=MS`` on every answer — the time from the request
    reaching the app to its answer starting, so a client can tell the daemon's own time from the
    machine's queueing (bench/api.py reports both)."""

    def __init__(self, app):
        self.app = app

    async def __call__(self, scope, receive, send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        t0 = time.perf_counter()

        async def timed(message: dict) -> None:
            if message["type"] == "http.response.start":
                ms = (time.perf_counter() - t0) * 1000.0
                message = {**message, "headers": [*message.get("headers", []),
                                                  (b"server-timing", f"app;dur={ms:.3f}".encode())]}
            await send(message)

        await self.app(scope, receive, timed)
