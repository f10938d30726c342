"""One long-lived thread that runs the cell's jobs (a cycle, a goto, a jog) one after another.

A thread per job would be simpler, but OpenCV keeps ~0.9 KB of thread-local storage for
every thread that calls it and never frees it when the thread ends (opencv-python-headless
5.1.0, glibc malloc: 2000 short-lived threads each making one cv2 call left +1.75 MB in use;
the same calls on one thread, +0.01 MB). The cycle's vision runs on the worker, so the
daemon's memory grew with every job started.
"""
from __future__ import annotations

import logging
import queue
import threading
from typing import Callable

log = logging.getLogger("deltacell.cell")


class JobThread:
    """Runs submitted callables in order on one daemon thread, started on the first job."""

    def __init__(self, name: str) -> None:
        self.name = name
        self._jobs: queue.SimpleQueue[Callable[[], None] | None] = queue.SimpleQueue()
        self._lock = threading.Lock()
        self._pending = 0
        self._idle = threading.Event()
        self._idle.set()
        self._thread: threading.Thread | None = None
        self._closed = False

    def start(self) -> None:
        """Start the thread now (it inherits the caller's scheduling policy: start it from a
        thread at normal priority); ``submit`` starts it otherwise."""
        with self._lock:
            self._start_locked()

    def _start_locked(self) -> None:
        if self._closed:
            raise RuntimeError(f"{self.name}: closed")
        if self._thread is None or not self._thread.is_alive():
            self._thread = threading.Thread(target=self._run, name=self.name, daemon=True)
            self._thread.start()

    def submit(self, job: Callable[[], None]) -> None:
        """Queue ``job``; it runs after the jobs queued before it. Its exceptions are logged.
        RuntimeError after ``close``."""
        with self._lock:
            self._start_locked()
            self._pending += 1
            self._idle.clear()
            self._jobs.put(job)

    def busy(self) -> bool:
        """True from a submit until every job queued has returned."""
        return not self._idle.is_set()

    def join(self, timeout_s: float | None = None) -> bool:
        """Wait until no job is queued or running (at most ``timeout_s``); True if so."""
        return self._idle.wait(timeout_s)

    def is_current(self) -> bool:
        """True when called from a job (on this thread)."""
        return self._thread is not None and threading.current_thread() is self._thread

    def close(self, timeout_s: float = 2.0) -> None:
        """Let the thread end after the queued jobs (a running job is not interrupted)."""
        with self._lock:
            thread, self._closed = self._thread, True
            if thread is None:
                return
            self._jobs.put(None)
        if thread is not threading.current_thread():
            thread.join(timeout_s)

    def _run(self) -> None:
        while True:
            job = self._jobs.get()
            if job is None:
                return
            try:
                job()
            except Exception:  # noqa: BLE001 - the thread must outlive a job's bug
                log.exception("%s: job failed", self.name)
            finally:
                with self._lock:
                    self._pending -= 1
                    if self._pending == 0:
                        self._idle.set()
