"""Real-time scheduling for the threads on the bus path (Linux SCHED_FIFO; a no-op without the right),
memory locking, and the bus loop's absolute-deadline cycle timer."""
from __future__ import annotations

import ctypes
import ctypes.util
import os
import threading
import time

BUS_LOOP_PRIORITY = 50
CAN_RECEIVE_PRIORITY = 45
EMULATOR_PRIORITY = 40
#: the bus process's command thread: above the CAN receive threads and the drive emulators
#: (the simulated cell's, on the same machine), so a call (the first setpoints of a motion,
#: bus.read()) is answered when it arrives, not after their next burst of frames; it is short
#: (tenths of a ms). At 30, bench/cell.py's first-setpoint round trip was 0.98-1.91 ms median,
#: at 46 0.82-1.05 (interleaved runs)
RPC_PRIORITY = 46

_MCL_CURRENT, _MCL_FUTURE = 1, 2
_CLOCK_MONOTONIC, _TIMER_ABSTIME = 1, 1


def promote_current_thread(priority: int, reset_on_fork: bool = False) -> bool:
    """Run the calling thread under SCHED_FIFO at ``priority``; False where not permitted.
    ``reset_on_fork``: threads and processes it starts run normally (SCHED_RESET_ON_FORK).

    On Linux pid 0 names the calling thread. Needs CAP_SYS_NICE (root here); elsewhere the
    thread keeps its normal priority.
    """
    try:
        policy = os.SCHED_FIFO | (os.SCHED_RESET_ON_FORK if reset_on_fork else 0)
        os.sched_setscheduler(0, policy, os.sched_param(priority))
        return True
    except (AttributeError, PermissionError, OSError):
        return False


def demote_current_thread() -> bool:
    """Return the calling thread to normal scheduling (SCHED_OTHER); False where that fails."""
    try:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        return True
    except (AttributeError, PermissionError, OSError):
        return False


def promote_other_threads(priority: int) -> list[int]:
    """Run every other thread of this process that is under normal scheduling (SCHED_OTHER)
    under SCHED_FIFO at ``priority`` (threads they start get normal scheduling); the thread ids
    promoted, for ``demote_threads``. Threads already under a real-time policy keep it.

    For a window in which the calling thread runs real-time at ``priority`` or above (the cell:
    one above, so that it preempts them on a CPU they share): a thread holding the GIL runs no
    later than it would, instead of behind every normal process of the machine while the caller
    waits for the GIL. Linux only ([] elsewhere, or without the right)."""
    try:
        tids = [int(t) for t in os.listdir("/proc/self/task")]
        policy = os.SCHED_FIFO | os.SCHED_RESET_ON_FORK
        me = threading.get_native_id()
    except (AttributeError, OSError, ValueError):
        return []
    done = []
    for tid in tids:
        try:
            if tid == me or os.sched_getscheduler(tid) != os.SCHED_OTHER:
                continue
            os.sched_setscheduler(tid, policy, os.sched_param(priority))
            done.append(tid)
        except (PermissionError, OSError):  # gone meanwhile, or not permitted
            continue
    return done


def demote_threads(tids: list[int], priority: int) -> None:
    """Return the threads ``promote_other_threads(priority)`` promoted to normal scheduling: those
    still alive and still as it left them (not one that has set its own policy since)."""
    for tid in tids:
        try:
            if (os.sched_getscheduler(tid) == os.SCHED_FIFO | os.SCHED_RESET_ON_FORK
                    and os.sched_getparam(tid).sched_priority == priority):
                os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))
        except (AttributeError, PermissionError, OSError):
            continue


def libc() -> ctypes.CDLL | None:
    """The C library (errno kept for ctypes.get_errno), None where it cannot be loaded."""
    name = ctypes.util.find_library("c")
    try:
        return ctypes.CDLL(name, use_errno=True) if name else None
    except OSError:
        return None


def lock_memory() -> bool:
    """mlockall(MCL_CURRENT | MCL_FUTURE): no page of this process is paged out or faulted in
    lazily later (a page fault on the bus path costs a trip through the kernel). False where not
    permitted (needs CAP_IPC_LOCK or a large enough RLIMIT_MEMLOCK) or not Linux."""
    lib = libc()
    if lib is None or not hasattr(lib, "mlockall"):
        return False
    return lib.mlockall(_MCL_CURRENT | _MCL_FUTURE) == 0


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


class _Timespec(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]


class CycleTimer:
    """Wakes on the absolute grid ``start + k * period_s`` (seconds, ``time.monotonic`` clock).

    ``wait()`` sleeps until ``spin_s`` before the next due time, then spins on the clock to it.
    The sleep is libc's ``clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME)`` where available
    (a preemption between reading the clock and going to sleep does not lengthen the sleep,
    as it would with ``time.sleep``'s relative timeout), ``time.sleep`` otherwise; ctypes
    releases the GIL for the call.

    A missed cycle is a due time that passed by a whole period or more before the loop woke:
    its SYNC was not sent within one period of when it was due. Those cycles are skipped
    (counted in ``missed``, the grid kept), and the loop goes on with the next due time.
    """

    def __init__(self, period_s: float, spin_s: float = 0.0001, absolute_sleep: bool = True) -> None:
        self.period_s, self.spin_s = period_s, spin_s
        self.missed = 0
        self.deadline = time.monotonic()  # the grid: the next wait() is due one period after it
        self.due = self.deadline  # the due time of the last wait(), before any skip
        lib = libc() if absolute_sleep else None
        self._nanosleep = getattr(lib, "clock_nanosleep", None) if lib is not None else None
        self._ts = _Timespec()
        self._ts_ref = ctypes.byref(self._ts)

    @property
    def absolute(self) -> bool:
        """True when the sleep goes to an absolute deadline (clock_nanosleep)."""
        return self._nanosleep is not None

    def wait(self) -> float:
        """Block until the next due time; how late the wake-up was (s, raw, before any skip)."""
        period, clock = self.period_s, time.monotonic
        self.deadline += period
        deadline = self.due = self.deadline
        wake = deadline - self.spin_s
        if self._nanosleep is not None:
            if wake > clock():
                ts = self._ts
                ts.tv_sec = int(wake)
                ts.tv_nsec = int((wake - ts.tv_sec) * 1e9)
                self._nanosleep(_CLOCK_MONOTONIC, _TIMER_ABSTIME, self._ts_ref, None)
        else:
            remaining = wake - clock()
            if remaining > 0:
                time.sleep(remaining)
        now = clock()
        while now < deadline:
            now = clock()
        late = now - deadline
        if late >= period:
            skipped = int(late // period)
            self.missed += skipped
            self.deadline += skipped * period
        return late
