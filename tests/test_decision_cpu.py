"""controller.decision_cpu: a CPU reserved for one thread, the process tree kept off it, restored after."""
import os
import subprocess
import sys
import threading

import pytest

from controller.decision_cpu import current_cpu, process_tree_threads, reserve

ALLOWED = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
needs_two = pytest.mark.skipif(len(ALLOWED) < 2 or current_cpu() is None,
                               reason="needs Linux affinity and two CPUs allowed")

CHILD = """
import threading, time, sys
t = threading.Thread(target=time.sleep, args=(60,), daemon=True)
t.start()
print("ready", flush=True)
sys.stdin.readline()
"""


def _affinity(tid: int) -> set[int]:
    return set(os.sched_getaffinity(tid))


@pytest.fixture()
def child():
    """A child process with two threads, waiting on stdin."""
    proc = subprocess.Popen([sys.executable, "-c", CHILD], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "ready"
    yield proc
    proc.stdin.close()
    proc.wait(10)


def test_the_tree_lists_this_process_threads_and_a_child_s(child):
    stop = threading.Event()
    t = threading.Thread(target=stop.wait)
    t.start()
    try:
        mine = {(os.getpid(), threading.get_native_id()), (os.getpid(), t.native_id)}
        childs = {(child.pid, int(x)) for x in os.listdir(f"/proc/{child.pid}/task")}
        tree = set(process_tree_threads())
        assert mine | childs <= tree
        descendants = set(process_tree_threads(own=False))
        assert childs <= descendants and not mine & descendants
    finally:
        stop.set()
        t.join()


@needs_two
def test_the_caller_gets_the_cpu_alone_and_everything_comes_back(child):
    stop = threading.Event()
    other = threading.Thread(target=stop.wait)
    other.start()
    child_tids = [int(x) for x in os.listdir(f"/proc/{child.pid}/task")]
    before = {tid: _affinity(tid) for tid in [other.native_id, *child_tids]}
    mine = _affinity(0)
    try:
        res = reserve()
        assert res.active
        cpu = res.cpu
        assert _affinity(0) == {cpu}
        for tid in [other.native_id, *child_tids]:
            assert cpu not in _affinity(tid), tid
            assert _affinity(tid) == before[tid] - {cpu}
        res.release()
        assert _affinity(0) == mine
        for tid in [other.native_id, *child_tids]:
            assert _affinity(tid) == before[tid]
        assert not res.active
        res.release()  # idempotent
        assert _affinity(0) == mine
    finally:
        stop.set()
        other.join()


@needs_two
def test_a_thread_already_on_one_cpu_is_left_there():
    """A thread pinned to the CPU alone (nowhere else to go) is not moved, and not restored either."""
    cpu = ALLOWED[0]
    pinned = threading.Event()
    stop = threading.Event()

    def run() -> None:
        os.sched_setaffinity(0, {cpu})
        pinned.set()
        stop.wait()

    t = threading.Thread(target=run)
    t.start()
    pinned.wait(5)
    try:
        res = reserve(cpu)
        assert (os.getpid(), t.native_id) not in res.saved
        assert _affinity(t.native_id) == {cpu}
        res.release()
    finally:
        stop.set()
        t.join()


def test_a_cpu_not_allowed_reserves_nothing():
    mine = _affinity(0) if ALLOWED else None
    res = reserve(cpu=10_000)
    assert not res.active and res.saved == {}
    if mine is not None:
        assert _affinity(0) == mine


def test_a_thread_gone_meanwhile_is_skipped():
    """Listed, then its process ended: skipped (its id may name another thread by now)."""
    proc = subprocess.Popen([sys.executable, "-c", CHILD], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "ready"
    listed = [(proc.pid, int(x)) for x in os.listdir(f"/proc/{proc.pid}/task")]
    proc.stdin.close()
    proc.wait(10)
    res = reserve(threads=listed)
    assert not any(pair in res.saved for pair in listed)
    res.release()


@needs_two
def test_a_thread_that_ends_during_the_reservation_is_not_restored():
    """Its id may name another thread by the release: nothing is set on it."""
    proc = subprocess.Popen([sys.executable, "-c", CHILD], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "ready"
    listed = [(proc.pid, int(x)) for x in os.listdir(f"/proc/{proc.pid}/task")]
    mine = _affinity(0)
    res = reserve(threads=listed)
    assert all(pair in res.saved for pair in listed)
    proc.stdin.close()
    proc.wait(10)
    res.release()  # the child's threads have gone: skipped, no error
    assert _affinity(0) == mine and res.saved == {}


@needs_two
def test_gathered_threads_are_pinned_to_the_cpu_and_restored_after():
    """``gather``: this process's other threads onto the reserved CPU (one kept off it by its own
    affinity stays where it is), each back where it was at the release; own_threads lists them."""
    from controller.decision_cpu import own_threads

    stop, ready = threading.Event(), threading.Barrier(3)
    cpu, other_cpu = ALLOWED[0], ALLOWED[1]

    def run(pin: set[int] | None) -> None:
        if pin is not None:
            os.sched_setaffinity(0, pin)
        ready.wait()
        stop.wait()

    free = threading.Thread(target=run, args=(None,))
    elsewhere = threading.Thread(target=run, args=({other_cpu},))
    free.start()
    elsewhere.start()
    ready.wait()
    try:
        listed = own_threads()
        assert (os.getpid(), threading.get_native_id()) not in listed
        assert {(os.getpid(), free.native_id), (os.getpid(), elsewhere.native_id)} <= set(listed)
        before = _affinity(free.native_id)
        res = reserve(cpu, threads=[], gather=listed)
        assert _affinity(0) == {cpu}
        assert _affinity(free.native_id) == {cpu}
        assert _affinity(elsewhere.native_id) == {other_cpu}  # not allowed on the CPU: left alone
        res.release()
        assert _affinity(free.native_id) == before
        assert _affinity(elsewhere.native_id) == {other_cpu}
    finally:
        stop.set()
        free.join()
        elsewhere.join()
