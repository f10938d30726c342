"""glibc malloc settings for the controller's long-running process: Python's small objects on
glibc malloc instead of pymalloc, a bound on malloc's arenas, fixed mmap and trim thresholds,
and trimming free pages after each cycle (the soak's memory target).

pymalloc keeps each 1 MiB arena until every object in it is freed, and hands no page of it
back meanwhile: over the soak its arenas grew by one every ~40 cycles while its live blocks
stayed flat (bench/soak.py's per-cycle pymalloc records, 120 cycles: 45 -> 48 arenas, 45.7 ->
45.8 MB live, 0.3 -> 3.1 MB of empty pools pinned), ~25 KB a cycle, most of the RSS growth.
On glibc malloc the same objects sit in pages that malloc_trim hands back; the decision
path's CPU was the same within the noise (bench/decision.py, interleaved runs: it is numpy
and OpenCV work, not small-object churn).

glibc gives a thread its own malloc arena (up to 8 per core) when it first allocates
while the existing ones are taken. The controller's process starts short-lived threads
all the time (the API's worker threads, which anyio retires after 10 s idle; a cycle,
goto or jog worker each), and each arena keeps the free chunks its threads left behind
in pages it never hands back: the soak measured the process's RSS growing ~0.12 MB a
cycle with the Python heap and malloc's in-use bytes flat, only malloc's free bytes
growing (bench/soak.py, 40 cycles with the API round: +4.4 MB default, +0.5 MB with two
arenas; malloc_trim(0) after every cycle left +2.5 MB). Two arenas serve the
controller's few busy threads on this 2-core machine; the motion bus loop runs in a
process of its own.
"""
from __future__ import annotations

import ctypes
import functools
import os
import sys

#: the Python allocator the controller's process runs on (the PYTHONMALLOC environment variable)
PYTHON_ALLOCATOR = "malloc"
#: mallopt's M_ARENA_MAX (glibc malloc.h)
_M_ARENA_MAX = -8
#: the controller's default bound (MALLOC_ARENA_MAX in the environment takes precedence)
ARENAS = 2
#: mallopt's M_MMAP_THRESHOLD, and the controller's fixed value (bytes): above the vision's
#: per-frame temporaries (a part's coverage upsampled for its sub-pixel contour, ~1.3 MB), which
#: at 256 KiB each took a fresh mapping and its page faults: ~170 faults per acquisition, and
#: bench/cell.py's acquire 0.7-1.2 ms CPU more (interleaved runs, image -> motion median
#: 22.1/18.7/19.2 against 18.1/16.6/18.1 ms at 4 MiB); the cycle-end trim hands their pages back
_M_MMAP_THRESHOLD = -3
MMAP_THRESHOLD = 4 * 1024 * 1024
#: mallopt's M_TRIM_THRESHOLD, and the controller's fixed value (bytes). Fixing the mmap threshold
#: leaves glibc's trim threshold at its 128 KiB default: every free that left that much at the top
#: of a heap handed it back, and the next acquisition faulted it in again (in the cell 115-185
#: page faults per acquisition, on every step, measured with getrusage; 0 on a cycle's second step
#: at 32 MiB). The cycle-end trim (trim_free_memory) still hands the free pages back.
_M_TRIM_THRESHOLD = -1
TRIM_THRESHOLD = 32 * 1024 * 1024


@functools.lru_cache(maxsize=1)
def _glibc() -> ctypes.CDLL | None:
    """The process's libc as a ctypes library when it is glibc, else None (the symbols already
    loaded: no ``find_library``, which runs ldconfig in a subprocess)."""
    try:
        libc = ctypes.CDLL(None)
    except OSError:
        return None
    return libc if hasattr(libc, "gnu_get_libc_version") else None


def trim_free_memory() -> bool:
    """Hand malloc's free pages back to the system (glibc malloc_trim(0): every arena, the
    middle of the heap too). A cycle's large temporaries (images, paths: MBs) leave free
    chunks between live ones that malloc keeps; the soak saw the RSS step up by ~2.5 MB with
    malloc's free bytes growing by as much and its in-use bytes flat. Called when a cycle
    ends, off the image -> motion path (it walks every arena). False without glibc."""
    libc = _glibc()
    if libc is None:
        return False
    libc.malloc_trim.argtypes, libc.malloc_trim.restype = (ctypes.c_size_t,), ctypes.c_int
    libc.malloc_trim(0)
    return True


def limit_malloc_arenas(n: int = ARENAS) -> bool:
    """Bound glibc's malloc arenas to ``n`` for the threads that allocate from now on (arenas
    already made stay). False (nothing done) without glibc, or when MALLOC_ARENA_MAX is set:
    the operator's setting wins."""
    if n < 1:
        raise ValueError(f"malloc arenas: need at least 1, got {n}")
    return _mallopt(_M_ARENA_MAX, n, "MALLOC_ARENA_MAX")


def fix_mmap_threshold(n_bytes: int = MMAP_THRESHOLD) -> bool:
    """Serve every allocation of ``n_bytes`` or more from its own mmap, returned to the system
    when freed. glibc's default threshold is dynamic: it rises to the size of the largest
    mmapped block freed (up to 32 MB), so after a cycle frees its first images and paths,
    the next ones of that size go to the heap, between long-lived blocks, and leave holes
    the heap keeps (the soak's RSS crept while malloc's free bytes grew). A fixed threshold
    also stops the trim threshold's rise: it stays at 128 KiB unless fixed too
    (``fix_trim_threshold``). False when not done: no glibc, or MALLOC_MMAP_THRESHOLD_
    is set (the operator's setting wins)."""
    if n_bytes < 0:
        raise ValueError(f"mmap threshold: need >= 0 bytes, got {n_bytes}")
    return _mallopt(_M_MMAP_THRESHOLD, n_bytes, "MALLOC_MMAP_THRESHOLD_")


def fix_trim_threshold(n_bytes: int = TRIM_THRESHOLD) -> bool:
    """Keep up to ``n_bytes`` free at the top of a heap instead of handing them back at each free
    (see TRIM_THRESHOLD). False when not done: no glibc, or MALLOC_TRIM_THRESHOLD_ is set (the
    operator's setting wins)."""
    if n_bytes < 0:
        raise ValueError(f"trim threshold: need >= 0 bytes, got {n_bytes}")
    return _mallopt(_M_TRIM_THRESHOLD, n_bytes, "MALLOC_TRIM_THRESHOLD_")


def _mallopt(option: int, value: int, env: str) -> bool:
    """glibc mallopt(option, value), unless the environment variable ``env`` (glibc's own
    tunable for it) is set: the operator's setting wins. False when not done."""
    if os.environ.get(env):
        return False
    libc = _glibc()  # mallopt exists elsewhere with other options: glibc only
    if libc is None:
        return False
    libc.mallopt.argtypes, libc.mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    return libc.mallopt(option, int(value)) == 1


def reexec_on_system_malloc() -> None:
    """Run this process again, the same command line and pid (execve), with PYTHONMALLOC=malloc:
    Python reads the allocator only at start-up. Returns without doing anything when
    PYTHONMALLOC is already set (the operator's setting wins, e.g. ``pymalloc``) or without
    glibc (no malloc_trim to hand pages back). Call it first thing, before any file, socket
    or thread is opened: nothing of this process survives the exec but its open descriptors."""
    if os.environ.get("PYTHONMALLOC") or _glibc() is None:
        return
    sys.stdout.flush()
    sys.stderr.flush()
    os.execve(sys.executable, list(sys.orig_argv), {**os.environ, "PYTHONMALLOC": PYTHON_ALLOCATOR})
