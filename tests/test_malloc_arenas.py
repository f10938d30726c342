"""controller.malloc_arenas: the controller's process keeps to a few glibc malloc arenas."""
import os
import platform
import subprocess
import sys
from pathlib import Path

import pytest

from controller.malloc_arenas import limit_malloc_arenas

ROOT = Path(__file__).resolve().parents[1]

# 8 threads alive at once, each allocating; then glibc's own report of its arenas (<heap nr=...>)
PROBE = r"""
import ctypes, os, sys, tempfile, threading
from controller.malloc_arenas import limit_malloc_arenas
print("limited" if (sys.argv[1] == "limit" and limit_malloc_arenas(2)) else "default")
go, ready = threading.Event(), threading.Barrier(9)
def work():
    keep = [bytearray(4096) for _ in range(200)]
    ready.wait()
    go.wait()
threads = [threading.Thread(target=work) for _ in range(8)]
for t in threads: t.start()
ready.wait()
libc = ctypes.CDLL("libc.so.6")
libc.fopen.restype = ctypes.c_void_p
path = tempfile.mktemp()
f = libc.fopen(path.encode(), b"w")
libc.malloc_info(0, ctypes.c_void_p(f))
libc.fclose(ctypes.c_void_p(f))
go.set()
for t in threads: t.join()
print(open(path).read().count("<heap nr="))
os.unlink(path)
"""


def _arenas(mode: str) -> tuple[str, int]:
    env = {k: v for k, v in os.environ.items() if k != "MALLOC_ARENA_MAX"}
    env["PYTHONPATH"] = str(ROOT)
    out = subprocess.run([sys.executable, "-c", PROBE, mode], capture_output=True, text=True, env=env,
                         timeout=60, check=True).stdout.split()
    return out[0], int(out[1])


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="glibc malloc only")
def test_threads_share_two_arenas_once_limited():
    mode, limited = _arenas("limit")
    assert mode == "limited" and limited <= 2
    assert _arenas("default")[1] > 2  # the probe does make arenas without the bound


def test_the_operator_setting_wins(monkeypatch):
    monkeypatch.setenv("MALLOC_ARENA_MAX", "4")
    assert limit_malloc_arenas() is False


def test_at_least_one_arena():
    with pytest.raises(ValueError, match="at least 1"):
        limit_malloc_arenas(0)


# 40 MB of 4 KB blocks (below the mmap threshold: on the heap), every 16th kept, the rest freed:
# the free chunks sit between live ones, so malloc keeps their pages until trimmed
TRIM_PROBE = r"""
import ctypes, sys
from controller.malloc_arenas import trim_free_memory
libc = ctypes.CDLL(None)
libc.malloc.restype = ctypes.c_void_p
libc.free.argtypes = (ctypes.c_void_p,)
def rss_mb():
    return int(open("/proc/self/statm").read().split()[1]) * 4096 / 1e6
blocks = [libc.malloc(4096) for _ in range(10000)]
for b in blocks:
    ctypes.memset(b, 1, 4096)
for i, b in enumerate(blocks):
    if i % 16:
        libc.free(b)
before = rss_mb()
trimmed = trim_free_memory()
print(trimmed, before - rss_mb())
"""


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="glibc malloc only")
def test_trim_hands_the_free_pages_between_live_blocks_back():
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    out = subprocess.run([sys.executable, "-c", TRIM_PROBE], capture_output=True, text=True, env=env,
                         timeout=60, check=True).stdout.split()
    assert out[0] == "True"
    assert float(out[1]) > 20.0  # of the ~38 MB freed, most pages went back


# glibc's dynamic threshold: freeing a 4 MB mmapped block raises it to 4 MB, so the next 1 MB
# block comes from the heap; with the threshold fixed it is mmapped (and handed back when freed)
MMAP_PROBE = r"""
import ctypes, sys
from controller.malloc_arenas import MMAP_THRESHOLD, fix_mmap_threshold
class MI(ctypes.Structure):
    _fields_ = [(n, ctypes.c_size_t) for n in ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks",
                                               "fsmblks", "uordblks", "fordblks", "keepcost")]
libc = ctypes.CDLL(None)
libc.malloc.restype, libc.free.argtypes = ctypes.c_void_p, (ctypes.c_void_p,)
libc.mallinfo2.restype = MI
fixed = sys.argv[1] == "fix" and fix_mmap_threshold()
libc.free(libc.malloc(16 << 20))  # the dynamic threshold rises to 16 MB
before = libc.mallinfo2().hblks
block = libc.malloc(MMAP_THRESHOLD * 2)
print(fixed, libc.mallinfo2().hblks - before)
"""


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="glibc malloc only")
def test_a_fixed_mmap_threshold_keeps_large_blocks_off_the_heap():
    env = {k: v for k, v in os.environ.items() if k != "MALLOC_MMAP_THRESHOLD_"}
    env["PYTHONPATH"] = str(ROOT)

    def probe(mode):
        return subprocess.run([sys.executable, "-c", MMAP_PROBE, mode], capture_output=True, text=True,
                              env=env, timeout=60, check=True).stdout.split()

    assert probe("fix") == ["True", "1"]  # the block above the fixed threshold has a mapping of its own
    assert probe("default") == ["False", "0"]  # without: the risen threshold put it on the heap


# with the mmap threshold fixed (as the controller fixes it), a 2 MB block freed at the top of the
# heap is handed back at the default 128 KiB trim threshold: the next one faults its pages in
# again; with the trim threshold fixed too it stays, and the next one faults none
TRIM_THRESHOLD_PROBE = r"""
import ctypes, resource, sys
from controller.malloc_arenas import fix_mmap_threshold, fix_trim_threshold
libc = ctypes.CDLL(None)
libc.malloc.restype, libc.free.argtypes = ctypes.c_void_p, (ctypes.c_void_p,)
fix_mmap_threshold()
fixed = sys.argv[1] == "fix" and fix_trim_threshold()
faults = []
for _ in range(3):
    f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    b = libc.malloc(2 << 20)
    ctypes.memset(b, 1, 2 << 20)
    faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0)
    libc.free(b)
print(fixed, faults[-1])
"""


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="glibc malloc only")
def test_a_fixed_trim_threshold_keeps_the_freed_top_of_the_heap():
    env = {k: v for k, v in os.environ.items() if k not in ("MALLOC_TRIM_THRESHOLD_", "MALLOC_MMAP_THRESHOLD_")}
    env["PYTHONPATH"] = str(ROOT)

    def probe(mode):
        out = subprocess.run([sys.executable, "-c", TRIM_THRESHOLD_PROBE, mode], capture_output=True, text=True,
                             env=env, timeout=60, check=True).stdout.split()
        return out[0], int(out[1])

    fixed, faults = probe("fix")
    assert fixed == "True" and faults < 50  # the 512 pages of the block were still there
    fixed, faults = probe("default")
    assert fixed == "False" and faults >= 400  # handed back at the free, faulted in again


def test_the_operator_trim_threshold_wins(monkeypatch):
    from controller.malloc_arenas import fix_trim_threshold

    monkeypatch.setenv("MALLOC_TRIM_THRESHOLD_", "65536")
    assert fix_trim_threshold() is False


def test_the_operator_mmap_threshold_wins(monkeypatch):
    from controller.malloc_arenas import fix_mmap_threshold

    monkeypatch.setenv("MALLOC_MMAP_THRESHOLD_", "65536")
    assert fix_mmap_threshold() is False


REEXEC = r"""
import os, sys
from controller.malloc_arenas import reexec_on_system_malloc
print(os.getpid(), os.environ.get("PYTHONMALLOC", "-"), sys.getallocatedblocks() > 0, *sys.argv[1:], flush=True)
reexec_on_system_malloc()
print("went-on")
"""


def _reexec(**env: str) -> list[list[str]]:
    base = {k: v for k, v in os.environ.items() if k != "PYTHONMALLOC"}
    out = subprocess.run([sys.executable, "-c", REEXEC, "a", "b c"], capture_output=True, text=True, timeout=60,
                         env={**base, "PYTHONPATH": str(ROOT), **env}, check=True).stdout
    return [line.split(" ", 3) for line in out.splitlines()]


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="glibc malloc only")
def test_reexec_runs_the_same_command_again_on_glibc_malloc():
    first, second, last = _reexec()
    assert first[1:] == ["-", "True", "a b c"]  # pymalloc: blocks counted
    assert second == [first[0], "malloc", "False", "a b c"]  # same pid and arguments, no pymalloc blocks
    assert last == ["went-on"]


def test_reexec_leaves_the_operator_allocator(monkeypatch):
    lines = _reexec(PYTHONMALLOC="pymalloc")
    assert len(lines) == 2 and lines[0][1] == "pymalloc" and lines[1] == ["went-on"]
