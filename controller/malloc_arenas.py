"""A bound on glibc's malloc arenas for the controller's process.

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
import ctypes.util
import os

#: mallopt's M_ARENA_MAX (glibc malloc.h)
_M_ARENA_MAX = -8
#: the controller's default bound (MALLOC_ARENA_MAX in the environment takes precedence)
ARENAS = 2


def limit_malloc_arenas(n: int = ARENAS) -> bool:
    """Bound glibc's malloc arenas to ``n`` for the threads that allocate from now on (arenas
    already made stay). False (nothing done) without glibc, or when MALLOC_ARENA_MAX is set:
    the operator's setting wins."""
    if n < 1:
        raise ValueError(f"malloc arenas: need at least 1, got {n}")
    if os.environ.get("MALLOC_ARENA_MAX"):
        return False
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name)
        mallopt = libc.mallopt
    except (OSError, AttributeError, TypeError):
        return False
    if not hasattr(libc, "gnu_get_libc_version"):  # mallopt exists elsewhere with other options
        return False
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    return mallopt(_M_ARENA_MAX, int(n)) == 1
