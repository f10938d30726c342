"""The control lock: one client at a time may move the robot, under an expiring lease.

A client takes the lock (``acquire``), keeps it by renewing before the lease
runs out, and gives it back (``release``). A holder that vanishes stops
renewing and loses the lock after ``lease_s``. Times are ``clock()`` seconds.
"""
from __future__ import annotations

import secrets
import threading
import time
from dataclasses import dataclass
from typing import Callable


class LockError(Exception):
    """The lock is held by someone else, or the presented lock id is not (or no longer) valid."""


@dataclass(frozen=True)
class Lease:
    lock_id: str
    holder: str  # who took it (a free-form client description, e.g. "cli jog")
    expires_at_s: float  # clock() time

    def remaining_s(self, now: float) -> float:
        return max(0.0, self.expires_at_s - now)


class ControlLock:
    """At most one unexpired lease at a time; thread-safe."""

    def __init__(self, lease_s: float, clock: Callable[[], float] = time.monotonic):
        self.lease_s = lease_s
        self._clock = clock
        self._lease: Lease | None = None
        self._mutex = threading.Lock()

    def now(self) -> float:
        return self._clock()

    def _live(self, now: float) -> Lease | None:
        if self._lease is not None and self._lease.expires_at_s <= now:
            self._lease = None
        return self._lease

    def current(self) -> Lease | None:
        """The unexpired lease, or None when the lock is free."""
        with self._mutex:
            return self._live(self._clock())

    def acquire(self, holder: str) -> Lease:
        """Take the free lock; LockError if someone holds it."""
        with self._mutex:
            now = self._clock()
            live = self._live(now)
            if live is not None:
                raise LockError(f"the control lock is held by {live.holder!r} "
                                f"for another {live.remaining_s(now):.1f} s")
            self._lease = Lease(secrets.token_urlsafe(16), holder, now + self.lease_s)
            return self._lease

    def _check(self, lock_id: str | None, now: float) -> Lease:
        live = self._live(now)
        if not lock_id:
            raise LockError("this command needs the control lock (POST /api/lock, then send "
                            "its id in the X-Deltacell-Lock header)")
        if live is None:
            raise LockError("the control lock has expired or was released; take it again")
        if not secrets.compare_digest(lock_id.encode(), live.lock_id.encode()):
            raise LockError(f"the control lock is held by {live.holder!r}, not by this client")
        return live

    def renew(self, lock_id: str | None) -> Lease:
        """Extend the holder's lease by ``lease_s`` from now."""
        with self._mutex:
            now = self._clock()
            live = self._check(lock_id, now)
            self._lease = Lease(live.lock_id, live.holder, now + self.lease_s)
            return self._lease

    def check(self, lock_id: str | None) -> Lease:
        """The lease if ``lock_id`` holds the lock now; else LockError (nothing changes)."""
        with self._mutex:
            return self._check(lock_id, self._clock())

    def release(self, lock_id: str | None) -> None:
        """Give the lock back (only its holder can)."""
        with self._mutex:
            self._check(lock_id, self._clock())
            self._lease = None


class HoldToRun:
    """Hold-to-run watchdog: ``on_expire()`` runs when a begun jog is not renewed within ``lease_s``.

    A background thread checks the deadline every ``poll_s``; ``on_expire`` must
    be quick and must not raise (it is the jog's stop).
    """

    def __init__(self, lease_s: float, on_expire: Callable[[], None],
                 clock: Callable[[], float] = time.monotonic, poll_s: float = 0.02):
        self.lease_s = lease_s
        self._on_expire = on_expire
        self._clock = clock
        self._poll_s = poll_s
        self._jog: tuple[str, float] | None = None  # (jog id, deadline)
        self._mutex = threading.Lock()
        self._closed = threading.Event()
        self._thread = threading.Thread(target=self._watch, name="hold-to-run", daemon=True)
        self._thread.start()

    def begin(self) -> str:
        """A new jog id whose lease runs from now (replaces any earlier jog's)."""
        jog_id = secrets.token_urlsafe(12)
        with self._mutex:
            self._jog = (jog_id, self._clock() + self.lease_s)
        return jog_id

    def renew(self, jog_id: str) -> None:
        """Extend the lease of the running jog; LockError when ``jog_id`` is not it (or expired)."""
        with self._mutex:
            if self._jog is None or not secrets.compare_digest(jog_id.encode(), self._jog[0].encode()):
                raise LockError("no such jog is running (it ended or its hold-to-run lease expired)")
            self._jog = (jog_id, self._clock() + self.lease_s)

    def end(self) -> None:
        """Forget the running jog without calling ``on_expire``."""
        with self._mutex:
            self._jog = None

    def active(self) -> bool:
        with self._mutex:
            return self._jog is not None

    def check_now(self) -> bool:
        """Expire an overdue jog now (calls ``on_expire``); True if it did. The thread calls this."""
        with self._mutex:
            overdue = self._jog is not None and self._clock() >= self._jog[1]
            if overdue:
                self._jog = None
        if overdue:
            self._on_expire()
        return overdue

    def _watch(self) -> None:
        while not self._closed.wait(self._poll_s):
            self.check_now()

    def close(self) -> None:
        self._closed.set()
        self._thread.join(timeout=1.0)
