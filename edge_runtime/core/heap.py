"""The process heap of a long-running daemon (glibc; a no-op elsewhere).

After a model swap the old session is freed, but glibc keeps the pages in its arenas (a
long-running daemon grew 8 MB a swap for the first few, measured in benchmarks/soak.py):
`return_freed()` hands them back.  Tried and not kept (session 16): fixing glibc's mmap and trim
thresholds at start (`mallopt`, 256 KiB / 1 MiB) kept RSS 4 MB lower in the field soak, but every
large temporary then cost a fresh mapping, and the first minute's swap lost 177-669 steady
estimates to queue overflow (none with glibc's defaults).
"""
from __future__ import annotations

import ctypes
import gc


def return_freed() -> None:
    """Collect, then `malloc_trim(0)`: the freed pages back to the OS (rare: once per swap)."""
    gc.collect()
    try:
        libc = ctypes.CDLL("libc.so.6")
    except OSError:
        return
    if hasattr(libc, "malloc_trim"):
        libc.malloc_trim(0)
