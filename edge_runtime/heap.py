"""The process heap of a long-running daemon (glibc; a no-op elsewhere).

glibc's malloc raises its mmap threshold (and with it the trim threshold) each time a large
block is freed, up to 32 MB: after a model load, a probe or a burst of large temporaries, big
allocations come from the heap and freed memory stays in it.  A daemon that runs for months then
creeps (benchmarks/soak.py, issue 34: +1 MB over 14 minutes, handed back only by the next swap's
trim).  `settle()`, once at start, fixes both thresholds (so blocks of 256 KiB and more are
mapped and unmapped on their own, and a free heap top over 1 MiB goes back); `return_freed()`,
after a swap, hands back what the old model's session left behind.
"""
from __future__ import annotations

import ctypes
import gc

M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3  # glibc's mallopt parameters (malloc.h)
MMAP_THRESHOLD_BYTES = 256 * 1024
TRIM_THRESHOLD_BYTES = 1024 * 1024


def _libc():
    try:
        return ctypes.CDLL("libc.so.6")
    except OSError:
        return None


def settle() -> bool:
    """Fixed thresholds from now on (True where glibc took them)."""
    libc = _libc()
    if libc is None or not hasattr(libc, "mallopt"):
        return False
    return bool(libc.mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES)) and \
        bool(libc.mallopt(M_TRIM_THRESHOLD, TRIM_THRESHOLD_BYTES))


def return_freed() -> None:
    """Collect, then `malloc_trim(0)`: the freed pages back to the OS (rare: once per swap)."""
    gc.collect()
    libc = _libc()
    if libc is not None and hasattr(libc, "malloc_trim"):
        libc.malloc_trim(0)
