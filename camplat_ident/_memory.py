"""Letting freed arrays go back to the system (glibc).

glibc serves large allocations from their own memory mappings and unmaps them when they are
freed, but its threshold for that adapts: after the first such block is freed, blocks up to
that size (at most 32 MB) come from the heap, whose freed memory the process keeps. On a long
log (one hour at 1 kHz: 29 MB a column) analyze's peak memory then grows with every
temporary column. A fixed threshold keeps the peak at what is really alive at once.
"""

from __future__ import annotations

M_MMAP_THRESHOLD = -3  # mallopt parameter (glibc malloc.h)
# above a chunk of the usual 1 MiB of records (a little more than 1 MiB decompressed): at 1 MiB
# every chunk's decompressed buffer was a fresh mapping, 250 of its pages faulted in each time
# (a one-hour log: 0.5 s of system time in the columnar pass); a long log's columns (29 MB an
# hour) are mapped on their own and given back as before
THRESHOLD_BYTES = 4 << 20


def return_freed_memory() -> bool:
    """Fix glibc's mmap threshold at 4 MiB for this process; False where there is no glibc.

    libc's symbols are among the process's own (``CDLL(None)``), which saves
    ``ctypes.util.find_library``'s search (the command line calls this at every start).
    """
    import ctypes

    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError, TypeError):  # not glibc (macOS, Windows)
        return False
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    mallopt.restype = ctypes.c_int
    return bool(mallopt(M_MMAP_THRESHOLD, THRESHOLD_BYTES))
