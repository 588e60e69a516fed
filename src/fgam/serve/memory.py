"""The C allocator's thresholds for a server that allocates an image's worth of memory
per request (Linux with glibc).

glibc's ``malloc`` serves an allocation above its mmap threshold (128 kB at first, then
raised as such blocks are freed, per process) with a fresh ``mmap``, and gives memory at
the top of a heap back to the system once more than its trim threshold is free there. A
request's image body, its decoded pixels and the detector's input are each an MB or more,
allocated and freed once per request: with the thresholds as they are, many requests
fault their pages in afresh, more so on a thread of its own (a TCP connection's), whose
heap is trimmed apart. ``benchmarks/load_serve.py`` on the project's 2-core AMD EPYC
found the server's decode of a 1280x1024 BMP 1.00 ms on the TCP connection's thread
against 0.29 ms with the thresholds raised (the environment's ``MALLOC_MMAP_THRESHOLD_``
and ``MALLOC_TRIM_THRESHOLD_``), and the server's own added time over TCP 2.80, 2.28,
2.08 ms against 1.91, 1.92, 1.85 for BMP, PNG and JPEG.
"""

from __future__ import annotations

import ctypes

__all__ = ["MMAP_THRESHOLD", "TRIM_THRESHOLD", "keep_freed_memory"]

#: Allocations up to this many bytes come from the heap: glibc's largest on 64-bit.
MMAP_THRESHOLD = 32 * 1024 * 1024
#: Free memory at the top of a heap kept for reuse, up to this many bytes.
TRIM_THRESHOLD = 128 * 1024 * 1024

_M_TRIM_THRESHOLD = -1  # glibc's malloc.h
_M_MMAP_THRESHOLD = -3


def keep_freed_memory() -> bool:
    """Raise this process's mmap and trim thresholds (:data:`MMAP_THRESHOLD`,
    :data:`TRIM_THRESHOLD`), so that freed request buffers are reused, not mapped and
    faulted in again. The process then keeps up to about that much more memory resident.

    Returns False, and changes nothing, where the C library has no ``mallopt`` (not glibc)
    or refuses a value.
    """
    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError, TypeError):
        return False
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    mallopt.restype = ctypes.c_int
    return bool(mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD)) and bool(
        mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD)
    )
