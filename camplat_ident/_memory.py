"""Letting freed arrays go back to the system (glibc), and numpy's arrays in ordinary pages.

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


def ordinary_pages() -> bool:
    """numpy's large arrays without its request for transparent huge pages (madvise), for
    this process; False where numpy has no such switch.

    A huge page is zeroed (and, under the kernel's default ``defrag=madvise``, compacted
    for) when first touched: on the 2-core development machine the one-hour log's columnar
    pass took 1.5 s (0.45 s of it in the kernel) with ordinary pages against 2.0 s (0.9 s)
    with huge pages, and analyze writes every column it makes once. The numbers are the same
    bits; only the paging differs. (numpy's own switch is ``NUMPY_MADVISE_HUGEPAGE=0`` before
    its import.)
    """
    import numpy as np

    core = getattr(np, "_core", None) or getattr(np, "core", None)
    setter = getattr(getattr(core, "multiarray", None), "_set_madvise_hugepage", None)
    if setter is None:
        return False
    setter(False)
    return True
