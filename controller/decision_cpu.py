"""A CPU of its own for the image -> motion window (Linux CPU affinity; a no-op elsewhere).

Measured on the 2-vCPU sim cell: the decision path (acquire + plan) costs 6-7 + 3 ms of CPU
alone, and 11-13.5 + 5-7 ms with the holding cell's threads sharing its CPU (bench/decision.py
at SCHED_FIFO 10 beside an idle daemon): the bus process and the sim host wake thousands of
times a second, each wake-up preempts the worker and spoils its caches. With the cell's
processes kept on the other CPU the path is back at its own cost.

``reserve(cpu, threads, gather)`` pins the calling thread to ``cpu``, keeps the listed threads
off it and pins the ``gather`` ones onto it, each one's own affinity saved;
``Reservation.release()`` restores them. The cell keeps its child processes' threads off
(``process_tree_threads(own=False)``: the bus process; on the sim cell the cell host and its
render worker) and gathers its own other threads onto the CPU, below the worker's priority:
they then run only while the worker blocks, and one that holds the GIL when the worker wakes
is preempted by it and hands the GIL over within the switch interval. Left free to run on the
other CPU, one holding the GIL there was preempted by the children's real-time threads and
kept the worker waiting (bench/cell.py: the acquire phase slept 0.3-0.5 ms at the median and
1.3-3.1 ms at p95; gathered, 0.0). A thread that starts or a process that is spawned
meanwhile is not moved. Affinity needs no
privilege for one's own processes. With fewer than two CPUs allowed, or where affinity cannot
be set, the reservation is empty and moves nothing.
"""
from __future__ import annotations

import ctypes
import functools
import os
import threading
from dataclasses import dataclass, field

from drivers.cia402.realtime import libc


@functools.lru_cache(maxsize=1)
def _sched_getcpu():
    fn = getattr(libc(), "sched_getcpu", None)
    if fn is not None:
        fn.restype = ctypes.c_int
    return fn


def current_cpu() -> int | None:
    """The CPU the calling thread runs on now (glibc's sched_getcpu), None where unknown."""
    fn = _sched_getcpu()
    if fn is None:
        return None
    cpu = int(fn())
    return cpu if cpu >= 0 else None


def _tids(pid: int) -> list[int]:
    try:
        return [int(t) for t in os.listdir(f"/proc/{pid}/task")]
    except (OSError, ValueError):
        return []


def _children(pid: int, tids: list[int]) -> list[int]:
    """The child processes of ``pid`` (from each thread's /proc children list)."""
    out: list[int] = []
    for tid in tids:
        try:
            with open(f"/proc/{pid}/task/{tid}/children") as f:
                out += [int(c) for c in f.read().split()]
        except (OSError, ValueError):
            continue
    return out


def own_threads() -> list[tuple[int, int]]:
    """(pid, native thread id) of this process's threads, the calling one excepted."""
    pid, me = os.getpid(), threading.get_native_id()
    return [(pid, tid) for tid in _tids(pid) if tid != me]


def process_tree_threads(root: int | None = None, *, own: bool = True) -> list[tuple[int, int]]:
    """(pid, native thread id) of every thread of process ``root`` (default: this one) and of its
    descendants; ``own`` False: of the descendants only."""
    root = os.getpid() if root is None else root
    todo, seen, threads = [root], set(), []
    while todo:
        pid = todo.pop()
        if pid in seen:
            continue
        seen.add(pid)
        tids = _tids(pid)
        if own or pid != root:
            threads += [(pid, tid) for tid in tids]
        todo += _children(pid, tids)
    return threads


@dataclass
class Reservation:
    """What ``reserve`` changed: each moved thread's affinity before, to put back."""

    cpu: int | None = None
    holder: int | None = None  # native id of the thread the CPU is reserved for
    saved: dict[tuple[int, int], frozenset[int]] = field(default_factory=dict)  # (pid, tid): CPUs

    @property
    def active(self) -> bool:
        return self.cpu is not None

    def release(self) -> None:
        """Every thread moved back to the affinity it had (those still alive); idempotent."""
        for (pid, tid), cpus in self.saved.items():
            if not _alive(pid, tid):
                continue
            try:
                os.sched_setaffinity(tid, cpus)
            except OSError:  # gone meanwhile
                continue
        self.saved = {}
        self.cpu = self.holder = None


def reserve(cpu: int | None = None, threads: list[tuple[int, int]] | None = None,
            gather: list[tuple[int, int]] = ()) -> Reservation:
    """Reserve ``cpu`` (default: the one the caller runs on) for the calling thread: it is pinned
    there, every thread of ``threads`` ((pid, tid) pairs; default: this process tree's,
    ``process_tree_threads``) is moved off it and every thread of ``gather`` is pinned onto it.
    A pair whose thread has gone is skipped (its id may name another thread by now). An empty
    Reservation where that is not possible (fewer than two CPUs, no affinity API, ``cpu`` not
    allowed here)."""
    try:
        me = threading.get_native_id()
        allowed = frozenset(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return Reservation()
    cpu = current_cpu() if cpu is None else cpu
    if cpu is None or cpu not in allowed or len(allowed) < 2:
        return Reservation()
    res = Reservation(cpu=cpu, holder=me)
    for pid, tid in process_tree_threads() if threads is None else threads:
        if tid == me or not _alive(pid, tid):
            continue
        try:
            before = frozenset(os.sched_getaffinity(tid))
            if cpu in before and len(before) > 1:
                os.sched_setaffinity(tid, before - {cpu})
                res.saved[pid, tid] = before
        except OSError:  # gone meanwhile, or not ours
            continue
    for pid, tid in gather:
        if tid == me or (pid, tid) in res.saved or not _alive(pid, tid):
            continue
        try:
            before = frozenset(os.sched_getaffinity(tid))
            if before != {cpu} and cpu in before:
                os.sched_setaffinity(tid, {cpu})
                res.saved[pid, tid] = before
        except OSError:  # gone meanwhile, or not ours
            continue
    try:
        res.saved[os.getpid(), me] = allowed
        os.sched_setaffinity(0, {cpu})
    except OSError:
        pass
    return res


def _alive(pid: int, tid: int) -> bool:
    """Thread ``tid`` still runs in process ``pid`` (ids are reused once a thread has gone)."""
    return os.path.exists(f"/proc/{pid}/task/{tid}")
