"""Real-time scheduling for the threads on the bus path (Linux SCHED_FIFO; a no-op without the right)."""
from __future__ import annotations

import os
import threading

BUS_LOOP_PRIORITY = 50
CAN_RECEIVE_PRIORITY = 45
EMULATOR_PRIORITY = 40
RPC_PRIORITY = 30  # the bus process's command thread


def promote_current_thread(priority: int) -> bool:
    """Run the calling thread under SCHED_FIFO at ``priority``; False where not permitted.

    On Linux pid 0 names the calling thread. Needs CAP_SYS_NICE (root here); elsewhere the
    thread keeps its normal priority.
    """
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        return True
    except (AttributeError, PermissionError, OSError):
        return False


class PromoteOnce:
    """A CAN callback that promotes the thread it first runs in (a python-can Notifier's thread)."""

    def __init__(self, priority: int) -> None:
        self.priority = priority
        self._done: set[int] = set()

    def __call__(self) -> None:
        ident = threading.get_ident()
        if ident not in self._done:
            self._done.add(ident)
            promote_current_thread(self.priority)
